"""Texture lookup: bilinear sampling of a float texture at interpolated UVs (differentiable w.r.t. the UVs)."""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor

__all__ = ["sample_texture"]


def sample_texture(texture: Tensor, uv: Tensor) -> Tensor:
    """Bilinear lookup of ``texture`` at OBJ-convention UVs, the convention of :mod:`poserefine.io.mesh`'s textures.

    Texel ``(i, j)`` has its centre at ``u = (j + 0.5) / Wt``, ``v = 1 - (i + 0.5) / Ht`` (v up). UVs outside
    ``[0, 1]`` wrap (repeat); inside, the border is clamped, so that ``u = 1`` at a seam does not wrap to ``u = 0``.

    Args:
        texture: ``(1, C, Ht, Wt)`` float.
        uv: ``(N, 2)``.

    Returns:
        ``(N, C)`` in the dtype of ``uv`` (the texture is cast when they differ).
    """
    if texture.ndim != 4 or texture.shape[0] != 1:
        raise ValueError(f"texture must have shape (1, C, Ht, Wt), got {tuple(texture.shape)}")
    if uv.ndim != 2 or uv.shape[1] != 2:
        raise ValueError(f"uv must have shape (N, 2), got {tuple(uv.shape)}")
    uv = torch.where((uv < 0) | (uv > 1), torch.remainder(uv, 1.0), uv)
    # grid_sample with align_corners=False maps -1 / +1 to the outer texel edges, i.e. index = u * Wt - 0.5
    grid = torch.stack([2.0 * uv[:, 0] - 1.0, 1.0 - 2.0 * uv[:, 1]], -1)[None, None]
    tex = texture if texture.dtype == uv.dtype else texture.to(uv.dtype)
    out = F.grid_sample(tex, grid, mode="bilinear", padding_mode="border", align_corners=False)
    return out[0, :, 0].T
