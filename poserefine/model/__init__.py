"""The Self6D pose network (stage 1: trained on synthetic RGB): ResNet-FPN, FCOS detection, ROI-Align on the fused
feature map, and rotation / centroid / distance / visible-mask branches. See :mod:`poserefine.model.network`.

Poses are model-to-camera (``X_cam = R X + t``), ``t`` in metres, OpenCV camera (x right, y down, z forward).
"""

from .checkpoint import ObjectSet, load_model, read_checkpoint, save_checkpoint
from .loss import Stage1Loss, Stage1Weights, point_matching_loss
from .network import NetworkConfig, Self6DNet

__all__ = ["NetworkConfig", "Self6DNet", "Stage1Weights", "Stage1Loss", "point_matching_loss", "ObjectSet",
           "save_checkpoint", "read_checkpoint", "load_model"]
