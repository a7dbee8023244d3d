"""Synthetic training data: rendering BOP-format training images (:mod:`.generate`), photometric augmentation
(:mod:`.augment`) and the training datasets over BOP folders (:mod:`.dataset`).

Poses are model-to-camera in the OpenCV camera (x right, y down, z forward); metres inside, millimetres in files.
"""

from ..data.augment import PhotometricAugment
from ..data.datasets import PoseDataset, UnlabeledFrames, collate_pose_batch

__all__ = ["PoseDataset", "UnlabeledFrames", "collate_pose_batch", "PhotometricAugment"]
