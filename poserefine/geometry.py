"""Camera and pose geometry: the one place for rotations, projection, back-projection and crops.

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

__all__ = [
    "rotvec_to_matrix",
    "matrix_to_rotvec",
    "quaternion_to_matrix",
    "matrix_to_quaternion",
    "transform_points",
    "project_points",
    "pixel_centers",
    "backproject_depth",
    "crop_camera",
    "square_crop_box",
    "look_at_rotation",
]


def _check_last(x: Tensor, n: int, name: str) -> None:
    if x.shape[-1] != n:
        raise ValueError(f"{name} must have last dimension {n}, got shape {tuple(x.shape)}")


def rotvec_to_matrix(rotvec: Tensor) -> Tensor:
    """Rotation vector (axis times angle, radians) to rotation matrix by Rodrigues' formula.

    Args:
        rotvec: ``(..., 3)``.

    Returns:
        ``(..., 3, 3)`` rotation matrices. Smooth at zero (Taylor expansion), so gradients are exact there too.
    """
    _check_last(rotvec, 3, "rotvec")
    theta2 = (rotvec * rotvec).sum(-1, keepdim=True)
    small = theta2 < 1e-8
    theta2_safe = torch.where(small, torch.ones_like(theta2), theta2)
    theta = theta2_safe.sqrt()
    # sin(t)/t and (1-cos(t))/t^2 with their Taylor series near 0
    a = torch.where(small, 1.0 - theta2 / 6.0, torch.sin(theta) / theta)
    b = torch.where(small, 0.5 - theta2 / 24.0, (1.0 - torch.cos(theta)) / theta2_safe)
    x, y, z = rotvec.unbind(-1)
    zero = torch.zeros_like(x)
    skew = torch.stack([zero, -z, y, z, zero, -x, -y, x, zero], -1).reshape(*rotvec.shape[:-1], 3, 3)
    eye = torch.eye(3, dtype=rotvec.dtype, device=rotvec.device).expand_as(skew)
    return eye + a[..., None] * skew + b[..., None] * (skew @ skew)


def matrix_to_rotvec(R: Tensor) -> Tensor:
    """Rotation matrix to rotation vector (axis times angle in ``[0, pi]``).

    Args:
        R: ``(..., 3, 3)``.

    Returns:
        ``(..., 3)``. Goes through the quaternion, which is stable at 0 and pi.
    """
    q = matrix_to_quaternion(R)
    w = q[..., :1].clamp(-1.0, 1.0)
    xyz = q[..., 1:]
    sin_half = xyz.norm(dim=-1, keepdim=True)
    angle = 2.0 * torch.atan2(sin_half, w)
    scale = torch.where(sin_half < 1e-8, 2.0 / w.clamp(min=1e-8), angle / sin_half.clamp(min=1e-12))
    return xyz * scale


def quaternion_to_matrix(q: Tensor) -> Tensor:
    """Quaternion ``(w, x, y, z)`` to rotation matrix; the quaternion is normalised first.

    Args:
        q: ``(..., 4)``, scalar first.

    Returns:
        ``(..., 3, 3)``.
    """
    _check_last(q, 4, "quaternion")
    q = q / q.norm(dim=-1, keepdim=True).clamp(min=1e-12)
    w, x, y, z = q.unbind(-1)
    return torch.stack(
        [
            1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
            2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
            2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y),
        ],
        -1,
    ).reshape(*q.shape[:-1], 3, 3)


def matrix_to_quaternion(R: Tensor) -> Tensor:
    """Rotation matrix to unit quaternion ``(w, x, y, z)`` with ``w >= 0`` (Shepperd's method, branch-free).

    Args:
        R: ``(..., 3, 3)``.

    Returns:
        ``(..., 4)``.
    """
    if R.shape[-2:] != (3, 3):
        raise ValueError(f"R must have shape (..., 3, 3), got {tuple(R.shape)}")
    m = R
    tr = m[..., 0, 0] + m[..., 1, 1] + m[..., 2, 2]
    # Four candidate solutions; take the numerically best one (largest denominator) per element.
    cands = torch.stack(
        [
            torch.stack([1 + tr, m[..., 2, 1] - m[..., 1, 2], m[..., 0, 2] - m[..., 2, 0], m[..., 1, 0] - m[..., 0, 1]], -1),
            torch.stack([m[..., 2, 1] - m[..., 1, 2], 1 + m[..., 0, 0] - m[..., 1, 1] - m[..., 2, 2], m[..., 0, 1] + m[..., 1, 0], m[..., 0, 2] + m[..., 2, 0]], -1),
            torch.stack([m[..., 0, 2] - m[..., 2, 0], m[..., 0, 1] + m[..., 1, 0], 1 - m[..., 0, 0] + m[..., 1, 1] - m[..., 2, 2], m[..., 1, 2] + m[..., 2, 1]], -1),
            torch.stack([m[..., 1, 0] - m[..., 0, 1], m[..., 0, 2] + m[..., 2, 0], m[..., 1, 2] + m[..., 2, 1], 1 - m[..., 0, 0] - m[..., 1, 1] + m[..., 2, 2]], -1),
        ],
        -2,
    )
    diag = torch.stack([tr, m[..., 0, 0], m[..., 1, 1], m[..., 2, 2]], -1)
    best = diag.argmax(-1)
    q = torch.gather(cands, -2, best[..., None, None].expand(*best.shape, 1, 4)).squeeze(-2)
    q = q / q.norm(dim=-1, keepdim=True).clamp(min=1e-12)
    return torch.where(q[..., :1] < 0, -q, q)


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


def pixel_centers(height: int, width: int, dtype: torch.dtype = torch.float32, device=None) -> Tensor:
    """Image-plane coordinates of the pixel centres, ``(H, W, 2)`` with ``[..., 0] = u + 0.5``, ``[..., 1] = v + 0.5``."""
    v, u = torch.meshgrid(
        torch.arange(height, dtype=dtype, device=device) + 0.5,
        torch.arange(width, dtype=dtype, device=device) + 0.5,
        indexing="ij",
    )
    return torch.stack([u, v], -1)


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


def look_at_rotation(forward: Tensor, up_hint: Tensor | None = None) -> Tensor:
    """Camera-to-world style rotation whose third column is ``forward`` (unit), for sampling viewpoints.

    Args:
        forward: ``(..., 3)`` viewing direction.
        up_hint: ``(..., 3)`` rough up direction; a fallback is used when nearly parallel to ``forward``.

    Returns:
        ``(..., 3, 3)`` with columns (right, down, forward), an OpenCV camera orientation.
    """
    f = forward / forward.norm(dim=-1, keepdim=True).clamp(min=1e-12)
    if up_hint is None:
        up_hint = torch.tensor([0.0, 0.0, 1.0], dtype=f.dtype, device=f.device).expand_as(f)
    alt = torch.tensor([0.0, 1.0, 0.0], dtype=f.dtype, device=f.device).expand_as(f)
    parallel = torch.cross(f, up_hint, dim=-1).norm(dim=-1, keepdim=True) < 1e-6
    up = torch.where(parallel, alt, up_hint)
    right = torch.cross(f, up, dim=-1)
    right = right / right.norm(dim=-1, keepdim=True)
    down = torch.cross(f, right, dim=-1)
    return torch.stack([right, down, f], -1)
