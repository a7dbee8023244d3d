"""Pose error metrics exactly as bop_toolkit's ``pose_error.py`` defines them, and recall thresholds.

All poses are model-to-camera (``X_cam = R X + t``), all lengths in metres, model points in the model frame.

* ADD: mean distance between corresponding model points under the two poses.
* ADD-S (bop_toolkit's ``adi``): for every point under the ground-truth pose, the distance to the nearest point under
  the estimated pose (KD-tree), averaged.
* rotation error: ``arccos((trace(R_e R_g^T) - 1) / 2)`` in degrees, the cosine clipped to [-1, 1].
* translation error: ``||t_e - t_g||``.
* ADD(-S) recall: the error is **strictly** below ``k * diameter`` (k = 0.1 by default).
* 5 deg 5 cm: rotation error < 5 deg and translation error < 5 cm.
"""

from __future__ import annotations

import math

import numpy as np
from scipy.spatial import cKDTree

__all__ = [
    "transform",
    "add_error",
    "adds_error",
    "add_or_adds_error",
    "rotation_error_deg",
    "translation_error",
    "is_correct_add",
    "is_correct_5deg5cm",
]


def transform(R: np.ndarray, t: np.ndarray, points: np.ndarray) -> np.ndarray:
    """``(N, 3)`` model points to the camera frame: ``points @ R.T + t``."""
    return points @ np.asarray(R, np.float64).T + np.asarray(t, np.float64).reshape(1, 3)


def add_error(R_e: np.ndarray, t_e: np.ndarray, R_g: np.ndarray, t_g: np.ndarray, points: np.ndarray) -> float:
    """ADD: mean ``||(R_e x + t_e) - (R_g x + t_g)||`` over model points ``x`` (metres)."""
    pts = np.asarray(points, np.float64)
    return float(np.linalg.norm(transform(R_e, t_e, pts) - transform(R_g, t_g, pts), axis=1).mean())


def adds_error(R_e: np.ndarray, t_e: np.ndarray, R_g: np.ndarray, t_g: np.ndarray, points: np.ndarray) -> float:
    """ADD-S: mean over ground-truth-posed points of the distance to the nearest estimate-posed point (metres)."""
    pts = np.asarray(points, np.float64)
    dist, _ = cKDTree(transform(R_e, t_e, pts)).query(transform(R_g, t_g, pts), k=1)
    return float(dist.mean())


def add_or_adds_error(
    R_e: np.ndarray, t_e: np.ndarray, R_g: np.ndarray, t_g: np.ndarray, points: np.ndarray, symmetric: bool
) -> float:
    """ADD-S for symmetric objects, ADD otherwise (the ADD(-S) protocol)."""
    fn = adds_error if symmetric else add_error
    return fn(R_e, t_e, R_g, t_g, points)


def rotation_error_deg(R_e: np.ndarray, R_g: np.ndarray) -> float:
    """Angle of ``R_e R_g^T`` in degrees, ``arccos((trace - 1) / 2)`` with the cosine clipped to [-1, 1]."""
    cos = 0.5 * (np.trace(np.asarray(R_e, np.float64) @ np.asarray(R_g, np.float64).T) - 1.0)
    return math.degrees(math.acos(min(1.0, max(-1.0, float(cos)))))


def translation_error(t_e: np.ndarray, t_g: np.ndarray) -> float:
    """``||t_e - t_g||`` in the units of the inputs (metres inside poserefine)."""
    return float(np.linalg.norm(np.asarray(t_e, np.float64).reshape(3) - np.asarray(t_g, np.float64).reshape(3)))


def is_correct_add(error: float, diameter: float, k: float = 0.1) -> bool:
    """ADD(-S) correctness: ``error < k * diameter`` (strict, as in bop_toolkit)."""
    return bool(error < k * diameter)


def is_correct_5deg5cm(rot_err_deg: float, trans_err_m: float) -> bool:
    """Rotation error below 5 degrees and translation error below 5 cm (both strict)."""
    return bool(rot_err_deg < 5.0 and trans_err_m < 0.05)
