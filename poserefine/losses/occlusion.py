"""Occlusion from depth: rendered pixels that the sensor shows covered by something in front of the object.

The renderer draws the object alone. Where another object stands in front of it, the frame's visible mask M^P stops
at the occluder while the render goes on; those rendered pixels are not evidence against the pose, and counting them
as negatives (L_mask), as mismatching colours (L_ab, L_ms-ssim, L_perceptual) or as rendered surface (L_geom) makes
a smaller or farther silhouette pay. Depth tells them apart: outside M^P, the sensor sees a surface nearer than the
rendered one (or, beyond the rendered silhouette, nearer than the object's nearest rendered point) by more than a
tolerance of the depth's noise (:func:`occlusion_tolerance`): one that grows with the object misses an occluder standing
close in front of it. Without depth occlusion cannot be told.
"""

from __future__ import annotations

import torch
from torch import Tensor

__all__ = ["occluded_pixels", "occlusion_tolerance"]


def occlusion_tolerance(diameter: float, margin: float | None) -> float:
    """Metres by which a surface must be in front of the render to count as an occluder: ``margin`` (the objectives'
    :data:`~poserefine.losses.objective.OCCLUSION_TOLERANCE`, 5 mm: depth noise, not the object's size), or with
    None a tenth of the object's ``diameter`` (metres), at least 1 cm (before issue 31: an occluder standing closer
    than that in front of the object was taken for background)."""
    return float(margin) if margin is not None else max(0.01, 0.1 * float(diameter))


@torch.no_grad()
def occluded_pixels(sensor_depth: Tensor, target_mask: Tensor, rendered_depth: Tensor, rendered_mask: Tensor,
                    tolerance: float) -> Tensor:
    """``(B, H, W)`` bool: outside M^P, valid sensor depth in front of the rendered object by more than ``tolerance``.

    Args:
        sensor_depth: ``(B, H, W)`` metres (0 = invalid).
        target_mask: ``(B, H, W)`` M^P.
        rendered_depth: ``(B, H, W)`` metres, valid where ``rendered_mask``.
        rendered_mask: ``(B, H, W)`` hard rendered mask.
        tolerance: metres (:func:`occlusion_tolerance`).

    Inside the rendered silhouette the reference is the rendered depth at that pixel; outside it (the soft band) the
    object's nearest rendered point. Not differentiable (a selection of pixels).
    """
    covered = rendered_mask.bool()
    far = torch.full_like(rendered_depth, float("inf"))
    nearest = torch.where(covered, rendered_depth, far).flatten(1).min(1).values[:, None, None]
    reference = torch.where(covered, rendered_depth, nearest.expand_as(rendered_depth))
    valid = (sensor_depth > 0) & (target_mask <= 0.5)
    return valid & (sensor_depth < reference - tolerance)
