"""From branch outputs to a model-to-camera pose (OpenCV camera: x right, y down, z forward; metres).

Parametrisation, relative to the square ROI (centre ``(b_x, b_y)``, side ``s`` pixels) of camera ``K``:

* centroid: ``c_x = b_x + d_x s``, ``c_y = b_y + d_y s``. ROI-Align removes the position and size of the window from
  the features, so the branch can only see where the object's centre lies *within* the window, in window units.
* distance: ``t_z = (f / s) * D * exp(d_z)``, ``f = sqrt(f_x f_y)``, ``D`` the object diameter. An object of size
  ``D`` at depth ``z`` spans about ``f D / z`` pixels; in the resampled window only the ratio of that span to ``s``
  is visible, so ``d_z`` (a log scale factor, 0 = "the diameter fills the window") is what the features determine,
  independent of zoom and focal length, and ``exp`` keeps the depth positive.
* translation: ``t = t_z K^{-1} (c_x, c_y, 1)^T``.
* rotation: the branch predicts the **allocentric** quaternion, the rotation relative to the viewing ray through the
  centroid. A window shows the same appearance for the same allocentric rotation wherever the object is in the image,
  whereas the egocentric rotation of that appearance changes with the ray (Kundu et al. 2018, ROI-10D).
  ``R_ego = R_ray R_allo`` with ``R_ray`` the smallest rotation taking the optical axis ``(0, 0, 1)`` to the ray.
"""

from __future__ import annotations

import torch
from torch import Tensor

from ..geometry import quaternion_to_matrix

__all__ = ["ray_rotation", "allocentric_to_egocentric", "egocentric_to_allocentric", "decode_translation",
           "encode_translation", "decode_pose", "viewing_rays"]


def viewing_rays(centroid: Tensor, K: Tensor) -> Tensor:
    """``(N, 3)`` unit rays through image points ``centroid`` ``(N, 2)`` px for cameras ``K`` ``(N, 3, 3)``."""
    h = torch.cat([centroid, torch.ones_like(centroid[:, :1])], 1)
    d = torch.linalg.solve(K, h[..., None])[..., 0]
    return d / d.norm(dim=1, keepdim=True)


def ray_rotation(ray: Tensor) -> Tensor:
    """``(N, 3, 3)`` smallest rotation taking ``(0, 0, 1)`` to the unit ``ray`` ``(N, 3)`` (Rodrigues' formula for two
    unit vectors: ``I + [v]_x + [v]_x^2 / (1 + c)``, ``v = z x ray``, ``c = z . ray``; smooth for rays with ``c > -1``,
    i.e. everything in front of the camera)."""
    zero = torch.zeros_like(ray[:, 0])
    vx, vy, c = -ray[:, 1], ray[:, 0], ray[:, 2]  # (0,0,1) x ray = (-ry, rx, 0)
    V = torch.stack([zero, zero, vy, zero, zero, -vx, -vy, vx, zero], 1).view(-1, 3, 3)
    eye = torch.eye(3, dtype=ray.dtype, device=ray.device).expand_as(V)
    return eye + V + V @ V / (1 + c)[:, None, None]


def allocentric_to_egocentric(R_allo: Tensor, ray: Tensor) -> Tensor:
    """Egocentric (model-to-camera) ``(N, 3, 3)`` rotation from the allocentric one and the unit viewing ray ``(N, 3)``."""
    return ray_rotation(ray) @ R_allo


def egocentric_to_allocentric(R_ego: Tensor, ray: Tensor) -> Tensor:
    """Inverse of :func:`allocentric_to_egocentric`."""
    return ray_rotation(ray).transpose(1, 2) @ R_ego


def _focal(K: Tensor) -> Tensor:
    return torch.sqrt(K[:, 0, 0] * K[:, 1, 1])


def decode_translation(offset: Tensor, log_z: Tensor, rois: Tensor, K: Tensor, diameters: Tensor) -> tuple[Tensor, Tensor]:
    """``t`` ``(N, 3)`` metres (model-to-camera, OpenCV camera) and the centroid ``(N, 2)`` px, from the branch outputs
    ``offset`` ``(N, 2)``, ``log_z`` ``(N,)``, square ``rois`` ``(N, 4)`` xyxy px, ``K`` ``(N, 3, 3)`` and object
    ``diameters`` ``(N,)`` metres."""
    side = rois[:, 2] - rois[:, 0]
    centre = (rois[:, :2] + rois[:, 2:]) / 2
    c = centre + offset * side[:, None]
    z = _focal(K) / side * diameters * torch.exp(log_z)
    h = torch.cat([c, torch.ones_like(c[:, :1])], 1)
    d = torch.linalg.solve(K, h[..., None])[..., 0]
    return d * (z / d[:, 2])[:, None], c


def encode_translation(t: Tensor, rois: Tensor, K: Tensor, diameters: Tensor) -> tuple[Tensor, Tensor]:
    """Inverse of :func:`decode_translation`: ``(offset (N, 2), log_z (N,))`` for translations ``t`` ``(N, 3)``."""
    p = (K @ t[..., None])[..., 0]
    c = p[:, :2] / p[:, 2:3]
    side = rois[:, 2] - rois[:, 0]
    centre = (rois[:, :2] + rois[:, 2:]) / 2
    return (c - centre) / side[:, None], torch.log(t[:, 2] * side / (_focal(K) * diameters))


def decode_pose(quat: Tensor, offset: Tensor, log_z: Tensor, rois: Tensor, K: Tensor, diameters: Tensor) -> dict[str, Tensor]:
    """Differentiable ``R`` ``(N, 3, 3)`` (egocentric) and ``t`` ``(N, 3)`` metres from the branch outputs."""
    t, c = decode_translation(offset, log_z, rois, K, diameters)
    R_allo = quaternion_to_matrix(quat)
    R = allocentric_to_egocentric(R_allo, viewing_rays(c, K))
    return {"R": R, "t": t, "centroid": c, "R_allo": R_allo}
