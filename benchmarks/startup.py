"""Wall seconds of the command line's answers that load nothing heavy: ``poserefine --help``, ``poserefine refine
--help``, a bad option value and a missing input file of ``refine`` (both exit 2), each a new process, as a user
types them.

Usage: python benchmarks/startup.py [--n 5]

Prints the median and the range over ``--n`` runs after one warm-up run of each, the exit code, and whether torch was
imported (``-X importtime``, a separate run). Note the machine's load (printed).
"""

from __future__ import annotations

import argparse
import os
import statistics
import subprocess
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
SCRIPT = Path(sys.executable).with_name("poserefine")  # the console script beside this interpreter
REFINE = ["refine", "--K", "1066.8,1067.5,313.0,241.3", "--model", "samples/ycbv-real/models/obj_000021.ply",
          "--init", "init.csv", "--out", "/tmp/startup_out"]
CASES = {
    "poserefine --help": ["--help"],
    "poserefine refine --help": ["refine", "--help"],
    "refine, bad option (--iters 0)": [*REFINE, "--rgb", "rgb.png", "--iters", "0"],
    "refine, missing input file": [*REFINE, "--rgb", "missing.png"],
}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=5)
    args = ap.parse_args()
    print(f"load average {os.getloadavg()[0]:.2f} ({os.cpu_count()} CPUs); {SCRIPT}; median (min-max) of {args.n} "
          "runs after a warm-up run")
    for name, argv in CASES.items():
        walls, code = [], None
        for k in range(args.n + 1):
            t0 = time.perf_counter()
            code = subprocess.run([str(SCRIPT), *argv], capture_output=True, cwd=REPO).returncode
            if k:
                walls.append(time.perf_counter() - t0)
        trace = subprocess.run([sys.executable, "-X", "importtime", "-m", "poserefine.cli.main", *argv],
                               capture_output=True, text=True, cwd=REPO).stderr
        torch = any(line.rstrip().endswith("| torch") for line in trace.splitlines())
        print(f"{name:34s} {statistics.median(walls):5.2f} s ({min(walls):.2f}-{max(walls):.2f}), exit {code}, "
              f"torch {'imported' if torch else 'not imported'}")


if __name__ == "__main__":
    main()
