"""Second-order steps of the full-size stage: L_geom's Gauss-Newton matrix against the integrals of a plane, the
Levenberg-Marquardt stepper on a known quadratic, and the refiner with them against its optimizer's steps."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from scipy.spatial import cKDTree

from poserefine.eval.metrics import rotation_error_deg, translation_error
from poserefine.geometry import backproject_depth, matrix_to_rotvec, rotvec_to_matrix
from poserefine.geometry.pose import perturb_pose
from poserefine.io.mesh import Mesh
from poserefine.losses import LossWeights
from poserefine.losses.geometric import SensorCloud, pixel_keys
from poserefine.refine import RefineConfig, Refiner
from poserefine.refine.gauss_newton import LevenbergMarquardt, geom_gauss_newton
from poserefine.render import RenderMesh, render
from tests.conftest import benchmark_module


def test_gauss_newton_matrix_of_a_plane_matches_its_integrals():
    """A 0.1 m square facing the camera at 0.5 m, seen 4 mm in front of the observed plane: every rendered point's
    distance is 4 mm, n = z, X - t = (x, y, 0); so H = 2 w / d * mean over the square of J J^T with
    J = (y, -x, 0, 0, 0, 1) (up to the sign of n): H_tz,tz = 2 w / d, H_wx,wx = H_wy,wy = 2 w / d * h^2 / 3, the rest
    0."""
    h, d, w, S = 0.05, 0.004, 100.0, 256
    V = np.array([[-h, -h, 0], [h, -h, 0], [h, h, 0], [-h, h, 0]], np.float32)
    plane = RenderMesh.from_mesh(Mesh(V, np.array([[0, 1, 2], [0, 2, 3]], np.int64), name="square"))
    R, t = torch.eye(3)[None], torch.tensor([[0.0, 0.0, 0.5]])
    K = torch.tensor([[1000.0, 0, S / 2], [0, 1000.0, S / 2], [0, 0, 1]])  # the square: 200 px of the 256
    out = render(plane, R, t, K, S, S, cull_backfaces=False)
    seen = out.hard_mask[0]
    sensor = torch.where(seen, out.depth[0] + d, torch.zeros_like(out.depth[0]))
    points = backproject_depth(sensor, K)
    cloud = SensorCloud(points, cKDTree(points.double().numpy()), pixel_keys(S, S))
    normals = plane.face_planes()[0]  # not of unit length: the matrix normalises the ones it reads
    assert not torch.allclose(normals.norm(dim=1), torch.ones(2))
    H = geom_gauss_newton(out, seen[None].float(), sensor[None], [cloud], R, t, normals, w, max_points=S * S)[0].numpy()
    # without the KD-tree (other devices): the same nearest points by cdist; the normals' length does not count
    H_cdist = geom_gauss_newton(out, seen[None].float(), sensor[None], [SensorCloud(points, None, pixel_keys(S, S))],
                                R, t, 7.0 * normals, w, max_points=S * S)[0].numpy()
    np.testing.assert_allclose(H_cdist, H, rtol=1e-6, atol=1e-9)
    # rows: the images asked for, in that order (here the one image twice)
    both = geom_gauss_newton(out, seen[None].float(), sensor[None], [cloud], R, t, normals, w, rows=[0, 0],
                             max_points=S * S).numpy()
    np.testing.assert_array_equal(both[0], H)
    np.testing.assert_array_equal(both[1], H)
    scale = 2 * w / d
    assert H[5, 5] == pytest.approx(scale, rel=0.01)
    assert H[0, 0] == pytest.approx(scale * h**2 / 3, rel=0.03) and H[1, 1] == pytest.approx(scale * h**2 / 3, rel=0.03)
    off = H.copy()
    off[[0, 1, 5], [0, 1, 5]] = 0
    assert np.abs(off).max() < 0.02 * scale * h**2  # x, y shifts and turns about z do not move the plane


def _quadratic(R, t, R_star, t_star, a=4.0, b=900.0):
    """Loss a |log(R R*^T)|^2 + b |t - t*|^2 with its gradient and Hessian in (left turn, shift)."""
    r = matrix_to_rotvec((R @ R_star.T)[None].double())[0]
    loss = a * float(r @ r) + b * float((t - t_star) @ (t - t_star))
    grad = torch.cat([2 * a * r, 2 * b * (t - t_star)])
    return loss, grad, torch.diag(torch.tensor([2 * a] * 3 + [2 * b] * 3, dtype=torch.float64))


def test_levenberg_marquardt_converges_on_a_quadratic_and_takes_back_a_worse_step():
    R_star, t_star = torch.eye(3, dtype=torch.float64), torch.tensor([0.0, 0.0, 0.5], dtype=torch.float64)
    R = rotvec_to_matrix(torch.tensor([0.004, -0.003, 0.002], dtype=torch.float64))
    t = t_star + torch.tensor([0.001, -0.0005, 0.0008], dtype=torch.float64)
    lm = LevenbergMarquardt()
    for steps in range(1, 30):
        loss, grad, H = _quadratic(R, t, R_star, t_star)
        step = lm.step(0, R, t, loss, grad, H)
        if step.status != "stepping":
            break
        R, t = step.R, step.t
    assert step.status == "converged" and steps < 10, steps
    assert float(matrix_to_rotvec(R[None])[0].norm()) < 1e-4 and float((t - t_star).norm()) < 1e-5
    # a pose whose loss is higher than the accepted one's is taken back: the next step starts from the accepted pose
    # again, shorter (more damping)
    lm = LevenbergMarquardt()
    R0, t0 = rotvec_to_matrix(torch.tensor([0.004, 0.0, 0.0], dtype=torch.float64)), t_star.clone()
    first = lm.step(0, R0, t0, *_quadratic(R0, t0, R_star, t_star))
    again = lm.step(0, first.R, first.t, 1e9, *_quadratic(first.R, first.t, R_star, t_star)[1:])
    assert first.accepted and not again.accepted and again.status == "stepping"
    turn = lambda A: float(matrix_to_rotvec((A @ R0.T)[None])[0].norm())  # noqa: E731
    assert 0 < turn(again.R) < turn(first.R)


@pytest.fixture(scope="module")
def good_start():
    with benchmark_module("good_start") as module:
        yield module


def test_second_order_steps_reach_the_truth_in_fewer_full_size_steps(ycbv, good_start):
    """The box re-rendered at its annotation, one start 3 deg / 5 mm off: the full-size stage's Gauss-Newton steps end
    at least as close to the truth as the optimizer's, in under half their full-size iterations."""
    inst = next(i for i in ycbv.instances(1, 1) if i.obj_id == 8)
    mesh, gt = ycbv.mesh(8), inst.pose
    frame, mask = good_start.rendered_frame(ycbv.load_frame(1, 1), mesh, gt)
    start = perturb_pose(gt, np.random.default_rng(7), (3.0, 3.0), (0.005, 0.005))
    runs = {}
    for fine_step in ("optimizer", "gauss_newton"):
        cfg = RefineConfig(weights=LossWeights(perceptual=0.0), hypotheses=1, fine_step=fine_step)
        r = Refiner(cfg).refine(frame, mesh, start, mask)
        runs[fine_step] = (rotation_error_deg(r.pose.R, gt.R), translation_error(r.pose.t, gt.t),
                           sum(e.stage == "fine" for e in r.iterations), r.status)
    (rot_a, trans_a, fine_a, _), (rot_g, trans_g, fine_g, status) = runs["optimizer"], runs["gauss_newton"]
    assert status == "converged" and fine_g < fine_a / 2, runs
    assert rot_g <= max(rot_a, 0.1) and trans_g <= max(trans_a, 1e-4), runs


def test_a_row_that_no_damping_helps_has_converged_at_a_minimum_and_is_stuck_at_a_kink():
    """Every pose after the first evaluates worse: the row stops at the first pose once its damping passes the cap,
    converged where the undamped step promises a decrease under 0.2 % of the loss, stuck where it promises more
    while its loss was still falling (eight accepted poses' loss falling by 5 %; the rejected evaluations count in the
    last 8), converged again where it had levelled off (0.5 %)."""
    R, t = torch.eye(3, dtype=torch.float64), torch.tensor([0.0, 0.0, 0.5], dtype=torch.float64)
    H = torch.diag(torch.tensor([10.0] * 3 + [1e4] * 3, dtype=torch.float64))
    # promises 0.5 g^2 / H: 5e-5 and 5e-3 of a loss of 1
    for g_t, fallen, expected in ((1.0, 0.05, "converged"), (10.0, 0.05, "stuck"), (10.0, 0.005, "converged")):
        lm = LevenbergMarquardt()
        grad = torch.tensor([0.0, 0.0, 0.0, g_t, 0.0, 0.0], dtype=torch.float64)
        for k in range(8):  # accepted poses, the loss falling by `fallen` over them
            lm.step(0, R, t, 1.0 + fallen * (8 - k) / 8, grad, H)
        step = lm.step(0, R, t, 1.0, grad, H)
        for _ in range(10):
            if step.status != "stepping":
                break
            step = lm.step(0, step.R, step.t, 2.0, grad, H)
        assert step.status == expected and not step.accepted
        assert torch.equal(step.R, R) and torch.equal(step.t, t)  # back at the accepted pose
