"""Soft silhouette: DIB-R values at known distances, agreement with a dense brute force, hand-written backward, and
the compiled CPU loops against the tensor path."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest
import torch

from poserefine.geometry import project_points, transform_points
from poserefine.io.mesh import Mesh
from poserefine.render import (
    DIBR_SIGMA_PX2, RenderMesh, contour_edges, front_facing, rasterize, render, render_mesh, soft_silhouette,
)
from poserefine.render.silhouette import _EdgeDist2, _EdgeLogQ, _Pairs

K_SQUARE = np.array([[500.0, 0, 32], [0, 500.0, 32], [0, 0, 1]])


def _square() -> RenderMesh:
    """A front-facing square at z = 0.5 m covering image x in [3.5, 43.5], y in [8, 56] (f = 500 -> 1000 px/m)."""
    x0, x1 = (3.5 - 32) / 1000, (43.5 - 32) / 1000
    y0, y1 = (8 - 32) / 1000, (56 - 32) / 1000
    v = np.array([[x0, y0, 0.5], [x1, y0, 0.5], [x1, y1, 0.5], [x0, y1, 0.5]])
    faces = np.array([[0, 3, 2], [0, 2, 1]])
    return RenderMesh.from_mesh(Mesh(v, faces))


def test_default_sigma_is_official_dibr():
    # sigmainv = 7000 on NDC coordinates of a 640 px wide image (1 px = 2 / 640 NDC)
    assert math.exp(-7000 * (2 / 640) ** 2) == pytest.approx(math.exp(-1 / DIBR_SIGMA_PX2))
    assert math.exp(-1 / DIBR_SIGMA_PX2) == pytest.approx(0.934, abs=1e-3)
    assert math.exp(-25 / DIBR_SIGMA_PX2) == pytest.approx(0.181, abs=1e-3)


@pytest.mark.parametrize("aggregate", ["product", "nearest"])
@pytest.mark.parametrize("backend", ["open3d", "torch"])
def test_values_at_known_distances(backend, aggregate):
    """One edge in reach: both aggregations give DIB-R's single-face value."""
    rm = _square()
    out = render(rm, np.eye(3), np.zeros(3), K_SQUARE, 64, 64, backend=backend, aggregate=aggregate)
    row = out.soft_mask[0, 31]  # mid-height: top and bottom edges are 23.5 px away, beyond the band
    assert out.hard_mask[0, 31, 5:43].all() and not out.hard_mask[0, 31, 44:].any()
    # pixel 44 has its centre 1 px right of the edge, pixel 48 5 px; terms are lowered by exp(-9) to fade at 3 sigma
    assert float(row[44]) == pytest.approx(math.exp(-1 / DIBR_SIGMA_PX2) - math.exp(-9), abs=1e-6)
    assert float(row[48]) == pytest.approx(math.exp(-25 / DIBR_SIGMA_PX2) - math.exp(-9), abs=1e-6)
    assert float(row[44]) == pytest.approx(0.934, abs=1e-3) and float(row[48]) == pytest.approx(0.181, abs=1e-3)
    assert float(row[20]) == 1.0
    assert float(out.soft_mask[0, 31, 63]) == 0.0  # 20 px away: beyond the band
    # sigma is in window pixels: 4x sigma gives at 2 px what the default gives at 1 px
    wide = render(rm, np.eye(3), np.zeros(3), K_SQUARE, 64, 64, backend=backend, sigma=4 * DIBR_SIGMA_PX2,
                  aggregate=aggregate)
    assert float(wide.soft_mask[0, 31, 45]) == pytest.approx(math.exp(-1 / DIBR_SIGMA_PX2) - math.exp(-9), abs=1e-6)


def _dense_soft(
    xy: torch.Tensor, faces: torch.Tensor, contour: torch.Tensor, covered: torch.Tensor, band: float | None,
    aggregate: str = "product",
) -> torch.Tensor:
    """Brute force over every pixel and every contour edge (small images only)."""
    H, W = covered.shape
    _, f, k = torch.nonzero(contour, as_tuple=True)
    a = xy[0, faces[f, k]]
    b = xy[0, faces[f, (k + 1) % 3]]
    vv, uu = torch.meshgrid(torch.arange(H), torch.arange(W), indexing="ij")
    p = torch.stack([uu, vv], -1).reshape(-1, 1, 2).to(xy.dtype) + 0.5
    e = b - a
    s = (((p - a) * e).sum(-1) / (e * e).sum(-1)).clamp(0, 1)
    d2 = ((p - a - s[..., None] * e) ** 2).sum(-1)
    prob = torch.exp(-d2 / DIBR_SIGMA_PX2)
    if band is not None:
        prob = torch.where(d2 / DIBR_SIGMA_PX2 < band**2, prob - math.exp(-(band**2)), torch.zeros_like(prob))
    if aggregate == "product":
        soft = 1 - torch.prod(1 - prob, dim=1).reshape(H, W)
    else:
        soft = prob.max(1).values.reshape(H, W)
    return torch.where(covered, torch.ones_like(soft), soft)


def test_matches_dense_brute_force(brick, brick_gt_pose, camera_K):
    R, t = (torch.tensor(x) for x in brick_gt_pose)
    full = render_mesh(brick, R, t, camera_K, 640, 480)
    rows, cols = torch.nonzero(full.hard_mask[0], as_tuple=True)
    box = (float(cols.min()) - 20, float(rows.min()) - 20, 160.0, 160.0)
    out = render_mesh(brick, R, t, camera_K, 640, 480, crop=box, size=64)
    rm = RenderMesh.from_mesh(brick)
    vc = transform_points(R, t, rm.vertices.double())[None]
    xy = project_points(vc, out.K)
    contour = contour_edges(front_facing(vc, rm.faces), rm.neighbors)
    assert 50 < contour.sum() < 2000
    covered = out.hard_mask[0]
    ref = _dense_soft(xy, rm.faces, contour, covered, band=3.0)
    assert (out.soft_mask[0] - ref).abs().max() < 1e-6
    # the band only changes DIB-R's value a little: a few dozen nearby edges, each lowered by exp(-9) ~ 1.2e-4
    untruncated = _dense_soft(xy, rm.faces, contour, covered, band=None)
    assert (out.soft_mask[0] - untruncated).abs().max() < 5e-3
    # and the soft band is really there
    ring = ~covered & (ref > 0.5)
    assert ring.sum() > 100
    nearest = render_mesh(brick, R, t, camera_K, 640, 480, crop=box, size=64, aggregate="nearest")
    ref_nearest = _dense_soft(xy, rm.faces, contour, covered, band=3.0, aggregate="nearest")
    assert (nearest.soft_mask[0] - ref_nearest).abs().max() < 1e-6
    assert (nearest.soft_mask[0] <= out.soft_mask[0] + 1e-9).all()  # one factor of the product at most


def _band_profile(mesh, R, t, K, aggregate: str) -> list[float]:
    """Median soft value 1.5, 3 and 5 px outside the silhouette (distance to the nearest covered pixel centre)."""
    out = render_mesh(mesh, R, t, K, 640, 480, aggregate=aggregate)
    hard = out.hard_mask[0].numpy().astype(np.uint8)
    dist = cv2.distanceTransform(1 - hard, cv2.DIST_L2, 5)
    soft = out.soft_mask[0].numpy()
    return [float(np.median(soft[(np.abs(dist - d) < 0.25) & (hard == 0)])) for d in (1.5, 3.0, 5.0)]


def test_nearest_aggregation_does_not_depend_on_tessellation(brick, brick_gt_pose, camera_K):
    R, t = (torch.tensor(x) for x in brick_gt_pose)
    coarse = brick.decimated(1000)
    fine_n, coarse_n = (_band_profile(m, R, t, camera_K, "nearest") for m in (brick, coarse))
    assert np.allclose(fine_n, coarse_n, atol=0.03)
    # about exp(-D^2 / sigma) for D the distance to the outline, ~0.5 px less than to the nearest pixel centre
    assert np.allclose(fine_n, [math.exp(-((d - 0.5) ** 2) / DIBR_SIGMA_PX2) for d in (1.5, 3.0, 5.0)], atol=0.06)
    # DIB-R's product collects a factor per short outline edge: the finer mesh has the wider band
    fine_p, coarse_p = (_band_profile(m, R, t, camera_K, "product") for m in (brick, coarse))
    assert fine_p[2] > coarse_p[2] + 0.15 and coarse_p[2] > fine_n[2] + 0.05


def test_edge_term_backward_matches_gradcheck():
    torch.manual_seed(0)
    seg = (torch.rand(6, 2, 2, dtype=torch.float64) * 12).requires_grad_()
    pair = torch.sort(torch.randint(0, 5, (200,))).values  # sorted by segment; segment 5 has no pairs
    count = torch.bincount(pair, minlength=6)
    px = torch.rand(200, dtype=torch.float64) * 24 - 6
    py = torch.rand(200, dtype=torch.float64) * 24 - 6
    pairs = _Pairs(seg=pair, seg_count=count, pixel=torch.arange(200), px=px, py=py)
    assert torch.autograd.gradcheck(lambda s: _EdgeLogQ.apply(s, pairs, DIBR_SIGMA_PX2, 3.0), (seg,), eps=1e-6)
    assert torch.autograd.gradcheck(lambda s: _EdgeDist2.apply(s, pairs), (seg,), eps=1e-6)


@pytest.mark.parametrize("aggregate", ["product", "nearest"])
def test_compiled_loops_equal_tensor_path(aggregate, brick, brick_gt_pose, camera_K):
    """Values and gradients of the compiled band equal the tensor path's, on a batch of two poses of the brick in a
    crop (the gradient up to ties between equidistant edges, which the tensor path splits and the loop gives to one)."""
    R, t = brick_gt_pose
    rm = RenderMesh.from_mesh(brick)
    Rb = torch.tensor(np.stack([R, R @ cv2.Rodrigues(np.array([0.3, -0.2, 0.1]))[0]]))
    tb = torch.tensor(np.stack([t, t + [0.005, 0.0, 0.02]]))
    K = torch.tensor(camera_K * np.array([[0.4], [0.4], [1.0]]))[None].expand(2, 3, 3)
    vc = transform_points(Rb, tb, rm.vertices.double())
    face_index = rasterize(rm.vertices, rm.faces, Rb.float(), tb.float(), K.float(), 256, 192)
    contour = contour_edges(front_facing(vc, rm.faces), rm.neighbors)
    weights = torch.rand(2, 192, 256, generator=torch.Generator().manual_seed(0), dtype=torch.float64)
    results = []
    for compiled in (False, True):
        xy = project_points(vc, K).detach().requires_grad_(True)
        soft = soft_silhouette(xy, rm.faces, contour, face_index, aggregate=aggregate, compiled=compiled)
        (soft * weights).sum().backward()
        results.append((soft.detach(), xy.grad))
    (ref, ref_grad), (fast, fast_grad) = results
    band = (ref > 0) & (ref < 1)
    assert band.sum() > 2000
    assert (fast - ref).abs().max() < 1e-12
    close = torch.isclose(fast_grad, ref_grad, rtol=1e-9, atol=1e-9)
    assert close.float().mean() > 0.999 and (fast_grad - ref_grad).abs().sum() < 1e-3 * ref_grad.abs().sum()


def test_compiled_contour_edges_equal_tensor_ops(brick, brick_textured, sphere_mesh):
    """The loop and the tensor ops mark the same contour edges, for a batch of random views of closed and seamed
    meshes."""
    from poserefine.geometry import rotvec_to_matrix

    gen = torch.Generator().manual_seed(0)
    for mesh in (brick, brick_textured, sphere_mesh):
        rm = RenderMesh.from_mesh(mesh)
        R = rotvec_to_matrix(torch.randn(5, 3, generator=gen, dtype=torch.float64))
        t = torch.tensor([0.0, 0.0, 0.6], dtype=torch.float64).expand(5, 3)
        front = front_facing(transform_points(R, t, rm.vertices.double()), rm.faces)
        ref = contour_edges(front, rm.neighbors, compiled=False)
        assert ref.sum() > 50
        assert torch.equal(contour_edges(front, rm.neighbors, compiled=True), ref)


def test_nearest_band_skips_hidden_contour_edges_without_changing_values(sphere_mesh, camera_K):
    """Two spheres, the back one half hidden: its outline behind the front sphere is made of contour edges inside the
    silhouette, which the compiled loop skips (they cannot be nearest to a background pixel); the values and
    gradients are still the tensor path's."""
    v = np.asarray(sphere_mesh.vertices)  # radius 5 cm
    both = Mesh(np.concatenate([v, v + [0.05, 0.01, 0.08]]),
                np.concatenate([sphere_mesh.faces, np.asarray(sphere_mesh.faces) + len(v)]))
    rm = RenderMesh.from_mesh(both)
    R, t = torch.eye(3, dtype=torch.float64)[None], torch.tensor([[0.0, 0.0, 0.5]], dtype=torch.float64)
    K = torch.tensor(camera_K)[None]
    vc = transform_points(R, t, rm.vertices.double())
    face_index = rasterize(rm.vertices, rm.faces, R.float(), t.float(), K.float(), 640, 480)
    contour = contour_edges(front_facing(vc, rm.faces), rm.neighbors)
    xy = project_points(vc, K)
    ends = rm.faces[torch.nonzero(contour[0])[:, 0]][:, 0]
    seen = face_index[0][xy[0, ends, 1].long().clamp(0, 479), xy[0, ends, 0].long().clamp(0, 639)]
    n_front = len(sphere_mesh.faces)
    hidden = (ends >= len(v)) & (seen >= 0) & (seen < n_front)
    assert hidden.sum() > 20  # back-sphere contour edges behind the front sphere
    weights = torch.rand(1, 480, 640, generator=torch.Generator().manual_seed(0), dtype=torch.float64)
    results = []
    for compiled in (False, True):
        p = xy.detach().requires_grad_(True)
        soft = soft_silhouette(p, rm.faces, contour, face_index, aggregate="nearest", compiled=compiled)
        (soft * weights).sum().backward()
        results.append((soft.detach(), p.grad))
    assert (results[0][0] - results[1][0]).abs().max() < 1e-12
    assert torch.allclose(results[0][1], results[1][1], atol=1e-9)


@pytest.mark.parametrize("aggregate", ["product", "nearest"])
def test_compiled_band_backward_matches_gradcheck(aggregate):
    """Random segments around a covered square: the compiled loops' backward is the derivative of their forward."""
    torch.manual_seed(1)
    face_index = torch.full((1, 24, 28), -1, dtype=torch.int64)
    face_index[0, 9:15, 10:17] = 0
    xy = (torch.rand(1, 8, 2, dtype=torch.float64) * torch.tensor([28.0, 24.0])).requires_grad_()
    faces = torch.tensor([[0, 1, 2], [3, 4, 5], [5, 6, 7]])
    contour = torch.ones(1, 3, 3, dtype=torch.bool)
    fn = lambda p: soft_silhouette(p, faces, contour, face_index, aggregate=aggregate, compiled=True)  # noqa: E731
    assert torch.autograd.gradcheck(fn, (xy,), eps=1e-6, atol=1e-6)


def test_soft_mask_gradient_recovers_a_shift(brick, brick_gt_pose, camera_K):
    """Render 3 px off a target silhouette: the gradient on t points back, and a 1 px step along it helps.

    The target is the soft mask at the target pose, so the loss is minimal there. (Against a *hard* target mask
    the soft band outside the silhouette is itself a cost, and the sum of squares then mostly asks to shrink the
    silhouette by moving away, +z, which would make this check about the loss, not the renderer.)
    """
    R, t0 = (torch.tensor(x) for x in brick_gt_pose)
    full = render_mesh(brick, R, t0, camera_K, 640, 480)
    rows, cols = torch.nonzero(full.hard_mask[0], as_tuple=True)
    side = float(max(cols.max() - cols.min(), rows.max() - rows.min())) * 1.4
    box = (float(cols.float().mean()) - side / 2, float(rows.float().mean()) - side / 2, side, side)
    target = render_mesh(brick, R, t0, camera_K, 640, 480, crop=box, size=128).soft_mask
    px_per_m = 128 / side * camera_K[0, 0] / float(t0[2])

    def loss_grad(t):
        t = t.clone().requires_grad_(True)
        out = render_mesh(brick, R, t, camera_K, 640, 480, crop=box, size=128)
        loss = ((out.soft_mask - target) ** 2).sum()
        loss.backward()
        return loss.item(), t.grad

    for axis in (0, 1):
        for sign in (1, -1):
            offset = torch.zeros(3, dtype=t0.dtype)
            offset[axis] = sign * 3 / px_per_m
            loss, g = loss_grad(t0 + offset)
            assert loss > 50
            assert sign * g[axis] > 0  # descent moves back towards the target
            assert abs(g[axis]) > 3 * abs(g[1 - axis]) and abs(g[axis]) > 3 * abs(g[2])
            step = -g / g.norm() / px_per_m  # 1 window pixel
            loss_after, _ = loss_grad(t0 + offset + step)
            assert loss_after < 0.8 * loss
            assert abs(float((offset + step)[axis])) < abs(float(offset[axis]))


def test_the_product_band_is_the_same_bits_on_one_thread_and_two(brick, brick_gt_pose, camera_K):
    """With two torch threads the product band's halves run side by side: values and gradients equal the one-thread
    run's bit for bit, for a full-frame brick (over the size that is split) in a batch of two."""
    from poserefine.render import cpu_kernels

    R, t = brick_gt_pose
    rm = RenderMesh.from_mesh(brick)
    Rb = torch.tensor(np.stack([R, R @ cv2.Rodrigues(np.array([0.3, -0.2, 0.1]))[0]]), dtype=torch.float32)
    tb = torch.tensor(np.stack([t, t + [0.005, 0.0, 0.02]]), dtype=torch.float32)
    K = torch.tensor(camera_K, dtype=torch.float32)[None].expand(2, 3, 3)
    vc = transform_points(Rb, tb, rm.vertices)
    face_index = rasterize(rm.vertices, rm.faces, Rb, tb, K, 640, 480)
    contour = contour_edges(front_facing(vc, rm.faces), rm.neighbors)
    assert int(contour.sum()) > cpu_kernels._MIN_SPLIT_SEGMENTS
    weights = torch.rand(2, 480, 640, generator=torch.Generator().manual_seed(0))
    results = []
    before = torch.get_num_threads()
    try:
        for threads in (1, 2):
            torch.set_num_threads(threads)
            xy = project_points(vc, K).detach().requires_grad_(True)
            soft = soft_silhouette(xy, rm.faces, contour, face_index, aggregate="product", compiled=True)
            (soft * weights).sum().backward()
            results.append((soft.detach(), xy.grad))
    finally:
        torch.set_num_threads(before)
    assert ((results[0][0] > 0) & (results[0][0] < 1)).sum() > 5000
    assert torch.equal(results[0][0], results[1][0]) and torch.equal(results[0][1], results[1][1])
    assert cpu_kernels._SECOND_THREAD is not None  # the two-thread run did use the second thread
