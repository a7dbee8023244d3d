"""Does the refiner stay at the true pose? Start every sample instance at its ground truth and refine.

For each objective (the paper's L_self, the unbiased one) and each loss configuration (each term alone, and all
terms), prints how far the returned (best-loss) pose and the last pose end up from the truth, in mm and degrees.
A refiner whose loss has its minimum at the truth stays there.

    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/stay_at_truth.py --iters 200 [--only mask,full] [--objectives paper,unbiased]
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np
import torch

from poserefine import BopDataset, GroundTruth, LossWeights, RefineConfig, Refiner
from poserefine.eval.metrics import rotation_error_deg, translation_error

SAMPLE = Path(__file__).resolve().parents[1] / "samples" / "ycbv-real"
CONFIGS = {"mask": ("mask",), "ab": ("ab",), "ms_ssim": ("ms_ssim",), "geom": ("geom",),
           "full": ("mask", "ab", "ms_ssim", "geom")}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--iters", type=int, default=200)
    ap.add_argument("--only", default="mask,geom,full", help=f"configurations, of {','.join(CONFIGS)}")
    ap.add_argument("--objectives", default="paper,unbiased")
    ap.add_argument("--json", type=Path, help="write the rows here too")
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    ds = BopDataset(SAMPLE, symmetric_obj_ids=(14, 21))
    frame = ds.load_frame(1, 1)
    rows = []
    print(f"{'objective':9s} {'config':7s} {'obj':>3s} {'best mm':>8s} {'best deg':>8s} {'last mm':>8s} {'last deg':>8s} {'best it':>7s} {'s':>5s}")
    for objective in args.objectives.split(","):
        for name in args.only.split(","):
            weights = LossWeights().only(*CONFIGS[name])
            # appearance="on": a single appearance term on a flat mesh is what is being measured
            refiner = Refiner(RefineConfig(iters=args.iters, weights=weights, objective=objective, appearance="on"))
            for inst in ds.instances(1, 1):
                start = time.perf_counter()
                res = refiner.refine(frame, ds.mesh(inst.obj_id), inst.pose, mask=ds.load_mask_visib(inst),
                                     gt=GroundTruth(inst.pose, ds.is_symmetric(inst.obj_id)))
                last = res.iterations[-1]
                row = {"objective": objective, "config": name, "obj_id": inst.obj_id,
                       "best_mm": 1e3 * translation_error(res.pose.t, inst.pose.t),
                       "best_deg": rotation_error_deg(res.pose.R, inst.pose.R),
                       "last_mm": last["trans_err_mm"], "last_deg": last["rot_err_deg"], "best_iter": res.best_iter,
                       "seconds": time.perf_counter() - start}
                rows.append(row)
                print(f"{objective:9s} {name:7s} {inst.obj_id:3d} {row['best_mm']:8.2f} {row['best_deg']:8.2f} "
                      f"{row['last_mm']:8.2f} {row['last_deg']:8.2f} {row['best_iter']:7d} {row['seconds']:5.1f}", flush=True)
    if args.json:
        args.json.write_text(json.dumps(rows, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
