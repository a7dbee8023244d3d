"""Seconds per frame of `Refiner.refine` at the defaults (200 iterations, 256 x 256 crop), with a per-stage breakdown.

Usage: python benchmarks/refine.py [--iters 200] [--repeats 2] [--threads N]

Runs on the bundled sample's foam brick (16k faces) from a perturbed pose, with all terms but the perceptual one
(no ImageNet weights can be downloaded here), and then with the perceptual term on a randomly initialised AlexNet of
the same architecture: its cost is what is measured, not its value.
"""

from __future__ import annotations

import argparse
import os
import time
import warnings
from pathlib import Path

import numpy as np
import torch

from poserefine.io.bop import BopDataset
from poserefine.losses import AlexNetFeatures, LossWeights, PerceptualLoss
from poserefine.geometry.pose import perturb_pose
from poserefine.refine import RefineConfig, Refiner

SAMPLE = Path(__file__).resolve().parents[1] / "samples" / "ycbv-real"


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--iters", type=int, default=200)
    ap.add_argument("--repeats", type=int, default=2)
    ap.add_argument("--threads", type=int, default=None, help="torch.set_num_threads (default: torch's choice)")
    args = ap.parse_args()
    warnings.simplefilter("ignore")
    if args.threads:
        torch.set_num_threads(args.threads)
    ds = BopDataset(SAMPLE)
    frame = ds.load_frame(1, 1)
    inst = next(i for i in ds.instances(1, 1) if i.obj_id == 21)
    mesh, mask = ds.mesh(21), ds.load_mask_visib(inst)
    init = perturb_pose(inst.pose, np.random.default_rng(0))
    print(f"torch threads {torch.get_num_threads()}, load average {os.getloadavg()[0]:.2f}, {mesh.num_faces} faces")

    random_alexnet = PerceptualLoss.__new__(PerceptualLoss)
    torch.nn.Module.__init__(random_alexnet)
    random_alexnet.net = AlexNetFeatures().eval().requires_grad_(False)
    for label, weights, perceptual in (
        ("all terms but perceptual", LossWeights(perceptual=0.0), None),
        ("all terms (perceptual on a random AlexNet, for timing)", LossWeights(), random_alexnet),
    ):
        refiner = Refiner(RefineConfig(iters=args.iters, weights=weights), perceptual)
        refiner.refine(frame, mesh, init, mask)  # warm-up
        runs = []
        for _ in range(args.repeats):
            start = time.perf_counter()
            res = refiner.refine(frame, mesh, init, mask)
            runs.append((time.perf_counter() - start, res.timings))
        wall, timings = min(runs, key=lambda r: r[0])
        print(f"\n{label}: {wall:.2f} s per frame ({args.iters} iterations, best of {args.repeats})")
        other = wall - sum(timings.values())
        for stage, sec in sorted(timings.items(), key=lambda kv: -kv[1]):
            print(f"  {stage:<18} {sec:7.2f} s  {1e3 * sec / (args.iters + 1):7.1f} ms/iter")
        print(f"  {'other':<18} {other:7.2f} s")


if __name__ == "__main__":
    main()
