"""``poserefine predict``: run the trained pose network on a BOP split, writing initial poses and masks."""

from __future__ import annotations

from pathlib import Path

import click

from poserefine.io.files import check_output_dir
from poserefine.model.predict import DetectionSettings, predict_dataset
from poserefine.runs.batch import DatasetSpec

from .common import handle_errors, parse_ids
from .options import device_option, field_option, field_options


@click.command("predict")
@click.argument("dataset_root", type=click.Path(path_type=Path))
@click.option("--model", "model_path", type=click.Path(path_type=Path), required=True, help="Checkpoint from `poserefine train`.")
@click.option("--out", "out_dir", type=click.Path(path_type=Path), required=True, help="Output folder.")
@field_option(DatasetSpec, "split")
@click.option("--scenes", help="Scene ids, comma-separated (default: all).")
@click.option("--objects", help="Object ids to report, comma-separated (default: all the network knows).")
@field_options(DetectionSettings, "score_threshold", "max_per_object")
@device_option()
@handle_errors
def predict_cmd(dataset_root, model_path, out_dir, split, scenes, objects, score_threshold, max_per_object, device) -> None:
    """Detect objects and estimate their poses and visible masks in every image of DATASET_ROOT/SPLIT.

    Writes OUT/results.csv (BOP results: score, R, t in mm, seconds per image) and
    OUT/mask_pred/<scene>/mask_pred_info.json with 8-bit mask PNGs, usable as --init and --masks of refine/batch.
    """
    from tqdm import tqdm

    check_output_dir(out_dir)
    with tqdm(desc="predicting", unit="img", leave=False) as bar:
        summary = predict_dataset(model_path, dataset_root, out_dir, split, parse_ids(scenes, "--scenes"),
                                  parse_ids(objects, "--objects"), device, score_threshold, max_per_object,
                                  on_image=lambda s, i: bar.update(1))
    click.echo(f"{summary['images']} images, {summary['detections']} detections, "
               f"{summary['seconds_per_image']:.2f} s/image -> {Path(out_dir) / 'results.csv'}")
