"""Wall seconds of a whole command-line call, as a user who refines one frame at a time sees them, against ICP called
the same way.

Usage: python benchmarks/cli_call.py [--n 5] [--obj 8,14,21]

For each of the sample's objects, from the same ``--n`` seeded starts as ``benchmarks/refine.py`` (10-20 deg,
1-3 cm), one new process per start:

- ``refine``: ``poserefine refine`` with the frame's visible mask and the default outputs (refined.csv and .json,
  iterations.csv, curves.png, overlay.png); its ``refined.json`` says where the call's time went
  (``timings_s.call``: import, load, setup, first_iteration, iterations, finish, outputs, wall);
- ``icp``: a Python process that does what the user of ICP would: import poserefine, read the same frame, mesh, mask
  and start, run :func:`poserefine.refine.icp.icp_refine` (Open3D point-to-plane ICP) and write a BOP CSV.

Each is called once first (a warm-up: the compiled loops are cached on disk after it, as for any user after their
first call), then timed; it prints the median wall time of the timed calls, the refine calls' median phases, and
ADD(-S) < 0.02 d of both, so a faster call cannot hide a less accurate one. Note the machine's load (printed).
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from poserefine.eval.metrics import add_or_adds_error
from poserefine.geometry.pose import perturb_pose
from poserefine.io.bop import BopDataset
from poserefine.io.bop_files import PoseEstimate, read_results_csv, write_results_csv

from refine_accuracy import LEVELS  # benchmarks/refine_accuracy.py

REPO = Path(__file__).resolve().parents[1]
SAMPLE = REPO / "samples" / "ycbv-real"
SCENE = SAMPLE / "test" / "000001"
POSEREFINE = [sys.executable, "-m", "poserefine.cli.main"]
ICP = """
import sys
from poserefine import BopDataset, read_results_csv, write_results_csv, PoseEstimate, icp_refine
sample, init, out, obj = sys.argv[1:5]
ds = BopDataset(sample)
frame = ds.load_frame(1, 1)
inst = next(i for i in ds.instances(1, 1) if i.obj_id == int(obj))
pose = icp_refine(frame, ds.mesh(int(obj)), read_results_csv(init)[0].pose, ds.load_mask_visib(inst))
write_results_csv(out, [PoseEstimate(1, 1, int(obj), pose)])
"""


def refine_args(obj_id: int, gt_idx: int, init: Path, out: Path) -> list[str]:
    return [*POSEREFINE, "refine", "--rgb", str(SCENE / "rgb" / "000001.png"), "--depth", str(SCENE / "depth" / "000001.png"),
            "--camera", str(SCENE / "scene_camera.json"), "--im-id", "1", "--model",
            str(SAMPLE / "models" / f"obj_{obj_id:06d}.ply"), "--model-units", "mm", "--init", str(init),
            "--mask", str(SCENE / "mask_visib" / f"000001_{gt_idx:06d}.png"), "--out", str(out)]


def timed_run(args: list[str]) -> float:
    t0 = time.perf_counter()
    subprocess.run(args, check=True, capture_output=True, cwd=REPO)
    return time.perf_counter() - t0


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=5)
    ap.add_argument("--obj", default="8,14,21")
    args = ap.parse_args()
    ds = BopDataset(SAMPLE, symmetric_obj_ids=(14, 21))
    print(f"load average {os.getloadavg()[0]:.2f} ({os.cpu_count()} CPUs); {args.n} timed calls per object and "
          "method after one warm-up call; medians")
    tmp = Path(tempfile.mkdtemp())
    for obj_id in (int(o) for o in args.obj.split(",")):
        inst = next(i for i in ds.instances(1, 1) if i.obj_id == obj_id)
        mesh = ds.mesh(obj_id)
        points, sym = mesh.vertices.astype(np.float64), ds.is_symmetric(obj_id)
        walls = {"refine": [], "icp": []}
        correct = {"refine": 0, "icp": 0}
        phases: dict[str, list[float]] = {}
        for k in range(args.n + 1):  # k = 0: the warm-up, from the first start
            start = perturb_pose(inst.pose, np.random.default_rng(1000 + max(k - 1, 0)), *LEVELS["small"])
            init = tmp / f"init_{obj_id}_{k}.csv"
            write_results_csv(init, [PoseEstimate(1, 1, obj_id, start)])
            runs = {"refine": (refine_args(obj_id, inst.gt_idx, init, tmp / f"r{k}"), tmp / f"r{k}" / "refined.csv"),
                    "icp": ([sys.executable, "-c", ICP, str(SAMPLE), str(init), str(tmp / f"i{k}.csv"), str(obj_id)],
                            tmp / f"i{k}.csv")}
            for name, (command, result) in runs.items():
                wall = timed_run(command)
                if k == 0:
                    continue
                walls[name].append(wall)
                pose = read_results_csv(result)[0].pose
                add = add_or_adds_error(pose.R, pose.t, inst.pose.R, inst.pose.t, points, sym)
                correct[name] += add < 0.02 * mesh.diameter
            if k:
                call = json.loads((tmp / f"r{k}" / "refined.json").read_text())["timings_s"]["call"]
                for phase, seconds in call.items():
                    phases.setdefault(phase, []).append(seconds)
        med = {name: statistics.median(w) for name, w in walls.items()}
        print(f"\nobj {obj_id} ({mesh.num_faces} faces): refine call {med['refine']:.2f} s, icp call {med['icp']:.2f} s "
              f"({med['refine'] / med['icp']:.1f}x); ADD(-S) < 0.02 d refine {correct['refine']}/{args.n}, "
              f"icp {correct['icp']}/{args.n}")
        print("  refine call phases (median s): " + ", ".join(f"{p} {statistics.median(v):.2f}" for p, v in phases.items()))


if __name__ == "__main__":
    main()
