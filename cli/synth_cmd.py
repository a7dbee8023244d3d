"""``poserefine synth``: render synthetic training images in BOP train format."""

from __future__ import annotations

from pathlib import Path

import click

from poserefine.io.files import check_output_dir
from poserefine.errors import InputError
from poserefine.io.frame import load_camera, parse_K
from poserefine.data.augment import PhotometricAugment
from poserefine.io.mesh import UNITS
from poserefine.runs.parallel import WorkerSettings
from poserefine.synth.generate import SynthConfig, SynthModel, generate, models_from_paths

from .common import handle_errors, parse_ids
from .options import device_option, field_option, field_options, settings_values


@click.command("synth")
@click.option("--models", "model_paths", multiple=True, type=click.Path(path_type=Path),
              help="Mesh file (PLY/OBJ) or BOP models folder (repeatable).")
@click.option("--dataset", "dataset_root", type=click.Path(path_type=Path), help="BOP dataset root: take the models and models_info from it.")
@click.option("--objects", "objects_text", help="Object ids to use, e.g. 21 or 8,21 (default: all given).")
@click.option("--obj-ids", "obj_ids_text", help="Ids of the --models mesh files, in order (default: from obj_NNNNNN names, else 1, 2...).")
@click.option("--models-info", type=click.Path(path_type=Path), help="models_info.json whose symmetries/diameters apply to --models mesh files.")
@click.option("--model-units", type=click.Choice(UNITS), default="auto", show_default=True, help="Units of --models mesh files.")
@click.option("--out", "out_root", type=click.Path(path_type=Path), required=True, help="Output BOP dataset root.")
@click.option("--n-images", type=int, required=True, help="Number of images.")
@field_options(SynthConfig, "seed", "width", "height")
@click.option("--K", "K_text", help="Intrinsics fx,fy,cx,cy (default: LineMOD-like 640x480).")
@click.option("--camera", type=click.Path(path_type=Path), help="BOP scene_camera.json (its first image) or camera JSON, instead of --K.")
@field_options(SynthConfig, "distance", "elevation", "azimuth", "inplane", "objects_per_image", "in_view")
@click.option("--backgrounds", type=click.Path(path_type=Path), help="Folder of background images (default: procedural textures).")
@field_options(SynthConfig, "lighting", "depth_noise", "background_depth")
@click.option("--augment", is_flag=True, help="Photometric augmentation (noise, intensity, contrast, blur, colour) of the written RGB.")
@field_options(SynthConfig, "depth_scale", "images_per_scene", "split")
@field_option(WorkerSettings, "workers", note="(rendering processes of one thread each)")
@device_option()
@handle_errors
def synth_cmd(model_paths, dataset_root, objects_text, obj_ids_text, models_info, model_units, out_root, n_images,
              K_text, camera, backgrounds, augment, workers, device, **options) -> None:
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
    K = SynthConfig().K_matrix
    if camera is not None:
        K = load_camera(camera, _first_im_id(camera)).K
    elif K_text is not None:
        K = parse_K(K_text)
    settings = settings_values(SynthConfig, options)
    config = SynthConfig(K=tuple(float(v) for v in K.reshape(-1)),
                         augment=PhotometricAugment(seed=settings["seed"]) if augment else None, **settings)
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
