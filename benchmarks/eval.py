"""Speed of the BOP19 evaluation: AR of a results file of ``--n`` estimates on 640 x 480 RGB-D frames.

Usage: python benchmarks/eval.py [--n 1000] [--symmetries] [--seed 0] [--cli]

Builds a BOP dataset in a temporary folder from the bundled ycbv frame (``samples/ycbv-real``: its models, camera,
depth and ground truth, the frame repeated as ``ceil(n / 3)`` images of one scene, three objects each) and a results
file of ``--n`` estimates, one per target, each the ground truth perturbed by a seeded rotation of 0-20 deg and a
translation of 0-30 mm (``perturb_pose``), so that errors spread over the thresholds. It times
``evaluate_bop19`` (reading the depth images, rendering VSD's depths, MSSD, MSPD, matching, recalls) and prints the
AR table. ``--symmetries`` gives the mug (14) a continuous symmetry about its model z axis and the brick (21) a
discrete 180 deg one in the dataset's models_info.json (their real ones are not in the sample): 315 and 2
transformations for MSSD/MSPD, the expensive case. ``--cli`` also times the whole ``poserefine eval --metrics
bop19`` command (the ADD(-S) table too, and the files it writes) in a subprocess.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from poserefine.eval.average_recall import evaluate_bop19
from poserefine.eval.evaluation import format_bop19
from poserefine.geometry.pose import perturb_pose
from poserefine.io.bop import BopDataset
from poserefine.io.bop_files import PoseEstimate, read_results_csv, write_results_csv

REPO = Path(__file__).resolve().parents[1]
SAMPLE = REPO / "samples" / "ycbv-real"
SYMMETRIES = {"14": {"symmetries_continuous": [{"axis": [0, 0, 1], "offset": [0, 0, 0]}]},
              "21": {"symmetries_discrete": [[-1, 0, 0, 0, 0, -1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1]]}}


def build_dataset(root: Path, n_images: int, symmetries: bool) -> None:
    """``root/models`` (the sample's PLYs linked, its models_info, with ``SYMMETRIES`` if asked) and ``root/test/
    000001`` holding the sample's frame ``n_images`` times (images linked, JSON entries repeated)."""
    (root / "models").mkdir(parents=True)
    for ply in (SAMPLE / "models").glob("*.ply"):
        (root / "models" / ply.name).symlink_to(ply)
    info = json.loads((SAMPLE / "models" / "models_info.json").read_text())
    if symmetries:
        for key, extra in SYMMETRIES.items():
            info[key].update(extra)
    (root / "models" / "models_info.json").write_text(json.dumps(info))
    src, dst = SAMPLE / "test" / "000001", root / "test" / "000001"
    for folder in ("rgb", "depth"):
        (dst / folder).mkdir(parents=True)
        for i in range(1, n_images + 1):
            (dst / folder / f"{i:06d}.png").symlink_to(src / folder / "000001.png")
    for name in ("scene_camera.json", "scene_gt.json", "scene_gt_info.json"):
        entry = json.loads((src / name).read_text())["1"]
        (dst / name).write_text(json.dumps({str(i): entry for i in range(1, n_images + 1)}))


def estimates(ds: BopDataset, n: int, seed: int) -> list[PoseEstimate]:
    """``n`` perturbed ground-truth poses, one per instance in image order, each drawn from its own seeded rng."""
    out = []
    for inst in ds.all_instances():
        if len(out) == n:
            break
        rng = np.random.default_rng(seed + len(out))
        pose = perturb_pose(inst.pose, rng, (0.0, 20.0), (0.0, 0.03))
        out.append(PoseEstimate(inst.scene_id, inst.im_id, inst.obj_id, pose, float(rng.uniform()), 0.1))
    return out


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--n", type=int, default=1000, help="estimates (one per target)")
    ap.add_argument("--symmetries", action="store_true", help="give objects 14 and 21 symmetries (the costly case)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--cli", action="store_true", help="also time `poserefine eval --metrics bop19`")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp) / "ycbv-bench"
        build_dataset(root, math.ceil(args.n / 3), args.symmetries)
        ds = BopDataset(root)
        results = Path(tmp) / "results.csv"
        write_results_csv(results, estimates(ds, args.n, args.seed))
        print(f"{args.n} estimates on {math.ceil(args.n / 3)} images of 640 x 480 (the sample's frame), "
              f"symmetries {'of 14 (continuous) and 21 (discrete)' if args.symmetries else 'none (the sample)'}; "
              f"OMP_NUM_THREADS={os.environ.get('OMP_NUM_THREADS', 'unset')}", flush=True)
        evaluate_bop19(BopDataset(root), read_results_csv(results)[:3])  # warm-up: the compiled loops load
        t0 = time.perf_counter()
        res = evaluate_bop19(BopDataset(root), read_results_csv(results))
        seconds = time.perf_counter() - t0
        print(format_bop19(res, "AR of the perturbed estimates [%]"))
        print(f"evaluate_bop19: {seconds:.1f} s for {args.n} estimates ({1e3 * seconds / args.n:.1f} ms each)",
              flush=True)
        if args.cli:
            t0 = time.perf_counter()
            subprocess.run([sys.executable, "-m", "poserefine.cli.main", "eval", str(root), str(results),
                            "--metrics", "bop19"], check=True, stdout=subprocess.DEVNULL)
            print(f"poserefine eval --metrics bop19 (ADD(-S) and AR, files written): "
                  f"{time.perf_counter() - t0:.1f} s wall")


if __name__ == "__main__":
    main()
