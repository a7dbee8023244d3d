"""Rotations: the one place for Rodrigues, rotation vectors, quaternions and look-at frames.

Conventions: poses are model-to-camera (``X_cam = R @ X_model + t``, metres); OpenCV camera (x right, y down, z forward).
"""

from __future__ import annotations

import numpy as np
import torch
from torch import Tensor

__all__ = ["rotation_between", "rotvec_to_matrix", "matrix_to_rotvec", "quaternion_to_matrix", "matrix_to_quaternion", "look_at_rotation"]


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


def rotation_between(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """The smallest rotation taking unit vector ``a`` to unit vector ``b``, ``(3, 3)`` float64 numpy (Rodrigues'
    formula in its two-vector form: ``I + [v]_x + [v]_x^2 / (1 + a.b)`` with ``v = a x b``)."""
    v = np.cross(a, b)
    c = float(a @ b)
    if c < -1 + 1e-12:  # opposite: any perpendicular axis
        axis = np.cross(a, [1.0, 0, 0]) if abs(a[0]) < 0.9 else np.cross(a, [0, 1.0, 0])
        axis /= np.linalg.norm(axis)
        return 2 * np.outer(axis, axis) - np.eye(3)
    S = np.array([[0, -v[2], v[1]], [v[2], 0, -v[0]], [-v[1], v[0], 0]])
    return np.eye(3) + S + S @ S / (1 + c)
