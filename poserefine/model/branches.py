"""Self6D's light-weight ROI branches: rotation, 2D centroid, distance and visible mask.

Each is a stack of conv3x3 + GroupNorm + LeakyReLU(0.1) layers (4, or 2 for the centroid), ended by a fully connected
layer on the flattened last map (rotation, centroid, distance) or a 3x3 conv (mask), as the supplement says. Outputs
are class-specific (one set per object, selected by the ROI's label), as ROI-10D's.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor, nn

__all__ = ["ConvStack", "PoseBranches"]


class ConvStack(nn.Sequential):
    """``n`` x (conv3x3, GroupNorm, LeakyReLU(0.1))."""

    def __init__(self, in_channels: int, channels: int, n: int):
        groups = math.gcd(32, channels)
        mods: list[nn.Module] = []
        for i in range(n):
            mods += [nn.Conv2d(in_channels if i == 0 else channels, channels, 3, padding=1, bias=False),
                     nn.GroupNorm(groups, channels), nn.LeakyReLU(0.1, inplace=True)]
        super().__init__(*mods)


class PoseBranches(nn.Module):
    """The four branches on ROI features ``(N, C, S, S)``.

    Returns a dict with ``quat`` ``(N, 4)`` (allocentric, scalar first, not normalised), ``centroid`` ``(N, 2)``
    (offset of the projected centroid from the ROI centre in ROI sides), ``z`` ``(N,)`` (log distance factor, see
    :mod:`poserefine.model.posecoding`) and ``mask`` ``(N, S, S)`` logits, all for the ROI's own class.
    """

    def __init__(self, in_channels: int, num_classes: int, roi_size: int, channels: int = 128):
        super().__init__()
        self.num_classes = num_classes
        flat = channels * roi_size * roi_size
        self.rot = ConvStack(in_channels, channels, 4)
        self.rot_fc = nn.Linear(flat, 4 * num_classes)
        self.ctr = ConvStack(in_channels, channels, 2)
        self.ctr_fc = nn.Linear(flat, 2 * num_classes)
        self.z = ConvStack(in_channels, channels, 4)
        self.z_fc = nn.Linear(flat, num_classes)
        self.mask = ConvStack(in_channels, channels, 4)
        self.mask_out = nn.Conv2d(channels, num_classes, 3, padding=1)
        # zero weights: every ROI starts at the prior pose below (with random weights on ~10^4-10^5 flattened
        # features the outputs start, and under Adam keep, jumping around it: measured pose loss 0.1 -> 0.6 m)
        for fc in (self.rot_fc, self.ctr_fc, self.z_fc):
            nn.init.zeros_(fc.weight)
            nn.init.zeros_(fc.bias)
        # start at the identity allocentric rotation, the ROI centre and the diameter-filling distance
        with torch.no_grad():
            self.rot_fc.bias.view(num_classes, 4)[:, 0] = 1.0

    def forward(self, feats: Tensor, labels: Tensor) -> dict[str, Tensor]:
        N = len(feats)
        idx = torch.arange(N, device=feats.device)
        quat = self.rot_fc(self.rot(feats).flatten(1)).view(N, self.num_classes, 4)[idx, labels]
        ctr = self.ctr_fc(self.ctr(feats).flatten(1)).view(N, self.num_classes, 2)[idx, labels]
        z = self.z_fc(self.z(feats).flatten(1))[idx, labels]
        mask = self.mask_out(self.mask(feats))[idx, labels]
        return {"quat": quat, "centroid": ctr, "z": z, "mask": mask}
