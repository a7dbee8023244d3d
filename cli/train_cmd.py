"""``poserefine train``: stage-1 training of the Self6D network on synthetic (or any labelled BOP) RGB images."""

from __future__ import annotations

from pathlib import Path

import click

from poserefine.io.files import check_output_dir
from poserefine.errors import InputError
from poserefine.model import NetworkConfig, ObjectSet
from poserefine.synth.generate import SynthConfig
from poserefine.train import TrainConfig, train
from poserefine.data.loading import open_pose_dataset

from .common import DEVICE, handle_errors, parse_ids
from .options import field_option, field_options, settings_values


@click.command("train")
@click.argument("dataset_root", type=click.Path(path_type=Path))
@click.option("--out", "out_dir", type=click.Path(path_type=Path), required=True, help="Output folder (checkpoints, curves).")
@field_option(SynthConfig, "split", help="Training split (default: the one `synth` writes; train_pbr...).")
@click.option("--val-split", help="Held-out split evaluated after every epoch (ADD(-S), mask IoU).")
@click.option("--objects", help="Object ids to learn, comma-separated (default: all in models_info.json).")
@field_options(NetworkConfig, "backbone")
@field_option(TrainConfig, "backbone_weights", type=click.Path(path_type=Path))
@field_options(NetworkConfig, "freeze_stages")
@field_options(TrainConfig, "epochs", "batch_size", "lr")
@field_options(NetworkConfig, "input_size", "roi_size", "branch_channels")
@click.option("--no-augment", is_flag=True, help="Switch the photometric augmentation off.")
@field_options(TrainConfig, "max_val_images", "workers", "device", "seed", "resume", device=DEVICE)
@handle_errors
def train_cmd(dataset_root, out_dir, split, val_split, objects, backbone_weights, no_augment, **options) -> None:
    """Train the pose network on DATASET_ROOT/SPLIT (a BOP folder with scene_gt, scene_gt_info and mask_visib).

    Writes OUT/last.pt (every epoch), OUT/model.pt, iterations.csv, epochs.csv and curves.png. For several GPUs or
    machines start it with torchrun (e.g. ``torchrun --nproc_per_node 4 -m poserefine.cli.main train ...``).
    """
    check_output_dir(out_dir)
    obj_ids = parse_ids(objects, "--objects")
    net_settings, settings = settings_values(NetworkConfig, options), settings_values(TrainConfig, options)
    size, seed = net_settings["input_size"], settings["seed"]
    objs = ObjectSet.from_bop(dataset_root, obj_ids, split=split)
    train_set = open_pose_dataset(dataset_root, split, objs.obj_ids, size, augment=not no_augment, seed=seed)
    if len(train_set) == 0:
        raise InputError(Path(dataset_root) / split, f"no training image shows objects {objs.obj_ids}")
    val_set = open_pose_dataset(dataset_root, val_split, objs.obj_ids, size) if val_split else None
    net_cfg = NetworkConfig(obj_ids=objs.obj_ids, diameters=objs.diameters, **net_settings)
    cfg = TrainConfig(out_dir=str(out_dir), backbone_weights=str(backbone_weights) if backbone_weights else None,
                      **settings)
    train(cfg, net_cfg, objs, train_set, val_set, log=lambda s: click.echo(s, err=True))
