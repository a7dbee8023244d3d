"""ROI-Align (He et al. 2017, "aligned" variant) with ``grid_sample``, and the square pose ROIs."""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor

__all__ = ["roi_align", "square_rois", "paste_masks"]


def roi_align(
    features: Tensor, boxes: Tensor, batch_idx: Tensor, output_size: int | tuple[int, int], spatial_scale: float,
    sampling_ratio: int = 2,
) -> Tensor:
    """Bilinear ROI-Align of ``features`` ``(B, C, H, W)`` in boxes ``(N, 4)`` xyxy image pixels.

    Each of the ``out_h x out_w`` bins averages ``sampling_ratio^2`` bilinear samples at regularly spaced points; a
    box coordinate ``x`` maps to feature coordinate ``x * spatial_scale`` in the pixel-corner convention (feature cell
    ``j`` covers ``[j, j + 1)``, its value sits at ``j + 0.5``), which is torchvision's ``aligned=True``. Outside the
    map the features are zero (torchvision clamps samples within one cell of the border instead).

    Args:
        batch_idx: ``(N,)`` image index of each box.

    Returns:
        ``(N, C, out_h, out_w)``; differentiable w.r.t. ``features`` and ``boxes``.
    """
    out_h, out_w = (output_size, output_size) if isinstance(output_size, int) else output_size
    N = len(boxes)
    B, C, H, W = features.shape
    if N == 0:
        return features.new_zeros(0, C, out_h, out_w)
    sr = sampling_ratio
    b = boxes * spatial_scale
    fy = (torch.arange(out_h * sr, device=b.device, dtype=b.dtype) + 0.5) / (out_h * sr)
    fx = (torch.arange(out_w * sr, device=b.device, dtype=b.dtype) + 0.5) / (out_w * sr)
    xs = b[:, 0:1] + fx[None] * (b[:, 2:3] - b[:, 0:1])  # (N, out_w*sr) feature coordinates, corner convention
    ys = b[:, 1:2] + fy[None] * (b[:, 3:4] - b[:, 1:2])
    # grid_sample with align_corners=False maps normalised -1/1 to the outer edges of the map: exactly this convention
    gx = (xs / W * 2 - 1)[:, None, :].expand(N, out_h * sr, out_w * sr)
    gy = (ys / H * 2 - 1)[:, :, None].expand(N, out_h * sr, out_w * sr)
    grid = torch.stack([gx, gy], -1)
    out = features.new_zeros(N, C, out_h * sr, out_w * sr)
    for img in torch.unique(batch_idx).tolist():
        sel = torch.nonzero(batch_idx == img).squeeze(1)
        # all boxes of one image stacked along the grid's height: one grid_sample call per image
        g = grid[sel].reshape(1, len(sel) * out_h * sr, out_w * sr, 2)
        s = F.grid_sample(features[img : img + 1], g, mode="bilinear", padding_mode="zeros", align_corners=False)
        out = out.index_copy(0, sel, s.reshape(C, len(sel), out_h * sr, out_w * sr).transpose(0, 1))
    return F.avg_pool2d(out, sr) if sr > 1 else out


def square_rois(boxes: Tensor, scale: float = 1.2, min_size: float = 4.0) -> Tensor:
    """``(N, 4)`` xyxy squares centred on ``boxes``, side ``scale * max(w, h)`` (at least ``min_size`` px).

    Pose branches see square windows so that the object's aspect is not distorted by ROI-Align.
    """
    c = (boxes[:, :2] + boxes[:, 2:]) / 2
    side = ((boxes[:, 2:] - boxes[:, :2]).max(1).values * scale).clamp(min=min_size)
    half = side[:, None] / 2
    return torch.cat([c - half, c + half], 1)


def paste_masks(mask_probs: Tensor, rois: Tensor, height: int, width: int) -> Tensor:
    """Paste ``(N, S, S)`` ROI mask probabilities into ``(N, height, width)`` full-image maps (0 outside the ROI).

    Inverse of :func:`roi_align`'s sampling: every image pixel centre is mapped into its ROI and sampled bilinearly.
    """
    N = len(rois)
    if N == 0:
        return mask_probs.new_zeros(0, height, width)
    ys = torch.arange(height, device=rois.device, dtype=rois.dtype) + 0.5
    xs = torch.arange(width, device=rois.device, dtype=rois.dtype) + 0.5
    w = (rois[:, 2] - rois[:, 0]).clamp(min=1e-6)
    h = (rois[:, 3] - rois[:, 1]).clamp(min=1e-6)
    gx = ((xs[None] - rois[:, 0:1]) / w[:, None]) * 2 - 1  # (N, W)
    gy = ((ys[None] - rois[:, 1:2]) / h[:, None]) * 2 - 1  # (N, H)
    grid = torch.stack([gx[:, None, :].expand(N, height, width), gy[:, :, None].expand(N, height, width)], -1)
    return F.grid_sample(mask_probs[:, None], grid, mode="bilinear", padding_mode="zeros", align_corners=False)[:, 0]
