"""Camera geometry: the one place for projection, back-projection and crop windows.

Conventions used everywhere in poserefine:

* Poses are **model-to-camera**: ``X_cam = R @ X_model + t``, with ``t`` in metres.
* The camera is the **OpenCV** pinhole camera: x right, y down, z forward; ``K = [[fx, 0, cx], [0, fy, cy], [0, 0, 1]]``.
* Pixel ``(u, v)`` (column, row) covers the image-plane square ``[u, u + 1) x [v, v + 1)``; its centre is the image
  point ``(u + 0.5, v + 0.5)``. This is the convention of bop_toolkit's renderers and of Open3D's
  ``RaycastingScene.create_rays_pinhole``, and the BOP masks shipped in ``samples/`` follow it. A point that projects
  to the image point ``(x, y)`` therefore lies in pixel ``(floor(x), floor(y))``.

All functions are differentiable torch functions and accept leading batch dimensions where the docstring says so.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor

from .rotations import _check_last

__all__ = ["transform_points", "project_points", "backproject_depth", "crop_camera", "square_crop_box"]


def transform_points(R: Tensor, t: Tensor, points: Tensor) -> Tensor:
    """Apply a model-to-camera pose: ``R @ X + t``.

    Args:
        R: ``(..., 3, 3)``.
        t: ``(..., 3)`` metres.
        points: ``(..., N, 3)`` or ``(N, 3)`` model points in metres.

    Returns:
        ``(..., N, 3)`` camera-frame points.
    """
    _check_last(points, 3, "points")
    return points @ R.transpose(-1, -2) + t[..., None, :]


def project_points(points_cam: Tensor, K: Tensor, min_depth: float = 1e-6) -> Tensor:
    """Project camera-frame points to continuous image coordinates ``(x, y)``.

    The result is in the pixel-corner convention of this module: pixel ``(u, v)`` has its centre at
    ``(u + 0.5, v + 0.5)``.

    Args:
        points_cam: ``(..., N, 3)`` in metres, OpenCV camera frame.
        K: ``(..., 3, 3)`` or ``(3, 3)``.
        min_depth: depths are clamped to this to avoid division by zero for points at or behind the camera.

    Returns:
        ``(..., N, 2)``.
    """
    _check_last(points_cam, 3, "points_cam")
    z = points_cam[..., 2:3].clamp(min=min_depth)
    xy = points_cam[..., :2] / z
    fx, fy = K[..., 0, 0], K[..., 1, 1]
    cx, cy = K[..., 0, 2], K[..., 1, 2]
    skew = K[..., 0, 1]
    x = fx[..., None] * xy[..., 0] + skew[..., None] * xy[..., 1] + cx[..., None]
    y = fy[..., None] * xy[..., 1] + cy[..., None]
    return torch.stack([x, y], -1)


def backproject_depth(depth: Tensor, K: Tensor, mask: Tensor | None = None) -> Tensor:
    """Back-project a depth image to camera-frame points through the pixel centres.

    Args:
        depth: ``(H, W)`` camera-space z in metres; 0 means no measurement and is always skipped.
        K: ``(3, 3)``.
        mask: optional ``(H, W)`` bool (or 0/1) selecting the pixels to use.

    Returns:
        ``(N, 3)`` points in metres, OpenCV camera frame, in row-major pixel order. Differentiable in ``depth``.
    """
    if depth.ndim != 2:
        raise ValueError(f"depth must have shape (H, W), got {tuple(depth.shape)}")
    valid = depth > 0
    if mask is not None:
        if mask.shape != depth.shape:
            raise ValueError(f"mask shape {tuple(mask.shape)} differs from depth shape {tuple(depth.shape)}")
        valid = valid & (mask > 0)
    vs, us = torch.nonzero(valid, as_tuple=True)
    z = depth[vs, us]
    fx, fy, cx, cy, skew = K[0, 0], K[1, 1], K[0, 2], K[1, 2], K[0, 1]
    y = ((vs.to(z.dtype) + 0.5) - cy) / fy
    x = ((us.to(z.dtype) + 0.5) - cx - skew * y) / fx
    return torch.stack([x * z, y * z, z], -1)


def crop_camera(K: Tensor, box: tuple[float, float, float, float], size: tuple[int, int] | int) -> Tensor:
    """Intrinsics of a crop window resampled to a new size: a crop is a change of K, not an image resize.

    Args:
        K: ``(..., 3, 3)`` intrinsics of the full image.
        box: ``(x0, y0, w, h)`` of the window in image-plane coordinates of the full image (pixel-corner convention:
            the window covers ``[x0, x0 + w) x [y0, y0 + h)``).
        size: output ``(width, height)``, or one int for a square output.

    Returns:
        ``(..., 3, 3)`` intrinsics such that projecting with them gives coordinates in the output window.
    """
    out_w, out_h = (size, size) if isinstance(size, int) else size
    x0, y0, w, h = box
    if w <= 0 or h <= 0:
        raise ValueError(f"crop box must have positive size, got {box}")
    sx, sy = out_w / w, out_h / h
    A = torch.tensor([[sx, 0.0, -x0 * sx], [0.0, sy, -y0 * sy], [0.0, 0.0, 1.0]], dtype=K.dtype, device=K.device)
    return A @ K


def square_crop_box(bbox_xywh: tuple[float, float, float, float], scale: float = 1.5) -> tuple[float, float, float, float]:
    """Square window centred on a 2D box, with side ``scale`` times the larger box side (the official Self6D crop).

    Returns ``(x0, y0, side, side)`` in image-plane coordinates; it may extend past the image borders.
    """
    x, y, w, h = bbox_xywh
    side = max(w, h) * scale
    if not math.isfinite(side) or side <= 0:
        raise ValueError(f"cannot build a crop from box {bbox_xywh}")
    cx, cy = x + w / 2.0, y + h / 2.0
    return (cx - side / 2.0, cy - side / 2.0, side, side)
