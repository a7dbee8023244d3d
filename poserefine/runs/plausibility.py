"""Plausibility of a refinement's inputs taken together: does the mesh's size fit the frame at the initial pose (its
units), do the depth values around the initial pose agree with the pose's distance (the depth scale), does the
principal point lie in the image.

Each check is cheap and runs before the optimisation. An implausible input is warned about (stderr, and the run's
notes in ``refined.json`` / ``instances.csv``); where the evidence is overwhelming (no depth value in the whole frame
within 10x of the object's distance) it is an :class:`InputError`.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..errors import InputError, warn_input
from ..geometry.pose import Pose
from ..io.mesh import Mesh

__all__ = ["check_inputs", "MESH_SIZE_FACTOR", "DEPTH_ERROR_FACTOR"]

MESH_SIZE_FACTOR = 10.0
"""A mesh projected wider than this many frames (or narrower than 2 px) is implausible (units)."""
DEPTH_ERROR_FACTOR = 10.0
"""No depth value within this factor of the object's distance anywhere in the frame is an error."""


def _object_box(mesh: Mesh, pose: Pose, K: np.ndarray, width: int, height: int) -> tuple[int, int, int, int] | None:
    """The projected bounding box of the mesh's box corners, clipped to the image (None: off the image or behind)."""
    cam = mesh.bbox_corners.astype(np.float64) @ pose.R.T + pose.t
    if (cam[:, 2] <= 1e-6).any():
        return None
    uv = cam[:, :2] / cam[:, 2:] * np.diag(K)[:2] + K[:2, 2]
    x0, y0 = np.clip(np.floor(uv.min(0)), 0, [width, height]).astype(int)
    x1, y1 = np.clip(np.ceil(uv.max(0)), 0, [width, height]).astype(int)
    return (x0, y0, x1, y1) if x1 > x0 and y1 > y0 else None


def check_inputs(
    mesh: Mesh,
    pose: Pose,
    K: np.ndarray,
    width: int,
    height: int,
    depth: np.ndarray | None = None,
    depth_source: str | Path = "depth",
    notes: list[str] | None = None,
) -> list[str]:
    """Warn about implausible inputs of a refinement or render at ``pose`` (model-to-camera, metres).

    Args:
        mesh: the object (metres).
        K, width, height: the camera and image size.
        depth: the frame's depth in metres (0 = no measurement), if any.
        depth_source: the depth file, named in messages.
        notes: where the warnings are recorded as well (a new list when None).

    Returns:
        ``notes`` with the warnings appended.

    Raises:
        InputError: (naming ``depth_source``) no depth value in the frame within 10x of the object's distance.
    """
    notes = [] if notes is None else notes
    K = np.asarray(K, np.float64)
    z = float(pose.t[2])
    if z <= 0:
        return notes
    name = mesh.source or mesh.name
    size_px = float(K[0, 0]) * mesh.diameter / z
    frame_px = max(width, height)
    if size_px > MESH_SIZE_FACTOR * frame_px:
        warn_input(notes, name, f"at the initial pose ({z:.3g} m away) the object is {size_px:.3g} px wide, "
                                f"{size_px / frame_px:.0f}x the frame: are the mesh units right (a mm mesh read as m)?")
    elif size_px < 2.0:
        warn_input(notes, name, f"at the initial pose ({z:.3g} m away) the object is {size_px:.2g} px wide: are the "
                                "mesh units right (a metre mesh read as mm)?")
    cx, cy = K[0, 2], K[1, 2]
    if not (0 <= cx <= width and 0 <= cy <= height):
        warn_input(notes, "K", f"principal point ({cx:.1f}, {cy:.1f}) lies outside the {width}x{height} image")
    if depth is None:
        return notes
    valid = depth[depth > 0]
    if valid.size and not ((valid > z / DEPTH_ERROR_FACTOR) & (valid < z * DEPTH_ERROR_FACTOR)).any():
        raise InputError(depth_source, f"no depth value within {DEPTH_ERROR_FACTOR:.0f}x of the object's distance "
                                       f"{z:.3g} m (median depth {float(np.median(valid)):.3g} m): wrong depth scale, "
                                       "depth file or initial pose?")
    box = _object_box(mesh, pose, K, width, height)
    if box is None:
        return notes
    x0, y0, x1, y1 = box
    around = depth[y0:y1, x0:x1]
    around = around[around > 0]
    if around.size == 0:
        warn_input(notes, depth_source, "no depth measurement where the initial pose puts the object")
        return notes
    median = float(np.median(around))
    if abs(median - z) > max(0.25 * z, 2.0 * mesh.diameter):
        warn_input(notes, depth_source, f"depth around the initial pose is {median:.3g} m but the pose puts the "
                                        f"object at {z:.3g} m: wrong depth scale or initial pose?")
    return notes
