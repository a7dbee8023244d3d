"""Does the refiner stay at the true pose? Start every sample instance at its ground truth and refine.

For each objective (the paper's L_self, the unbiased one) and each loss configuration (each term alone, and all
terms), prints how far the returned (best-loss) pose and the last pose end up from the truth, in mm and degrees.
A refiner whose loss has its minimum at the truth stays there.

    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/stay_at_truth.py --iters 200 [--only mask,full] [--objectives paper,unbiased] [--icp]
        [--coarse-size 128]

With ``--icp`` it also starts Open3D point-to-plane ICP at the truth and prints every pose's distance from where ICP
ends: where the depth puts the object, independently of L_self (an annotation a little off shows in both).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import torch

from poserefine import BopDataset, GroundTruth, LossWeights, RefineConfig, Refiner
from poserefine.losses import APPEARANCE_TERMS
from poserefine.eval.metrics import rotation_error_deg, translation_error
from poserefine.refine.icp import icp_refine

from objectives import CANDIDATES  # benchmarks/objectives.py

SAMPLE = Path(__file__).resolve().parents[1] / "samples" / "ycbv-real"
CONFIGS = {"mask": ("mask",), "ab": ("ab",), "ms_ssim": ("ms_ssim",), "geom": ("geom",),
           "full": ("mask", "ab", "ms_ssim", "geom")}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--iters", type=int, default=200)
    ap.add_argument("--only", default="mask,geom,full", help=f"configurations, of {','.join(CONFIGS)}")
    ap.add_argument("--objectives", default="paper,unbiased", help=f"of {','.join(CANDIDATES)}")
    ap.add_argument("--icp", action="store_true", help="ICP from the truth too, and each pose's distance from ICP's")
    ap.add_argument("--coarse-size", type=int, default=RefineConfig.coarse_crop_size,
                    help="the refiner's coarse first-stage window, px (0: the full-size window throughout)")
    ap.add_argument("--json", type=Path, help="write the rows here too")
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    ds = BopDataset(SAMPLE, symmetric_obj_ids=(14, 21))
    frame = ds.load_frame(1, 1)
    instances = list(ds.instances(1, 1))
    # ICP from the truth: where the depth alone puts each object (the annotation's own error shows here)
    icp = {i.obj_id: icp_refine(frame, ds.mesh(i.obj_id), i.pose, ds.load_mask_visib(i)) for i in instances} if args.icp else {}
    rows = []
    print(f"{'objective':16s} {'config':7s} {'obj':>3s} {'best mm':>8s} {'best deg':>8s} {'last mm':>8s} {'last deg':>8s} "
          f"{'best it':>7s} {'s':>5s}" + (f" {'to ICP mm':>9s} {'to ICP deg':>10s}" if icp else ""))

    def report(objective: str, name: str, inst, pose, last: dict, best_iter: int, seconds: float) -> None:
        row = {"objective": objective, "config": name, "obj_id": inst.obj_id,
               "best_mm": 1e3 * translation_error(pose.t, inst.pose.t), "best_deg": rotation_error_deg(pose.R, inst.pose.R),
               "last_mm": last["trans_err_mm"], "last_deg": last["rot_err_deg"], "best_iter": best_iter, "seconds": seconds}
        if icp:
            ref = icp[inst.obj_id]
            row.update(icp_mm=1e3 * translation_error(pose.t, ref.t), icp_deg=rotation_error_deg(pose.R, ref.R))
        rows.append(row)
        print(f"{objective:16s} {name:7s} {inst.obj_id:3d} {row['best_mm']:8.2f} {row['best_deg']:8.2f} "
              f"{row['last_mm']:8.2f} {row['last_deg']:8.2f} {best_iter:7d} {seconds:5.1f}"
              + (f" {row['icp_mm']:9.2f} {row['icp_deg']:10.2f}" if icp else ""), flush=True)

    for inst in instances if icp else ():
        pose = icp[inst.obj_id]
        last = {"trans_err_mm": 1e3 * translation_error(pose.t, inst.pose.t), "rot_err_deg": rotation_error_deg(pose.R, inst.pose.R)}
        report("icp", "depth", inst, pose, last, -1, 0.0)
    for objective in args.objectives.split(","):
        for name in args.only.split(","):
            weights = LossWeights().only(*CONFIGS[name])
            # a configuration of appearance terms alone forces them on (on the geometry-only meshes "auto" would
            # switch off everything being measured); every other one runs as a user's would ("auto")
            appearance = "on" if set(CONFIGS[name]) <= set(APPEARANCE_TERMS) else "auto"
            refiner = Refiner(RefineConfig(iters=args.iters, weights=weights, objective=CANDIDATES[objective],
                                           appearance=appearance, coarse_crop_size=args.coarse_size or None))
            for inst in instances:
                start = time.perf_counter()
                res = refiner.refine(frame, ds.mesh(inst.obj_id), inst.pose, mask=ds.load_mask_visib(inst),
                                     gt=GroundTruth(inst.pose, ds.is_symmetric(inst.obj_id)))
                report(objective, name, inst, res.pose, res.iterations[-1].row(), res.best_iter, time.perf_counter() - start)
    if args.json:
        args.json.write_text(json.dumps(rows, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
