"""Several starts per initial pose (``RefineConfig.hypotheses``) at the large level, against ICP, with the confidence.

Usage: python benchmarks/hypotheses.py [--n 20] [--k 1,4,8] [--level large] [--obj 8,14,21] [--out results.json]
       [--cost] [--seed 1000]

From the same ``--n`` seeded starts of each sample object (large: 30-60 deg, 4-8 cm; xlarge, only here: 60-90 deg,
8-12 cm), start ``s`` drawn with ``np.random.default_rng(seed + s)`` (``--seed`` 1000, the default, gives the starts of
``benchmarks/refine_accuracy.py`` and of the committed runs; another seed gives starts no threshold was chosen on),
it prints per ``K`` ADD(-S)
recall at 0.1 / 0.02 d, the median errors, the BOP19 AR, seconds per frame, and how well the confidence's flag
(:mod:`poserefine.refine.confidence`) tells the failures (ADD(-S) >= 0.1 d): precision (flagged results that are
wrong) and recall (wrong results that are flagged); Open3D ICP from the same starts in the same run. ``--out``
writes every result's errors and confidence numbers (to choose the flag's thresholds). ``--cost`` also times the
``K`` starts refined together against ``K`` separate runs of the same starts. Its first lines give the commit (and
whether the tree is dirty), the date, the machine's load, the command line and the flag's thresholds; ``--out`` also
writes them, under ``"_meta"``.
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

from poserefine.eval.metrics import add_or_adds_error
from poserefine.geometry.pose import perturb_pose
from poserefine.io.bop import BopDataset
from poserefine.losses import LossWeights
from poserefine.refine import RefineConfig, Refiner
from poserefine.refine import confidence
from poserefine.refine.icp import icp_refine

import provenance  # benchmarks/provenance.py
from refine_accuracy import LEVELS as ACCURACY_LEVELS, ar_of, scores  # benchmarks/refine_accuracy.py

REPO = Path(__file__).resolve().parents[1]
SAMPLE = REPO / "samples" / "ycbv-real"
LEVELS = {**ACCURACY_LEVELS, "xlarge": ((60, 90), (0.08, 0.12))}  # degrees, metres


def run_provenance() -> dict:
    """The commit (short hash, and the paths that differ from it), the date, the load average, the command line and
    the flag's thresholds."""
    return {"commit": provenance.commit(), "dirty": provenance.changed_files(), "date": provenance.now(),
            "load_average": os.getloadavg(), "cpus": os.cpu_count(), "command": provenance.command_line(),
            "MIN_IOU": confidence.MIN_IOU, "MAX_GEOM_DIAMETERS": confidence.MAX_GEOM_DIAMETERS}


def flag_quality(flagged: list[bool], wrong: list[bool]) -> str:
    tp = sum(f and w for f, w in zip(flagged, wrong))
    precision = f"{tp / sum(flagged):.0%}" if any(flagged) else "-"
    recall = f"{tp / sum(wrong):.0%}" if any(wrong) else "-"
    return f"flagged {sum(flagged)}, wrong {sum(wrong)}: precision {precision}, recall {recall}"


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--n", type=int, default=20)
    ap.add_argument("--k", default="1,4,8")
    ap.add_argument("--level", default="large", choices=list(LEVELS))
    ap.add_argument("--obj", default="8,14,21")
    ap.add_argument("--out", type=Path)
    ap.add_argument("--cost", action="store_true", help="also time K together against K separate runs")
    ap.add_argument("--seed", type=int, default=1000, help="start s is drawn with default_rng(seed + s)")
    args = ap.parse_args()
    t_start = time.perf_counter()
    meta = run_provenance()
    dirty = f"dirty: {', '.join(meta['dirty'])}" if meta["dirty"] else "clean"
    print(f"commit {meta['commit']} (tree {dirty}), {meta['date']}, load average "
          f"{' '.join(f'{v:.2f}' for v in meta['load_average'])}")
    print(f"command: {meta['command']}")
    print(f"flag: IoU < {meta['MIN_IOU']} or surface distance > {meta['MAX_GEOM_DIAMETERS']} diameters; starts "
          f"default_rng({args.seed} + s), s < {args.n}", flush=True)
    warnings.simplefilter("ignore")
    torch.set_num_threads(1)
    ds = BopDataset(SAMPLE, symmetric_obj_ids=(14, 21))
    frame = ds.load_frame(1, 1)
    print(f"load average {os.getloadavg()[0]:.2f} ({os.cpu_count()} CPUs), 1 torch thread, {args.n} starts per object "
          f"at the {args.level} level")
    report: dict = {"_meta": {**meta, "seed": args.seed, "n": args.n, "level": args.level,
                              "level_range": LEVELS[args.level]}}
    for obj_id in (int(o) for o in args.obj.split(",")):
        inst = next(i for i in ds.instances(1, 1) if i.obj_id == obj_id)
        mesh, mask, gt = ds.mesh(obj_id), ds.load_mask_visib(inst), inst.pose
        pts, sym = mesh.vertices.astype(np.float64), ds.is_symmetric(obj_id)
        starts = [perturb_pose(gt, np.random.default_rng(args.seed + s), *LEVELS[args.level]) for s in range(args.n)]
        ar = ar_of(ds, frame, obj_id, gt)  # BOP19 AR, as benchmarks/refine_accuracy.py

        def summary(poses) -> str:
            sc = scores(poses, gt, pts, mesh.diameter, sym, ar)
            return (f"<0.1d {sc['add_s_recall_0.1d']:4.0%} <0.02d {sc['add_s_recall_0.02d']:4.0%}, median "
                    f"{sc['median_rot_deg']:5.2f} deg {sc['median_trans_mm']:6.2f} mm, AR {100 * sc['ar']:5.1f} %")

        # ICP and the refiner are timed alike: one untimed warm-up call from the first start, then every start
        icp_refine(frame, mesh, starts[0], mask)
        t0 = time.perf_counter()
        icp = [icp_refine(frame, mesh, p, mask) for p in starts]
        print(f"\nobj {obj_id}: icp {(time.perf_counter() - t0) / args.n:5.2f} s/frame; {summary(icp)}", flush=True)
        for k in (int(v) for v in args.k.split(",")):
            refiner = Refiner(RefineConfig(hypotheses=k, weights=LossWeights(perceptual=0.0)))
            refiner.refine(frame, mesh, starts[0], mask)
            t0 = time.perf_counter()
            results = [refiner.refine(frame, mesh, p, mask) for p in starts]
            seconds = (time.perf_counter() - t0) / args.n
            errors = [add_or_adds_error(r.pose.R, r.pose.t, gt.R, gt.t, pts, sym) / mesh.diameter for r in results]
            wrong = [e >= 0.1 for e in errors]
            flagged = [r.confidence.flagged for r in results]
            print(f"  K={k:2d} {seconds:6.2f} s/frame; {summary([r.pose for r in results])}; "
                  f"{flag_quality(flagged, wrong)}", flush=True)
            report[f"obj{obj_id}/K{k}"] = {"seconds_per_frame": seconds, "runs": [
                {"add_d": e, "diameter": mesh.diameter, **r.confidence.as_dict()} for e, r in zip(errors, results)]}
            if args.out:  # after each K, so that a run cut short keeps what it measured
                args.out.write_text(json.dumps(report, indent=1))
        if args.cost:
            k = max(int(v) for v in args.k.split(","))
            refiner = Refiner(RefineConfig(hypotheses=k, weights=LossWeights(perceptual=0.0)))
            t0 = time.perf_counter()
            together = refiner.refine(frame, mesh, starts[0], mask)
            t_together = time.perf_counter() - t0
            single = Refiner(RefineConfig(hypotheses=1, weights=LossWeights(perceptual=0.0)))
            t0 = time.perf_counter()
            for h in together.hypotheses:
                single.refine(frame, mesh, h.start, mask)
            print(f"  cost of K={k}: {t_together:.2f} s together (pruned), {time.perf_counter() - t0:.2f} s as {k} "
                  "separate runs", flush=True)
    if args.out:
        args.out.write_text(json.dumps(report, indent=1))
    print(f"\ntotal {time.perf_counter() - t_start:.0f} s wall, load average now {os.getloadavg()[0]:.2f}")


if __name__ == "__main__":
    main()
