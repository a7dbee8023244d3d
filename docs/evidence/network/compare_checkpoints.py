"""Paired held-out comparison of two checkpoints on the same frames (one object per frame): ADD(-S) recall at 0.1 d,
median errors, and how many instances each one alone gets right (a sign test on the discordant pairs).

    python compare_checkpoints.py DATA SPLIT N_FRAMES BEFORE.pt AFTER.pt OUT.json
"""
import json
import math
import sys

import numpy as np
import torch

from poserefine.eval.metrics import add_or_adds_error, is_correct_add, rotation_error_deg, translation_error
from poserefine.model import load_model
from poserefine.model.predict import predict_images
from poserefine.data.loading import open_pose_dataset

torch.set_num_threads(1)
root, split, n, before, after, out = sys.argv[1], sys.argv[2], int(sys.argv[3]), sys.argv[4], sys.argv[5], sys.argv[6]


def per_instance(ck: str) -> list[dict]:
    net = load_model(ck).eval()
    obj = net.objects.obj_ids[0]
    size = None if net.config.input_size is None else tuple(net.config.input_size)
    ds = open_pose_dataset(root, split, [obj], size)
    rows = []
    for i in range(min(n, len(ds))):
        it = ds[i]
        dets = [d for d in predict_images(net, it["image"][None], it["K"][None], score_threshold=0.05)[0] if d.obj_id == obj]
        if not dets:
            rows.append({"correct": False, "rot": math.nan, "trans_cm": math.nan})
            continue
        d = dets[0]
        R_gt, t_gt = it["R"][0].double().numpy(), it["t"][0].double().numpy()
        err = add_or_adds_error(d.pose.R, d.pose.t, R_gt, t_gt, net.objects.points[0], net.objects.symmetric[0])
        rows.append({"correct": bool(is_correct_add(err, net.objects.diameters[0])), "add_mm": err * 1000,
                     "rot": rotation_error_deg(d.pose.R, R_gt), "trans_cm": translation_error(d.pose.t, t_gt) * 100})
    return rows


a, b = per_instance(before), per_instance(after)
only_a = sum(x["correct"] and not y["correct"] for x, y in zip(a, b))
only_b = sum(y["correct"] and not x["correct"] for x, y in zip(a, b))
k, m = only_b, only_a + only_b
# two-sided exact sign test on the discordant pairs
p = min(1.0, 2 * sum(math.comb(m, j) for j in range(min(k, m - k) + 1)) / 2 ** m) if m else 1.0
summary = {
    "frames": len(a),
    "before": {"checkpoint": before, "add_recall": float(np.mean([x["correct"] for x in a])),
               "rot_err_deg_median": float(np.nanmedian([x["rot"] for x in a])),
               "trans_err_cm_median": float(np.nanmedian([x["trans_cm"] for x in a]))},
    "after": {"checkpoint": after, "add_recall": float(np.mean([y["correct"] for y in b])),
              "rot_err_deg_median": float(np.nanmedian([y["rot"] for y in b])),
              "trans_err_cm_median": float(np.nanmedian([y["trans_cm"] for y in b]))},
    "correct_only_before": only_a, "correct_only_after": only_b, "sign_test_p": p,
}
print(json.dumps(summary, indent=1))
json.dump(summary, open(out, "w"), indent=1)
