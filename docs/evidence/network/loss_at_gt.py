"""L_self at the stage-1 pose and at the ground-truth pose of held-out target frames, per term.

With the teacher's visible masks as M^P (what fine-tuning sees) and with the ground-truth visible masks, for a
fine-tuning ``--geom-extent`` (a multiple of the diameter, or 'none'). If L_self is lower at the ground truth than at
the network's pose, fine-tuning has something to pull towards.

    python loss_at_gt.py DATA SPLIT STAGE1.pt N_FRAMES EXTENT OUT.json
"""
import json
import sys

import numpy as np
import torch
from torch import nn

from poserefine.io.bop import BopDataset
from poserefine.losses import LossWeights, SelfLoss
from poserefine.eval.metrics import rotation_error_deg, translation_error
from poserefine.model import load_model
from poserefine.model.predict import Detection, predict_images
from poserefine.data.loading import open_pose_dataset
from poserefine.train.finetune import FinetuneConfig, self_supervised_loss

torch.set_num_threads(1)
root, split, ck, n, extent, out = sys.argv[1], sys.argv[2], sys.argv[3], int(sys.argv[4]), sys.argv[5], sys.argv[6]
net = load_model(ck).eval()
obj = net.objects.obj_ids[0]
size = None if net.config.input_size is None else tuple(net.config.input_size)
ds = open_pose_dataset(root, split, [obj], size)
meshes = {obj: BopDataset(root, split=split).mesh(obj)}
cfg = FinetuneConfig(score_threshold=0.05, geom_extent=None if extent == "none" else float(extent))
weights = LossWeights().without("perceptual")


class FixedPose(nn.Module):
    """Stands in for the student: returns the given pose for the one detection."""

    def __init__(self, R, t):
        super().__init__()
        self.R, self.t, self.branches = R, t, nn.Linear(1, 1)

    def label_of(self, ids):
        return ids * 0

    def forward(self, images, K, rois, labels):
        return {"R": self.R, "t": self.t}


def loss_at(batch, det, R, t):
    R = torch.tensor(R, dtype=torch.float32)[None]
    t = torch.tensor(t, dtype=torch.float32)[None]
    with torch.no_grad():
        total, terms, _ = self_supervised_loss(FixedPose(R, t), lambda im, K: [[det]], batch, meshes,
                                               SelfLoss(weights, None, cfg.geom_max_points), cfg)
    return {"total": float(total), **terms}


rows = []
for i in range(min(n, len(ds))):
    it = ds[i]
    batch = {"image": it["image"][None], "K": it["K"][None], "depth": it["depth"][None]}
    dets = [d for d in predict_images(net, batch["image"], batch["K"], score_threshold=0.05, max_per_object=1)[0]
            if d.obj_id == obj]
    if not dets:
        continue
    d = dets[0]
    R_gt, t_gt = it["R"][0].double().numpy(), it["t"][0].double().numpy()
    gt_mask = it["masks"][0].numpy()
    row = {"rot_err_deg": rotation_error_deg(d.pose.R, R_gt), "trans_err_cm": translation_error(d.pose.t, t_gt) * 100,
           "teacher_mask_iou": float((d.mask & gt_mask).sum() / max((d.mask | gt_mask).sum(), 1))}
    for mask_name, det in (("teacher_mask", d), ("gt_mask", Detection(obj, 1.0, d.box, d.pose, gt_mask))):
        for pose_name, (R, t) in (("stage1_pose", (d.pose.R, d.pose.t)), ("gt_pose", (R_gt, t_gt))):
            for k, v in loss_at(batch, det, R, t).items():
                row[f"{mask_name}/{pose_name}/{k}"] = v
    rows.append(row)
    print(i, " ".join(f"{k} {v:.4f}" for k, v in row.items() if k.endswith("total") or "err" in k), flush=True)
summary = {}
for mask_name in ("teacher_mask", "gt_mask"):
    for k in ("total", "mask", "ab", "ms_ssim", "geom"):
        at_gt = np.array([r[f"{mask_name}/gt_pose/{k}"] for r in rows])
        at_s1 = np.array([r[f"{mask_name}/stage1_pose/{k}"] for r in rows])
        summary[f"{mask_name}/{k}"] = {"mean_at_stage1_pose": float(at_s1.mean()), "mean_at_gt_pose": float(at_gt.mean()),
                                       "fraction_lower_at_gt": float((at_gt < at_s1).mean())}
        print(f"{mask_name:12s} {k:8s} mean at stage-1 pose {at_s1.mean():.4f}, at GT {at_gt.mean():.4f}, "
              f"lower at GT in {(at_gt < at_s1).mean() * 100:.0f} % of {len(rows)}")
json.dump({"geom_extent": extent, "frames": len(rows), "summary": summary, "rows": rows}, open(out, "w"), indent=1)
