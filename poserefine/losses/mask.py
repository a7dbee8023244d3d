"""L_mask: the recalibrated cross-entropy of the rendered soft mask against the predicted visible mask (Self6D Eq. 3).

``L_mask = -1/|N+| sum_{N+} M^P log M^R  -  1/|N-| sum_{N-} log(1 - M^R)``, where N+ / N- are the pixels inside /
outside M^P: positives and negatives are each averaged over their own count, so a small object is not drowned by
the background (Jiang et al. 2019).

Two options make the minimum sit at the true pose on real frames (both off: the paper's term exactly):

* ``soft_target``: DIB-R's silhouette is soft outside the object (``exp(-d^2 / sigma)``) while M^P is hard, so the
  hard target is met best by a silhouette slightly *smaller* than the object (a band of soft negatives costs more
  than a band of soft positives). Passing M^P through the same soft operator (:func:`soft_target_mask`) and using the
  full cross-entropy on the negatives, ``-[q log p + (1 - q) log(1 - p)]``, puts the per-pixel minimum at ``p = q``:
  at the true pose when the render's fall-off is the target's (``aggregate="nearest"``).
* ``ignore``: pixels left out of the negatives, e.g. rendered pixels that the sensor shows covered by something in
  front (:func:`poserefine.losses.occlusion.occluded_pixels`); without it they count as negatives with ``p`` near 1.
"""

from __future__ import annotations

import math

import numpy as np
import torch
from scipy.ndimage import distance_transform_edt
from torch import Tensor

from ..render.silhouette import DEFAULT_BAND, DIBR_SIGMA_PX2

__all__ = ["mask_loss", "soft_target_mask"]


def soft_target_mask(target: Tensor, sigma: float = DIBR_SIGMA_PX2, band: float = DEFAULT_BAND) -> Tensor:
    """M^P with the renderer's soft fall-off outside it: 1 inside, ``exp(-d^2 / sigma) - exp(-band^2)`` (>= 0) outside.

    ``d`` is the distance in pixels from a pixel centre to the nearest pixel of M^P's boundary (the Euclidean distance
    transform to the nearest inside pixel centre, less half a pixel); ``sigma`` in squared pixels and ``band`` as in
    :func:`poserefine.render.soft_silhouette` with ``aggregate="nearest"``.

    Args:
        target: ``(B, H, W)`` bool or 0/1 M^P.

    Returns:
        ``(B, H, W)`` float in [0, 1] on ``target``'s device (computed on the CPU with SciPy; it is fixed per window).
    """
    hard = (target > 0.5).cpu().numpy()
    out = np.empty(hard.shape, np.float32)
    floor = math.exp(-band * band)
    for k, m in enumerate(hard):
        d = np.maximum(_distance_to_inside(m) - 0.5, 0.0)
        out[k] = np.where(m, 1.0, np.maximum(np.exp(-(d * d) / sigma) - floor, 0.0))
    return torch.from_numpy(out).to(device=target.device)


def _distance_to_inside(mask: np.ndarray) -> np.ndarray:
    """``(H, W)`` float64: Euclidean distance from each pixel centre to the nearest centre of a True pixel of ``mask``
    (0 on them; inf everywhere when there is none).

    SciPy's exact transform, not OpenCV's ``distanceTransform``: the latter's last bits depend on where the array
    sits in memory (its SIMD path), and a refinement of one window then differed from another run by 1e-4 m after 30
    steps."""
    return distance_transform_edt(~mask) if mask.any() else np.full(mask.shape, np.inf)


def mask_loss(soft_mask: Tensor, target: Tensor, eps: float = 1e-6, soft_target: Tensor | None = None,
              ignore: Tensor | None = None) -> Tensor:
    """Recalibrated cross-entropy.

    Args:
        soft_mask: ``(B, H, W)`` rendered silhouette probabilities M^R.
        target: ``(B, H, W)`` predicted / given visible mask M^P (bool or 0/1 float).
        eps: probabilities are clamped to ``[eps, 1 - eps]`` so the logs stay finite.
        soft_target: ``(B, H, W)`` :func:`soft_target_mask` of M^P: the negatives' target (None: 0, the paper).
        ignore: ``(B, H, W)`` bool pixels left out of the negatives (None: none, the paper).

    Returns:
        ``(B,)`` loss per image. An image without positive (or negative) pixels gets 0 for that half.
    """
    if soft_mask.shape != target.shape or soft_mask.ndim != 3:
        raise ValueError(f"soft_mask and target must both be (B, H, W), got {tuple(soft_mask.shape)} and {tuple(target.shape)}")
    p = soft_mask.clamp(eps, 1.0 - eps)
    pos = (target > 0.5).to(p.dtype)
    neg = 1.0 - pos
    if ignore is not None:
        neg = neg * (~ignore.bool()).to(p.dtype)
    weight = target.to(p.dtype)  # M^P in the positive term (1 for binary masks)
    n_pos = pos.sum((1, 2)).clamp(min=1.0)
    n_neg = neg.sum((1, 2)).clamp(min=1.0)
    loss_pos = -(pos * weight * torch.log(p)).sum((1, 2)) / n_pos
    if soft_target is None:
        loss_neg = -(neg * torch.log1p(-p)).sum((1, 2)) / n_neg
    else:
        q = soft_target.to(p.dtype)
        loss_neg = -(neg * (q * torch.log(p) + (1.0 - q) * torch.log1p(-p))).sum((1, 2)) / n_neg
    return loss_pos + loss_neg

