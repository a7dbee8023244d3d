"""``poserefine demo``: the main job on the bundled sample."""

from __future__ import annotations

from pathlib import Path

import click

from poserefine.io.files import check_output_dir
from poserefine.refine import RefineConfig
from poserefine.runs.demo import DEMO_OBJ_ID, DEMO_ROT_DEG, DEMO_SEED, DEMO_TRANS_M, prepare_demo, refine_demo

from .common import IterationBar, handle_errors, refinement_threads
from .options import alexnet_option, device_option, setting_option


@click.command("demo")
@click.option("--out", "out_dir", type=click.Path(path_type=Path), default=Path("out/demo"), show_default=True,
              help="Output folder.")
@click.option("--sample", type=click.Path(path_type=Path), default=None,
              help="BOP root of the sample (default: samples/ycbv-real of the checkout).")
@setting_option(RefineConfig, "iters", help="Most optimisation steps (a refinement stops once converged).")
@alexnet_option()
@device_option()
@setting_option(RefineConfig, "objective")
@handle_errors
def demo_cmd(out_dir: Path, sample: Path | None, iters: int, alexnet_weights: Path | None, device: str,
             objective: str) -> None:
    """Refine the foam brick (obj 21) of the bundled YCB-Video frame from its ground truth perturbed by 15 deg and
    2 cm (seed 0), with the frame's visible mask as M^P, and compare initial and refined poses with the ground truth.

    Writes OUT/init.csv and, like `poserefine refine`, refined.csv, refined.json, iterations.csv, curves.png and
    overlay.png, plus the evaluation tables init_eval.md and refined_eval.md and the printed summary summary.txt.
    """
    refinement_threads()
    check_output_dir(out_dir)
    case = prepare_demo(out_dir, sample)
    click.echo(f"sample: {case.dataset.root} (scene 1, image 1, obj {DEMO_OBJ_ID}); initial pose = ground truth "
               f"perturbed by {DEMO_ROT_DEG:g} deg / {DEMO_TRANS_M * 100:g} cm (seed {DEMO_SEED}) -> {case.init_csv}; "
               f"at most {iters} steps")
    with IterationBar(iters + 1) as bar:
        outcome = refine_demo(case, out_dir, iters, alexnet_weights, device, on_iteration=bar, objective=objective)
    for line in outcome.summary():
        click.echo(line)
    click.echo(f"wrote {', '.join(str(p) for p in outcome.paths.values())}")
