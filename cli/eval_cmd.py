"""``poserefine eval``: ADD(-S), 5deg 5cm and pose errors of a BOP results CSV, per object; with ``--metrics bop19``
also the BOP Challenge's average recalls (AR, AR_VSD, AR_MSSD, AR_MSPD)."""

from __future__ import annotations

from pathlib import Path

import click

from poserefine.io.bop import BopDataset, parse_symmetric_spec
from poserefine.io.bop_files import read_results_csv
from poserefine.runs.batch import DatasetSpec
from poserefine.eval.evaluation import (
    METRICS, evaluate, evaluation_paths, format_bop19, format_table, parse_metrics, summarize, write_evaluation,
)

from .common import handle_errors, parse_ids
from .options import field_option, symmetric_option


@click.command("eval")
@click.argument("dataset", type=click.Path(path_type=Path))
@click.argument("results", type=click.Path(path_type=Path))
@field_option(DatasetSpec, "split")
@click.option("--k", "k", type=click.FloatRange(min=0, min_open=True), default=0.1, show_default=True, help="ADD(-S) threshold as a fraction of the diameter.")
@symmetric_option()
@click.option("--scenes", help="Only these scene ids (comma-separated).")
@click.option("--objects", help="Only these object ids (comma-separated).")
@click.option("--metrics", default="add", show_default=True,
              help=f"Comma-separated, of {', '.join(METRICS)}: 'add' is the ADD(-S) / 5deg 5cm table (always); "
                   "'bop19' adds the BOP Challenge's AR = mean(AR_VSD, AR_MSSD, AR_MSPD) as bop_toolkit computes it.")
@click.option("--models-dir", default="models", show_default=True,
              help="Model folder of the dataset root whose vertices the errors use (bop_toolkit evaluates BOP "
                   "datasets with 'models_eval').")
@handle_errors
def eval_cmd(dataset: Path, results: Path, split: str, k: float, symmetric: str, scenes: str | None,
             objects: str | None, metrics: str, models_dir: str) -> None:
    """Evaluate RESULTS (a BOP results CSV) against the ground truth of DATASET (a BOP root).

    Prints a per-object table (objects as columns, mean last) and writes it beside RESULTS as
    <stem>_eval.csv and <stem>_eval.md, with per-instance errors in <stem>_errors.csv. With --metrics bop19 also
    the BOP19 average recalls per object, their mean and 'all' (every target pooled: the dataset's BOP score).
    """
    wanted = parse_metrics(metrics)
    evaluation_paths(results, check=True)  # before the evaluation, not after it
    sym_ids, sym_source = parse_symmetric_spec(symmetric, dataset)
    ds = BopDataset(dataset, split=split, models_dir=models_dir, symmetric_obj_ids=sym_ids)
    estimates = read_results_csv(results, check_poses=True)
    scene_ids, obj_ids = parse_ids(scenes, "--scenes"), parse_ids(objects, "--objects")
    bop19 = None
    if "bop19" in wanted:
        from poserefine.eval.average_recall import evaluate_bop19

        bop19 = evaluate_bop19(ds, estimates, scene_ids=scene_ids, obj_ids=obj_ids, source=results)
    res = evaluate(ds, estimates, k=k, scene_ids=scene_ids, obj_ids=obj_ids)
    if not res:
        raise click.ClickException(f"no ground-truth instances in {dataset}/{split} (with the given filters)")
    adds = sorted({r.obj_id for r in res if r.symmetric})
    title = f"{results.name} on {dataset.name}/{split}: ADD(-S) at {k:g} x diameter"
    click.echo(format_table(summarize(res), title=title))
    click.echo(f"ADD-S objects: {adds or 'none'} ({sym_source})")
    ar_title = f"{results.name} on {dataset.name}/{split}: BOP19 average recall, AR = mean(AR_VSD, AR_MSSD, AR_MSPD)"
    if bop19 is not None:
        click.echo("\n" + format_bop19(bop19, ar_title))
    for name, path in write_evaluation(res, results, title=title, bop19=bop19, bop19_title=ar_title).items():
        click.echo(f"wrote {path}")
