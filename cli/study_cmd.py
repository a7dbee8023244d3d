"""``poserefine study``: the loss-vs-pose-error study (paper Fig. 3) and, with --ablate, the per-term ablation."""

from __future__ import annotations

from pathlib import Path

import click

from poserefine.io.files import check_output_dir
from poserefine.runs.batch import BatchSettings, DatasetSpec
from poserefine.io.bop import parse_symmetric_spec
from poserefine.runs.parallel import WorkerSettings
from poserefine.runs.study import StudyConfig, run_study

from .common import handle_errors, parse_ids
from .options import (config_from_options, field_option, field_options, joined_option, refine_options, settings_values,
                      symmetric_option)


@click.command("study")
@click.argument("datasets", nargs=-1, required=True, type=click.Path(path_type=Path))
@field_option(DatasetSpec, "split", note="The same in every dataset.")
@click.option("--init", "init_path", type=click.Path(path_type=Path),
              help="Initial poses (BOP results CSV, one dataset only) instead of --perturb.")
@joined_option(StudyConfig, ("perturb_rot_deg", "perturb_trans_mm"), "perturb", "ROT_DEG,TRANS_MM")
@field_options(StudyConfig, "n", "ablate", "masks")
@click.option("--objects", help="Only these object ids (comma-separated).")
@symmetric_option("Auto: per dataset.")
@field_options(BatchSettings, "decimate")
@field_options(WorkerSettings, "workers", "threads")
@refine_options
@click.option("--out", "out_dir", type=click.Path(path_type=Path), required=True, help="Output folder.")
@handle_errors
def study_cmd(datasets, split, init_path, perturb, objects, symmetric, decimate, workers, threads, out_dir,
              **options) -> None:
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
    rot, trans = perturb
    base = config_from_options(options)
    study = StudyConfig(perturb_rot_deg=rot, perturb_trans_mm=trans, seed=base.seed,
                        **settings_values(StudyConfig, options))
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
