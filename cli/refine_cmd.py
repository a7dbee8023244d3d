"""``poserefine refine``: refine one object pose in one RGB(-D) frame."""

from __future__ import annotations

import time
from pathlib import Path

import click

from poserefine.errors import InputError, require_file
from poserefine.io.files import check_output_dir

from .common import IterationBar, handle_errors, refinement_threads, seconds_since_process_start
from .options import config_from_options, refine_options


@click.command("refine")
@click.option("--rgb", "rgb_path", type=click.Path(path_type=Path), required=True, help="RGB image (PNG/JPG).")
@click.option("--depth", "depth_path", type=click.Path(path_type=Path), help="Depth PNG (uint16); without it the geometric term is off.")
@click.option("--depth-scale", type=click.FloatRange(min=0, min_open=True), help="Millimetres per depth unit (BOP depth_scale); default from --camera, else 1.")
@click.option("--K", "K_text", help="Intrinsics fx,fy,cx,cy (or 9 numbers).")
@click.option("--camera", type=click.Path(path_type=Path), help="BOP scene_camera.json (with --im-id) or a camera JSON, instead of --K.")
@click.option("--model", type=click.Path(path_type=Path), required=True, help="Object mesh (PLY/OBJ; colours or a UV texture).")
@click.option("--model-units", type=click.Choice(["mm", "m"]), help="Units of the mesh; guessed with a warning when not given.")
@click.option("--decimate", type=click.IntRange(min=1), help="Simplify the mesh to about this many faces first (the official models have 5000).")
@click.option("--init", "init_path", type=click.Path(path_type=Path), help="Initial pose: BOP results CSV, or JSON with R and t_mm.")
@click.option("--init-model", type=click.Path(path_type=Path),
              help="Instead of --init: a pose network checkpoint (poserefine train) that detects the object; its visible "
                   "mask is then M^P unless --mask is given.")
@click.option("--obj-id", type=int, help="Object id selecting the row of --init / --gt.")
@click.option("--im-id", type=int, help="Image id selecting the row (and the --camera entry).")
@click.option("--scene-id", type=int, help="Scene id selecting the row.")
@click.option("--mask", "mask_path", type=click.Path(path_type=Path), help="Visible mask M^P (8-bit PNG); default: estimated from depth and the initial pose.")
@click.option("--gt", "gt_path", type=click.Path(path_type=Path), help="Ground-truth pose (CSV or JSON), only to log errors.")
@click.option("--symmetric", is_flag=True, help="Log ADD-S instead of ADD against --gt.")
@refine_options
@click.option("--out", "out_dir", type=click.Path(path_type=Path), required=True, help="Output folder.")
@handle_errors
def refine_cmd(rgb_path, depth_path, depth_scale, K_text, camera, model, model_units, decimate, init_path, init_model, obj_id,
               im_id, scene_id, mask_path, gt_path, symmetric, out_dir, **options) -> None:
    """Refine the pose of MODEL in one frame by minimising L_self, starting from --init (or the network of --init-model).

    Writes OUT/refined.csv (one BOP results row, time = seconds spent), refined.json, iterations.csv,
    curves.png and overlay.png (ground truth blue, initial red, refined green) and prints a summary.
    """
    # everything that needs no loading is checked first: a bad option fails at once, not after the optimisation
    out_dir = check_output_dir(out_dir)
    config = config_from_options(options)
    device = config.device
    if (K_text is None) == (camera is None):
        raise InputError("--K/--camera", "give exactly one of --K or --camera")
    if (init_path is None) == (init_model is None):
        raise InputError("--init/--init-model", "give exactly one of --init or --init-model")
    inputs = {rgb_path: "RGB image", depth_path: "depth image", camera: "camera file", model: "mesh file",
              init_path: "pose file", init_model: "model checkpoint", mask_path: "mask", gt_path: "pose file"}
    for path, what in inputs.items():
        if path is not None:
            require_file(path, what)  # a missing input fails at once, before torch and the readers load
    # the readers, the refiner and the report load torch, OpenCV and trimesh: only once the arguments are sound
    refinement_threads()
    from poserefine.io.frame import load_camera, load_frame, load_mask, parse_K
    from poserefine.io.mesh import load_mesh
    from poserefine.io.pose_file import read_pose_file
    from poserefine.losses import PerceptualLoss
    from poserefine.refine import GroundTruth, Refiner
    from poserefine.runs.initial import network_initial_pose
    from poserefine.runs.plausibility import check_inputs
    from poserefine.runs.report import summary_lines, write_refine_outputs

    imported, began = seconds_since_process_start(), time.perf_counter()  # the interpreter's start, the imports
    if camera is not None:
        cam = load_camera(camera, im_id)
        K, scale = cam.K, depth_scale if depth_scale is not None else (cam.depth_scale or 1.0)
    else:
        K, scale = parse_K(K_text), depth_scale if depth_scale is not None else 1.0
    frame = load_frame(rgb_path, K, depth_path, scale)
    mesh = load_mesh(model, units=model_units or "auto", decimate=decimate)
    mask = load_mask(mask_path, shape=(frame.height, frame.width)) if mask_path is not None else None
    if init_path is not None:
        init, ids = read_pose_file(init_path, obj_id, im_id, scene_id)
    else:
        found = network_initial_pose(init_model, frame, obj_id, device)
        click.echo(f"network: object {found.obj_id}, score {found.score:.2f}", err=True)
        init, mask = found.pose, found.mask if mask is None else mask
        ids = (scene_id or 0, im_id or 0, found.obj_id)
    gt = None
    if gt_path is not None:
        gt_pose, _ = read_pose_file(gt_path, obj_id, im_id, scene_id)
        gt = GroundTruth(gt_pose, symmetric)
    notes = check_inputs(mesh, init, frame.K, frame.width, frame.height, frame.depth, depth_path or "depth",
                         list(frame.notes))
    perceptual = PerceptualLoss(options["alexnet_weights"]) if config.weights.perceptual > 0 else None
    refiner = Refiner(config, perceptual)
    before = {"import": imported, "load": time.perf_counter() - began}  # load: the inputs read, the loss built
    with IterationBar(config.iters + 1) as bar:
        result = refiner.refine(frame, mesh, init, mask=mask, gt=gt, on_iteration=bar)
    paths = write_refine_outputs(out_dir, result, frame, mesh, ids, gt.pose if gt else None, device=device,
                                 input_notes=notes, before=before)
    for line in summary_lines(result, notes):
        click.echo(line)
    click.echo(f"wrote {', '.join(str(p) for p in paths.values())}")
