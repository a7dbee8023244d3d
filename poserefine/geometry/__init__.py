"""Geometry apart from models: rotations, camera projection and crop windows, poses, image windows.

Poses are model-to-camera (``X_cam = R @ X_model + t``, metres); the camera is OpenCV's (x right, y down, z forward).
"""

from ..lazy import lazy_exports

_EXPORTS = {
    # name -> the module of this package that defines it (imported when the name is first read)
    "backproject_depth": "camera",
    "crop_camera": "camera",
    "project_points": "camera",
    "square_crop_box": "camera",
    "transform_points": "camera",
    "crop_image": "image",
    "dilate_mask": "image",
    "largest_component": "image",
    "mask_bbox": "image",
    "Pose": "pose",
    "perturb_pose": "pose",
    "random_rotation_of_angle": "pose",
    "look_at_rotation": "rotations",
    "matrix_to_quaternion": "rotations",
    "matrix_to_rotvec": "rotations",
    "quaternion_to_matrix": "rotations",
    "rotation_between": "rotations",
    "rotvec_to_matrix": "rotations",
}

__all__ = [
    "rotvec_to_matrix", "matrix_to_rotvec", "quaternion_to_matrix", "matrix_to_quaternion", "look_at_rotation",
    "rotation_between",
    "transform_points", "project_points", "backproject_depth", "crop_camera", "square_crop_box",
    "crop_image", "mask_bbox", "dilate_mask", "largest_component",
    "Pose", "perturb_pose", "random_rotation_of_angle",
]

__getattr__, __dir__ = lazy_exports(__name__, _EXPORTS)
