"""L_ab: colour agreement on the a and b channels of CIELAB, with the lightness dropped (Self6D Eq. 4).

``L_ab = 1/|N+| sum_{j in N} || rho(I^S)_j M^P_j - rho(I^R)_j ||_1`` with rho = RGB -> (a, b). a and b are divided by
128 so they lie in about [-1, 1] with neutral grey at 0: the black background of the render and the masked-out
sensor pixels then both map to 0 and cancel, instead of leaving a constant offset outside the object.
"""

from __future__ import annotations

import kornia
from torch import Tensor

__all__ = ["rgb_to_ab", "ab_loss"]

AB_SCALE = 128.0


def rgb_to_ab(rgb: Tensor) -> Tensor:
    """``(B, 3, H, W)`` RGB in [0, 1] to ``(B, 2, H, W)`` CIELAB a, b divided by 128 (kornia's D65 conversion)."""
    if rgb.ndim != 4 or rgb.shape[1] != 3:
        raise ValueError(f"rgb must be (B, 3, H, W), got {tuple(rgb.shape)}")
    return kornia.color.rgb_to_lab(rgb.clamp(0.0, 1.0))[:, 1:] / AB_SCALE


def ab_loss(sensor_rgb: Tensor, rendered_rgb: Tensor, target_mask: Tensor, sensor_ab: Tensor | None = None) -> Tensor:
    """L1 between masked sensor a,b and rendered a,b, summed over pixels and divided by the mask's pixel count.

    Args:
        sensor_rgb: ``(B, 3, H, W)`` I^S in [0, 1].
        rendered_rgb: ``(B, 3, H, W)`` I^R in [0, 1], black (0) where the object is not rendered.
        target_mask: ``(B, H, W)`` M^P.
        sensor_ab: ``rgb_to_ab(sensor_rgb)`` when it is fixed over many calls.

    Returns:
        ``(B,)``.
    """
    if sensor_rgb.shape != rendered_rgb.shape:
        raise ValueError(f"sensor and rendered images differ in shape: {tuple(sensor_rgb.shape)} vs {tuple(rendered_rgb.shape)}")
    m = target_mask.to(sensor_rgb.dtype)[:, None]
    ab_s = rgb_to_ab(sensor_rgb) if sensor_ab is None else sensor_ab
    diff = (ab_s * m - rgb_to_ab(rendered_rgb)).abs()
    return diff.sum((1, 2, 3)) / m.sum((1, 2, 3)).clamp(min=1.0)

