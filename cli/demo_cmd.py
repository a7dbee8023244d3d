"""``poserefine demo``: the main job on the bundled sample."""

from __future__ import annotations

from pathlib import Path

import click

from poserefine.demo import DEMO_OBJ_ID, DEMO_ROT_DEG, DEMO_TRANS_M, prepare_demo
from poserefine.evaluation import evaluate, format_table, summarize, write_evaluation
from poserefine.bop import read_results_csv

from .common import handle_errors


@click.command("demo")
@click.option("--out", "out_dir", type=click.Path(path_type=Path), default=Path("out/demo"), show_default=True,
              help="Output folder.")
@click.option("--sample", type=click.Path(path_type=Path), default=None,
              help="BOP root of the sample (default: samples/ycbv-real of the checkout).")
@handle_errors
def demo_cmd(out_dir: Path, sample: Path | None) -> None:
    """Run on the bundled YCB-Video sample: the foam brick (obj 21) from its ground truth perturbed by
    15 deg and 2 cm (seed 0), written to OUT/init.csv and evaluated against the ground truth."""
    case = prepare_demo(out_dir, sample)
    click.echo(f"sample: {case.dataset.root} (scene 1, image 1, obj {DEMO_OBJ_ID}); initial pose = ground truth "
               f"perturbed by {DEMO_ROT_DEG:g} deg / {DEMO_TRANS_M * 100:g} cm -> {case.init_csv}")
    res = evaluate(case.dataset, read_results_csv(case.init_csv), obj_ids=[DEMO_OBJ_ID])
    click.echo(format_table(summarize(res), title="initial pose"))
    for path in write_evaluation(res, case.init_csv, title="initial pose").values():
        click.echo(f"wrote {path}")
