"""L_mask: the recalibrated cross-entropy of the rendered soft mask against the predicted visible mask (Self6D Eq. 3).

``L_mask = -1/|N+| sum_{N+} M^P log M^R  -  1/|N-| sum_{N-} log(1 - M^R)``, where N+ / N- are the pixels inside /
outside M^P: positives and negatives are each averaged over their own count, so a small object is not drowned by
the background (Jiang et al. 2019).
"""

from __future__ import annotations

import torch
from torch import Tensor

__all__ = ["mask_loss"]


def mask_loss(soft_mask: Tensor, target: Tensor, eps: float = 1e-6) -> Tensor:
    """Recalibrated cross-entropy.

    Args:
        soft_mask: ``(B, H, W)`` rendered silhouette probabilities M^R.
        target: ``(B, H, W)`` predicted / given visible mask M^P (bool or 0/1 float).
        eps: probabilities are clamped to ``[eps, 1 - eps]`` so the logs stay finite.

    Returns:
        ``(B,)`` loss per image. An image without positive (or negative) pixels gets 0 for that half.
    """
    if soft_mask.shape != target.shape or soft_mask.ndim != 3:
        raise ValueError(f"soft_mask and target must both be (B, H, W), got {tuple(soft_mask.shape)} and {tuple(target.shape)}")
    p = soft_mask.clamp(eps, 1.0 - eps)
    pos = (target > 0.5).to(p.dtype)
    neg = 1.0 - pos
    weight = target.to(p.dtype)  # M^P in the positive term (1 for binary masks)
    n_pos = pos.sum((1, 2)).clamp(min=1.0)
    n_neg = neg.sum((1, 2)).clamp(min=1.0)
    loss_pos = -(pos * weight * torch.log(p)).sum((1, 2)) / n_pos
    loss_neg = -(neg * torch.log1p(-p)).sum((1, 2)) / n_neg
    return loss_pos + loss_neg

