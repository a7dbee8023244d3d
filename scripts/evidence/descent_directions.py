"""Does each L_self term's gradient at the stage-1 pose point towards the ground truth? (held-out target frames)

For every frame: the pose R = exp([w]) R_1, t = t_1 + dt around the stage-1 pose (R_1, t_1), the gradient of a term
with respect to w (rad, camera frame) and dt (m) at 0, and the cosine between its negative and the way to the ground
truth (log(R_gt R_1^T), t_gt - t_1). A mean cosine > 0 means the term, descended, moves the pose towards the truth.
M^P: the teacher's visible masks and, for comparison, the ground-truth visible masks. Fine-tuning defaults (geometric
extent 1 diameter).

    python scripts/evidence/descent_directions.py DATA SPLIT STAGE1.pt N_FRAMES OUT.json
"""

from __future__ import annotations

import json

import numpy as np
import torch

from evidence_common import FixedPose, detected_frames, open_stage1, stage1_frames_parser
from poserefine.geometry import matrix_to_rotvec, rotvec_to_matrix
from poserefine.io.bop import BopDataset
from poserefine.losses import LossWeights, SelfLoss
from poserefine.model.predict import Detection
from poserefine.train.finetune import FinetuneConfig, self_supervised_loss

TERM_WEIGHTS = {"mask": LossWeights().only("mask"), "ab": LossWeights().only("ab"),
                "ms_ssim": LossWeights().only("ms_ssim"), "geom": LossWeights().only("geom"),
                "L_self": LossWeights().without("perceptual")}
MASKS = ("teacher_mask", "gt_mask")


def cosine(a: torch.Tensor, b: torch.Tensor) -> float:
    return float(torch.dot(a, b) / (a.norm() * b.norm() + 1e-12))


def frame_cosines(item: dict, d: Detection, obj: int, meshes: dict, cfg: FinetuneConfig) -> dict:
    """``{mask: {term: (rotation cosine, translation cosine)}}`` for one frame and its stage-1 detection ``d``."""
    batch = {"image": item["image"][None], "K": item["K"][None], "depth": item["depth"][None]}
    R1, t1 = torch.tensor(d.pose.R, dtype=torch.float32), torch.tensor(d.pose.t, dtype=torch.float32)
    to_rot = matrix_to_rotvec(item["R"][0].float() @ R1.T)
    to_trans = item["t"][0].float() - t1
    out = {}
    for mask_name, det in zip(MASKS, (d, Detection(obj, 1.0, d.box, d.pose, item["masks"][0].numpy()))):
        out[mask_name] = {}
        for term, weights in TERM_WEIGHTS.items():
            w, dt = torch.zeros(3, requires_grad=True), torch.zeros(3, requires_grad=True)
            total, _, _ = self_supervised_loss(FixedPose((rotvec_to_matrix(w) @ R1)[None], (t1 + dt)[None]),
                                               lambda im, K: [[det]], batch, meshes,
                                               SelfLoss(weights, None, cfg.geom_max_points), cfg)
            g_w, g_t = torch.autograd.grad(total, [w, dt])
            out[mask_name][term] = (cosine(-g_w, to_rot), cosine(-g_t, to_trans))
    return out


def summarize_cosines(per_frame: list[dict]) -> dict:
    summary = {}
    for mask_name in MASKS:
        for term in TERM_WEIGHTS:
            r = np.array([f[mask_name][term][0] for f in per_frame])
            t = np.array([f[mask_name][term][1] for f in per_frame])
            summary[f"{mask_name}/{term}"] = {"rotation_mean_cos": float(r.mean()),
                                              "rotation_fraction_positive": float((r > 0).mean()),
                                              "translation_mean_cos": float(t.mean()),
                                              "translation_fraction_positive": float((t > 0).mean())}
            print(f"{mask_name:12s} {term:8s} rotation: mean cos {r.mean():+.2f}, > 0 in {(r > 0).mean() * 100:3.0f} %   "
                  f"translation: mean cos {t.mean():+.2f}, > 0 in {(t > 0).mean() * 100:3.0f} %")
    return summary


def main(argv: list[str] | None = None) -> dict:
    args = stage1_frames_parser(__doc__).parse_args(argv)
    torch.set_num_threads(1)
    net, obj, ds = open_stage1(args.root, args.split, args.checkpoint)
    meshes = {obj: BopDataset(args.root, split=args.split).mesh(obj)}
    cfg = FinetuneConfig(score_threshold=args.score_threshold)
    per_frame = []
    for i, it, d in detected_frames(net, obj, ds, args.n_frames, args.score_threshold):
        per_frame.append(frame_cosines(it, d, obj, meshes, cfg))
        print(i, flush=True)
    doc = {"frames": len(per_frame), "summary": summarize_cosines(per_frame)}
    with open(args.out, "w") as f:
        json.dump(doc, f, indent=1)
    return doc


if __name__ == "__main__":
    main()
