"""``poserefine demo``: the main job on the bundled sample."""

from __future__ import annotations

from pathlib import Path

import click

from poserefine.io.bop import PoseEstimate
from poserefine.runs.demo import DEMO_OBJ_ID, DEMO_ROT_DEG, DEMO_TRANS_M, prepare_demo
from poserefine.eval.evaluation import evaluate, format_table, summarize, write_evaluation
from poserefine.losses import LossWeights, PerceptualLoss
from poserefine.refine import GroundTruth, RefineConfig, Refiner
from poserefine.runs.report import summary_lines, write_refine_outputs

from .common import IterationBar, handle_errors


@click.command("demo")
@click.option("--out", "out_dir", type=click.Path(path_type=Path), default=Path("out/demo"), show_default=True,
              help="Output folder.")
@click.option("--sample", type=click.Path(path_type=Path), default=None,
              help="BOP root of the sample (default: samples/ycbv-real of the checkout).")
@click.option("--iters", type=int, default=200, show_default=True, help="Optimisation steps.")
@click.option("--alexnet-weights", type=click.Path(path_type=Path), help="ImageNet AlexNet weights for the perceptual term.")
@click.option("--device", default="cpu", show_default=True, help="Torch device (cpu, cuda).")
@handle_errors
def demo_cmd(out_dir: Path, sample: Path | None, iters: int, alexnet_weights: Path | None, device: str) -> None:
    """Refine the foam brick (obj 21) of the bundled YCB-Video frame from its ground truth perturbed by 15 deg and
    2 cm (seed 0), with the frame's visible mask as M^P, and compare initial and refined poses with the ground truth.

    Writes OUT/init.csv and, like `poserefine refine`, refined.csv, refined.json, iterations.csv, curves.png and
    overlay.png, plus the evaluation tables init_eval.md and refined_eval.md.
    """
    case = prepare_demo(out_dir, sample)
    click.echo(f"sample: {case.dataset.root} (scene 1, image 1, obj {DEMO_OBJ_ID}); initial pose = ground truth "
               f"perturbed by {DEMO_ROT_DEG:g} deg / {DEMO_TRANS_M * 100:g} cm -> {case.init_csv}")
    ds = case.dataset
    frame = ds.load_frame(1, 1)
    inst = next(i for i in ds.instances(1, 1) if i.obj_id == DEMO_OBJ_ID)
    mesh = ds.mesh(DEMO_OBJ_ID)
    weights = LossWeights()
    config = RefineConfig(iters=iters, weights=weights, device=device)
    refiner = Refiner(config, PerceptualLoss(alexnet_weights))
    with IterationBar(iters + 1) as bar:
        result = refiner.refine(frame, mesh, case.init, mask=ds.load_mask_visib(inst),
                                gt=GroundTruth(inst.pose, ds.is_symmetric(DEMO_OBJ_ID)), on_iteration=bar)
    paths = write_refine_outputs(out_dir, result, frame, mesh, (1, 1, DEMO_OBJ_ID), inst.pose, device=device)
    for line in summary_lines(result):
        click.echo(line)
    refined_csv = out_dir / "refined.csv"
    for name, csv_path, ests in (
        ("initial pose", case.init_csv, [PoseEstimate(1, 1, DEMO_OBJ_ID, case.init, time=-1)]),
        ("refined pose", refined_csv, [PoseEstimate(1, 1, DEMO_OBJ_ID, result.pose, time=result.seconds)]),
    ):
        res = evaluate(ds, ests, obj_ids=[DEMO_OBJ_ID])
        click.echo(format_table(summarize(res), title=name))
        write_evaluation(res, csv_path, title=name)
    click.echo(f"wrote {', '.join(str(p) for p in paths.values())}")
