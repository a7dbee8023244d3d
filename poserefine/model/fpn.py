"""Feature pyramid (Lin et al. 2017) on C3-C5 with FCOS's extra P6, P7, and the Self6D feature fusion."""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor, nn

__all__ = ["FPN", "FusedFeatures", "coordinate_channels"]


class FPN(nn.Module):
    """P3..P(2+num_levels) with ``channels`` channels each (strides 8, 16, 32, 64, 128).

    Args:
        in_channels: channels of C3, C4, C5.
        channels: FPN width (128 in Self6D's supplement: "reduce the dimension of each layer from 128 to 64").
        num_levels: 3 (P3-P5) to 5 (P3-P7, as FCOS).
    """

    def __init__(self, in_channels: tuple[int, int, int], channels: int = 128, num_levels: int = 5):
        super().__init__()
        if not 3 <= num_levels <= 5:
            raise ValueError(f"num_levels must be 3, 4 or 5, got {num_levels}")
        self.num_levels = num_levels
        self.lateral = nn.ModuleList(nn.Conv2d(c, channels, 1) for c in in_channels)
        self.output = nn.ModuleList(nn.Conv2d(channels, channels, 3, padding=1) for _ in in_channels)
        # FCOS builds P6 from P5 (not C5) and P7 from relu(P6)
        self.extra = nn.ModuleList(nn.Conv2d(channels, channels, 3, 2, 1) for _ in range(num_levels - 3))
        for m in self.modules():
            if isinstance(m, nn.Conv2d):
                nn.init.kaiming_uniform_(m.weight, a=1)
                nn.init.zeros_(m.bias)

    def forward(self, feats: list[Tensor]) -> list[Tensor]:
        """``[C3, C4, C5]`` -> ``[P3, ..., P(2+num_levels)]``, each ``(B, channels, H_l, W_l)``."""
        lat = [lateral(f) for lateral, f in zip(self.lateral, feats)]
        for i in range(len(lat) - 2, -1, -1):
            lat[i] = lat[i] + F.interpolate(lat[i + 1], size=lat[i].shape[-2:], mode="nearest")
        outs = [conv(x) for conv, x in zip(self.output, lat)]
        x = outs[-1]
        for j, conv in enumerate(self.extra):
            x = conv(x if j == 0 else F.relu(x))
            outs.append(x)
        return outs


def coordinate_channels(b: int, h: int, w: int, dtype=torch.float32, device=None) -> Tensor:
    """``(b, 2, h, w)`` CoordConv channels (Liu et al. 2018): x then y of the cell centres, in [-1, 1] over the image."""
    ys = (torch.arange(h, dtype=dtype, device=device) + 0.5) / h * 2 - 1
    xs = (torch.arange(w, dtype=dtype, device=device) + 0.5) / w * 2 - 1
    return torch.stack(torch.meshgrid(xs, ys, indexing="xy"), 0)[None].expand(b, 2, h, w)


class FusedFeatures(nn.Module):
    """Self6D's fused map: each FPN level reduced (3x3 conv) to ``reduced`` channels, bilinearly resized to the largest
    level (P3, stride 8), concatenated, then concatenated with the input RGB (area-resized) and 2D coordinates.

    Output channels: ``num_levels * reduced + 3 + 2``.
    """

    def __init__(self, channels: int = 128, reduced: int = 64, num_levels: int = 5):
        super().__init__()
        self.reduce = nn.ModuleList(nn.Conv2d(channels, reduced, 3, padding=1) for _ in range(num_levels))
        self.out_channels = num_levels * reduced + 5

    def forward(self, pyramid: list[Tensor], rgb: Tensor) -> Tensor:
        """``pyramid`` from :class:`FPN`, ``rgb`` ``(B, 3, H, W)`` in [0, 1] -> ``(B, C, H/8, W/8)``."""
        size = pyramid[0].shape[-2:]
        parts = [
            F.interpolate(conv(p), size=size, mode="bilinear", align_corners=False) if i else conv(p)
            for i, (conv, p) in enumerate(zip(self.reduce, pyramid))
        ]
        parts.append(F.interpolate(rgb, size=size, mode="area"))
        parts.append(coordinate_channels(rgb.shape[0], size[0], size[1], rgb.dtype, rgb.device))
        return torch.cat(parts, 1)
