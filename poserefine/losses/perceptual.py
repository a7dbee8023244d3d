"""L_perceptual: distance of unit-normalised AlexNet features at its five ReLU layers (Zhang et al. 2018, LPIPS-style).

``L = sum_l mean_j || phi_l(I^S * M^P)_j / |.| - phi_l(I^R)_j / |.| ||_2^2``, features normalised over channels.
The network is the ImageNet AlexNet (torchvision's layout, re-declared here so torchvision is not needed). Weights come
from a local file or, when online, torchvision's download URL through ``torch.hub``; when neither works the term is
switched off with one warning: random features would give a meaningless loss.

``size``: both images are area-averaged to at most ``size`` pixels a side before AlexNet (None: as they come). The
comparison window is the object's box, so at 64 px (the patch size LPIPS was fitted on) the features still span the
object, and a pose costs about a tenth of the network's time at 256 px (docs/results.md). MS-SSIM and L_ab compare the full-resolution detail.
"""

from __future__ import annotations

from pathlib import Path

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from ..io.weights import load_weights

__all__ = ["AlexNetFeatures", "load_alexnet", "perceptual_input", "perceptual_loss", "sensor_features",
           "PerceptualLoss", "ALEXNET_URL"]

ALEXNET_URL = "https://download.pytorch.org/models/alexnet-owt-7be5be79.pth"
IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)


class AlexNetFeatures(nn.Module):
    """AlexNet's convolutional trunk returning the five ReLU outputs (relu1 ... relu5).

    Input ``(B, 3, H, W)`` RGB in [0, 1]; ImageNet normalisation is applied inside.
    """

    def __init__(self) -> None:
        super().__init__()
        # indices match torchvision's alexnet.features so its state dict loads as is
        self.features = nn.Sequential(
            nn.Conv2d(3, 64, 11, 4, 2), nn.ReLU(inplace=False), nn.MaxPool2d(3, 2),
            nn.Conv2d(64, 192, 5, padding=2), nn.ReLU(inplace=False), nn.MaxPool2d(3, 2),
            nn.Conv2d(192, 384, 3, padding=1), nn.ReLU(inplace=False),
            nn.Conv2d(384, 256, 3, padding=1), nn.ReLU(inplace=False),
            nn.Conv2d(256, 256, 3, padding=1), nn.ReLU(inplace=False),
        )
        self.register_buffer("mean", torch.tensor(IMAGENET_MEAN).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("std", torch.tensor(IMAGENET_STD).view(1, 3, 1, 1), persistent=False)
        self.taps = (1, 4, 7, 9, 11)
        # NHWC: on one CPU thread PyTorch then takes oneDNN's convolutions where NCHW takes its slow im2col path at
        # small batches (docs/results.md)
        self.to(memory_format=torch.channels_last)

    def forward(self, x: Tensor) -> list[Tensor]:
        x = ((x - self.mean) / self.std).contiguous(memory_format=torch.channels_last)
        out = []
        for i, layer in enumerate(self.features):
            x = layer(x)
            if i in self.taps:
                out.append(x)
        return out


def load_alexnet(weights: str | Path | None = None, allow_download: bool = True) -> AlexNetFeatures | None:
    """The ImageNet AlexNet trunk, frozen, or None (with one :class:`~poserefine.io.weights.WeightsMissingWarning`)
    when no weights load.

    Args:
        weights: a state-dict file (torchvision's ``alexnet-owt-*.pth`` or one with ``features.*`` keys). Defaults to
            ``$POSEREFINE_ALEXNET`` if set, else torch hub's cache / download of :data:`ALEXNET_URL`.
        allow_download: try the URL when no local file is given.
    """
    # without weights the term must be off, never computed on random features
    return load_weights(_frozen_alexnet, ALEXNET_URL, weights, "POSEREFINE_ALEXNET", allow_download, what="AlexNet",
                        consequence="perceptual loss disabled", parameter="alexnet_weights")


def _frozen_alexnet(state: dict) -> AlexNetFeatures:
    """An :class:`AlexNetFeatures` in eval mode without gradients, from a state dict with ``features.*`` keys."""
    model = AlexNetFeatures()
    feats = {k: v for k, v in state.items() if k.startswith("features.")}
    missing, _ = model.load_state_dict(feats, strict=False)
    if missing:
        raise KeyError(f"weights lack {missing}")
    model.eval()
    for p in model.parameters():
        p.requires_grad_(False)
    return model


def _unit(f: Tensor, eps: float = 1e-10) -> Tensor:
    return f / (f.pow(2).sum(1, keepdim=True) + eps).sqrt()


def perceptual_input(images: Tensor, size: int | None) -> Tensor:
    """``(B, C, H, W)`` area-averaged so that its longer side is at most ``size`` pixels (aspect kept; as it is when
    already that small or ``size`` is None)."""
    H, W = images.shape[-2:]
    if size is None or max(H, W) <= size:
        return images
    scale = size / max(H, W)
    h, w = max(1, round(H * scale)), max(1, round(W * scale))
    if H % h == 0 and W % w == 0:  # whole blocks (256 to 64 px): the same means, and a much faster backward
        return F.avg_pool2d(images, (H // h, W // w))
    return F.interpolate(images, size=(h, w), mode="area")


def sensor_features(net: AlexNetFeatures, sensor_rgb: Tensor, target_mask: Tensor,
                    size: int | None = None) -> list[Tensor]:
    """Unit-normalised features of ``I^S * M^P`` (at :func:`perceptual_input` ``size``), for a sensor image fixed
    over many calls."""
    with torch.no_grad():
        masked = sensor_rgb * target_mask.to(sensor_rgb.dtype)[:, None]
        return [_unit(f) for f in net(perceptual_input(masked, size))]


def perceptual_loss(
    net: AlexNetFeatures, sensor_rgb: Tensor, rendered_rgb: Tensor, target_mask: Tensor,
    sensor_feats: list[Tensor] | None = None, size: int | None = None,
) -> Tensor:
    """``(B,)`` perceptual distance between ``I^S * M^P`` and ``I^R`` (both ``(B, 3, H, W)`` in [0, 1]), both
    compared at :func:`perceptual_input` ``size`` (None: as they are).

    ``sensor_feats`` = :func:`sensor_features` (of the same ``size``) may be given when the sensor side is fixed.
    """
    rendered = perceptual_input(rendered_rgb, size)
    if sensor_feats is None:
        masked = perceptual_input(sensor_rgb * target_mask.to(sensor_rgb.dtype)[:, None], size)
        feats = net(torch.cat([masked, rendered], 0))
        pairs = [_unit(f).chunk(2, 0) for f in feats]
    else:
        pairs = list(zip(sensor_feats, (_unit(f) for f in net(rendered))))
    total = 0.0
    for a, b in pairs:
        total = total + (a - b).pow(2).sum(1).mean((1, 2))
    return total


class PerceptualLoss(nn.Module):
    """Module form; ``available`` is False (and the loss 0) when no weights could be loaded."""

    def __init__(self, weights: str | Path | None = None, allow_download: bool = True):
        super().__init__()
        self.net = load_alexnet(weights, allow_download)

    @property
    def available(self) -> bool:
        return self.net is not None

    def forward(self, sensor_rgb: Tensor, rendered_rgb: Tensor, target_mask: Tensor,
                sensor_feats: list[Tensor] | None = None, size: int | None = None) -> Tensor:
        if self.net is None:
            return sensor_rgb.new_zeros(sensor_rgb.shape[0])
        return perceptual_loss(self.net, sensor_rgb, rendered_rgb, target_mask, sensor_feats, size)
