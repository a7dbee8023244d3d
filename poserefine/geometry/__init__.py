"""Geometry apart from models: rotations, camera projection and crop windows, poses, image windows.

Poses are model-to-camera (``X_cam = R @ X_model + t``, metres); the camera is OpenCV's (x right, y down, z forward).
"""

from .camera import backproject_depth, crop_camera, project_points, square_crop_box, transform_points
from .image import crop_image, dilate_mask, largest_component, mask_bbox
from .pose import Pose, perturb_pose, random_rotation_of_angle
from .rotations import (
    look_at_rotation, matrix_to_quaternion, matrix_to_rotvec, quaternion_to_matrix, rotation_between, rotvec_to_matrix,
)

__all__ = [
    "rotvec_to_matrix", "matrix_to_rotvec", "quaternion_to_matrix", "matrix_to_quaternion", "look_at_rotation",
    "rotation_between",
    "transform_points", "project_points", "backproject_depth", "crop_camera", "square_crop_box",
    "crop_image", "mask_bbox", "dilate_mask", "largest_component",
    "Pose", "perturb_pose", "random_rotation_of_angle",
]
