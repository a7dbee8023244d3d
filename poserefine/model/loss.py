"""Self6D's stage-1 (synthetic) loss.

``L = l_class L_focal + l_box L_giou + l_mask L_bce + l_pose L_pose`` (+ FCOS's centerness BCE), with
``L_pose = mean_x ||(R x + t) - (R_gt x + t_gt)||_1`` over model points (metres), the minimum over the object's
symmetries for symmetric objects. Poses are model-to-camera, OpenCV camera.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor, nn

from ..geometry.rotations import rotvec_to_matrix
from .fcos import centerness_target, fcos_targets, giou_loss, sigmoid_focal_loss
from .roi import roi_align

__all__ = ["Stage1Weights", "Stage1Loss", "point_matching_loss", "symmetry_transforms", "jitter_boxes"]


@dataclass
class Stage1Weights:
    """Stage-1 balance factors of the supplement's Table (synthetic stage): 1, 1, 1, 10; centerness 1 as in FCOS."""

    cls: float = 1.0
    box: float = 1.0
    centerness: float = 1.0
    mask: float = 1.0
    pose: float = 10.0


def symmetry_transforms(symmetries_discrete=(), symmetries_continuous=(), continuous_steps: int = 36) -> np.ndarray:
    """``(S, 4, 4)`` model-frame symmetry transforms (translations metres), the identity first.

    BOP's discrete symmetries are taken as they are; each continuous one (axis, offset) is sampled at
    ``continuous_steps`` angles, combined with the discrete ones as bop_toolkit's ``get_symmetry_transformations``.
    """
    disc = [np.eye(4)] + [np.asarray(T, np.float64).reshape(4, 4) for T in symmetries_discrete]
    cont = [np.eye(4)]
    for sym in symmetries_continuous:
        axis = np.asarray(sym["axis"], np.float64)
        axis = axis / np.linalg.norm(axis)
        offset = np.asarray(sym.get("offset", (0, 0, 0)), np.float64).reshape(3)
        angles = 2 * np.pi * np.arange(1, continuous_steps) / continuous_steps
        rotations = rotvec_to_matrix(torch.from_numpy(angles[:, None] * axis)).numpy()  # Rodrigues, float64
        for R in rotations:
            T = np.eye(4)
            T[:3, :3], T[:3, 3] = R, -R @ offset + offset
            cont.append(T)
    out = [d @ c for c in cont for d in disc]
    return np.stack(out)


def point_matching_loss(R: Tensor, t: Tensor, R_gt: Tensor, t_gt: Tensor, points: Tensor, sym: Tensor | None = None) -> Tensor:
    """``(N,)`` mean over points of the L1 distance between model points under the predicted and the ground-truth pose.

    Args:
        R, R_gt: ``(N, 3, 3)``; t, t_gt: ``(N, 3)`` metres (model-to-camera).
        points: ``(N, P, 3)`` model points, metres.
        sym: optional ``(N, S, 4, 4)`` symmetry transforms per instance (identity first); the loss is the minimum
            over the ground truth composed with each (``R_gt S_R``, ``t_gt + R_gt S_t``).
    """
    pred = points @ R.transpose(1, 2) + t[:, None]
    if sym is None:
        gt = points @ R_gt.transpose(1, 2) + t_gt[:, None]
        return (pred - gt).abs().sum(-1).mean(-1)
    Rs = R_gt[:, None] @ sym[..., :3, :3]  # (N, S, 3, 3)
    ts = t_gt[:, None] + (R_gt[:, None] @ sym[..., :3, 3:])[..., 0]
    gt = points[:, None] @ Rs.transpose(-1, -2) + ts[:, :, None]  # (N, S, P, 3)
    return (pred[:, None] - gt).abs().sum(-1).mean(-1).min(1).values


def jitter_boxes(boxes: Tensor, generator: torch.Generator | None, shift: float = 0.1, scale: float = 0.1) -> Tensor:
    """Training ROIs: ``(N, 4)`` boxes moved by up to ``shift`` of their size and rescaled by up to ``1 +- scale``,
    so the branches see windows like the detector's imperfect ones."""
    if len(boxes) == 0:
        return boxes
    c = (boxes[:, :2] + boxes[:, 2:]) / 2
    wh = boxes[:, 2:] - boxes[:, :2]
    u = torch.rand(len(boxes), 4, generator=generator, dtype=boxes.dtype).to(boxes.device) * 2 - 1
    c = c + u[:, :2] * shift * wh
    wh = wh * (1 + u[:, 2:] * scale)
    return torch.cat([c - wh / 2, c + wh / 2], 1)


class Stage1Loss(nn.Module):
    """The stage-1 loss for a batch.

    Args:
        points: per class ``(P, 3)`` model points in metres (same P for all classes).
        symmetries: per class ``(S_c, 4, 4)`` from :func:`symmetry_transforms` (padded to the largest S with
            identities, which never change the minimum).
        sizes, center_radius: FCOS target assignment (see :func:`poserefine.model.fcos.fcos_targets`).
    """

    def __init__(self, points: list[Tensor], symmetries: list[Tensor], weights: Stage1Weights | None = None,
                 sizes: tuple[float, ...] = (64.0, 128.0, 256.0, 512.0), center_radius: float = 1.5):
        super().__init__()
        self.weights = weights or Stage1Weights()
        self.sizes, self.center_radius = tuple(sizes), center_radius
        self.register_buffer("points", torch.stack([torch.as_tensor(p, dtype=torch.float32) for p in points]))
        S = max(len(s) for s in symmetries)
        eye = torch.eye(4)
        sym = [torch.cat([torch.as_tensor(s, dtype=torch.float32), eye.expand(S - len(s), 4, 4)]) for s in symmetries]
        self.register_buffer("sym", torch.stack(sym))
        self.has_sym = [len(s) > 1 for s in symmetries]

    def detection_terms(self, out: dict, gt_boxes: list[Tensor], gt_labels: list[Tensor], strides) -> dict[str, Tensor]:
        logits, reg, ctr, points = out["cls_logits"], out["box_reg"], out["centerness"], out["points"]
        B, C = logits[0].shape[:2]
        cls_all = torch.cat([x.permute(0, 2, 3, 1).reshape(B, -1, C) for x in logits], 1)
        reg_all = torch.cat([x.permute(0, 2, 3, 1).reshape(B, -1, 4) for x in reg], 1)
        ctr_all = torch.cat([x.permute(0, 2, 3, 1).reshape(B, -1) for x in ctr], 1)
        tc, tr = zip(*[fcos_targets(points, strides, gt_boxes[b], gt_labels[b], self.sizes, self.center_radius) for b in range(B)])
        tc, tr = torch.stack(tc), torch.stack(tr)
        pos = tc >= 0
        n_pos = max(float(pos.sum()), 1.0)
        onehot = F.one_hot(tc.clamp(min=0), C).to(cls_all.dtype) * pos[..., None]
        l_cls = sigmoid_focal_loss(cls_all, onehot).sum() / n_pos
        if pos.any():
            ct = centerness_target(tr[pos])
            # distances from the location as boxes around it: GIoU is translation-invariant
            pr, gr = reg_all[pos], tr[pos]
            pb = torch.stack([-pr[:, 0], -pr[:, 1], pr[:, 2], pr[:, 3]], 1)
            gb = torch.stack([-gr[:, 0], -gr[:, 1], gr[:, 2], gr[:, 3]], 1)
            l_box = (giou_loss(pb, gb) * ct).sum() / ct.sum().clamp(min=1e-6)
            l_ctr = F.binary_cross_entropy_with_logits(ctr_all[pos], ct, reduction="mean")
        else:
            l_box = l_ctr = reg_all.sum() * 0.0
        return {"cls": l_cls, "box": l_box, "centerness": l_ctr}

    @classmethod
    def for_objects(cls, objects, weights: Stage1Weights | None = None,
                    sizes: tuple[float, ...] = (64.0, 128.0, 256.0, 512.0), center_radius: float = 1.5) -> "Stage1Loss":
        """The loss for the objects of an :class:`poserefine.model.checkpoint.ObjectSet` (its points and symmetries)."""
        return cls([torch.from_numpy(np.asarray(p)) for p in objects.points],
                   [torch.from_numpy(np.asarray(s)) for s in objects.symmetries], weights, sizes, center_radius)

    def roi_terms(self, out: dict, gt: dict) -> dict[str, Tensor]:
        """The per-ROI terms ``mask`` (BCE of the visible mask) and ``pose`` (point matching) of ``out`` (run with
        ``rois`` = the instances' boxes in the order of ``gt``) against ``gt``'s per-image ``masks`` and concatenated
        ``R``, ``t`` (metres); 0 (on the graph) when there is no ROI. Used alone by fine-tuning on pseudo-labels, which
        have no complete set of boxes for the detection terms."""
        lab = out["labels"]
        if not len(lab):
            zero = out["cls_logits"][0].sum() * 0.0
            return {"mask": zero, "pose": zero}
        # visible-mask targets resampled in the same square windows as the features
        masks = [m.to(out["mask_logits"].dtype)[:, None] for m in gt["masks"]]
        S = out["mask_logits"].shape[-1]
        tgt = torch.cat([_mask_targets(m, out["rois"][out["batch_idx"] == b], S) for b, m in enumerate(masks)])
        sym = self.sym[lab] if any(self.has_sym) else None
        return {"mask": F.binary_cross_entropy_with_logits(out["mask_logits"], tgt),
                "pose": point_matching_loss(out["R"], out["t"], gt["R"], gt["t"], self.points[lab], sym).mean()}

    def forward(self, out: dict, gt: dict, strides) -> dict[str, Tensor]:
        """Loss terms and ``total`` for the network output ``out`` (run with ``rois`` = the batch's instance boxes,
        possibly jittered, in the same order as ``gt``) and ground truth ``gt``: per-image lists ``boxes`` (xyxy px),
        ``labels`` (class indices), ``masks`` ``(N_b, H, W)`` bool, and concatenated ``R`` ``(N, 3, 3)``, ``t``
        ``(N, 3)`` metres."""
        terms = self.detection_terms(out, gt["boxes"], gt["labels"], strides)
        terms.update(self.roi_terms(out, gt))
        w = self.weights
        terms["total"] = (w.cls * terms["cls"] + w.box * terms["box"] + w.centerness * terms["centerness"]
                          + w.mask * terms["mask"] + w.pose * terms["pose"])
        return terms


def _mask_targets(masks: Tensor, rois: Tensor, size: int) -> Tensor:
    """``(N, S, S)`` soft visible-mask targets: each ``(N, 1, H, W)`` mask ROI-aligned in its own window."""
    if len(rois) == 0:
        return masks.new_zeros(0, size, size)
    idx = torch.arange(len(rois), device=rois.device)
    return roi_align(masks, rois, idx, size, 1.0, 2)[:, 0]
