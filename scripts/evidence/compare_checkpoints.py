"""Paired held-out comparison of two checkpoints on the same frames (one object per frame): ADD(-S) recall at 0.1 d,
median errors, and how many instances each one alone gets right (a sign test on the discordant pairs).

    python scripts/evidence/compare_checkpoints.py DATA SPLIT N_FRAMES BEFORE.pt AFTER.pt OUT.json [--out-root DIR]

The two checkpoints are recorded as ``$OUT/...`` when they lie under ``--out-root`` (``run.sh`` passes its ``OUT``),
repository-relative inside the repository, else as given (``recorded_paths.py``). ``per_frame_correct`` holds, per
frame in order, ``1`` where that network's pose is correct, so a choice made on some of the frames can be tested on
the others without rerunning the networks.
"""

from __future__ import annotations

import argparse
import json
import math

import numpy as np
import torch

from evidence_common import add_score_threshold, first_detection, open_stage1
from recorded_paths import add_out_root, recorded_path
from poserefine.eval.metrics import add_or_adds_error, is_correct_add, rotation_error_deg, translation_error


def per_instance(root: str, split: str, n: int, checkpoint: str, score_threshold: float) -> list[dict]:
    """Per frame: whether the network's pose is correct (ADD(-S) < 0.1 d), its rotation (deg) and translation (cm)
    errors; a frame without a detection is wrong with NaN errors."""
    net, obj, ds = open_stage1(root, split, checkpoint)
    rows = []
    for i in range(min(n, len(ds))):
        it = ds[i]
        d = first_detection(net, it, obj, score_threshold)
        if d is None:
            rows.append({"correct": False, "rot": math.nan, "trans_cm": math.nan})
            continue
        R_gt, t_gt = it["R"][0].double().numpy(), it["t"][0].double().numpy()
        err = add_or_adds_error(d.pose.R, d.pose.t, R_gt, t_gt, net.objects.points[0], net.objects.symmetric[0])
        rows.append({"correct": bool(is_correct_add(err, net.objects.diameters[0])), "add_mm": err * 1000,
                     "rot": rotation_error_deg(d.pose.R, R_gt), "trans_cm": translation_error(d.pose.t, t_gt) * 100})
    return rows


def sign_test_p(k: int, m: int) -> float:
    """Two-sided exact sign test: ``k`` of ``m`` discordant pairs favour one side."""
    return min(1.0, 2 * sum(math.comb(m, j) for j in range(min(k, m - k) + 1)) / 2 ** m) if m else 1.0


def side(checkpoint: str, rows: list[dict], out_root: str | None = None) -> dict:
    return {"checkpoint": recorded_path(checkpoint, out_root),
            "add_recall": float(np.mean([x["correct"] for x in rows])),
            "rot_err_deg_median": float(np.nanmedian([x["rot"] for x in rows])),
            "trans_err_cm_median": float(np.nanmedian([x["trans_cm"] for x in rows]))}


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("root")
    ap.add_argument("split")
    ap.add_argument("n_frames", type=int)
    ap.add_argument("before")
    ap.add_argument("after")
    ap.add_argument("out")
    add_score_threshold(ap)
    add_out_root(ap)
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    a = per_instance(args.root, args.split, args.n_frames, args.before, args.score_threshold)
    b = per_instance(args.root, args.split, args.n_frames, args.after, args.score_threshold)
    only_a = sum(x["correct"] and not y["correct"] for x, y in zip(a, b))
    only_b = sum(y["correct"] and not x["correct"] for x, y in zip(a, b))
    summary = {
        "frames": len(a),
        "before": side(args.before, a, args.out_root), "after": side(args.after, b, args.out_root),
        "correct_only_before": only_a, "correct_only_after": only_b, "sign_test_p": sign_test_p(only_b, only_a + only_b),
        "per_frame_correct": {k: "".join("1" if x["correct"] else "0" for x in rows) for k, rows in
                              (("before", a), ("after", b))},
    }
    print(json.dumps(summary, indent=1))
    with open(args.out, "w") as f:
        json.dump(summary, f, indent=1)
    return summary


if __name__ == "__main__":
    main()
