"""Accuracy of the refiner on the bundled sample from seeded perturbed initial poses, against point-to-plane ICP.

Usage: python benchmarks/refine_accuracy.py [--n 20] [--iters 200] [--levels small,medium,large]
       [--variants full,no_geom,mask_geom,icp] [--obj 21]

Perturbation levels (rotation deg, translation cm, z weighted x2): small 10-20 / 1-3, medium 20-40 / 3-5,
large 30-60 / 4-8. Prints, per level and method, ADD(-S) and strict-ADD recall at 0.1 d and median errors.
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

LEVELS = {"small": ((10, 20), (0.01, 0.03)), "medium": ((20, 40), (0.03, 0.05)), "large": ((30, 60), (0.04, 0.08))}
VARIANTS = {
    "full": LossWeights(perceptual=0.0),
    "no_geom": LossWeights(perceptual=0.0, geom=0.0),
    "mask_geom": LossWeights().only("mask", "geom"),
}
SAMPLE = Path(__file__).resolve().parents[1] / "samples" / "ycbv-real"


def scores(poses, gt, pts, diameter):
    out = []
    for p in poses:
        out.append((rotation_error_deg(p.R, gt.R), 1e3 * translation_error(p.t, gt.t),
                    adds_error(p.R, p.t, gt.R, gt.t, pts) < 0.1 * diameter, add_error(p.R, p.t, gt.R, gt.t, pts) < 0.1 * diameter))
    a = np.array(out, dtype=float)
    return {"median_rot_deg": float(np.median(a[:, 0])), "median_trans_mm": float(np.median(a[:, 1])),
            "adds_recall": float(a[:, 2].mean()), "add_recall": float(a[:, 3].mean())}


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--n", type=int, default=20)
    ap.add_argument("--iters", type=int, default=200)
    ap.add_argument("--levels", default="small,medium,large")
    ap.add_argument("--variants", default="full,no_geom,mask_geom,icp")
    ap.add_argument("--obj", type=int, default=21)
    ap.add_argument("--lr-rot", type=float, default=RefineConfig.lr_rot)
    ap.add_argument("--lr-trans", type=float, default=RefineConfig.lr_trans)
    ap.add_argument("--out", type=Path, default=None, help="Write the results as JSON here.")
    args = ap.parse_args()
    warnings.simplefilter("ignore")
    ds = BopDataset(SAMPLE)
    frame = ds.load_frame(1, 1)
    inst = next(i for i in ds.instances(1, 1) if i.obj_id == args.obj)
    mesh = ds.mesh(args.obj)
    mask = ds.load_mask_visib(inst)
    pts = mesh.vertices.astype(np.float64)
    report = {}
    for level in args.levels.split(","):
        rot, trans = LEVELS[level]
        inits = [perturb_pose(inst.pose, np.random.default_rng(1000 + s), rot, trans) for s in range(args.n)]
        report[level] = {"init": scores(inits, inst.pose, pts, mesh.diameter)}
        print(f"[{level}] init: {report[level]['init']}", flush=True)
        for variant in args.variants.split(","):
            start = time.perf_counter()
            if variant == "icp":
                poses = [icp_refine(frame, mesh, p, mask) for p in inits]
            else:
                refiner = Refiner(RefineConfig(iters=args.iters, weights=VARIANTS[variant], lr_rot=args.lr_rot, lr_trans=args.lr_trans))
                poses = [r.pose for r in refiner.refine_hypotheses(frame, mesh, inits, mask=mask)]
            sec = (time.perf_counter() - start) / len(inits)
            report[level][variant] = {**scores(poses, inst.pose, pts, mesh.diameter), "seconds_per_pose": sec}
            print(f"[{level}] {variant}: {report[level][variant]}", flush=True)
    if args.out:
        args.out.write_text(json.dumps(report, indent=2))


if __name__ == "__main__":
    main()
