"""``poserefine batch`` and ``poserefine merge``: refine every instance of a dataset, in parallel and resumably."""

from __future__ import annotations

import sys
from pathlib import Path

import click

from poserefine.runs.batch import (
    MASK_MODES, BatchSettings, DatasetSpec, default_masks, merge_results, parse_shard, plan_batch, run_batch,
    shard_items,
)
from poserefine.runs.initial import folder_initial_poses, predict_initial_poses
from poserefine.io.bop import parse_symmetric_spec
from poserefine.io.bop_files import read_results_csv
from poserefine.errors import InputError
from poserefine.io.files import check_output_dir
from poserefine.io.frame import parse_K
from poserefine.runs.parallel import WorkerSettings

from .common import handle_errors, parse_ids
from .options import config_from_options, field_option, field_options, refine_options, symmetric_option


@click.command("batch")
@click.argument("dataset", type=click.Path(path_type=Path))
@field_option(DatasetSpec, "split")
@click.option("--init", "init_path", type=click.Path(path_type=Path),
              help="Initial poses: BOP results CSV (default: DATASET/init.csv for a plain folder).")
@click.option("--init-model", type=click.Path(path_type=Path),
              help="Instead of --init: a pose network checkpoint; its poses and visible masks (OUT/network/) are the "
                   "initial poses and, with --masks auto, the target masks.")
@click.option("--masks", default="auto", show_default=True,
              help=f"Target masks M^P: {', '.join(MASK_MODES)}, a folder of predicted masks "
                   "(<scene>/mask_pred_info.json), or auto (mask_visib if present, else mask_pred, else fallback).")
@click.option("--scenes", help="Only these scene ids (comma-separated).")
@click.option("--objects", help="Only these object ids (comma-separated).")
@click.option("--max-per-object", type=click.IntRange(min=1), help="Refine at most this many estimates per object and image (best score first).")
@click.option("--limit", type=click.IntRange(min=1), help="Only the first N instances of the plan (a quick try).")
@click.option("--shard", help="Run shard i of n (i/n, 1-based): whole images dealt round-robin; merge with `poserefine merge`.")
@field_options(WorkerSettings, "workers", "threads")
@field_options(BatchSettings, "decimate")
@symmetric_option()
@click.option("--K", "K_text", help="Plain folder: intrinsics fx,fy,cx,cy for all frames (instead of camera.json).")
@field_options(DatasetSpec, "depth_scale")
@click.option("--model", "model_path", type=click.Path(path_type=Path), help="Plain folder: the mesh (mm), instead of models/.")
@click.option("--obj-id", type=int, default=1, show_default=True, help="Plain folder: object id of --model.")
@field_options(BatchSettings, "log_iterations")
@click.option("--overwrite", is_flag=True, help="Start over in OUT even if it holds a run with other settings.")
@refine_options
@click.option("--out", "out_dir", type=click.Path(path_type=Path), required=True, help="Output folder.")
@handle_errors
def batch_cmd(dataset, split, init_path, init_model, masks, scenes, objects, max_per_object, limit, shard, workers, threads, decimate,
              symmetric, K_text, depth_scale, model_path, obj_id, log_iterations, overwrite, out_dir, **options) -> None:
    """Refine every initial estimate in DATASET (a BOP root or a plain folder, see docs/formats.md) and write OUT/results.csv.

    Each instance's record goes to OUT/instances/ as soon as it is done; running the same command again skips
    finished instances. Failing instances are recorded with their reason and the batch goes on. Also writes
    init.csv, instances.csv (one line per instance), summary.json/.md, and with ground truth the evaluation of the
    initial and refined poses (init_eval.md, results_eval.md). Exit code 1 when no instance succeeded.
    """
    out_dir = check_output_dir(out_dir)  # before anything is loaded or refined
    config, alexnet_weights = config_from_options(options), options["alexnet_weights"]
    i, n = parse_shard(shard)
    sym_ids, _ = parse_symmetric_spec(symmetric, dataset)
    spec = DatasetSpec(
        root=str(dataset), split=split, symmetric_obj_ids=tuple(sym_ids),
        K=None if K_text is None else tuple(parse_K(K_text).reshape(-1)), depth_scale=depth_scale,
        model_paths=((obj_id, str(model_path)),) if model_path is not None else (),
    )
    ds = spec.open()
    if init_model is not None:
        if init_path is not None:
            raise InputError("--init/--init-model", "give one of --init or --init-model")
        init_path, mask_dir, predicted = predict_initial_poses(init_model, ds, Path(out_dir) / "network",
                                                               parse_ids(scenes, "--scenes"), parse_ids(objects, "--objects"), config.device)
        if predicted is not None:
            click.echo(f"network: {predicted['detections']} detections in {predicted['images']} images "
                       f"({predicted['seconds_per_image']:.2f} s per image)", err=True)
        if masks == "auto":
            masks = str(mask_dir)
    init_path = init_path or folder_initial_poses(ds)
    if init_path is None:
        raise InputError("--init", "give the initial poses (a BOP results CSV)")
    estimates = read_results_csv(init_path, check_times=False)
    if masks == "auto":
        masks = default_masks(ds)
        click.echo(f"masks: {masks}", err=True)
    plan = plan_batch(ds, estimates, masks, parse_ids(scenes, "--scenes"), parse_ids(objects, "--objects"), max_per_object)
    items = shard_items(plan[:limit] if limit is not None else plan, i, n)
    if not items:
        raise InputError(init_path, f"no initial estimate matches a frame of {dataset} (split {split}, filters, shard {i}/{n})")
    settings = BatchSettings(spec, config, decimate, None if alexnet_weights is None else str(alexnet_weights), log_iterations)
    run_info = {"argv": sys.argv, "init": str(init_path), "masks": masks, "shard": f"{i}/{n}"}
    click.echo(f"{len(items)} instances in {len({(t.scene_id, t.im_id) for t in items})} images"
               + (f" (shard {i}/{n})" if n > 1 else "") + f", {workers} worker(s)", err=True)
    summary = run_batch(ds, items, settings, out_dir, workers=workers, threads=threads, overwrite=overwrite,
                        run_info=run_info, notes=plan.notes)
    click.echo(f"{summary.planned} instances: {summary.skipped} already done, {summary.refined} refined now in "
               f"{summary.wall_seconds:.1f} s; " + ", ".join(f"{k} {v}" for k, v in sorted(summary.statuses.items())))
    for line in summary.usage_lines():
        click.echo(line)
    for key, reason in summary.failures[:20]:
        click.echo(f"failed {key}: {reason}")
    if len(summary.failures) > 20:
        click.echo(f"... and {len(summary.failures) - 20} more failures (see {summary.paths['log']})")
    for table in summary.tables:
        click.echo(table)
    click.echo(f"wrote {', '.join(str(p) for p in summary.paths.values())}")
    if summary.crashed:
        click.echo(f"{summary.crashed} instances were lost to a crashed worker; run the command again to retry them", err=True)
    if summary.succeeded == 0:
        sys.exit(1)


@click.command("merge")
@click.argument("inputs", nargs=-1, required=True, type=click.Path(path_type=Path))
@click.option("--out", "out_csv", type=click.Path(path_type=Path), required=True, help="Merged BOP results CSV.")
@handle_errors
def merge_cmd(inputs, out_csv) -> None:
    """Combine shard outputs (batch output folders or results CSVs) into one BOP results CSV.

    Refuses overlapping shards (an image in two inputs, whatever the status of its instances). With folders, also
    writes <stem>_instances.csv.
    """
    rows, images = merge_results(inputs, out_csv)
    click.echo(f"merged {len(inputs)} inputs: {rows} estimates in {images} images -> {out_csv}")
