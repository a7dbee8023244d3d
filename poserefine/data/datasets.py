"""Training datasets over BOP folders: labelled images (:class:`PoseDataset`) and unlabelled frames
(:class:`UnlabeledFrames`, for self-supervised fine-tuning).

Any BOP split with ``scene_camera.json`` (and, for :class:`PoseDataset`, ``scene_gt.json``, ``scene_gt_info.json`` and
``mask_visib/``) is read: ``poserefine synth`` output (``train_synth``), BOP ``train_pbr`` (JPEG rgb) or a real split
with ground truth. Poses are model-to-camera in the OpenCV camera (x right, y down, z forward), translations in metres
(the files hold millimetres); depth in metres, 0 = no measurement.
"""

from __future__ import annotations

from pathlib import Path
from typing import Callable, Mapping, Sequence

import numpy as np
import torch

from ..io.bop import BopDataset, FrameRef, GtInstance
from ..geometry.image import crop_image, mask_bbox
from ..io.frame import load_mask

__all__ = ["PoseDataset", "UnlabeledFrames", "collate_pose_batch", "Augment"]

Augment = Callable[[np.ndarray, np.random.Generator], np.ndarray]
"""``augment(image (H, W, 3) float32 RGB in [0, 1], rng) -> image`` of the same shape (see :mod:`.augment`)."""


def _parse_size(size) -> tuple[int, int] | None:
    if size is None:
        return None
    if isinstance(size, int):
        return size, size
    w, h = (int(v) for v in size)
    if w <= 0 or h <= 0:
        raise ValueError(f"size must be positive (W, H), got {size}")
    return w, h


class _Frames:
    """Shared frame loading: image, depth and K, resized to ``size`` when given."""

    def __init__(self, root: str | Path, split: str, scene_ids: Sequence[int] | None, size):
        self.bop = BopDataset(root, split=split)
        self.size = _parse_size(size)
        self.scene_ids = list(scene_ids) if scene_ids is not None else self.bop.scene_ids()

    def _resize_K(self, K: np.ndarray, w0: int, h0: int) -> np.ndarray:
        # pixel-corner convention: the image point x maps to x * W / W0 (geometry.crop_camera of the whole image)
        w, h = self.size
        return np.diag([w / w0, h / h0, 1.0]) @ K

    def _load(self, ref: FrameRef) -> tuple[np.ndarray, np.ndarray, np.ndarray, tuple[int, int]]:
        """``(image (H, W, 3) float32, depth (H, W) float32 m, K (3, 3) float64, (W0, H0))`` at the output size."""
        frame = self.bop.load_frame(ref.scene_id, ref.im_id, allow_empty_depth=True)
        K, rgb = frame.K, frame.rgb.astype(np.float32) / 255.0
        h0, w0 = rgb.shape[:2]
        depth = frame.depth if frame.depth is not None else np.zeros((h0, w0), np.float32)
        if self.size is not None and self.size != (w0, h0):
            box = (0.0, 0.0, float(w0), float(h0))
            rgb = np.clip(crop_image(rgb, box, self.size), 0.0, 1.0)
            depth = crop_image(depth, box, self.size, nearest=True)  # never blend depth across object edges
            K = self._resize_K(K, w0, h0)
        return rgb, depth, K, (w0, h0)

    def _resize_mask(self, mask: np.ndarray, w0: int, h0: int) -> np.ndarray:
        if self.size is None or self.size == (w0, h0):
            return mask
        return crop_image(mask, (0.0, 0.0, float(w0), float(h0)), self.size, nearest=True)


class PoseDataset(torch.utils.data.Dataset):
    """Labelled images of a BOP split, one item per image with its visible object instances.

    Poses are model-to-camera (OpenCV camera), ``t`` in metres. Instances without a visible mask, with no visible
    pixel, or with ``visib_fract < min_visib_fract`` are dropped; images left with no instance are skipped.

    Args:
        root: BOP dataset root.
        split: split folder (``"train_synth"``, ``"train_pbr"``, ``"test"``...).
        obj_ids: keep only these objects (None: all).
        size: ``(W, H)`` to resize every image to (K is scaled to match), None to keep the file size.
        augment: photometric augmentation ``augment(image (H, W, 3) float32, rng) -> image``, or None. Its rng is
            seeded by ``(seed, epoch, index)`` (see :meth:`set_epoch`), so results do not depend on DataLoader workers.
        scene_ids: scenes to use (None: all).
        min_visib_fract: instances seen less than this (scene_gt_info ``visib_fract``) are dropped.
        seed: base seed of the augmentation.
        labels: the instances of each frame to use instead of the split's ground truth (then scene_gt is never
            read), e.g. pseudo-labels: ``{FrameRef: [GtInstance, ...]}`` with pose and visible-mask file; frames not
            in it are left out.

    Items (``__getitem__``) are dicts: ``image`` float32 ``(3, H, W)`` RGB in [0, 1]; ``K`` float32 ``(3, 3)`` of the
    returned image; ``depth`` float32 ``(H, W)`` metres (zeros without depth); ``obj_ids`` int64 ``(N,)``; ``boxes``
    float32 ``(N, 4)`` xyxy pixels of the visible mask (``x1 = x_max + 1``); ``masks`` bool ``(N, H, W)`` visible
    masks; ``R`` float32 ``(N, 3, 3)``; ``t`` float32 ``(N, 3)`` metres; ``scene_id``, ``im_id`` ints.
    """

    def __init__(
        self,
        root: str | Path,
        split: str = "train_synth",
        obj_ids: Sequence[int] | None = None,
        size: tuple[int, int] | None = None,
        augment: Augment | None = None,
        scene_ids: Sequence[int] | None = None,
        *,
        min_visib_fract: float = 0.05,
        seed: int = 0,
        labels: Mapping[FrameRef, Sequence[GtInstance]] | None = None,
    ):
        self._frames = _Frames(root, split, scene_ids, size)
        self.bop = self._frames.bop
        self.size = self._frames.size
        self.obj_ids = None if obj_ids is None else frozenset(int(i) for i in obj_ids)
        self.augment = augment
        self.min_visib_fract = float(min_visib_fract)
        self.seed = int(seed)
        self.epoch = 0
        self.items: list[tuple[FrameRef, list[GtInstance]]] = []
        for ref in self.bop.frames(self._frames.scene_ids):
            found = self.bop.instances(ref.scene_id, ref.im_id) if labels is None else labels.get(ref, ())
            insts = [i for i in found if self._keep(i)]
            if insts:
                self.items.append((ref, insts))

    def _keep(self, inst: GtInstance) -> bool:
        if self.obj_ids is not None and inst.obj_id not in self.obj_ids:
            return False
        if inst.mask_visib_path is None:
            return False
        if inst.visib_fract is not None and inst.visib_fract < self.min_visib_fract:
            return False
        return inst.bbox_visib is None or inst.bbox_visib[2] > 0  # BOP writes [-1, -1, -1, -1] for unseen objects

    def set_epoch(self, epoch: int) -> None:
        """Change the augmentation draws (call once per epoch)."""
        self.epoch = int(epoch)

    def __len__(self) -> int:
        return len(self.items)

    def __getitem__(self, i: int) -> dict:
        if not 0 <= i < len(self.items):
            raise IndexError(i)
        ref, insts = self.items[i]
        rgb, depth, K, (w0, h0) = self._frames._load(ref)
        if self.augment is not None:
            rng = np.random.default_rng([self.seed, self.epoch, i])
            rgb = np.clip(np.asarray(self.augment(rgb, rng), np.float32), 0.0, 1.0)
        h, w = rgb.shape[:2]
        masks, boxes, obj_ids, Rs, ts = [], [], [], [], []
        for inst in insts:
            m = self._frames._resize_mask(load_mask(inst.mask_visib_path, (h0, w0), allow_empty=True), w0, h0)
            box = mask_bbox(m)
            if box is None:  # e.g. a sliver lost in downsizing
                continue
            x, y, bw, bh = box
            masks.append(m)
            boxes.append((x, y, x + bw, y + bh))
            obj_ids.append(inst.obj_id)
            Rs.append(inst.pose.R)
            ts.append(inst.pose.t)
        n = len(masks)
        return {
            "image": torch.from_numpy(np.ascontiguousarray(rgb.transpose(2, 0, 1))),
            "K": torch.from_numpy(K.astype(np.float32)),
            "depth": torch.from_numpy(np.ascontiguousarray(depth, np.float32)),
            "obj_ids": torch.tensor(obj_ids, dtype=torch.int64),
            "boxes": torch.tensor(np.asarray(boxes, np.float32).reshape(n, 4)),
            "masks": torch.from_numpy(np.asarray(masks, bool).reshape(n, h, w)),
            "R": torch.from_numpy(np.asarray(Rs, np.float32).reshape(n, 3, 3)),
            "t": torch.from_numpy(np.asarray(ts, np.float32).reshape(n, 3)),
            "scene_id": ref.scene_id,
            "im_id": ref.im_id,
        }


class UnlabeledFrames(torch.utils.data.Dataset):
    """Frames of a BOP split without any label: never opens scene_gt, scene_gt_info or mask files.

    Items: ``image`` float32 ``(3, H, W)`` RGB in [0, 1], ``depth`` float32 ``(H, W)`` metres (zeros without depth),
    ``K`` float32 ``(3, 3)`` of the returned image (scaled when ``size=(W, H)`` resizes), ``scene_id``, ``im_id``.
    """

    def __init__(self, root: str | Path, split: str, scene_ids: Sequence[int] | None = None, size=None):
        self._frames = _Frames(root, split, scene_ids, size)
        self.size = self._frames.size
        self.refs = list(self._frames.bop.frames(self._frames.scene_ids))

    def __len__(self) -> int:
        return len(self.refs)

    def __getitem__(self, i: int) -> dict:
        if not 0 <= i < len(self.refs):
            raise IndexError(i)
        ref = self.refs[i]
        rgb, depth, K, _ = self._frames._load(ref)
        return {
            "image": torch.from_numpy(np.ascontiguousarray(rgb.transpose(2, 0, 1))),
            "depth": torch.from_numpy(np.ascontiguousarray(depth, np.float32)),
            "K": torch.from_numpy(K.astype(np.float32)),
            "scene_id": ref.scene_id,
            "im_id": ref.im_id,
        }


_STACKED = ("image", "K", "depth")


def collate_pose_batch(items: list[dict]) -> dict:
    """Batch items of :class:`PoseDataset` (or :class:`UnlabeledFrames`).

    ``image`` ``(B, 3, H, W)``, ``K`` ``(B, 3, 3)`` and ``depth`` ``(B, H, W)`` are stacked (all images must have one
    size: pass ``size=`` to the dataset otherwise); ``scene_id`` and ``im_id`` become int64 ``(B,)`` tensors; the
    per-instance fields (``obj_ids``, ``boxes``, ``masks``, ``R``, ``t``) stay lists of per-image tensors.
    """
    if not items:
        raise ValueError("cannot collate an empty batch")
    out: dict = {}
    for key in items[0]:
        values = [it[key] for it in items]
        if key in _STACKED:
            shapes = {tuple(v.shape) for v in values}
            if len(shapes) > 1:
                raise ValueError(f"cannot stack {key} of different shapes {sorted(shapes)}; give the dataset size=(W, H)")
            out[key] = torch.stack(values)
        elif key in ("scene_id", "im_id"):
            out[key] = torch.tensor(values, dtype=torch.int64)
        else:
            out[key] = values
    return out
