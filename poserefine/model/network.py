"""The Self6D stage-1 network: ResNet + FPN, FCOS detection, ROI-Align on the fused map, pose and mask branches.

Poses are model-to-camera (``X_cam = R X + t``), ``t`` in metres, OpenCV camera (x right, y down, z forward).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from ..losses.perceptual import IMAGENET_MEAN, IMAGENET_STD  # the backbone's ImageNet input statistics
from ..settings import TextForm, setting
from .backbone import RESNET_URLS, build_resnet
from .branches import PoseBranches
from .fcos import FCOS_SIZES, FCOSHead, decode_detections, locations
from .fpn import FPN, FusedFeatures
from .posecoding import decode_pose
from .roi import roi_align, square_rois

__all__ = ["NetworkConfig", "Self6DNet"]

_STRIDES = (8, 16, 32, 64, 128)
MIN_INPUT_SIDE = 32  # the smallest side of an input_size


def _parse_size(text: str) -> tuple[int, int]:
    try:
        w, h = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise ValueError(f"expected WxH like 320x240, got {text!r}") from None
    if w < MIN_INPUT_SIDE or h < MIN_INPUT_SIDE:
        raise ValueError(f"images must be at least {MIN_INPUT_SIDE}x{MIN_INPUT_SIDE}, got {text!r}")
    return w, h


SIZE_FORM = TextForm(_parse_size, lambda size: f"{size[0]}x{size[1]}", "WxH")  # an image size (W, H) as WxH


@dataclass
class NetworkConfig:
    """Everything that defines the architecture (stored in checkpoints).

    Attributes:
        obj_ids: BOP object ids, one class each (class index = position in this list).
        diameters: object diameters in metres, same order (the distance parametrisation needs them).
        backbone: ResNet depth 18, 34 or 50 (50 in the paper).
        base_width: ResNet stem width (64 for the real networks; smaller only for tests).
        freeze_stages: backbone stages frozen (3 in the paper: stem, layer1, layer2).
        pretrained: load ImageNet weights: True (hub URL / ``$POSEREFINE_RESNET_WEIGHTS``), a file path, or False.
        fpn_channels, fused_channels: FPN width (128) and per-level width after fusion (64).
        num_levels: FPN levels, P3..P(2+num_levels) (5 = FCOS's P3-P7).
        head_convs: convs per FCOS tower (4).
        fcos_sizes: FCOS per-level size boundaries in pixels (``num_levels - 1`` values).
        roi_size: ROI-Align output side (also the mask resolution).
        roi_scale: square ROI side / larger box side.
        branch_channels: width of the pose and mask branches.
        input_size: ``(W, H)`` the training images were resized to; inference resizes frames to it (None: as given).
    """

    obj_ids: list[int] = field(default_factory=lambda: [1])
    diameters: list[float] = field(default_factory=lambda: [0.1])
    backbone: int = setting(50, values={f"resnet{depth}": depth for depth in RESNET_URLS}, help="ResNet backbone.")
    base_width: int = 64
    freeze_stages: int = setting(3, help="Backbone stages frozen (3: stem, layer1, layer2).")
    pretrained: bool | str = True
    fpn_channels: int = 128
    fused_channels: int = 64
    num_levels: int = 5
    head_convs: int = 4
    fcos_sizes: tuple[float, ...] = FCOS_SIZES
    center_radius: float = 1.5
    roi_size: int = setting(32, help="ROI-Align output side (mask resolution).")
    roi_scale: float = 1.2
    branch_channels: int = setting(128, help="Width of the pose and mask branches.")
    input_size: tuple[int, int] | None = setting(None, option="image-size", form=SIZE_FORM,
                                                 help="Resize images to WxH (K scaled to match), e.g. 320x240.")

    def __post_init__(self) -> None:
        self.obj_ids = [int(i) for i in self.obj_ids]
        self.diameters = [float(d) for d in self.diameters]
        self.fcos_sizes = tuple(float(s) for s in self.fcos_sizes)[: self.num_levels - 1]
        if len(self.obj_ids) != len(self.diameters) or not self.obj_ids:
            raise ValueError(f"need one diameter per object, got {len(self.obj_ids)} ids and {len(self.diameters)} diameters")
        if len(self.fcos_sizes) != self.num_levels - 1:
            raise ValueError(f"fcos_sizes needs {self.num_levels - 1} values for {self.num_levels} levels")

    def to_dict(self) -> dict:
        d = dataclasses.asdict(self)
        d["fcos_sizes"] = list(self.fcos_sizes)
        d["input_size"] = None if self.input_size is None else list(self.input_size)
        return d

    @classmethod
    def from_dict(cls, d: dict) -> "NetworkConfig":
        names = {f.name for f in dataclasses.fields(cls)}
        return cls(**{k: v for k, v in d.items() if k in names})


class Self6DNet(nn.Module):
    """The stage-1 network.

    ``forward(images, K, rois=None, labels=None)``:

    Args:
        images: ``(B, 3, H, W)`` RGB in [0, 1].
        K: ``(B, 3, 3)`` intrinsics of the images (OpenCV).
        rois: optional per-image list of ``(N_b, 4)`` xyxy boxes in pixels: the pose/mask branches then run on these
            (training, self-supervised fine-tuning); without them they run on the FCOS detections.
        labels: per-image list of ``(N_b,)`` class indices for ``rois`` (required with ``rois``).

    Returns:
        dict with the FCOS outputs (``cls_logits``, ``box_reg``, ``centerness``: per-level lists; ``points``) and per
        ROI (all images concatenated, ``N`` rows): ``batch_idx`` ``(N,)``, ``labels`` ``(N,)``, ``boxes`` ``(N, 4)``
        (the given or detected boxes), ``scores`` ``(N,)`` (detection score, 1 for given ROIs), ``rois`` ``(N, 4)``
        square windows, ``R`` ``(N, 3, 3)`` and ``t`` ``(N, 3)`` metres (differentiable, model-to-camera),
        ``centroid`` ``(N, 2)`` px, ``quat``, ``offset``, ``log_z``, ``mask_logits`` ``(N, S, S)`` on the window.
    """

    def __init__(self, config: NetworkConfig, backbone_weights: str | None = None, allow_download: bool = True):
        super().__init__()
        self.config = cfg = config
        pretrained = backbone_weights or cfg.pretrained
        self.backbone, self.pretrained_loaded = build_resnet(cfg.backbone, cfg.base_width, cfg.freeze_stages, pretrained,
                                                             allow_download)
        self.strides = _STRIDES[: cfg.num_levels]
        self.fpn = FPN(self.backbone.out_channels, cfg.fpn_channels, cfg.num_levels)
        self.head = FCOSHead(cfg.fpn_channels, len(cfg.obj_ids), cfg.head_convs, self.strides)
        self.fuse = FusedFeatures(cfg.fpn_channels, cfg.fused_channels, cfg.num_levels)
        self.branches = PoseBranches(self.fuse.out_channels, len(cfg.obj_ids), cfg.roi_size, cfg.branch_channels)
        self.register_buffer("diameters", torch.tensor(cfg.diameters, dtype=torch.float32), persistent=False)
        self.register_buffer("mean", torch.tensor(IMAGENET_MEAN).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("std", torch.tensor(IMAGENET_STD).view(1, 3, 1, 1), persistent=False)

    @property
    def obj_ids(self) -> list[int]:
        return self.config.obj_ids

    def label_of(self, obj_ids: Tensor) -> Tensor:
        """Class indices of BOP ``obj_ids`` (any shape); -1 for objects the network does not know."""
        table = torch.tensor(self.config.obj_ids, device=obj_ids.device)
        match = obj_ids[..., None] == table
        return torch.where(match.any(-1), match.to(torch.long).argmax(-1), torch.full_like(obj_ids, -1))

    def features(self, images: Tensor) -> tuple[list[Tensor], Tensor]:
        """FPN pyramid and fused map of ``images`` ``(B, 3, H, W)``; the images are zero-padded on the right/bottom to
        a multiple of 32 so that level ``l`` has stride exactly ``2^l`` (boxes and K are unaffected)."""
        H, W = images.shape[-2:]
        ph, pw = (-H) % 32, (-W) % 32
        x = F.pad(images, (0, pw, 0, ph))
        pyramid = self.fpn(self.backbone((x - self.mean) / self.std))
        return pyramid, self.fuse(pyramid, x)

    def forward(self, images: Tensor, K: Tensor, rois: list[Tensor] | None = None, labels: list[Tensor] | None = None,
                score_threshold: float = 0.05, nms_threshold: float = 0.6, max_detections: int = 100) -> dict:
        B, _, H, W = images.shape
        pyramid, fused = self.features(images)
        logits, box_reg, ctr = self.head(pyramid)
        points = locations([p.shape[-2:] for p in pyramid], self.strides, images.device, images.dtype)
        out: dict = {"cls_logits": logits, "box_reg": box_reg, "centerness": ctr, "points": points}
        if rois is None:
            dets = decode_detections(logits, box_reg, ctr, points, (W, H), score_threshold, nms_threshold=nms_threshold,
                                     max_detections=max_detections)
            boxes = [d[0].detach() for d in dets]
            scores = torch.cat([d[1] for d in dets]).detach()
            labels = [d[2] for d in dets]
        else:
            if labels is None or len(labels) != len(rois) or len(rois) != B:
                raise ValueError("rois and labels need one entry per image")
            boxes = [r.to(images.dtype) for r in rois]
            scores = torch.ones(sum(len(r) for r in rois), dtype=images.dtype, device=images.device)
        batch_idx = torch.cat([torch.full((len(b),), i, dtype=torch.long, device=images.device) for i, b in enumerate(boxes)])
        box_all = torch.cat(boxes).reshape(-1, 4)
        lab = torch.cat([torch.as_tensor(l, device=images.device).long() for l in labels]).reshape(-1)
        sq = square_rois(box_all, self.config.roi_scale)
        feats = roi_align(fused, sq, batch_idx, self.config.roi_size, 1.0 / self.strides[0])
        br = self.branches(feats, lab)
        Kn = K[batch_idx].to(images.dtype)
        pose = decode_pose(br["quat"], br["centroid"], br["z"], sq, Kn, self.diameters[lab])
        out.update(
            batch_idx=batch_idx, labels=lab, boxes=box_all, scores=scores, rois=sq, R=pose["R"], t=pose["t"],
            centroid=pose["centroid"], quat=br["quat"], offset=br["centroid"], log_z=br["z"], mask_logits=br["mask"],
        )
        return out
