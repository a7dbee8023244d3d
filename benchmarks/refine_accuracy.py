"""Accuracy of the refiner on the bundled sample from seeded perturbed initial poses, against point-to-plane ICP.

Usage: python benchmarks/refine_accuracy.py [--n 20] [--iters 200] [--levels small,medium,large]
       [--variants full,unbiased,occlusion_only,soft_target_only,no_geom,mask_geom,icp] [--obj 8,14,21]

``full``, ``no_geom`` and ``mask_geom`` use the paper's objective, ``unbiased`` the unbiased one, ``occlusion_only`` and
``soft_target_only`` one of its two changes each (benchmarks/objectives.py), ``unbiased_fixed`` the unbiased one
with RAdam + Lookahead for exactly ``--iters`` constant steps (the refiner's loop before the converge schedule; the
others use the default Adam + converge schedule, ``--iters`` the cap), ``unbiased_single`` the default without its
coarse stage (the full-size window throughout); all use every term but the perceptual
one (appearance terms off on the geometry-only meshes 8 and 14 by the refiner's ``appearance="auto"``).

Perturbation levels (rotation deg, translation cm, z weighted x2): small 10-20 / 1-3, medium 20-40 / 3-5,
large 30-60 / 4-8. Prints, per level, object and method, ADD(-S) recall at 0.1 / 0.05 / 0.02 d, strict-ADD recall at 0.1 d and
median errors.
"""

from __future__ import annotations

import argparse
import json
import time
import warnings
from pathlib import Path

import numpy as np

from poserefine.io.bop import BopDataset
from poserefine.refine.icp import icp_refine
from poserefine.losses import LossWeights
from poserefine.eval.metrics import add_error, adds_error, rotation_error_deg, translation_error
from poserefine.geometry.pose import perturb_pose
from poserefine.refine import RefineConfig, Refiner

from objectives import CANDIDATES  # benchmarks/objectives.py

LEVELS = {"small": ((10, 20), (0.01, 0.03)), "medium": ((20, 40), (0.03, 0.05)), "large": ((30, 60), (0.04, 0.08))}
# 200 constant steps of RAdam + Lookahead from the initial pose alone (the loop before the schedule)
FIXED = {"optimizer": "radam_lookahead", "schedule": None, "hypotheses": 1}
ONE_START = {"hypotheses": 1}  # the default from the initial pose alone
SINGLE = {"coarse_crop_size": None, "hypotheses": 1}  # that in the full-size window throughout (no coarse stage)
VARIANTS = {  # name -> (weights, objective[, other RefineConfig fields])
    "full": (LossWeights(perceptual=0.0), "paper"),
    "unbiased": (LossWeights(perceptual=0.0), "unbiased"),
    "occlusion_only": (LossWeights(perceptual=0.0), CANDIDATES["occlusion_only"]),
    "soft_target_only": (LossWeights(perceptual=0.0), CANDIDATES["soft_target_only"]),
    "unbiased_fixed": (LossWeights(perceptual=0.0), "unbiased", FIXED),
    "unbiased_single": (LossWeights(perceptual=0.0), "unbiased", SINGLE),
    "no_geom": (LossWeights(perceptual=0.0, geom=0.0), "paper"),
    "mask_geom": (LossWeights().only("mask", "geom"), "paper"),
}
SAMPLE = Path(__file__).resolve().parents[1] / "samples" / "ycbv-real"


def scores(poses, gt, pts, diameter, symmetric: bool):
    out = []
    for p in poses:
        e = (adds_error if symmetric else add_error)(p.R, p.t, gt.R, gt.t, pts) / diameter
        out.append((rotation_error_deg(p.R, gt.R), 1e3 * translation_error(p.t, gt.t), e < 0.1, e < 0.05, e < 0.02,
                    add_error(p.R, p.t, gt.R, gt.t, pts) < 0.1 * diameter))
    a = np.array(out, dtype=float)
    return {"median_rot_deg": float(np.median(a[:, 0])), "median_trans_mm": float(np.median(a[:, 1])),
            "add_s_recall_0.1d": float(a[:, 2].mean()), "add_s_recall_0.05d": float(a[:, 3].mean()),
            "add_s_recall_0.02d": float(a[:, 4].mean()), "strict_add_recall_0.1d": float(a[:, 5].mean())}


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--n", type=int, default=20)
    ap.add_argument("--iters", type=int, default=200)
    ap.add_argument("--levels", default="small,medium,large")
    ap.add_argument("--variants", default="full,no_geom,mask_geom,icp")
    ap.add_argument("--obj", default="8,14,21", help="object ids of the sample frame")
    ap.add_argument("--lr-rot", type=float, default=RefineConfig.lr_rot)
    ap.add_argument("--lr-trans", type=float, default=RefineConfig.lr_trans)
    ap.add_argument("--out", type=Path, default=None, help="Write the results as JSON here.")
    args = ap.parse_args()
    warnings.simplefilter("ignore")
    ds = BopDataset(SAMPLE, symmetric_obj_ids=(14, 21))
    frame = ds.load_frame(1, 1)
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
    out = {"init": scores(inits, inst.pose, pts, mesh.diameter, sym)}
    for variant in ["init"] + args.variants.split(","):
        start = time.perf_counter()
        if variant == "icp":
            poses = [icp_refine(frame, mesh, p, mask) for p in inits]
        elif variant != "init":
            weights, objective, *extra = VARIANTS[variant]
            refiner = Refiner(RefineConfig(iters=args.iters, weights=weights, objective=objective, lr_rot=args.lr_rot,
                                           lr_trans=args.lr_trans, **(extra[0] if extra else {})))
            results = refiner.refine_hypotheses(frame, mesh, inits, mask=mask)
            poses = [r.pose for r in results]
            steps = float(np.mean([len(r.iterations) - 1 for r in results]))
        if variant != "init":
            out[variant] = {**scores(poses, inst.pose, pts, mesh.diameter, sym),
                            "seconds_per_pose": (time.perf_counter() - start) / len(inits)}
            if variant != "icp":
                out[variant]["mean_steps"] = steps
        row = out[variant]
        print(f"[{level}] obj {obj_id:2d} {variant:9s} ADD(-S)<0.1/0.05/0.02d {row['add_s_recall_0.1d']:5.0%} "
              f"{row['add_s_recall_0.05d']:5.0%} {row['add_s_recall_0.02d']:5.0%}  median rot {row['median_rot_deg']:5.2f} deg "
              f"trans {row['median_trans_mm']:6.2f} mm" + (f"  {row['mean_steps']:.0f} steps" if "mean_steps" in row else ""),
              flush=True)
    return out


if __name__ == "__main__":
    main()
