"""FCOS detection head (Tian et al. 2019): per-location classification, box distances and centerness.

Locations are the centres of the cells of each pyramid level in image pixels (pixel-corner convention: cell ``(i, j)``
of stride ``s`` is at ``((j + 0.5) s, (i + 0.5) s)``). Boxes are ``xyxy`` in image pixels.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import Tensor, nn

__all__ = [
    "FCOSHead", "locations", "fcos_targets", "sigmoid_focal_loss", "giou_loss", "box_iou", "nms", "batched_nms",
    "decode_detections", "FCOS_SIZES",
]

# FCOS's per-level ranges of max(l, t, r, b) in pixels, P3..P7
FCOS_SIZES = (64.0, 128.0, 256.0, 512.0)


class Scale(nn.Module):
    def __init__(self, init: float = 1.0):
        super().__init__()
        self.scale = nn.Parameter(torch.tensor(float(init)))

    def forward(self, x: Tensor) -> Tensor:
        return x * self.scale


class FCOSHead(nn.Module):
    """Shared towers of ``num_convs`` (conv3x3, GroupNorm 32, ReLU) for classification and regression.

    Returns per level: class logits ``(B, num_classes, H, W)``, box distances ``(B, 4, H, W)`` (l, t, r, b in pixels,
    positive) and centerness logits ``(B, 1, H, W)`` (on the regression tower, FCOS's later variant).
    """

    def __init__(self, channels: int, num_classes: int, num_convs: int = 4, strides: tuple[int, ...] = (8, 16, 32, 64, 128),
                 prior_prob: float = 0.01):
        super().__init__()
        groups = math.gcd(32, channels)

        def tower() -> nn.Sequential:
            mods: list[nn.Module] = []
            for _ in range(num_convs):
                mods += [nn.Conv2d(channels, channels, 3, padding=1), nn.GroupNorm(groups, channels), nn.ReLU(inplace=True)]
            return nn.Sequential(*mods)

        self.strides = strides
        self.cls_tower, self.box_tower = tower(), tower()
        self.cls_logits = nn.Conv2d(channels, num_classes, 3, padding=1)
        self.bbox_pred = nn.Conv2d(channels, 4, 3, padding=1)
        self.centerness = nn.Conv2d(channels, 1, 3, padding=1)
        self.scales = nn.ModuleList(Scale() for _ in strides)
        for m in self.modules():
            if isinstance(m, nn.Conv2d):
                nn.init.normal_(m.weight, std=0.01)
                nn.init.zeros_(m.bias)
        # focal-loss prior: start with p = 0.01 everywhere so that background does not swamp the first steps
        nn.init.constant_(self.cls_logits.bias, -math.log((1 - prior_prob) / prior_prob))

    def forward(self, pyramid: list[Tensor]) -> tuple[list[Tensor], list[Tensor], list[Tensor]]:
        logits, boxes, ctr = [], [], []
        for x, s, scale in zip(pyramid, self.strides, self.scales):
            c, b = self.cls_tower(x), self.box_tower(x)
            logits.append(self.cls_logits(c))
            # distances in units of the stride, exp keeps them positive (FCOS's norm_reg_targets variant uses relu)
            boxes.append(torch.exp(scale(self.bbox_pred(b)).clamp(max=10.0)) * s)
            ctr.append(self.centerness(b))
        return logits, boxes, ctr


def locations(sizes: list[tuple[int, int]], strides: tuple[int, ...], device=None, dtype=torch.float32) -> list[Tensor]:
    """Per level ``(H_l W_l, 2)`` cell centres ``(x, y)`` in image pixels, row-major."""
    out = []
    for (h, w), s in zip(sizes, strides):
        ys = (torch.arange(h, device=device, dtype=dtype) + 0.5) * s
        xs = (torch.arange(w, device=device, dtype=dtype) + 0.5) * s
        yy, xx = torch.meshgrid(ys, xs, indexing="ij")
        out.append(torch.stack([xx.reshape(-1), yy.reshape(-1)], 1))
    return out


def fcos_targets(
    points: list[Tensor], strides: tuple[int, ...], boxes: Tensor, labels: Tensor, sizes: tuple[float, ...] = FCOS_SIZES,
    center_radius: float = 1.5,
) -> tuple[Tensor, Tensor]:
    """FCOS target assignment for one image.

    A location is positive for a box when it lies inside the box and within ``center_radius`` strides of its centre
    (centre sampling), and the box's ``max(l, t, r, b)`` falls in the level's size range; among several boxes the
    smallest area wins.

    Args:
        points: per-level ``(P_l, 2)`` from :func:`locations`.
        boxes: ``(M, 4)`` xyxy pixels; labels: ``(M,)`` class indices (0-based).

    Returns:
        ``cls`` ``(P,)`` class index or -1 for background, and ``reg`` ``(P, 4)`` target (l, t, r, b) distances.
    """
    pts = torch.cat(points, 0)
    P = len(pts)
    if len(boxes) == 0:
        return torch.full((P,), -1, dtype=torch.long, device=pts.device), pts.new_zeros(P, 4)
    bounds = (0.0,) + tuple(sizes) + (float("inf"),)
    lo = torch.cat([pts.new_full((len(p),), bounds[i]) for i, p in enumerate(points)])
    hi = torch.cat([pts.new_full((len(p),), bounds[i + 1]) for i, p in enumerate(points)])
    stride = torch.cat([pts.new_full((len(p),), float(s)) for p, s in zip(points, strides)])
    x, y = pts[:, 0:1], pts[:, 1:2]
    l, t = x - boxes[None, :, 0], y - boxes[None, :, 1]
    r, b = boxes[None, :, 2] - x, boxes[None, :, 3] - y
    reg = torch.stack([l, t, r, b], 2)  # (P, M, 4)
    inside = reg.min(2).values > 0
    cx, cy = (boxes[:, 0] + boxes[:, 2]) / 2, (boxes[:, 1] + boxes[:, 3]) / 2
    rad = stride[:, None] * center_radius
    near = ((x - cx[None]).abs() < rad) & ((y - cy[None]).abs() < rad)
    m = reg.max(2).values
    in_level = (m >= lo[:, None]) & (m <= hi[:, None])
    ok = inside & near & in_level
    area = ((boxes[:, 2] - boxes[:, 0]) * (boxes[:, 3] - boxes[:, 1]))[None].expand(P, -1)
    area = torch.where(ok, area, torch.full_like(area, float("inf")))
    best_area, best = area.min(1)
    cls = torch.where(torch.isfinite(best_area), labels[best], torch.full_like(best, -1))
    return cls, reg[torch.arange(P, device=pts.device), best]


def sigmoid_focal_loss(logits: Tensor, targets: Tensor, alpha: float = 0.25, gamma: float = 2.0) -> Tensor:
    """Elementwise focal loss (Lin et al. 2017): ``-alpha_t (1 - p_t)^gamma log p_t``; same shapes, targets in {0, 1}."""
    p = torch.sigmoid(logits)
    ce = F.binary_cross_entropy_with_logits(logits, targets, reduction="none")
    p_t = p * targets + (1 - p) * (1 - targets)
    a_t = alpha * targets + (1 - alpha) * (1 - targets)
    return a_t * (1 - p_t) ** gamma * ce


def giou_loss(pred: Tensor, target: Tensor, eps: float = 1e-7) -> Tensor:
    """``(N,)`` ``1 - GIoU`` (Rezatofighi et al. 2019) of ``(N, 4)`` xyxy boxes (or l, t, r, b distances from one
    common point: the same formula holds)."""
    x0, y0 = torch.maximum(pred[:, 0], target[:, 0]), torch.maximum(pred[:, 1], target[:, 1])
    x1, y1 = torch.minimum(pred[:, 2], target[:, 2]), torch.minimum(pred[:, 3], target[:, 3])
    inter = (x1 - x0).clamp(min=0) * (y1 - y0).clamp(min=0)
    a_p = (pred[:, 2] - pred[:, 0]) * (pred[:, 3] - pred[:, 1])
    a_t = (target[:, 2] - target[:, 0]) * (target[:, 3] - target[:, 1])
    union = a_p + a_t - inter
    iou = inter / (union + eps)
    ex0, ey0 = torch.minimum(pred[:, 0], target[:, 0]), torch.minimum(pred[:, 1], target[:, 1])
    ex1, ey1 = torch.maximum(pred[:, 2], target[:, 2]), torch.maximum(pred[:, 3], target[:, 3])
    enclose = (ex1 - ex0) * (ey1 - ey0)
    return 1 - (iou - (enclose - union) / (enclose + eps))


def centerness_target(reg: Tensor) -> Tensor:
    """``(N,)`` FCOS centerness ``sqrt(min(l,r)/max(l,r) * min(t,b)/max(t,b))`` of ``(N, 4)`` distances."""
    lr, tb = reg[:, [0, 2]], reg[:, [1, 3]]
    return torch.sqrt((lr.min(1).values / lr.max(1).values).clamp(min=0) * (tb.min(1).values / tb.max(1).values).clamp(min=0))


def box_iou(a: Tensor, b: Tensor) -> Tensor:
    """``(N, M)`` IoU of xyxy boxes ``a`` ``(N, 4)`` and ``b`` ``(M, 4)``."""
    lt = torch.maximum(a[:, None, :2], b[None, :, :2])
    rb = torch.minimum(a[:, None, 2:], b[None, :, 2:])
    inter = (rb - lt).clamp(min=0).prod(2)
    area_a = (a[:, 2:] - a[:, :2]).clamp(min=0).prod(1)
    area_b = (b[:, 2:] - b[:, :2]).clamp(min=0).prod(1)
    return inter / (area_a[:, None] + area_b[None] - inter).clamp(min=1e-12)


def nms(boxes: Tensor, scores: Tensor, iou_threshold: float) -> Tensor:
    """Greedy non-maximum suppression: indices of kept boxes, by decreasing score (a box is dropped when its IoU with
    an already kept box is strictly above ``iou_threshold``)."""
    order = scores.argsort(descending=True)
    if len(order) == 0:
        return order
    iou = box_iou(boxes[order], boxes[order])
    keep = torch.ones(len(order), dtype=torch.bool, device=boxes.device)
    for i in range(len(order)):
        if keep[i]:
            later = torch.arange(len(order), device=boxes.device) > i
            keep &= ~(later & (iou[i] > iou_threshold))
    return order[keep]


def batched_nms(boxes: Tensor, scores: Tensor, classes: Tensor, iou_threshold: float) -> Tensor:
    """NMS within each class independently (boxes of different classes never suppress each other)."""
    if len(boxes) == 0:
        return torch.zeros(0, dtype=torch.long, device=boxes.device)
    # shift each class to its own region of the plane, the usual trick for one NMS pass over all classes
    offset = classes.to(boxes.dtype)[:, None] * (boxes.max() + 1)
    return nms(boxes + offset, scores, iou_threshold)


def decode_detections(
    logits: list[Tensor], boxes: list[Tensor], ctr: list[Tensor], points: list[Tensor], image_size: tuple[int, int],
    score_threshold: float = 0.05, pre_nms_top_n: int = 1000, nms_threshold: float = 0.6, max_detections: int = 100,
) -> list[tuple[Tensor, Tensor, Tensor]]:
    """Per image ``(boxes (D, 4) xyxy px clipped to the image (W, H), scores (D,), labels (D,))``.

    The score is ``sqrt(sigmoid(cls) * sigmoid(centerness))`` as in FCOS's inference.
    """
    W, H = image_size
    B, C = logits[0].shape[:2]
    cls = torch.cat([x.permute(0, 2, 3, 1).reshape(B, -1, C) for x in logits], 1).sigmoid()
    reg = torch.cat([x.permute(0, 2, 3, 1).reshape(B, -1, 4) for x in boxes], 1)
    cen = torch.cat([x.permute(0, 2, 3, 1).reshape(B, -1) for x in ctr], 1).sigmoid()
    pts = torch.cat(points, 0)
    out = []
    for b in range(B):
        scores = torch.sqrt(cls[b] * cen[b][:, None])
        flat = scores.reshape(-1)
        cand = torch.nonzero(flat > score_threshold).squeeze(1)
        if len(cand) > pre_nms_top_n:
            cand = cand[flat[cand].topk(pre_nms_top_n).indices]
        loc, lab = cand // C, cand % C
        d = reg[b, loc]
        p = pts[loc]
        bx = torch.stack([p[:, 0] - d[:, 0], p[:, 1] - d[:, 1], p[:, 0] + d[:, 2], p[:, 1] + d[:, 3]], 1)
        bx = torch.stack([bx[:, 0].clamp(0, W), bx[:, 1].clamp(0, H), bx[:, 2].clamp(0, W), bx[:, 3].clamp(0, H)], 1)
        sc = flat[cand]
        keep = batched_nms(bx, sc, lab, nms_threshold)[:max_detections]
        out.append((bx[keep], sc[keep], lab[keep]))
    return out
