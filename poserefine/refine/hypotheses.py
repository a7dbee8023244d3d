"""Several starting poses derived from one initial pose, to widen the basin of a refinement.

One initial pose reaches the optimum only from within about 30-40 deg and a few centimetres of it. From the start
and the frame this module derives ``K`` starts that cover more (:func:`spread_hypotheses`), in this order:

1. the initial pose as given;
2. the same rotation with the translation re-centred on M^P (:func:`recentred_translation`): the centre moved so
   the rendered silhouette's centroid falls on M^P's, and along the viewing ray to the sensor depth of M^P (without
   depth: scaled so that the silhouette's area matches M^P's);
3. the re-centred pose turned by ``turn_deg`` about the camera's x, y and z axes, both ways (6 starts);
4. the re-centred pose flipped by 180 deg about the object's three principal axes (3 starts): the views of a box
   or a can that look alike.

The refiner then refines them together and keeps the best (:meth:`poserefine.refine.Refiner.refine_multistart`).
Poses are model-to-camera, metres, OpenCV camera (x right, y down, z forward).
"""

from __future__ import annotations

import numpy as np

from ..errors import InputError
from ..geometry.pose import Pose
from ..io.mesh import Mesh
from .config import MAX_HYPOTHESES, TURN_DEG  # the settings check against them

__all__ = ["recentred_translation", "spread_hypotheses", "principal_axes", "axis_rotation", "MAX_HYPOTHESES",
           "TURN_DEG"]



def axis_rotation(axis: np.ndarray, angle_deg: float) -> np.ndarray:
    """``(3, 3)`` rotation by ``angle_deg`` about the unit vector ``axis`` (Rodrigues)."""
    a = np.asarray(axis, np.float64) / np.linalg.norm(axis)
    th = np.deg2rad(angle_deg)
    k = np.array([[0.0, -a[2], a[1]], [a[2], 0.0, -a[0]], [-a[1], a[0], 0.0]])
    return np.eye(3) + np.sin(th) * k + (1.0 - np.cos(th)) * (k @ k)


def principal_axes(mesh: Mesh) -> np.ndarray:
    """``(3, 3)`` rows: the model-frame principal axes of the mesh's vertices, largest spread first."""
    v = mesh.vertices.astype(np.float64)
    _, _, vt = np.linalg.svd(v - v.mean(0), full_matrices=False)
    return vt


def _centroid(mask: np.ndarray) -> np.ndarray:
    ys, xs = np.nonzero(mask)
    return np.array([xs.mean() + 0.5, ys.mean() + 0.5])  # pixel centres


def recentred_translation(init: Pose, init_mask: np.ndarray, init_depth: np.ndarray, target_mask: np.ndarray,
                          sensor_depth: np.ndarray | None, K: np.ndarray) -> np.ndarray:
    """The translation that puts the initial pose's silhouette where M^P is.

    Args:
        init: the initial pose.
        init_mask, init_depth: ``(H, W)`` its rendered silhouette (bool) and depth (metres, 0 off the object).
        target_mask: ``(H, W)`` bool M^P.
        sensor_depth: ``(H, W)`` metres (0: no measurement), or None.
        K: ``(3, 3)`` intrinsics.

    Returns:
        ``(3,)`` metres: the centre moved by the offset of M^P's centroid from the silhouette's, at the distance
        where the silhouette's median depth equals the sensor's median depth over M^P (without valid depth there:
        where the silhouette's area equals M^P's).
    """
    if not init_mask.any() or not target_mask.any():
        return init.t.copy()
    z = float(init.t[2])
    observed = sensor_depth[target_mask & (sensor_depth > 0)] if sensor_depth is not None else np.zeros(0)
    if observed.size:
        # the centre lies behind the visible surface by what it does at the initial pose
        z_new = z + float(np.median(observed)) - float(np.median(init_depth[init_mask]))
    else:
        z_new = z * np.sqrt(init_mask.sum() / target_mask.sum())
    z_new = max(z_new, 0.1 * z)
    u, v = (K[:2, :2] @ (init.t[:2] / z)) + K[:2, 2]
    u, v = np.array([u, v]) + _centroid(target_mask) - _centroid(init_mask)
    return z_new * np.linalg.solve(K, np.array([u, v, 1.0]))


def spread_hypotheses(init: Pose, k: int, mesh: Mesh, init_mask: np.ndarray, init_depth: np.ndarray,
                      target_mask: np.ndarray, sensor_depth: np.ndarray | None, K: np.ndarray,
                      turn_deg: float = TURN_DEG) -> list[Pose]:
    """The first ``k`` starts of the module's list (``1 <= k <= MAX_HYPOTHESES``); see :func:`recentred_translation`
    for the arguments."""
    if not 1 <= k <= MAX_HYPOTHESES:
        raise InputError("hypotheses", f"must be 1..{MAX_HYPOTHESES}, got {k}")
    t = recentred_translation(init, init_mask, init_depth, target_mask, sensor_depth, K)
    poses = [init, Pose(init.R, t)]
    for axis in np.eye(3):
        for sign in (1.0, -1.0):
            poses.append(Pose(axis_rotation(axis, sign * turn_deg) @ init.R, t))
    for axis in principal_axes(mesh):
        poses.append(Pose(init.R @ axis_rotation(axis, 180.0), t))
    return poses[:k]
