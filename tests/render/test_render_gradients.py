"""Gradients of rgb, depth and soft mask w.r.t. the pose (rotation vector and t) and the vertices, against finite
differences in float64."""

from __future__ import annotations

from typing import Callable

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from poserefine.geometry import rotvec_to_matrix
from poserefine.render import RenderMesh, render, render_mesh, window_camera


def _erode(mask: torch.Tensor, r: int) -> torch.Tensor:
    return -F.max_pool2d(-mask.double()[:, None], 2 * r + 1, 1, r)[:, 0] > 0.5


def _pose_loss(mesh, R0, t0, K, box, size, seed=0, **render_kw) -> Callable[[torch.Tensor], torch.Tensor]:
    """Loss of the 6 pose increments (rotation vector, rad, then t, m) = weighted rgb + depth on pixels >= 3 px inside
    the silhouette (rasterization is piecewise constant; at the silhouette rgb/depth jump, which finite differences
    cannot see) + squared soft-mask error to a target."""
    R0, t0 = torch.as_tensor(R0), torch.as_tensor(t0)
    gen = torch.Generator().manual_seed(seed)
    base = render_mesh(mesh, R0, t0, K, 640, 480, crop=box, size=size, **render_kw)
    inner = _erode(base.hard_mask, 3)
    assert inner.sum() > 500
    w_rgb = torch.rand(base.rgb.shape, generator=gen, dtype=torch.float64) * inner[:, None]
    w_depth = torch.rand(base.depth.shape, generator=gen, dtype=torch.float64) * inner
    shifted_t = t0 + torch.tensor([0.002, -0.001, 0.004], dtype=torch.float64)
    target = render_mesh(mesh, R0, shifted_t, K, 640, 480, crop=box, size=size, **render_kw).soft_mask.detach()

    def loss(params: torch.Tensor) -> torch.Tensor:
        R = rotvec_to_matrix(params[:3]) @ R0
        out = render_mesh(mesh, R, t0 + params[3:], K, 640, 480, crop=box, size=size, **render_kw)
        return (w_rgb * out.rgb).sum() + 10.0 * (w_depth * out.depth).sum() + ((out.soft_mask - target) ** 2).sum()

    return loss


def _pose_gradient(loss: Callable[[torch.Tensor], torch.Tensor]) -> torch.Tensor:
    """The autograd gradient of ``loss`` at the zero increment."""
    params = torch.zeros(6, dtype=torch.float64, requires_grad=True)
    loss(params).backward()
    return params.grad.clone()


def _check_pose_gradients(mesh, R0, t0, K, box, size, seed=0, rtol=0.05, **render_kw):
    """The autograd gradient of :func:`_pose_loss` against central finite differences (each component above 5 % of
    its group's largest within ``rtol``); returns the autograd gradient."""
    loss = _pose_loss(mesh, R0, t0, K, box, size, seed, **render_kw)
    analytic = _pose_gradient(loss)
    steps = [2e-5] * 3 + [1e-5] * 3  # rad, m: about 0.01-0.02 px of motion
    fd = torch.zeros(6, dtype=torch.float64)
    with torch.no_grad():
        for i, h in enumerate(steps):
            e = torch.zeros(6, dtype=torch.float64)
            e[i] = h
            fd[i] = (loss(e) - loss(-e)) / (2 * h)
    checked = 0
    for group in (slice(0, 3), slice(3, 6)):  # rad and m: compare each with its own scale
        scale = analytic[group].abs().max()
        assert scale > 0
        for i in range(6)[group]:
            if analytic[i].abs() > 0.05 * scale:
                rel = float((fd[i] - analytic[i]).abs() / analytic[i].abs())
                assert rel < rtol, (i, float(analytic[i]), float(fd[i]))
                checked += 1
    assert checked >= 4
    return analytic


def _box_around(mesh, R, t, K, margin=1.3):
    full = render_mesh(mesh, torch.as_tensor(R), torch.as_tensor(t), K, 640, 480)
    rows, cols = torch.nonzero(full.hard_mask[0], as_tuple=True)
    side = float(max(cols.max() - cols.min(), rows.max() - rows.min())) * margin
    return (float(cols.float().mean()) - side / 2, float(rows.float().mean()) - side / 2, side, side)


@pytest.mark.parametrize("aggregate", ["product", "nearest"])
def test_pose_gradients_match_finite_differences_brick(aggregate, brick, brick_gt_pose, camera_K):
    R, t = brick_gt_pose
    g = _check_pose_gradients(brick, R, t, camera_K, _box_around(brick, R, t, camera_K), 96, aggregate=aggregate)
    assert (g.abs() > 0).all()


def test_pose_gradients_match_finite_differences_textured(brick_textured, brick_gt_pose, camera_K):
    R, t = brick_gt_pose
    _check_pose_gradients(brick_textured, R, t, camera_K, _box_around(brick_textured, R, t, camera_K), 96, seed=1)


def test_pose_gradients_match_finite_differences_sphere(sphere_mesh, camera_K):
    R = rotvec_to_matrix(torch.tensor([0.3, -0.2, 0.1], dtype=torch.float64)).numpy()
    t = np.array([0.03, -0.02, 0.5])
    _check_pose_gradients(sphere_mesh, R, t, camera_K, _box_around(sphere_mesh, R, t, camera_K), 96, seed=2)


def test_vertex_gradients_are_consistent_with_pose_gradients(brick, brick_gt_pose, camera_K):
    """X_cam = R X + t, so sum_v dL/dX_v = R^T dL/dt exactly."""
    R, t0 = (torch.tensor(x) for x in brick_gt_pose)
    rm = RenderMesh.from_mesh(brick)
    verts = rm.vertices.double().requires_grad_(True)
    t = t0.clone().requires_grad_(True)
    mesh = RenderMesh(verts, rm.faces, rm.vertex_colors.double(), neighbors=rm.neighbors)
    K_win, w, h = window_camera(torch.tensor(camera_K), 640, 480, _box_around(brick, R, t0, camera_K), 96)
    out = render(mesh, R, t, K_win, w, h)
    gen = torch.Generator().manual_seed(3)
    loss = (torch.rand(out.rgb.shape, generator=gen, dtype=torch.float64) * out.rgb).sum()
    loss = loss + (out.depth * 5).sum() + (out.soft_mask ** 2).sum()
    loss.backward()
    assert verts.grad.abs().sum() > 0
    assert torch.allclose(verts.grad.sum(0), R.T @ t.grad, rtol=1e-8, atol=1e-8)


BACKENDS = ("open3d", "torch", "compiled")


@pytest.mark.parametrize("backend", BACKENDS)
def test_gradients_do_not_depend_on_backend(backend, brick, brick_gt_pose, camera_K):
    """Each backend's pose gradient (rotation and translation) matches central finite differences of its own render
    in float64, the reference no backward pass takes part in, and the autograd gradient of the next backend in
    ``BACKENDS`` (cyclically: no case compares a backend with itself)."""
    R, t = brick_gt_pose
    box = _box_around(brick, R, t, camera_K)
    # measured (this sample, 96 px window): |FD - autograd| / |autograd| at most 0.41 % on every backend (t_x), so
    # 1 % is asserted rather than the 5 % of the other finite-difference tests
    grad = _check_pose_gradients(brick, R, t, camera_K, box, 96, backend=backend, rtol=0.01)
    other = BACKENDS[(BACKENDS.index(backend) + 1) % len(BACKENDS)]
    grad_other = _pose_gradient(_pose_loss(brick, R, t, camera_K, box, 96, backend=other))
    # measured: torch and compiled agree exactly; Open3D's ray casts differ from them by at most 0.38 % (the small
    # rotation-z component, 9.4 against 155 for rotation-y) and 0.012 % on t
    assert torch.allclose(grad, grad_other, rtol=0.01, atol=0.0), (backend, other, grad, grad_other)
    assert torch.allclose(grad[3:], grad_other[3:], rtol=1e-3, atol=0.0), (backend, other, grad, grad_other)
