"""ResNet 18/34/50 backbones written by hand (torchvision is not a dependency).

Module and parameter names follow torchvision's ``resnet*`` exactly (``conv1``, ``bn1``, ``layer1.0.conv1``,
``layer1.0.downsample.0``...), so ImageNet checkpoints (``resnet50-0676ba61.pth`` and friends) load as they are.
``base_width`` shrinks every stage for tiny test configurations (the weights then cannot be pretrained).
"""

from __future__ import annotations

from pathlib import Path

from torch import Tensor, nn

from ..io.weights import load_weights

__all__ = ["ResNet", "build_resnet", "RESNET_URLS", "load_pretrained"]

RESNET_URLS = {
    18: "https://download.pytorch.org/models/resnet18-f37072fd.pth",
    34: "https://download.pytorch.org/models/resnet34-b627a593.pth",
    50: "https://download.pytorch.org/models/resnet50-0676ba61.pth",
}
_LAYERS = {18: (2, 2, 2, 2), 34: (3, 4, 6, 3), 50: (3, 4, 6, 3)}


class BasicBlock(nn.Module):
    expansion = 1

    def __init__(self, inplanes: int, planes: int, stride: int = 1, downsample: nn.Module | None = None):
        super().__init__()
        self.conv1 = nn.Conv2d(inplanes, planes, 3, stride, 1, bias=False)
        self.bn1 = nn.BatchNorm2d(planes)
        self.conv2 = nn.Conv2d(planes, planes, 3, 1, 1, bias=False)
        self.bn2 = nn.BatchNorm2d(planes)
        self.relu = nn.ReLU(inplace=True)
        self.downsample = downsample

    def forward(self, x: Tensor) -> Tensor:
        idt = x if self.downsample is None else self.downsample(x)
        out = self.relu(self.bn1(self.conv1(x)))
        return self.relu(self.bn2(self.conv2(out)) + idt)


class Bottleneck(nn.Module):
    expansion = 4

    def __init__(self, inplanes: int, planes: int, stride: int = 1, downsample: nn.Module | None = None):
        super().__init__()
        self.conv1 = nn.Conv2d(inplanes, planes, 1, bias=False)
        self.bn1 = nn.BatchNorm2d(planes)
        # torchvision's v1.5: the stride sits on the 3x3 conv
        self.conv2 = nn.Conv2d(planes, planes, 3, stride, 1, bias=False)
        self.bn2 = nn.BatchNorm2d(planes)
        self.conv3 = nn.Conv2d(planes, planes * 4, 1, bias=False)
        self.bn3 = nn.BatchNorm2d(planes * 4)
        self.relu = nn.ReLU(inplace=True)
        self.downsample = downsample

    def forward(self, x: Tensor) -> Tensor:
        idt = x if self.downsample is None else self.downsample(x)
        out = self.relu(self.bn1(self.conv1(x)))
        out = self.relu(self.bn2(self.conv2(out)))
        return self.relu(self.bn3(self.conv3(out)) + idt)


class ResNet(nn.Module):
    """ResNet trunk returning the outputs of ``layer2``, ``layer3``, ``layer4`` (C3, C4, C5 at strides 8, 16, 32).

    Args:
        depth: 18, 34 or 50.
        base_width: channels of the stem and of ``layer1`` (64 in the real networks).
        freeze_stages: stages whose parameters are frozen and whose BatchNorms stay in eval mode: 1 = the stem,
            2 = stem + ``layer1``, 3 = stem + ``layer1`` + ``layer2`` (the paper's "first 3 stages"), 0 = none.
    """

    def __init__(self, depth: int = 50, base_width: int = 64, freeze_stages: int = 3):
        super().__init__()
        if depth not in _LAYERS:
            raise ValueError(f"ResNet depth must be 18, 34 or 50, got {depth}")
        block = Bottleneck if depth == 50 else BasicBlock
        self.depth, self.base_width, self.freeze_stages = depth, base_width, freeze_stages
        self.inplanes = base_width
        self.conv1 = nn.Conv2d(3, base_width, 7, 2, 3, bias=False)
        self.bn1 = nn.BatchNorm2d(base_width)
        self.relu = nn.ReLU(inplace=True)
        self.maxpool = nn.MaxPool2d(3, 2, 1)
        widths = [base_width * m for m in (1, 2, 4, 8)]
        for i, (w, n) in enumerate(zip(widths, _LAYERS[depth])):
            setattr(self, f"layer{i + 1}", self._make_layer(block, w, n, 1 if i == 0 else 2))
        self.out_channels = tuple(w * block.expansion for w in widths[1:])
        self._init_weights()
        self._freeze()

    def _make_layer(self, block, planes: int, blocks: int, stride: int) -> nn.Sequential:
        down = None
        if stride != 1 or self.inplanes != planes * block.expansion:
            down = nn.Sequential(
                nn.Conv2d(self.inplanes, planes * block.expansion, 1, stride, bias=False),
                nn.BatchNorm2d(planes * block.expansion),
            )
        layers = [block(self.inplanes, planes, stride, down)]
        self.inplanes = planes * block.expansion
        layers += [block(self.inplanes, planes) for _ in range(1, blocks)]
        return nn.Sequential(*layers)

    def _init_weights(self) -> None:
        for m in self.modules():
            if isinstance(m, nn.Conv2d):
                nn.init.kaiming_normal_(m.weight, mode="fan_out", nonlinearity="relu")
            elif isinstance(m, nn.BatchNorm2d):
                nn.init.ones_(m.weight)
                nn.init.zeros_(m.bias)

    def frozen_modules(self) -> list[nn.Module]:
        mods: list[nn.Module] = [self.conv1, self.bn1] if self.freeze_stages >= 1 else []
        return mods + [getattr(self, f"layer{i}") for i in range(1, min(self.freeze_stages, 5))]

    def _freeze(self) -> None:
        for m in self.frozen_modules():
            for p in m.parameters():
                p.requires_grad_(False)

    def train(self, mode: bool = True) -> "ResNet":
        super().train(mode)
        # frozen stages keep their (ImageNet) statistics: small synthetic batches must not overwrite them
        for m in self.frozen_modules():
            m.eval()
        return self

    def forward(self, x: Tensor) -> list[Tensor]:
        """``x`` ``(B, 3, H, W)`` ImageNet-normalised RGB -> ``[C3, C4, C5]`` at strides 8, 16, 32."""
        x = self.maxpool(self.relu(self.bn1(self.conv1(x))))
        c2 = self.layer1(x)
        c3 = self.layer2(c2)
        c4 = self.layer3(c3)
        return [c3, c4, self.layer4(c4)]


def load_pretrained(net: ResNet, weights: str | Path | None = None, allow_download: bool = True) -> bool:
    """Load ImageNet weights into ``net``; True on success, else False with one
    :class:`~poserefine.io.weights.WeightsMissingWarning`.

    Args:
        weights: a torchvision ResNet state-dict file. Defaults to ``$POSEREFINE_RESNET_WEIGHTS`` if set, else torch
            hub's cache / download of :data:`RESNET_URLS` for the depth.
        allow_download: try the URL when no local file is given.
    """

    def use(state) -> bool:
        state = state.get("state_dict", state) if isinstance(state, dict) else state
        state = {k.removeprefix("module.").removeprefix("backbone."): v for k, v in state.items() if not k.startswith("fc.")}
        missing, unexpected = net.load_state_dict(state, strict=False)
        if missing:
            raise KeyError(f"weights lack {missing[:4]}{'...' if len(missing) > 4 else ''}")
        return True

    # a shrunk test network has no pretrained weights: say so without downloading any
    unavailable = None if net.base_width == 64 else f"base_width {net.base_width} != 64 has no pretrained weights"
    return bool(load_weights(use, RESNET_URLS[net.depth], weights, "POSEREFINE_RESNET_WEIGHTS", allow_download,
                             what=f"ResNet-{net.depth}", consequence=f"ResNet-{net.depth} backbone randomly initialised",
                             parameter="backbone_weights", unavailable=unavailable))


def build_resnet(depth: int = 50, base_width: int = 64, freeze_stages: int = 3, pretrained: bool | str | Path = True,
                 allow_download: bool = True) -> tuple[ResNet, bool]:
    """A ResNet trunk and whether ImageNet weights were loaded (``pretrained`` may be a file path)."""
    net = ResNet(depth, base_width, freeze_stages)
    loaded = False
    if pretrained:
        loaded = load_pretrained(net, None if pretrained is True else pretrained, allow_download)
    return net, loaded
