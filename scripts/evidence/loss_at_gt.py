"""L_self at the stage-1 pose and at the ground-truth pose of held-out target frames, per term.

With the teacher's visible masks as M^P (what fine-tuning sees) and with the ground-truth visible masks, for a
fine-tuning ``--geom-extent`` (a multiple of the diameter, or 'none'). If L_self is lower at the ground truth than at
the network's pose, fine-tuning has something to pull towards.

    python scripts/evidence/loss_at_gt.py DATA SPLIT STAGE1.pt N_FRAMES EXTENT OUT.json
"""

from __future__ import annotations

import json

import numpy as np
import torch

from evidence_common import FixedPose, detected_frames, open_stage1, stage1_frames_parser
from poserefine.eval.metrics import rotation_error_deg, translation_error
from poserefine.io.bop import BopDataset
from poserefine.losses import LossWeights, SelfLoss
from poserefine.model.predict import Detection
from poserefine.train.finetune import FinetuneConfig, self_supervised_loss

TERMS = ("total", "mask", "ab", "ms_ssim", "geom")


def loss_at(batch: dict, det: Detection, R, t, meshes: dict, cfg: FinetuneConfig, weights: LossWeights) -> dict:
    """L_self and its terms for M^P = ``det.mask`` with the object at ``R`` ``(3, 3)``, ``t`` ``(3,)`` metres."""
    R = torch.tensor(R, dtype=torch.float32)[None]
    t = torch.tensor(t, dtype=torch.float32)[None]
    with torch.no_grad():
        total, terms, _ = self_supervised_loss(FixedPose(R, t), lambda im, K: [[det]], batch, meshes,
                                               SelfLoss(weights, None, cfg.geom_max_points), cfg)
    return {"total": float(total), **terms}


def frame_row(item: dict, d: Detection, obj: int, meshes: dict, cfg: FinetuneConfig, weights: LossWeights) -> dict:
    """Errors of the stage-1 pose, the teacher mask's IoU, and every term at both poses with both masks."""
    batch = {"image": item["image"][None], "K": item["K"][None], "depth": item["depth"][None]}
    R_gt, t_gt = item["R"][0].double().numpy(), item["t"][0].double().numpy()
    gt_mask = item["masks"][0].numpy()
    row = {"rot_err_deg": rotation_error_deg(d.pose.R, R_gt), "trans_err_cm": translation_error(d.pose.t, t_gt) * 100,
           "teacher_mask_iou": float((d.mask & gt_mask).sum() / max((d.mask | gt_mask).sum(), 1))}
    for mask_name, det in (("teacher_mask", d), ("gt_mask", Detection(obj, 1.0, d.box, d.pose, gt_mask))):
        for pose_name, (R, t) in (("stage1_pose", (d.pose.R, d.pose.t)), ("gt_pose", (R_gt, t_gt))):
            for k, v in loss_at(batch, det, R, t, meshes, cfg, weights).items():
                row[f"{mask_name}/{pose_name}/{k}"] = v
    return row


def summarize_rows(rows: list[dict]) -> dict:
    summary = {}
    for mask_name in ("teacher_mask", "gt_mask"):
        for k in TERMS:
            at_gt = np.array([r[f"{mask_name}/gt_pose/{k}"] for r in rows])
            at_s1 = np.array([r[f"{mask_name}/stage1_pose/{k}"] for r in rows])
            summary[f"{mask_name}/{k}"] = {"mean_at_stage1_pose": float(at_s1.mean()),
                                           "mean_at_gt_pose": float(at_gt.mean()),
                                           "fraction_lower_at_gt": float((at_gt < at_s1).mean())}
            print(f"{mask_name:12s} {k:8s} mean at stage-1 pose {at_s1.mean():.4f}, at GT {at_gt.mean():.4f}, "
                  f"lower at GT in {(at_gt < at_s1).mean() * 100:.0f} % of {len(rows)}")
    return summary


def main(argv: list[str] | None = None) -> dict:
    args = stage1_frames_parser(__doc__, ("extent", "L_geom extent in object diameters, or 'none'.")).parse_args(argv)
    torch.set_num_threads(1)
    net, obj, ds = open_stage1(args.root, args.split, args.checkpoint)
    meshes = {obj: BopDataset(args.root, split=args.split).mesh(obj)}
    cfg = FinetuneConfig(score_threshold=args.score_threshold,
                         geom_extent=None if args.extent == "none" else float(args.extent))
    weights = LossWeights().without("perceptual")
    rows = []
    for i, it, d in detected_frames(net, obj, ds, args.n_frames, args.score_threshold):
        rows.append(frame_row(it, d, obj, meshes, cfg, weights))
        print(i, " ".join(f"{k} {v:.4f}" for k, v in rows[-1].items() if k.endswith("total") or "err" in k), flush=True)
    doc = {"geom_extent": args.extent, "frames": len(rows), "summary": summarize_rows(rows), "rows": rows}
    with open(args.out, "w") as f:
        json.dump(doc, f, indent=1)
    return doc


if __name__ == "__main__":
    main()
