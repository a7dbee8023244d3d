"""The pose type and seeded pose perturbations.

A pose is **model-to-camera**: ``X_cam = R @ X_model + t``, ``t`` in metres, OpenCV camera (x right, y down,
z forward).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from ..errors import InputError
from .rotations import rotvec_to_matrix

__all__ = ["Pose", "perturb_pose", "random_rotation_of_angle"]


@dataclass(frozen=True)
class Pose:
    """A model-to-camera pose: ``X_cam = R @ X_model + t``; ``t`` in metres, OpenCV camera."""

    R: np.ndarray
    t: np.ndarray

    def __post_init__(self) -> None:
        object.__setattr__(self, "R", np.asarray(self.R, dtype=np.float64).reshape(3, 3))
        object.__setattr__(self, "t", np.asarray(self.t, dtype=np.float64).reshape(3))

    def check(self, source: str | Path | None = None, in_front: bool = True) -> "Pose":
        """Raise :class:`InputError` for a NaN or infinite pose, an R that is not a rotation (not orthonormal, or a
        reflection with det -1) or, with ``in_front``, an object behind the camera. Every command checks its poses
        here (``eval`` without ``in_front``: an estimate behind the camera is a wrong estimate, not bad input)."""
        if not (np.isfinite(self.R).all() and np.isfinite(self.t).all()):
            raise InputError(source, "pose contains NaN or infinite values")
        if abs(np.linalg.det(self.R) - 1.0) > 1e-3 or np.abs(self.R @ self.R.T - np.eye(3)).max() > 1e-3:
            raise InputError(source, "R is not a rotation matrix (det != 1 or not orthonormal)")
        if in_front and self.t[2] <= 0:
            raise InputError(source, f"object is behind the camera (t_z = {self.t[2]:.4f} m)")
        return self

    def matrix(self) -> np.ndarray:
        """``(4, 4)`` homogeneous model-to-camera transform (metres)."""
        T = np.eye(4)
        T[:3, :3], T[:3, 3] = self.R, self.t
        return T


def random_rotation_of_angle(angle_deg: float, rng: np.random.Generator) -> np.ndarray:
    """A rotation by exactly ``angle_deg`` about a uniformly random axis, ``(3, 3)``."""
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    return rotvec_to_matrix(torch.from_numpy(axis * np.radians(angle_deg))).numpy()  # Rodrigues, float64


def perturb_pose(
    pose: Pose,
    rng: np.random.Generator,
    rot_deg: tuple[float, float] = (10.0, 20.0),
    trans_m: tuple[float, float] = (0.01, 0.03),
    z_weight: float = 2.0,
) -> Pose:
    """A perturbed copy of ``pose``: rotation error uniform in ``rot_deg``, translation error uniform in ``trans_m``.

    The rotation is applied about the object centre (``R' = dR @ R``, ``t`` unchanged by it), so the rotation error
    of the result is exactly the sampled angle. The translation direction is random with its z component weighted
    by ``z_weight`` (initial poses from a monocular network err most along the viewing ray).
    """
    angle = rng.uniform(*rot_deg)
    dR = random_rotation_of_angle(angle, rng)
    direction = rng.normal(size=3) * np.array([1.0, 1.0, z_weight])
    direction /= np.linalg.norm(direction)
    dt = direction * rng.uniform(*trans_m)
    return Pose(dR @ pose.R, pose.t + dt)
