"""Is `poserefine refine` still fast beside another CPU-bound process?

Runs the same `poserefine refine` (the sample's foam brick, a fixed number of iterations, torch's default thread
count, then one thread) alone, then beside one busy process (a pure-Python loop), each under the passive and the
spinning (``OMP_WAIT_POLICY=ACTIVE``) OpenMP wait policy, and prints seconds and the busy / alone ratio. The machine's load average before each run is printed: measure on an otherwise quiet machine.

    .venv/bin/python benchmarks/busy.py [--iters 50] [--policies PASSIVE,ACTIVE]
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from poserefine.runs.demo import prepare_demo

ROOT = Path(__file__).resolve().parents[1]
SAMPLE = ROOT / "samples" / "ycbv-real"
BUSY = "while True: pass"


def refine_seconds(iters: int, policy: str, out: Path, init_csv: Path, threads: str) -> float:
    env = {k: v for k, v in os.environ.items() if k not in ("OMP_NUM_THREADS", "OMP_WAIT_POLICY")}
    env["OMP_WAIT_POLICY"] = policy
    if threads != "default":
        env["OMP_NUM_THREADS"] = threads
    scene = SAMPLE / "test" / "000001"
    cmd = [sys.executable, "-m", "poserefine.cli.main", "refine", "--rgb", str(scene / "rgb" / "000001.png"),
           "--depth", str(scene / "depth" / "000001.png"), "--camera", str(scene / "scene_camera.json"),
           "--im-id", "1", "--scene-id", "1",
           "--model", str(SAMPLE / "models" / "obj_000021.ply"), "--init", str(init_csv), "--obj-id", "21", "--mask", str(scene / "mask_visib" / "000001_000002.png"), "--iters", str(iters),
           "--out", str(out)]
    start = time.perf_counter()
    subprocess.run(cmd, check=True, env=env, capture_output=True)
    return time.perf_counter() - start


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--iters", type=int, default=50)
    ap.add_argument("--policies", default="PASSIVE,ACTIVE")
    ap.add_argument("--threads", default="default,1", help="OMP_NUM_THREADS values to try (default: not set)")
    args = ap.parse_args(argv)
    with tempfile.TemporaryDirectory() as tmp:
        init_csv = prepare_demo(Path(tmp)).init_csv  # the demo's start: 15 deg / 2 cm from the truth
        for threads, policy in ((n, p) for n in args.threads.split(",") for p in args.policies.split(",")):
            alone = refine_seconds(args.iters, policy, Path(tmp) / "alone", init_csv, threads)
            load = os.getloadavg()[0]
            hog = subprocess.Popen([sys.executable, "-c", BUSY])
            try:
                time.sleep(1.0)
                busy = refine_seconds(args.iters, policy, Path(tmp) / "busy", init_csv, threads)
            finally:
                hog.kill()
                hog.wait()
            print(f"OMP_NUM_THREADS={threads:7s} OMP_WAIT_POLICY={policy:7s} alone {alone:6.1f} s, beside a busy process {busy:6.1f} s: "
                  f"{busy / alone:.2f}x (load average before: {load:.2f}, {os.cpu_count()} CPUs)", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
