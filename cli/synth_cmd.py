"""``poserefine synth``: render synthetic training images in BOP train format."""

from __future__ import annotations

from pathlib import Path

import click

from poserefine.io.files import check_output_dir
from poserefine.errors import InputError
from poserefine.io.frame import load_camera, parse_K
from poserefine.data.augment import PhotometricAugment
from poserefine.synth.generate import (
    DEPTH_NOISE_PRESETS,
    LIGHTING_PRESETS,
    SynthConfig,
    SynthModel,
    generate,
    models_from_paths,
    parse_preset,
)

from .common import DEVICE, handle_errors, parse_ids


def _range(text: str, what: str, cast=float) -> tuple:
    try:
        vals = [cast(v) for v in text.split(",") if v.strip()]
    except ValueError:
        raise InputError(what, f"expected lo,hi numbers, got {text!r}") from None
    if len(vals) == 1:
        vals = vals * 2
    if len(vals) != 2 or vals[0] > vals[1]:
        raise InputError(what, f"expected lo,hi with lo <= hi, got {text!r}")
    return tuple(vals)


@click.command("synth")
@click.option("--models", "model_paths", multiple=True, type=click.Path(path_type=Path),
              help="Mesh file (PLY/OBJ) or BOP models folder (repeatable).")
@click.option("--dataset", "dataset_root", type=click.Path(path_type=Path), help="BOP dataset root: take the models and models_info from it.")
@click.option("--objects", "objects_text", help="Object ids to use, e.g. 21 or 8,21 (default: all given).")
@click.option("--obj-ids", "obj_ids_text", help="Ids of the --models mesh files, in order (default: from obj_NNNNNN names, else 1, 2...).")
@click.option("--models-info", type=click.Path(path_type=Path), help="models_info.json whose symmetries/diameters apply to --models mesh files.")
@click.option("--model-units", type=click.Choice(["mm", "m", "auto"]), default="auto", show_default=True, help="Units of --models mesh files.")
@click.option("--out", "out_root", type=click.Path(path_type=Path), required=True, help="Output BOP dataset root.")
@click.option("--n-images", type=int, required=True, help="Number of images.")
@click.option("--seed", type=int, default=0, show_default=True)
@click.option("--width", type=int, help="Image width (default 640).")
@click.option("--height", type=int, help="Image height (default 480).")
@click.option("--K", "K_text", help="Intrinsics fx,fy,cx,cy (default: LineMOD-like 640x480).")
@click.option("--camera", type=click.Path(path_type=Path), help="BOP scene_camera.json (its first image) or camera JSON, instead of --K.")
@click.option("--distance", default="0.4,1.0", show_default=True, help="Object distance range, metres.")
@click.option("--elevation", default="-10,80", show_default=True, help="Camera elevation range above the model's xy plane, degrees.")
@click.option("--azimuth", default="0,360", show_default=True, help="Camera azimuth range about the model z axis, degrees.")
@click.option("--inplane", default="-180,180", show_default=True, help="In-plane rotation range, degrees.")
@click.option("--objects-per-image", default="1", show_default=True, help="Objects per image: N or lo,hi.")
@click.option("--in-view", type=float, default=0.5, show_default=True, help="Keep the centre this many projected radii inside the border.")
@click.option("--backgrounds", type=click.Path(path_type=Path), help="Folder of background images (default: procedural textures).")
@click.option("--light", default="default", show_default=True,
              help=f"Lighting preset {sorted(LIGHTING_PRESETS)} with optional overrides, e.g. 'harsh,ambient=0.1:0.2'.")
@click.option("--depth-noise", default="none", show_default=True,
              help=f"Depth noise preset {sorted(DEPTH_NOISE_PRESETS)} with overrides, e.g. 'kinect,dropout=0.05'.")
@click.option("--background-depth", type=click.Choice(["plane", "none"]), default="plane", show_default=True)
@click.option("--augment", is_flag=True, help="Photometric augmentation (noise, intensity, contrast, blur, colour) of the written RGB.")
@click.option("--depth-scale", type=float, default=0.1, show_default=True, help="Millimetres per depth unit in the PNGs.")
@click.option("--images-per-scene", type=int, default=1000, show_default=True)
@click.option("--split", default="train_synth", show_default=True, help="Split folder name.")
@click.option("--workers", type=int, default=1, show_default=True, help="Rendering processes.")
@click.option("--device", type=DEVICE, default=None, help="Torch device for rendering (default cpu).")
@handle_errors
def synth_cmd(model_paths, dataset_root, objects_text, obj_ids_text, models_info, model_units, out_root, n_images, seed,
              width, height, K_text, camera, distance, elevation, azimuth, inplane, objects_per_image, in_view,
              backgrounds, light, depth_noise, background_depth, augment, depth_scale, images_per_scene, split,
              workers, device) -> None:
    """Render N training images of the given objects into OUT/SPLIT in BOP train format (rgb, depth, mask,
    mask_visib, scene_gt, scene_gt_info, scene_camera) and OUT/models. Same arguments, same bytes; a rerun resumes.

    Poses are model-to-camera in the OpenCV camera; files use BOP units (mm).
    """
    check_output_dir(out_root, "out_root")
    only = parse_ids(objects_text, "--objects")
    models: list[SynthModel] = []
    if dataset_root is not None:
        models_dir = Path(dataset_root) / "models"
        if not models_dir.is_dir():
            raise InputError(models_dir, "the dataset has no models folder")
        models += models_from_paths([models_dir], only=only)
    if model_paths:
        models += models_from_paths(model_paths, parse_ids(obj_ids_text, "--obj-ids"), model_units, models_info, only)
    if not models:
        raise InputError("--models/--dataset", "give mesh files or a models folder (--models), or --dataset ROOT")
    if K_text is not None and camera is not None:
        raise InputError("--K/--camera", "give at most one of --K or --camera")
    base = SynthConfig()
    K = base.K_matrix
    scale = depth_scale
    if camera is not None:
        cam = load_camera(camera, _first_im_id(camera))
        K = cam.K
    elif K_text is not None:
        K = parse_K(K_text)
    lo, hi = _range(objects_per_image, "--objects-per-image", int)
    config = SynthConfig(
        width=width or base.width, height=height or base.height, K=tuple(float(v) for v in K.reshape(-1)),
        distance=_range(distance, "--distance"), elevation=_range(elevation, "--elevation"),
        azimuth=_range(azimuth, "--azimuth"), inplane=_range(inplane, "--inplane"), objects_per_image=(lo, hi),
        in_view=in_view, lighting=parse_preset(light, LIGHTING_PRESETS, "--light"),
        depth_noise=parse_preset(depth_noise, DEPTH_NOISE_PRESETS, "--depth-noise"),
        background_depth=background_depth, augment=PhotometricAugment(seed=seed) if augment else None,
        depth_scale=scale, images_per_scene=images_per_scene, split=split, seed=seed,
    )
    r = generate(models, out_root, n_images, config, backgrounds, workers=workers, device=device)
    rate = r["written"] / r["seconds"] if r["seconds"] > 0 and r["written"] else 0.0
    click.echo(f"wrote {r['written']} images ({r['skipped']} already there) to {r['split_dir']} "
               f"in {r['seconds']:.1f} s ({rate:.2f} images/s); objects {[m.obj_id for m in models]}")


def _first_im_id(path: Path) -> int | None:
    import json

    try:
        data = json.loads(Path(path).read_text())
    except (OSError, ValueError):
        return None  # load_camera reports the problem
    if isinstance(data, dict) and data and all(k.isdigit() for k in data):
        return min(int(k) for k in data)
    return None
