"""``poserefine eval``: ADD(-S), 5deg 5cm and pose errors of a BOP results CSV, per object."""

from __future__ import annotations

from pathlib import Path

import click

from poserefine.io.bop import BopDataset, parse_symmetric_spec
from poserefine.io.bop_files import read_results_csv
from poserefine.eval.evaluation import evaluate, evaluation_paths, format_table, summarize, write_evaluation

from .common import handle_errors, parse_ids


@click.command("eval")
@click.argument("dataset", type=click.Path(path_type=Path))
@click.argument("results", type=click.Path(path_type=Path))
@click.option("--split", default="test", show_default=True, help="Split folder of the BOP dataset.")
@click.option("--k", "k", type=click.FloatRange(min=0, min_open=True), default=0.1, show_default=True, help="ADD(-S) threshold as a fraction of the diameter.")
@click.option("--symmetric", default="auto", show_default=True,
              help="ADD-S objects: ids (13,21), a bop_toolkit dataset name (ycbv, lm, lmo), 'none', or 'auto' "
                   "(dataset name from the root folder's name). models_info symmetries always count.")
@click.option("--scenes", help="Only these scene ids (comma-separated).")
@click.option("--objects", help="Only these object ids (comma-separated).")
@handle_errors
def eval_cmd(dataset: Path, results: Path, split: str, k: float, symmetric: str, scenes: str | None,
             objects: str | None) -> None:
    """Evaluate RESULTS (a BOP results CSV) against the ground truth of DATASET (a BOP root).

    Prints a per-object table (objects as columns, mean last) and writes it beside RESULTS as
    <stem>_eval.csv and <stem>_eval.md, with per-instance errors in <stem>_errors.csv.
    """
    evaluation_paths(results, check=True)  # before the evaluation, not after it
    sym_ids, sym_source = parse_symmetric_spec(symmetric, dataset)
    ds = BopDataset(dataset, split=split, symmetric_obj_ids=sym_ids)
    estimates = read_results_csv(results, check_poses=True)
    res = evaluate(ds, estimates, k=k, scene_ids=parse_ids(scenes, "--scenes"), obj_ids=parse_ids(objects, "--objects"))
    if not res:
        raise click.ClickException(f"no ground-truth instances in {dataset}/{split} (with the given filters)")
    adds = sorted({r.obj_id for r in res if r.symmetric})
    title = f"{results.name} on {dataset.name}/{split}: ADD(-S) at {k:g} x diameter"
    click.echo(format_table(summarize(res), title=title))
    click.echo(f"ADD-S objects: {adds or 'none'} ({sym_source})")
    for name, path in write_evaluation(res, results, title=title).items():
        click.echo(f"wrote {path}")
