"""Training data plumbing: batching, and opening the synthetic/BOP pose dataset of ``poserefine.synth``."""

from __future__ import annotations

from pathlib import Path
from typing import Sequence

import torch

from ..errors import InputError

__all__ = ["collate_pose_batch", "open_pose_dataset", "PER_INSTANCE"]

PER_INSTANCE = ("obj_ids", "boxes", "masks", "R", "t")


def collate_pose_batch(items: list[dict]) -> dict:
    """Stack ``image`` ``(B, 3, H, W)``, ``K`` ``(B, 3, 3)``, ``depth`` ``(B, H, W)``; per-instance fields stay lists
    (same contract as ``poserefine.synth.dataset.collate_pose_batch``)."""
    out: dict = {k: torch.stack([it[k] for it in items]) for k in ("image", "K", "depth")}
    for k in PER_INSTANCE:
        out[k] = [it[k] for it in items]
    out["scene_id"] = [int(it["scene_id"]) for it in items]
    out["im_id"] = [int(it["im_id"]) for it in items]
    return out


def open_pose_dataset(root: str | Path, split: str, obj_ids: Sequence[int] | None, size: tuple[int, int] | None,
                      augment: bool = False, scene_ids: Sequence[int] | None = None, seed: int = 0):
    """``poserefine.synth.dataset.PoseDataset`` on a BOP folder (synthetic ``train_synth``, ``train_pbr``, or a real
    split with ground truth), with ``poserefine.synth.augment.PhotometricAugment`` when ``augment``."""
    try:
        from ..synth.augment import PhotometricAugment
        from ..synth.dataset import PoseDataset
    except ImportError as exc:
        raise InputError(root, f"cannot read pose training data: poserefine.synth is not available ({exc})") from exc
    aug = PhotometricAugment(seed=seed) if augment else None
    return PoseDataset(root, split=split, obj_ids=obj_ids, size=size, augment=aug, scene_ids=scene_ids, seed=seed)
