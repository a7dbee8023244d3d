"""Throughput of `poserefine batch` with 1 and 2 worker processes, and the start-up cost of a worker.

Usage: python benchmarks/batch_workers.py [--n 12] [--iters 200] [--schedule converge|constant]

Refines ``--n`` perturbed ground-truth instances of the bundled sample (15 deg / 20 mm, the study's starts) at the
refiner's defaults (``--iters`` the cap; ``--schedule constant``: exactly ``--iters`` steps, as the logs before
December 22, 2026 afternoon ran it) with ``--workers 1`` and with ``--workers 2`` (one torch thread each), and prints wall seconds, instances per second and
the 2 / 1 ratio; then the seconds a fresh interpreter takes to import the batch code (what each spawned worker pays
first). Last, the ceiling of this machine: the same instances split in two halves, each refined by its own
``--workers 1`` process, both at once: no pool, no scheduling, only two busy processes. When those two together are
no faster than ``--workers 2``, the rest of the gap to 2x is the machine's (two virtual cores that slow each other
down), not the pool's. The median item's seconds with 1 and with 2 workers give the throughput of a batch long enough
that start-up does not count (each worker's first item pays the first calls of the compiled loops). Measure on an
otherwise idle machine: the load average is printed.
"""

from __future__ import annotations

import argparse
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
SAMPLE = ROOT / "samples" / "ycbv-real"


def _batch_command(init_csv: Path, workers: int, iters: int, schedule: str, out: Path) -> list[str]:
    return [sys.executable, "-m", "poserefine.cli.main", "batch", str(SAMPLE), "--init", str(init_csv), "--workers",
            str(workers), "--threads", "1", "--iters", str(iters), "--schedule", schedule, "--max-per-object",
            "1000", "--out", str(out)]


def batch_seconds(init_csv: Path, workers: int, iters: int, schedule: str, out: Path) -> float:
    start = time.perf_counter()
    subprocess.run(_batch_command(init_csv, workers, iters, schedule, out), check=True, capture_output=True)
    return time.perf_counter() - start


def item_seconds(out: Path) -> list[float]:
    """The refinement seconds of each item of a finished batch (its ``instances.csv``)."""
    import csv

    with open(out / "instances.csv", newline="") as f:
        return [float(row["seconds"]) for row in csv.DictReader(f)]


def two_halves_seconds(halves: list[Path], iters: int, schedule: str, out: Path) -> float:
    """Wall seconds of two ``--workers 1`` batches, one per half of the instances, run at the same time."""
    start = time.perf_counter()
    procs = [subprocess.Popen(_batch_command(csv, 1, iters, schedule, out / f"half{k}"), stdout=subprocess.DEVNULL,
                              stderr=subprocess.DEVNULL) for k, csv in enumerate(halves)]
    if any(p.wait() != 0 for p in procs):
        raise RuntimeError("a half batch failed")
    return time.perf_counter() - start


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--n", type=int, default=12)
    ap.add_argument("--iters", type=int, default=200)
    ap.add_argument("--schedule", choices=("converge", "constant"), default="converge")
    args = ap.parse_args(argv)
    from poserefine.io.bop import BopDataset
    from poserefine.io.bop_files import write_results_csv
    from poserefine.runs.study import perturbed_estimates

    with tempfile.TemporaryDirectory() as tmp:
        ds = BopDataset(SAMPLE, symmetric_obj_ids=(14, 21))
        init_csv = Path(tmp) / "init.csv"
        estimates = perturbed_estimates(ds, args.n, 15.0, 20.0, seed=0)
        write_results_csv(init_csv, estimates)
        halves = [Path(tmp) / "half0.csv", Path(tmp) / "half1.csv"]
        for k, half in enumerate(halves):  # alternate instances: each half has as many of each object
            write_results_csv(half, estimates[k::2])
        start = time.perf_counter()
        subprocess.run([sys.executable, "-c", "import poserefine.runs.batch, poserefine.render"], check=True)
        imports = time.perf_counter() - start
        rates = {}
        for workers in (1, 2):
            load = os.getloadavg()[0]
            seconds = batch_seconds(init_csv, workers, args.iters, args.schedule, Path(tmp) / f"w{workers}")
            rates[workers] = args.n / seconds
            print(f"--workers {workers}: {seconds:6.1f} s, {rates[workers]:.3f} instances/s (load average before {load:.2f})",
                  flush=True)
        print(f"2 workers / 1 worker: {rates[2] / rates[1]:.2f}x; a fresh interpreter importing the batch code: "
              f"{imports:.1f} s ({os.cpu_count()} CPUs)")
        # the median item leaves out each worker's first, which pays the first calls of the compiled loops: what a
        # batch long enough for the start-up not to count gets
        medians = {w: statistics.median(item_seconds(Path(tmp) / f"w{w}")) for w in (1, 2)}
        print(f"median item: {medians[1]:.2f} s with 1 worker, {medians[2]:.2f} s with 2 (each worker's first item: "
              f"start-up); a long batch: {2 * medians[1] / medians[2]:.2f}x with 2 workers")
        load = os.getloadavg()[0]
        seconds = two_halves_seconds(halves, args.iters, args.schedule, Path(tmp))
        print(f"ceiling, two --workers 1 processes with half the instances each, at once: {seconds:6.1f} s, "
              f"{args.n / seconds / rates[1]:.2f}x of 1 worker (load average before {load:.2f})", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
