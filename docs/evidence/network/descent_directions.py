"""Does each L_self term's gradient at the stage-1 pose point towards the ground truth? (held-out target frames)

For every frame: the pose R = exp([w]) R_1, t = t_1 + dt around the stage-1 pose (R_1, t_1), the gradient of a term
with respect to w (rad, camera frame) and dt (m) at 0, and the cosine between its negative and the way to the ground
truth (log(R_gt R_1^T), t_gt - t_1). A mean cosine > 0 means the term, descended, moves the pose towards the truth.
M^P: the teacher's visible masks and, for comparison, the ground-truth visible masks. Fine-tuning defaults (geometric
extent 1 diameter).

    python descent_directions.py DATA SPLIT STAGE1.pt N_FRAMES OUT.json
"""
import json
import sys

import numpy as np
import torch
from torch import nn

from poserefine.io.bop import BopDataset
from poserefine.geometry import matrix_to_rotvec, rotvec_to_matrix
from poserefine.losses import LossWeights, SelfLoss
from poserefine.model import load_model
from poserefine.model.predict import Detection, predict_images
from poserefine.data.loading import open_pose_dataset
from poserefine.train.finetune import FinetuneConfig, self_supervised_loss

torch.set_num_threads(1)
root, split, ck, n, out = sys.argv[1], sys.argv[2], sys.argv[3], int(sys.argv[4]), sys.argv[5]
net = load_model(ck).eval()
obj = net.objects.obj_ids[0]
size = None if net.config.input_size is None else tuple(net.config.input_size)
ds = open_pose_dataset(root, split, [obj], size)
meshes = {obj: BopDataset(root, split=split).mesh(obj)}
cfg = FinetuneConfig(score_threshold=0.05)
TERMS = {"mask": LossWeights().only("mask"), "ab": LossWeights().only("ab"), "ms_ssim": LossWeights().only("ms_ssim"),
         "geom": LossWeights().only("geom"), "L_self": LossWeights().without("perceptual")}


class FixedPose(nn.Module):
    def __init__(self, R, t):
        super().__init__()
        self.R, self.t, self.branches = R, t, nn.Linear(1, 1)

    def label_of(self, ids):
        return ids * 0

    def forward(self, images, K, rois, labels):
        return {"R": self.R, "t": self.t}


def cosine(a, b):
    return float(torch.dot(a, b) / (a.norm() * b.norm() + 1e-12))


cos = {m: {k: {"rotation": [], "translation": []} for k in TERMS} for m in ("teacher_mask", "gt_mask")}
for i in range(min(n, len(ds))):
    it = ds[i]
    batch = {"image": it["image"][None], "K": it["K"][None], "depth": it["depth"][None]}
    dets = [d for d in predict_images(net, batch["image"], batch["K"], score_threshold=0.05, max_per_object=1)[0]
            if d.obj_id == obj]
    if not dets:
        continue
    d = dets[0]
    R1, t1 = torch.tensor(d.pose.R, dtype=torch.float32), torch.tensor(d.pose.t, dtype=torch.float32)
    to_rot = matrix_to_rotvec(it["R"][0].float() @ R1.T)
    to_trans = it["t"][0].float() - t1
    for mask_name, det in (("teacher_mask", d), ("gt_mask", Detection(obj, 1.0, d.box, d.pose, it["masks"][0].numpy()))):
        for term, weights in TERMS.items():
            w, dt = torch.zeros(3, requires_grad=True), torch.zeros(3, requires_grad=True)
            total, _, _ = self_supervised_loss(FixedPose((rotvec_to_matrix(w) @ R1)[None], (t1 + dt)[None]),
                                               lambda im, K: [[det]], batch, meshes,
                                               SelfLoss(weights, None, cfg.geom_max_points), cfg)
            g_w, g_t = torch.autograd.grad(total, [w, dt])
            cos[mask_name][term]["rotation"].append(cosine(-g_w, to_rot))
            cos[mask_name][term]["translation"].append(cosine(-g_t, to_trans))
    print(i, flush=True)
summary = {}
for mask_name, by_term in cos.items():
    for term, c in by_term.items():
        r, t = np.array(c["rotation"]), np.array(c["translation"])
        summary[f"{mask_name}/{term}"] = {"rotation_mean_cos": float(r.mean()), "rotation_fraction_positive": float((r > 0).mean()),
                                          "translation_mean_cos": float(t.mean()), "translation_fraction_positive": float((t > 0).mean())}
        print(f"{mask_name:12s} {term:8s} rotation: mean cos {r.mean():+.2f}, > 0 in {(r > 0).mean() * 100:3.0f} %   "
              f"translation: mean cos {t.mean():+.2f}, > 0 in {(t > 0).mean() * 100:3.0f} %")
json.dump({"frames": len(cos["gt_mask"]["mask"]["rotation"]), "summary": summary}, open(out, "w"), indent=1)
