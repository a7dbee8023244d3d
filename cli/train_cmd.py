"""``poserefine train``: stage-1 training of the Self6D network on synthetic (or any labelled BOP) RGB images."""

from __future__ import annotations

from pathlib import Path

import click

from poserefine.io.files import check_output_dir
from poserefine.errors import InputError
from poserefine.model import NetworkConfig, ObjectSet
from poserefine.train import TrainConfig, train
from poserefine.data.loading import open_pose_dataset

from .common import DEVICE, handle_errors, parse_ids
from .options import settings_options


def parse_size(text: str | None) -> tuple[int, int] | None:
    if text is None:
        return None
    try:
        w, h = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise InputError("--image-size", f"expected WxH like 320x240, got {text!r}") from None
    if w < 32 or h < 32:
        raise InputError("--image-size", f"images must be at least 32x32, got {text!r}")
    return w, h


@click.command("train")
@click.argument("dataset_root", type=click.Path(path_type=Path))
@click.option("--out", "out_dir", type=click.Path(path_type=Path), required=True, help="Output folder (checkpoints, curves).")
@click.option("--split", default="train_synth", show_default=True, help="Training split (train_synth, train_pbr...).")
@click.option("--val-split", help="Held-out split evaluated after every epoch (ADD(-S), mask IoU).")
@click.option("--objects", help="Object ids to learn, comma-separated (default: all in models_info.json).")
@click.option("--backbone", type=click.Choice(["resnet18", "resnet34", "resnet50"]), default="resnet50", show_default=True)
@click.option("--backbone-weights", type=click.Path(path_type=Path),
              help="ImageNet ResNet state dict (torchvision's); default torch hub or $POSEREFINE_RESNET_WEIGHTS, else random.")
@click.option("--freeze-stages", type=int, default=3, show_default=True, help="Backbone stages frozen (stem, layer1, layer2).")
@click.option("--epochs", type=click.IntRange(min=1), default=8, show_default=True)
@click.option("--batch-size", type=click.IntRange(min=1), default=12, show_default=True, help="Images per step, over all processes.")
@settings_options(TrainConfig, "lr")
@click.option("--image-size", help="Resize images to WxH (K scaled to match), e.g. 320x240.")
@click.option("--roi-size", type=int, default=32, show_default=True, help="ROI-Align output side (mask resolution).")
@click.option("--branch-channels", type=int, default=128, show_default=True, help="Width of the pose and mask branches.")
@click.option("--no-augment", is_flag=True, help="Switch the photometric augmentation off.")
@click.option("--max-val-images", type=int, default=200, show_default=True, help="Held-out images per evaluation.")
@settings_options(TrainConfig, "workers", "device", "seed", device=DEVICE)
@click.option("--resume", is_flag=True, help="Continue from OUT/last.pt.")
@handle_errors
def train_cmd(dataset_root, out_dir, split, val_split, objects, backbone, backbone_weights, freeze_stages, epochs,
              batch_size, lr, image_size, roi_size, branch_channels, no_augment, max_val_images, workers, device, seed,
              resume) -> None:
    """Train the pose network on DATASET_ROOT/SPLIT (a BOP folder with scene_gt, scene_gt_info and mask_visib).

    Writes OUT/last.pt (every epoch), OUT/model.pt, iterations.csv, epochs.csv and curves.png. For several GPUs or
    machines start it with torchrun (e.g. ``torchrun --nproc_per_node 4 -m poserefine.cli.main train ...``).
    """
    check_output_dir(out_dir)
    obj_ids = parse_ids(objects, "--objects")
    size = parse_size(image_size)
    objs = ObjectSet.from_bop(dataset_root, obj_ids, split=split)
    train_set = open_pose_dataset(dataset_root, split, objs.obj_ids, size, augment=not no_augment, seed=seed)
    if len(train_set) == 0:
        raise InputError(Path(dataset_root) / split, f"no training image shows objects {objs.obj_ids}")
    val_set = open_pose_dataset(dataset_root, val_split, objs.obj_ids, size) if val_split else None
    net_cfg = NetworkConfig(obj_ids=objs.obj_ids, diameters=objs.diameters, backbone=int(backbone[6:]),
                            freeze_stages=freeze_stages, roi_size=roi_size, branch_channels=branch_channels, input_size=size)
    cfg = TrainConfig(out_dir=str(out_dir), epochs=epochs, batch_size=batch_size, lr=lr, workers=workers, device=device,
                      seed=seed, resume=resume, max_val_images=max_val_images,
                      backbone_weights=str(backbone_weights) if backbone_weights else None)
    train(cfg, net_cfg, objs, train_set, val_set, log=lambda s: click.echo(s, err=True))
