"""L_ab: colour agreement on the a and b channels of CIELAB, with the lightness dropped (Self6D Eq. 4).

``L_ab = 1/|N+| sum_{j in N} || rho(I^S)_j M^P_j - rho(I^R)_j ||_1`` with rho = RGB -> (a, b). a and b are divided by
128 so they lie in about [-1, 1] with neutral grey at 0: the black background of the render and the masked-out
sensor pixels then both map to 0 and cancel, instead of leaving a constant offset outside the object.
"""

from __future__ import annotations

import kornia
import torch
from torch import Tensor

__all__ = ["rgb_to_ab", "ab_loss"]

AB_SCALE = 128.0


def rgb_to_ab(rgb: Tensor) -> Tensor:
    """``(B, 3, H, W)`` RGB in [0, 1] to ``(B, 2, H, W)`` CIELAB a, b divided by 128 (kornia's D65 conversion)."""
    if rgb.ndim != 4 or rgb.shape[1] != 3:
        raise ValueError(f"rgb must be (B, 3, H, W), got {tuple(rgb.shape)}")
    return kornia.color.rgb_to_lab(rgb.clamp(0.0, 1.0))[:, 1:] / AB_SCALE


def _rendered_ab(rendered_rgb: Tensor, rendered_mask: Tensor | None) -> Tensor:
    """``rgb_to_ab`` of the render, converting only the pixels of ``rendered_mask`` when it is given: black maps to
    a = b = 0 exactly, and a render is black off its mask, so this is the same image for a third of the work."""
    if rendered_mask is None:
        return rgb_to_ab(rendered_rgb)
    B, _, H, W = rendered_rgb.shape
    index = torch.nonzero(rendered_mask.reshape(-1)).squeeze(1)
    pixels = rendered_rgb.permute(0, 2, 3, 1).reshape(B * H * W, 3).index_select(0, index)
    ab = rgb_to_ab(pixels.T[None, :, :, None])[0, :, :, 0].T  # (N, 2), as a 1-pixel-wide image
    out = ab.new_zeros(B * H * W, 2).index_put((index,), ab)
    return out.reshape(B, H, W, 2).permute(0, 3, 1, 2)


def ab_loss(
    sensor_rgb: Tensor, rendered_rgb: Tensor, target_mask: Tensor, sensor_ab: Tensor | None = None,
    rendered_mask: Tensor | None = None,
) -> Tensor:
    """L1 between masked sensor a,b and rendered a,b, summed over pixels and divided by the mask's pixel count.

    Args:
        sensor_rgb: ``(B, 3, H, W)`` I^S in [0, 1].
        rendered_rgb: ``(B, 3, H, W)`` I^R in [0, 1], black (0) where the object is not rendered.
        target_mask: ``(B, H, W)`` M^P.
        sensor_ab: ``rgb_to_ab(sensor_rgb)`` when it is fixed over many calls.
        rendered_mask: ``(B, H, W)`` bool pixels where the render may be non-black (its hard mask): only these are
            converted; the render must be black elsewhere.

    Returns:
        ``(B,)``.
    """
    if sensor_rgb.shape != rendered_rgb.shape:
        raise ValueError(f"sensor and rendered images differ in shape: {tuple(sensor_rgb.shape)} vs {tuple(rendered_rgb.shape)}")
    m = target_mask.to(sensor_rgb.dtype)[:, None]
    ab_s = rgb_to_ab(sensor_rgb) if sensor_ab is None else sensor_ab
    diff = (ab_s * m - _rendered_ab(rendered_rgb, rendered_mask)).abs()
    return diff.sum((1, 2, 3)) / m.sum((1, 2, 3)).clamp(min=1.0)

