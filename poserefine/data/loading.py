"""Training data plumbing: batching, and opening the synthetic/BOP pose dataset of ``poserefine.synth``."""

from __future__ import annotations

from pathlib import Path
from typing import Sequence

from .augment import PhotometricAugment
from .datasets import PoseDataset, collate_pose_batch  # the one batching of pose items (re-exported here)

__all__ = ["collate_pose_batch", "open_pose_dataset"]

def open_pose_dataset(root: str | Path, split: str, obj_ids: Sequence[int] | None, size: tuple[int, int] | None,
                      augment: bool = False, scene_ids: Sequence[int] | None = None, seed: int = 0):
    """``poserefine.data.datasets.PoseDataset`` on a BOP folder (synthetic ``train_synth``, ``train_pbr``, or a real
    split with ground truth), with ``poserefine.data.augment.PhotometricAugment`` when ``augment``."""
    aug = PhotometricAugment(seed=seed) if augment else None
    return PoseDataset(root, split=split, obj_ids=obj_ids, size=size, augment=aug, scene_ids=scene_ids, seed=seed)
