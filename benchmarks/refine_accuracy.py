"""Accuracy of the refiner on the bundled sample from seeded perturbed initial poses, against point-to-plane ICP.

Usage: python benchmarks/refine_accuracy.py [--n 20] [--iters 200] [--levels small,medium,large]
       [--variants default,paper,k1,paper_k1,fixed,k1_single,occlusion_only_k1,soft_target_only_k1,
                   paper_k1_no_geom,paper_k1_mask_geom,icp] [--obj 8,14,21] [--set KEY=VALUE ...]

``--set KEY=VALUE`` (repeatable) overrides a ``RefineConfig`` field for every refiner variant, after the variant's
own settings (``--set prune_every=8``); ``schedule.FIELD=VALUE`` overrides a field of its ``StepSchedule``
(``--set schedule.patience=6``; ignored by a variant without a schedule, such as ``fixed``). Values are Python
literals (``0.01``, ``None``, ``True``); anything else is taken as a string.

Each variant is named by its settings; all use every term but the perceptual one (no ImageNet weights here;
appearance terms off on the geometry-only meshes 8 and 14 by the refiner's ``appearance="auto"``) and ``--iters``
as the cap:

- ``default``: ``Refiner`` at its defaults (the unbiased objective, Adam + the converge schedule with its coarse
  128 px stage, then Levenberg-Marquardt steps at full size, 4 starts derived from each initial pose refined
  together, the lowest loss wins);
- ``paper``: the same with Self6D's objective (``objective="paper"``);
- ``icp_default``: ``default`` from ICP's pose (ICP from each start first, then the refiner);
- ``optimizer_fine``: ``default`` with the optimizer's steps in the full-size window too (the default before the
  Levenberg-Marquardt steps, ``fine_step``);
- ``k1``: ``default`` from the initial pose alone (``hypotheses=1``); ``paper_k1``: ``paper`` from it alone;
- ``fixed``: the unbiased objective from the initial pose alone with RAdam + Lookahead for exactly ``--iters``
  constant steps (the refiner's loop before the converge schedule);
- ``k1_single``: ``k1`` without its coarse stage (the full-size window throughout);
- ``occlusion_only_k1``, ``soft_target_only_k1``: ``k1`` with one of the unbiased objective's two changes each
  (benchmarks/objectives.py);
- ``paper_k1_no_geom``: ``paper_k1`` without L_geom; ``paper_k1_mask_geom``: ``paper_k1`` with L_mask and L_geom
  only;
- ``icp``: Open3D point-to-plane ICP (``poserefine.refine.icp``) from the same starts.

Logs written before December 22, 2026 (docs/evidence/speed/accuracy_*.log and older) used other names for the one-start variants (``OLD_NAMES``: ``unbiased`` was ``k1``,
``full`` was ``paper_k1``, and so on); those names still run, printed under their new name.

Perturbation levels (rotation deg, translation cm, z weighted x2): small 10-20 / 1-3, medium 20-40 / 3-5,
large 30-60 / 4-8, and peer 5-10 / 1-2 (a coarse method's estimate, as MegaPose's would be). Prints, per level, object and method, ADD(-S) recall at 0.1 / 0.05 / 0.02 d, strict-ADD recall at 0.1 d,
median errors, the BOP19 AR (``poserefine.eval.bop19``: the mean of AR_VSD, AR_MSSD, AR_MSPD over the starts, the
AR of a dataset holding the frame once per start; MSSD/MSPD with the sample's models_info, which has no symmetries),
and for the refiner's variants the mean poses evaluated per initial pose over all its starts
(``poses/frame``) and the mean (and median) ``RefineResult.seconds``.
"""

from __future__ import annotations

import argparse
import ast
import dataclasses
import json
import time
import warnings
from pathlib import Path

import numpy as np

from poserefine.io.bop import BopDataset
from poserefine.refine.icp import icp_refine
from poserefine.losses import LossWeights
from poserefine.eval.bop19 import ObjectModel, pose_errors
from poserefine.eval.metrics import add_error, adds_error, rotation_error_deg, translation_error
from poserefine.geometry.pose import perturb_pose
from poserefine.refine import RefineConfig, Refiner
from poserefine.refine.schedule import StepSchedule

from objectives import CANDIDATES  # benchmarks/objectives.py

LEVELS = {"small": ((10, 20), (0.01, 0.03)), "medium": ((20, 40), (0.03, 0.05)), "large": ((30, 60), (0.04, 0.08)),
          # a coarse method's estimate (issue 31: does refining a peer's estimates raise its BOP score as ICP does?)
          "peer": ((5, 10), (0.01, 0.02))}
# 200 constant steps of RAdam + Lookahead from the initial pose alone (the loop before the schedule)
FIXED = {"optimizer": "radam_lookahead", "schedule": None, "hypotheses": 1}
ONE_START = {"hypotheses": 1}  # the default from the initial pose alone
SINGLE = {"coarse_crop_size": None, "hypotheses": 1}  # that in the full-size window throughout (no coarse stage)
OPTIMIZER_FINE = {"fine_step": "optimizer"}  # the optimizer's steps in the full-size window too
VARIANTS = {  # name -> (weights, objective[, other RefineConfig fields]); the name says what differs from the defaults
    "default": (LossWeights(perceptual=0.0), "unbiased"),
    "paper": (LossWeights(perceptual=0.0), "paper"),
    "k1": (LossWeights(perceptual=0.0), "unbiased", ONE_START),
    "optimizer_fine": (LossWeights(perceptual=0.0), "unbiased", OPTIMIZER_FINE),
    "icp_default": (LossWeights(perceptual=0.0), "unbiased"),  # from ICP's pose (ICP_FIRST)
    "paper_k1": (LossWeights(perceptual=0.0), "paper", ONE_START),
    "fixed": (LossWeights(perceptual=0.0), "unbiased", FIXED),
    "k1_single": (LossWeights(perceptual=0.0), "unbiased", SINGLE),
    "occlusion_only_k1": (LossWeights(perceptual=0.0), CANDIDATES["occlusion_only"], ONE_START),
    "soft_target_only_k1": (LossWeights(perceptual=0.0), CANDIDATES["soft_target_only"], ONE_START),
    "paper_k1_no_geom": (LossWeights(perceptual=0.0, geom=0.0), "paper", ONE_START),
    "paper_k1_mask_geom": (LossWeights().only("mask", "geom"), "paper", ONE_START),
}
# the names older logs in docs/evidence use (they all ran from the initial pose alone)
OLD_NAMES = {"full": "paper_k1", "unbiased": "k1", "occlusion_only": "occlusion_only_k1",
             "soft_target_only": "soft_target_only_k1", "unbiased_fixed": "fixed", "unbiased_single": "k1_single",
             "no_geom": "paper_k1_no_geom", "mask_geom": "paper_k1_mask_geom"}
ICP_FIRST = ("icp_default",)  # variants that refine ICP's pose from each start rather than the start
SAMPLE = Path(__file__).resolve().parents[1] / "samples" / "ycbv-real"


def parse_overrides(items: list[str]) -> dict[str, object]:
    """``KEY=VALUE`` strings as a dict, each value a Python literal where it parses as one, else the string."""
    out = {}
    for item in items:
        key, sep, value = item.partition("=")
        if not sep or not key:
            raise SystemExit(f"--set expects KEY=VALUE, got {item!r}")
        try:
            out[key.strip()] = ast.literal_eval(value.strip())
        except (ValueError, SyntaxError):
            out[key.strip()] = value.strip()
    return out


def with_overrides(config: RefineConfig, overrides: dict[str, object]) -> RefineConfig:
    """``config`` with ``overrides`` (``field`` or ``schedule.field``) replaced, validated as the dataclasses do."""
    fields = {k: v for k, v in overrides.items() if not k.startswith("schedule.")}
    schedule = {k.removeprefix("schedule."): v for k, v in overrides.items() if k.startswith("schedule.")}
    unknown = set(fields) - {f.name for f in dataclasses.fields(RefineConfig)}
    unknown |= {f"schedule.{k}" for k in set(schedule) - {f.name for f in dataclasses.fields(StepSchedule)}}
    if unknown:
        raise SystemExit(f"--set: no such setting {', '.join(sorted(unknown))}")
    config = dataclasses.replace(config, **fields)
    if schedule and config.schedule is not None:
        config = dataclasses.replace(config, schedule=dataclasses.replace(config.schedule, **schedule))
    return config


def ar_of(ds: BopDataset, frame, obj_id: int, gt):
    """A pose's BOP19 average recalls against ``gt`` in ``frame`` (``ar``, ``ar_vsd``, ``ar_mssd``, ``ar_mspd``)."""
    info = ds.object_info(obj_id)
    model = ObjectModel.from_mesh(ds.mesh(obj_id), info.diameter, info.symmetries_discrete, info.symmetries_continuous)
    return lambda p: pose_errors(model, p.R, p.t, gt.R, gt.t, frame.K, frame.rgb.shape[1], frame.depth).average_recalls()


def scores(poses, gt, pts, diameter, symmetric: bool, ar=None):
    out = []
    for p in poses:
        e = (adds_error if symmetric else add_error)(p.R, p.t, gt.R, gt.t, pts) / diameter
        out.append((rotation_error_deg(p.R, gt.R), 1e3 * translation_error(p.t, gt.t), e < 0.1, e < 0.05, e < 0.02,
                    add_error(p.R, p.t, gt.R, gt.t, pts) < 0.1 * diameter))
    a = np.array(out, dtype=float)
    row = {"median_rot_deg": float(np.median(a[:, 0])), "median_trans_mm": float(np.median(a[:, 1])),
           "add_s_recall_0.1d": float(a[:, 2].mean()), "add_s_recall_0.05d": float(a[:, 3].mean()),
           "add_s_recall_0.02d": float(a[:, 4].mean()), "strict_add_recall_0.1d": float(a[:, 5].mean())}
    if ar is not None:  # the mean over starts of each start's share of thresholds met
        recalls = [ar(p) for p in poses]
        row.update({k: float(np.mean([r[k] for r in recalls])) for k in ("ar", "ar_vsd", "ar_mssd", "ar_mspd")})
    return row


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--n", type=int, default=20)
    ap.add_argument("--iters", type=int, default=200)
    ap.add_argument("--levels", default="small,medium,large")
    ap.add_argument("--variants", default="default,paper,k1,icp", help=f"of {','.join([*VARIANTS, 'icp'])}")
    ap.add_argument("--obj", default="8,14,21", help="object ids of the sample frame")
    ap.add_argument("--lr-rot", type=float, default=RefineConfig.lr_rot)
    ap.add_argument("--lr-trans", type=float, default=RefineConfig.lr_trans)
    ap.add_argument("--out", type=Path, default=None, help="Write the results as JSON here.")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                    help="Override a RefineConfig field (or schedule.FIELD) for every refiner variant; repeatable.")
    args = ap.parse_args()
    args.overrides = parse_overrides(args.set)
    with_overrides(RefineConfig(), args.overrides)  # a bad key or value fails now, not after the first variant
    warnings.simplefilter("ignore")
    ds = BopDataset(SAMPLE, symmetric_obj_ids=(14, 21))
    frame = ds.load_frame(1, 1)
    print("levels (rotation deg, translation m): " + "; ".join(f"{k} {r[0]}-{r[1]} / {t[0]}-{t[1]}"
                                                              for k, (r, t) in LEVELS.items()), flush=True)
    if args.overrides:
        print("overrides (every refiner variant): " + ", ".join(f"{k}={v!r}" for k, v in args.overrides.items()),
              flush=True)
    report = {}
    for level in args.levels.split(","):
        for obj_id in (int(v) for v in args.obj.split(",")):
            report[f"{level}/obj{obj_id}"] = run_object(args, ds, frame, level, obj_id)
    if args.out:
        args.out.write_text(json.dumps(report, indent=2))


def run_object(args, ds: BopDataset, frame, level: str, obj_id: int) -> dict:
    """Every variant from the same seeded starts of one object; prints a line per variant."""
    inst = next(i for i in ds.instances(1, 1) if i.obj_id == obj_id)
    mesh, mask = ds.mesh(obj_id), ds.load_mask_visib(inst)
    pts, sym = mesh.vertices.astype(np.float64), ds.is_symmetric(obj_id)
    rot, trans = LEVELS[level]
    inits = [perturb_pose(inst.pose, np.random.default_rng(1000 + s), rot, trans) for s in range(args.n)]
    ar = ar_of(ds, frame, obj_id, inst.pose)
    out = {"init": scores(inits, inst.pose, pts, mesh.diameter, sym, ar)}
    for variant in ["init"] + [OLD_NAMES.get(v, v) for v in args.variants.split(",")]:
        start = time.perf_counter()
        if variant == "icp":
            poses = [icp_refine(frame, mesh, p, mask) for p in inits]
        elif variant != "init":
            weights, objective, *extra = VARIANTS[variant]
            refiner = Refiner(with_overrides(RefineConfig(iters=args.iters, weights=weights, objective=objective,
                                                          lr_rot=args.lr_rot, lr_trans=args.lr_trans,
                                                          **(extra[0] if extra else {})), args.overrides))
            starts = [icp_refine(frame, mesh, p, mask) for p in inits] if variant in ICP_FIRST else inits
            if refiner.config.hypotheses > 1:  # each initial pose with the starts derived from it, as `refine` does
                results = [refiner.refine(frame, mesh, p, mask=mask) for p in starts]
            else:  # one start each: refined side by side, the same results as one at a time (tests/refine)
                results = refiner.refine_hypotheses(frame, mesh, starts, mask=mask)
            poses = [r.pose for r in results]
            steps = float(np.mean([len(r.iterations) - 1 for r in results]))
            # poses evaluated per initial pose, over all its starts (pruned ones included)
            poses_per_frame = float(np.mean([sum(h.iterations + 1 for h in r.hypotheses) if r.hypotheses
                                             else len(r.iterations) for r in results]))
            seconds = [r.seconds for r in results]  # the first frame of a process pays the loops' first calls
        if variant != "init":
            out[variant] = {**scores(poses, inst.pose, pts, mesh.diameter, sym, ar),
                            "seconds_per_pose": (time.perf_counter() - start) / len(inits)}
            if variant != "icp":
                out[variant].update(mean_steps=steps, poses_per_frame=poses_per_frame,
                                    seconds_per_frame=float(np.mean(seconds)),
                                    median_seconds_per_frame=float(np.median(seconds)))
        row = out[variant]
        print(f"[{level}] obj {obj_id:2d} {variant:18s} ADD(-S)<0.1/0.05/0.02d {row['add_s_recall_0.1d']:5.0%} "
              f"{row['add_s_recall_0.05d']:5.0%} {row['add_s_recall_0.02d']:5.0%}  median rot {row['median_rot_deg']:5.2f} deg "
              f"trans {row['median_trans_mm']:6.2f} mm  AR {100 * row['ar']:5.1f} %"
              + (f"  {row['mean_steps']:.0f} steps  {row['poses_per_frame']:5.1f} poses/frame  "
                 f"{row['seconds_per_frame']:.2f} s/frame (median {row['median_seconds_per_frame']:.2f})"
                 if "mean_steps" in row else ""),
              flush=True)
    return out


if __name__ == "__main__":
    main()
