"""``poserefine study``: the loss-vs-pose-error study (paper Fig. 3) and, with --ablate, the per-term ablation."""

from __future__ import annotations

from pathlib import Path

import click

from poserefine.io.files import check_output_dir
from poserefine.runs.batch import DatasetSpec
from poserefine.io.bop import parse_symmetric_spec
from poserefine.errors import InputError
from poserefine.runs.study import StudyConfig, run_study

from .common import handle_errors, parse_ids
from .options import config_from_options, refine_options


def parse_perturbation(text: str) -> tuple[float, float]:
    try:
        rot, trans = (float(v) for v in text.split(","))
    except ValueError:
        raise InputError("--perturb", f"expected ROT_DEG,TRANS_MM (e.g. 15,20), got {text!r}") from None
    if rot < 0 or trans < 0:
        raise InputError("--perturb", "perturbations must be >= 0")
    return rot, trans


@click.command("study")
@click.argument("datasets", nargs=-1, required=True, type=click.Path(path_type=Path))
@click.option("--split", default="test", show_default=True, help="Split folder (the same in every dataset).")
@click.option("--init", "init_path", type=click.Path(path_type=Path),
              help="Initial poses (BOP results CSV, one dataset only) instead of --perturb.")
@click.option("--perturb", default="15,20", show_default=True,
              help="ROT_DEG,TRANS_MM: start from ground truth rotated by exactly ROT_DEG about a random axis and "
                   "shifted by TRANS_MM in a random direction (z weighted twice), seeded per instance.")
@click.option("--n", "n", type=click.IntRange(min=1), default=100, show_default=True,
              help="Instances (cycling over the ground-truth instances, shared among the datasets).")
@click.option("--ablate", is_flag=True, help="Also run with each loss term removed and write the ablation table.")
@click.option("--masks", default="mask_visib", show_default=True, help="Target masks: mask_visib, mask_pred, fallback or a folder.")
@click.option("--objects", help="Only these object ids (comma-separated).")
@click.option("--symmetric", default="auto", show_default=True, help="ADD-S objects (as in `eval`), per dataset for auto.")
@click.option("--decimate", type=click.IntRange(min=1), help="Simplify meshes to about this many faces first.")
@click.option("--workers", type=click.IntRange(min=1), default=1, show_default=True, help="Worker processes.")
@click.option("--threads", type=click.IntRange(min=1), default=1, show_default=True, help="Torch threads per worker.")
@refine_options
@click.option("--out", "out_dir", type=click.Path(path_type=Path), required=True, help="Output folder.")
@handle_errors
def study_cmd(datasets, split, init_path, perturb, n, ablate, masks, objects, symmetric, decimate, workers, threads,
              out_dir, **options) -> None:
    """Optimise L_self on each of N instances of DATASETS (BOP roots with ground truth) and record, per iteration,
    the mean and spread of L_self, each term, rotation / translation error and ADD(-S) recall.

    Writes OUT/study_full.csv (and study_no_<term>.csv with --ablate), study.png (paper Fig. 3 style),
    ablation.md/.csv (paper Table 1 style: ADD(-S) recall per object and mean), study.json, the initial poses
    (init_<dataset>.csv) and resumable per-instance runs under OUT/runs/. Rerun the same command to go on.
    """
    check_output_dir(out_dir)
    specs = []
    for root in datasets:
        sym_ids, _ = parse_symmetric_spec(symmetric, root)
        specs.append(DatasetSpec(root=str(root), split=split, symmetric_obj_ids=tuple(sym_ids)))
    rot, trans = parse_perturbation(perturb)
    base = config_from_options(options)
    study = StudyConfig(n=n, perturb_rot_deg=rot, perturb_trans_mm=trans, seed=base.seed, ablate=ablate, masks=masks)
    alexnet_weights = options["alexnet_weights"]
    res = run_study(specs, base, study, out_dir, init_csv=init_path, obj_ids=parse_ids(objects, "--objects"),
                    decimate=decimate, alexnet_weights=None if alexnet_weights is None else str(alexnet_weights),
                    workers=workers, threads=threads)
    click.echo(res["title"])
    for cfg, f in res["final"].items():
        click.echo(f"{cfg:>14}: rot {f.get('rot_err_deg_mean_init', float('nan')):.2f} -> {f.get('rot_err_deg_mean', float('nan')):.2f} deg, "
                   f"trans {f.get('trans_err_mm_mean_init', float('nan')):.1f} -> {f.get('trans_err_mm_mean', float('nan')):.1f} mm, "
                   f"ADD(-S) recall {f.get('add_recall_init', float('nan')):.1f} -> {f.get('add_recall', float('nan')):.1f} % "
                   f"(last iteration); {res['statuses'][cfg]}")
    click.echo(res["table"])
    click.echo(f"wrote {', '.join(str(p) for p in res['paths'].values())}")
