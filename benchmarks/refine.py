"""Seconds per frame of `Refiner.refine`, per stage, and the accuracy of each timed configuration, against ICP.

Usage: python benchmarks/refine.py [--n 5] [--iters 200] [--threads 1] [--obj 8,14,21] [--configs default,fixed]
[--perceptual] [--device cuda] [--json rows.json]

On each of the sample's three objects (the foam brick's mesh has 16k faces) from the same ``--n`` seeded starts
(10-20 deg, 1-3 cm), one frame at a time, it times:

- ``default``: ``Refiner`` at its defaults (4 starts per initial pose, Adam, the converge schedule with its coarse
  128 px stage, then Levenberg-Marquardt steps at full size; ``--iters`` is the cap);
- ``optimizer_fine``: the default with the optimizer's steps in the full-size window too (``fine_step``; the default
  before the Levenberg-Marquardt steps);
- ``one``: the same from the initial pose alone (``hypotheses=1``);
- ``single``: that in the full-size 256 px window throughout (no coarse stage: the default before it);
- ``fixed``: exactly ``--iters`` constant steps of RAdam + Lookahead (the loop before the schedule);
- ``icp``: Open3D point-to-plane ICP (``poserefine.refine.icp``).

Refiner and ICP are timed alike: the first call per object and configuration is a warm-up, printed as ``cold``
(for the first object it includes the process's first calls: Open3D's set-up, the compiled loops' loading); the
seconds per frame (``warm``) are the mean over every start after it. It prints seconds per frame, the ratios to ICP, ms per iteration per stage, and for each configuration ADD(-S)
recall at 0.1 / 0.02 d and the median errors, so a faster configuration cannot hide a less accurate one. All terms
but the perceptual one (no ImageNet weights here); ``--perceptual`` adds it on a randomly initialised AlexNet of the
same architecture, for timing only. Note the machine's load (printed): other busy processes change every figure.
"""

from __future__ import annotations

import argparse
import json
import os
import time
import warnings
from pathlib import Path

import numpy as np
import torch

from poserefine.geometry.pose import perturb_pose
from poserefine.io.bop import BopDataset
from poserefine.losses import AlexNetFeatures, LossWeights, PerceptualLoss
from poserefine.refine import RefineConfig, Refiner
from poserefine.refine.icp import icp_refine

from refine_accuracy import FIXED, LEVELS, ONE_START, OPTIMIZER_FINE, SINGLE, scores  # benchmarks/refine_accuracy.py

SAMPLE = Path(__file__).resolve().parents[1] / "samples" / "ycbv-real"
CONFIGS = {"default": {}, "optimizer_fine": OPTIMIZER_FINE, "one": ONE_START, "single": SINGLE, "fixed": FIXED}


def random_alexnet() -> PerceptualLoss:
    """A PerceptualLoss on an untrained AlexNet: the cost of the term, not its value."""
    loss = PerceptualLoss.__new__(PerceptualLoss)
    torch.nn.Module.__init__(loss)
    loss.net = AlexNetFeatures().eval().requires_grad_(False)
    return loss


def timed(call) -> float:
    """Seconds one call takes."""
    t0 = time.perf_counter()
    call()
    return time.perf_counter() - t0


def accuracy(poses, gt, mesh, symmetric: bool) -> str:
    s = scores(poses, gt, mesh.vertices.astype(np.float64), mesh.diameter, symmetric)
    return (f"ADD(-S) <0.1d {s['add_s_recall_0.1d']:4.0%} <0.02d {s['add_s_recall_0.02d']:4.0%}, median "
            f"{s['median_rot_deg']:5.2f} deg {s['median_trans_mm']:5.2f} mm")


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--n", type=int, default=5)
    ap.add_argument("--iters", type=int, default=200)
    ap.add_argument("--threads", type=int, default=None, help="torch.set_num_threads (default: torch's choice)")
    ap.add_argument("--obj", default="8,14,21")
    ap.add_argument("--configs", default=",".join(CONFIGS), help=f"of {','.join(CONFIGS)}")
    ap.add_argument("--perceptual", action="store_true", help="time the perceptual term too (random AlexNet)")
    ap.add_argument("--device", default="cpu", help="the refiner's torch device (ICP runs on the CPU)")
    ap.add_argument("--json", type=Path, help="also write the rows here (scripts/gpu_check.sh tabulates CPU beside CUDA)")
    args = ap.parse_args()
    configs = {name: CONFIGS[name] for name in args.configs.split(",")}
    warnings.simplefilter("ignore")
    if args.threads:
        torch.set_num_threads(args.threads)
    ds = BopDataset(SAMPLE, symmetric_obj_ids=(14, 21))
    frame = ds.load_frame(1, 1)
    weights = LossWeights() if args.perceptual else LossWeights(perceptual=0.0)
    perceptual = random_alexnet() if args.perceptual else None
    print(f"torch threads {torch.get_num_threads()}, load average {os.getloadavg()[0]:.2f} ({os.cpu_count()} CPUs), "
          f"{args.n} starts per object, perceptual {'on (random AlexNet)' if args.perceptual else 'off'}, "
          f"device {args.device}")
    rows = []
    for obj_id in (int(o) for o in args.obj.split(",")):
        inst = next(i for i in ds.instances(1, 1) if i.obj_id == obj_id)
        mesh, mask, gt = ds.mesh(obj_id), ds.load_mask_visib(inst), inst.pose
        starts = [perturb_pose(gt, np.random.default_rng(1000 + s), *LEVELS["small"]) for s in range(args.n)]
        # ICP is timed exactly as the refiner: one warm-up call from the first start (timed: "cold"), then the mean
        # over every start ("warm"); Open3D's first call in a process pays its own set-up
        icp_cold = timed(lambda: icp_refine(frame, mesh, starts[0], mask))
        t0 = time.perf_counter()
        icp = [icp_refine(frame, mesh, p, mask) for p in starts]
        icp_s = (time.perf_counter() - t0) / args.n
        print(f"\nobj {obj_id} ({mesh.num_faces} faces): icp {icp_s:6.3f} s/frame warm, {icp_cold:6.3f} s cold; "
              f"{accuracy(icp, gt, mesh, ds.is_symmetric(obj_id))}")
        for name, extra in configs.items():
            refiner = Refiner(RefineConfig(iters=args.iters, weights=weights, device=args.device, **extra),
                              perceptual.to(args.device) if perceptual is not None else None)
            cold = timed(lambda: refiner.refine(frame, mesh, starts[0], mask))  # warm-up (caches, first calls)
            results, stages = [], {}
            t0 = time.perf_counter()
            for p in starts:
                results.append(refiner.refine(frame, mesh, p, mask))
            seconds = (time.perf_counter() - t0) / args.n
            steps = sum(len(r.iterations) for r in results)  # the returned start's
            # every start's evaluated poses (the timings are of the whole run, all starts together)
            poses = sum(sum(h.iterations + 1 for h in r.hypotheses) if r.hypotheses else len(r.iterations)
                        for r in results)
            for r in results:
                for stage, sec in r.timings.items():
                    stages[stage] = stages.get(stage, 0.0) + sec
            per_iter = ", ".join(f"{k} {1e3 * v / poses:.1f}" for k, v in sorted(stages.items(), key=lambda kv: -kv[1]))
            fine = sum(sum(e.stage == "fine" for e in r.iterations) for r in results)
            print(f"  {name:8s} {seconds:6.2f} s/frame warm ({seconds / icp_s:5.1f}x ICP), {cold:6.2f} s cold; {steps / args.n:5.1f} poses of the returned start ({fine / args.n:.0f} full-size), {poses / args.n:.0f} of all starts; "
                  f"{accuracy([r.pose for r in results], gt, mesh, ds.is_symmetric(obj_id))}", flush=True)
            print(f"           ms per evaluated pose: {per_iter}", flush=True)
            rows.append({"case": f"refine obj {obj_id} {name}", "device": args.device, "s_per_frame": seconds,
                         "cold_s": cold, "icp_s_per_frame": icp_s,
                         "add_0.02d": scores([r.pose for r in results], gt, mesh.vertices.astype(np.float64),
                                             mesh.diameter, ds.is_symmetric(obj_id))["add_s_recall_0.02d"]})
    if args.json:
        args.json.write_text(json.dumps(rows, indent=1))


if __name__ == "__main__":
    main()
