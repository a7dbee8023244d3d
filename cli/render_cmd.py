"""``poserefine render``: draw a pose (and optionally the ground truth and an initial pose) on a frame."""

from __future__ import annotations

from pathlib import Path

import click
import numpy as np

from poserefine.io.bop_files import read_results_csv, select_estimate
from poserefine.errors import InputError
from poserefine.io.files import atomic_write, check_output_file
from poserefine.io.frame import load_rgb, parse_K
from poserefine.io.mesh import UNITS, load_mesh
from poserefine.render import render_mesh
from poserefine.runs.plausibility import check_inputs
from poserefine.viz.overlay import PoseLayer, draw_pose_overlay, save_png

from .common import handle_errors
from .options import device_option


def pick_pose(path: Path, obj_id, im_id, scene_id):
    est = select_estimate(read_results_csv(path), obj_id, im_id, scene_id, source=path)
    return est.pose.check(path)


@click.command("render")
@click.option("--model", type=click.Path(path_type=Path), required=True, help="Mesh file (PLY/OBJ, colours or UV texture).")
@click.option("--model-units", type=click.Choice([u for u in UNITS if u != "auto"]), default=None,
              help="Units of the mesh file; guessed from its extent (with a warning) when not given.")
@click.option("--K", "K_text", required=True, help="Intrinsics fx,fy,cx,cy (or 9 numbers, row-major).")
@click.option("--width", type=click.IntRange(min=1), required=True, help="Image width, pixels.")
@click.option("--height", type=click.IntRange(min=1), required=True, help="Image height, pixels.")
@click.option("--pose", "pose_csv", type=click.Path(path_type=Path), required=True,
              help="BOP results CSV (R row-major, t in mm); the ids select a row when it has several.")
@click.option("--gt", "gt_csv", type=click.Path(path_type=Path), help="Ground-truth pose CSV, drawn in blue.")
@click.option("--init", "init_csv", type=click.Path(path_type=Path), help="Initial pose CSV, drawn in red.")
@click.option("--obj-id", type=int, help="Object id of the row to draw.")
@click.option("--im-id", type=int, help="Image id of the row to draw.")
@click.option("--scene-id", type=int, help="Scene id of the row to draw.")
@click.option("--rgb", "rgb_path", type=click.Path(path_type=Path), help="Image to draw on (default: black).")
@click.option("--out", "out_path", type=click.Path(path_type=Path), required=True, help="Overlay PNG to write.")
@click.option("--save-depth", type=click.Path(path_type=Path), help="Write the rendered depth (float32 H x W, metres, 0 = empty) as .npy.")
@click.option("--save-mask", type=click.Path(path_type=Path), help="Write the rendered hard mask as an 8-bit PNG (255 = object).")
@device_option()
@handle_errors
def render_cmd(model, model_units, K_text, width, height, pose_csv, gt_csv, init_csv, obj_id, im_id, scene_id,
               rgb_path, out_path, save_depth, save_mask, device) -> None:
    """Render a pose of MODEL with K and draw it: rendered colours blended over the image, the silhouette contour
    and the projected 3D bounding box (pose green, --init red, --gt blue)."""
    for path, field in ((out_path, "out_path"), (save_depth, "save_depth"), (save_mask, "save_mask")):
        if path is not None:
            check_output_file(path, field)
    K = parse_K(K_text)
    mesh = load_mesh(model, units=model_units or "auto")
    if rgb_path is not None:
        image = load_rgb(rgb_path)
        if image.shape[:2] != (height, width):
            raise InputError(rgb_path, f"image is {image.shape[1]}x{image.shape[0]}, not --width {width} x --height {height}")
    else:
        image = np.zeros((height, width, 3), np.uint8)
    layers = []
    if gt_csv is not None:
        layers.append(PoseLayer("gt", pick_pose(gt_csv, obj_id, im_id, scene_id)))
    if init_csv is not None:
        layers.append(PoseLayer("init", pick_pose(init_csv, obj_id, im_id, scene_id)))
    pose = pick_pose(pose_csv, obj_id, im_id, scene_id)
    layers.append(PoseLayer("refined" if init_csv is not None else "pose", pose))
    check_inputs(mesh, pose, K, width, height)
    # everything is drawn before anything is written: a failure leaves no partial set of outputs
    overlay = draw_pose_overlay(image, mesh, K, layers, device=device)
    if save_depth is not None or save_mask is not None:
        out = render_mesh(mesh, pose.R, pose.t, K, width, height, device=device)
        depth = out.depth[0].detach().cpu().numpy().astype(np.float32)
        mask = out.hard_mask[0].cpu().numpy().astype(np.uint8) * 255
    save_png(out_path, overlay)
    click.echo(f"wrote {out_path}")
    if save_depth is not None:
        atomic_write(save_depth, lambda p: np.save(p, depth))
        click.echo(f"wrote {save_depth}")
    if save_mask is not None:
        save_png(save_mask, mask)
        click.echo(f"wrote {save_mask}")
