"""The BOP19 errors (VSD, MSSD, MSPD) against values bop_toolkit's definitions give on cases built by hand."""

import math

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from poserefine.eval import bop19 as B
from poserefine.geometry.symmetry import symmetry_transformations

DIAMETER = 0.1
# a camera whose rays are the optical axis to 1e-12: distances equal depths to far below the differences used here
K_NARROW = np.array([[1e6, 0, 0], [0, 1e6, 0], [0, 0, 1]], float)


def test_vsd_by_hand_with_an_occluder_and_missing_depth():
    """One image row of 10 pixels: the model at the truth covers 0-6 at 1.000 m, at the estimate 2-8 at 1.022 m
    (0.22 diameters behind); the test depth sees the object at 1.000 m, an occluder at 0.5 m over pixel 1, no
    measurement at pixel 4, background at 2 m over 7-9.

    bop19 visibility (delta 15 mm): truth visible at 0, 2-6 (pixel 1 hidden; pixel 4 has no depth: visible);
    estimate: 22 mm behind the test surface is hidden except at pixel 4 (no depth) and 7-8 (in front of the
    background), and it takes the truth's visible pixels it covers (2-6): 2-8. Union 0, 2-8 = 8 pixels,
    intersection 2-6 = 5 pixels at 0.22 diameters apart: VSD = (5 + 3) / 8 = 1 for tau <= 0.2 and 3 / 8 above.
    """
    gt, est, test = np.zeros((1, 10)), np.zeros((1, 10)), np.full((1, 10), 2.0)
    gt[0, 0:7], est[0, 2:9], test[0, 0:7] = 1.0, 1.022, 1.0
    test[0, 1], test[0, 4] = 0.5, 0.0
    e = B.vsd_from_depths(test, est, gt, K_NARROW, DIAMETER)
    np.testing.assert_allclose(e, [1.0] * 4 + [3 / 8] * 6, rtol=1e-12)
    # the share of the 10 x 10 (tau, threshold) pairs with VSD < threshold: 6 taus, below thresholds 0.4, 0.45, 0.5
    errs = B.PoseErrors(e, 0.0, 0.0, DIAMETER, 640)
    assert errs.correct()["vsd"].sum() == 18 and errs.average_recalls()["ar_vsd"] == pytest.approx(0.18)
    # the window's offset enters the rays: the same pixels as columns 100-109 of a wide camera give the same VSD
    assert B.vsd_from_depths(test, est, gt, K_NARROW, DIAMETER, x0=100).tolist() == e.tolist()


def test_vsd_of_an_empty_union_is_one():
    zero = np.zeros((3, 3))
    np.testing.assert_array_equal(B.vsd_from_depths(zero, zero, zero, K_NARROW, DIAMETER), np.ones(10))


def test_distance_image_uses_the_pixel_index():
    K = np.array([[100.0, 0, 1.0], [0, 200.0, 0.0], [0, 0, 1]])
    d = B.distance_image(np.full((1, 3), 2.0), K, x0=10, y0=4)
    # pixel u = 10 + i, v = 4: rays ((u - 1) / 100, 4 / 200, 1)
    expected = [2.0 * math.sqrt(((10 + i - 1) / 100) ** 2 + 0.02 ** 2 + 1) for i in range(3)]
    np.testing.assert_allclose(d[0], expected, rtol=1e-14)


def _box_points(a=0.05, b=0.03, c=0.02) -> np.ndarray:
    return np.array([[x, y, z] for x in (-a, a) for y in (-b, b) for z in (-c, c)], float)


def _cylinder_points(r=0.03, h=0.04, n=630) -> np.ndarray:
    """Two rings of ``n`` points: a multiple of 315 maps onto itself under the discretised turns."""
    phi = 2 * math.pi * np.arange(n) / n
    ring = np.stack([r * np.cos(phi), r * np.sin(phi)], 1)
    return np.concatenate([np.c_[ring, np.full(n, h)], np.c_[ring, np.full(n, -h)]])


R_G = Rotation.from_rotvec([0.4, -0.9, 0.3]).as_matrix()
T_G = np.array([0.02, -0.01, 0.6])
K = np.array([[600.0, 0, 320], [0, 600.0, 240], [0, 0, 1]])
HALF_TURN_Z = np.diag([-1.0, -1.0, 1.0, 1.0])


def test_mssd_mspd_of_a_box_with_a_half_turn_symmetry():
    pts = _box_points()
    sym = symmetry_transformations([HALF_TURN_Z])
    none = symmetry_transformations()
    R_e = R_G @ HALF_TURN_Z[:3, :3]  # the box turned half about its z axis: indistinguishable
    assert B.mssd(R_e, T_G, R_G, T_G, pts, *sym) == pytest.approx(0.0, abs=1e-15)
    assert B.mspd(R_e, T_G, R_G, T_G, K, pts, *sym) == pytest.approx(0.0, abs=1e-9)
    # treated as asymmetric: every corner moves to the opposite one in x and y, 2 sqrt(a^2 + b^2)
    assert B.mssd(R_e, T_G, R_G, T_G, pts, *none) == pytest.approx(2 * math.hypot(0.05, 0.03), rel=1e-12)
    # an estimate off by a small turn scores the same as its symmetric twin
    R_off = R_G @ Rotation.from_rotvec([0.05, 0.02, 0.1]).as_matrix()
    twin = R_off @ HALF_TURN_Z[:3, :3]
    assert B.mssd(twin, T_G, R_G, T_G, pts, *sym) == pytest.approx(B.mssd(R_off, T_G, R_G, T_G, pts, *sym), rel=1e-12)
    assert B.mspd(twin, T_G, R_G, T_G, K, pts, *sym) == pytest.approx(B.mspd(R_off, T_G, R_G, T_G, K, pts, *sym),
                                                                      rel=1e-9)


def test_mssd_mspd_of_a_cylinder_with_a_continuous_symmetry():
    pts = _cylinder_points()
    sym = symmetry_transformations(continuous=[{"axis": [0, 0, 1], "offset": [0, 0, 0]}])
    step = 2 * math.pi / 315
    on_grid = R_G @ Rotation.from_rotvec([0, 0, 40 * step]).as_matrix()
    assert B.mssd(on_grid, T_G, R_G, T_G, pts, *sym) == pytest.approx(0.0, abs=1e-12)
    assert B.mspd(on_grid, T_G, R_G, T_G, K, pts, *sym) == pytest.approx(0.0, abs=1e-8)
    # between two grid turns: the nearest is a quarter step away, the chord 2 r sin(step / 8) (0.15 mm)
    off = R_G @ Rotation.from_rotvec([0, 0, 40.25 * step]).as_matrix()
    assert B.mssd(off, T_G, R_G, T_G, pts, *sym) == pytest.approx(2 * 0.03 * math.sin(step / 8), rel=1e-9)
    # symmetric poses score the same: turned about the axis by any grid turn, plus the same error
    R_err = Rotation.from_rotvec([0.03, -0.04, 0.0]).as_matrix()
    a = B.mssd(R_G @ R_err, T_G + 0.002, R_G, T_G, pts, *sym)
    b = B.mssd(R_G @ R_err @ Rotation.from_rotvec([0, 0, 123 * step]).as_matrix(), T_G + 0.002, R_G, T_G, pts, *sym)
    assert a == pytest.approx(b, rel=1e-9)
    # asymmetric: a turn of 40 steps moves every rim point by the chord 2 r sin(20 step)
    none = symmetry_transformations()
    assert B.mssd(on_grid, T_G, R_G, T_G, pts, *none) == pytest.approx(2 * 0.03 * math.sin(20 * step), rel=1e-9)


def test_translation_only_errors_by_hand():
    pts = _box_points()
    none = symmetry_transformations()
    dt = np.array([0.004, 0.0, 0.0])
    assert B.mssd(R_G, T_G + dt, R_G, T_G, pts, *none) == pytest.approx(0.004, rel=1e-12)
    # a shift along x moves each projection by fx dx / z: largest for the nearest corner
    z = (pts @ R_G.T + T_G)[:, 2]
    assert B.mspd(R_G, T_G + dt, R_G, T_G, K, pts, *none) == pytest.approx(600 * 0.004 / z.min(), rel=1e-9)


def test_mspd_thresholds_scale_with_the_image_width():
    # 16 px: below 20..50 px at 640 px width (7 of 10); at 1280 px it counts as 8 px: below 10..50 (9 of 10)
    at_640 = B.PoseErrors(np.zeros(10), 0.0, 16.0, DIAMETER, 640)
    at_1280 = B.PoseErrors(np.zeros(10), 0.0, 16.0, DIAMETER, 1280)
    assert at_640.correct()["mspd"].sum() == 7 and at_1280.correct()["mspd"].sum() == 9
    assert at_1280.average_recalls()["ar"] == pytest.approx((1.0 + 1.0 + 0.9) / 3)
    # MSSD strictly below 0.05..0.5 x diameter: 0.12 d passes from 0.15 on (8 of 10); one equal to a threshold
    # fails it
    assert B.PoseErrors(np.zeros(10), 0.012, 0.0, DIAMETER, 640).correct()["mssd"].sum() == 8
    on_threshold = B.PoseErrors(np.zeros(10), B.MSSD_THRESHOLDS[2], 0.0, 1.0, 640).correct()["mssd"]
    assert on_threshold.tolist() == [False] * 3 + [True] * 7
    # without depth: no VSD, AR over MSSD and MSPD
    rgb = B.PoseErrors(np.full(10, np.nan), 0.0, 16.0, DIAMETER, 640).average_recalls()
    assert math.isnan(rgb["ar_vsd"]) and rgb["ar"] == pytest.approx((1.0 + 0.7) / 2)


@pytest.fixture(scope="module")
def brick(ycbv):
    from tests.conftest import FOAM_BRICK

    inst = next(i for i in ycbv.instances(1, 1) if i.obj_id == FOAM_BRICK)
    frame = ycbv.load_frame(1, 1, with_depth=True)
    model = B.ObjectModel.from_mesh(ycbv.mesh(FOAM_BRICK), ycbv.object_info(FOAM_BRICK).diameter)
    return model, inst.pose, frame


def test_ground_truth_scores_one(brick):
    model, gt, frame = brick
    e = B.pose_errors(model, gt.R, gt.t, gt.R, gt.t, frame.K, 640, frame.depth)
    assert e.vsd.tolist() == [0.0] * 10 and e.mssd == 0.0 and e.mspd == 0.0
    assert e.average_recalls() == {"ar_vsd": 1.0, "ar_mssd": 1.0, "ar_mspd": 1.0, "ar": 1.0}


def test_shortcuts_of_far_estimates(brick):
    model, gt, frame = brick
    far = gt.t + np.array([0.5, 0.0, 0.0])  # the bounding-sphere projections do not overlap
    e = B.pose_errors(model, gt.R, far, gt.R, gt.t, frame.K, 640, frame.depth)
    assert e.vsd.tolist() == [1.0] * 10 and e.mssd == math.inf and e.average_recalls()["ar"] == 0.0


def test_vsd_depth_render_agrees_with_open3d_ray_casting(brick):
    model, gt, frame = brick
    R = np.stack([gt.R, gt.R @ Rotation.from_rotvec([0.2, 0.1, -0.3]).as_matrix()])
    t = np.stack([gt.t, gt.t + [0.01, -0.005, 0.02]])
    ours, box = B.render_depths(model.rmesh, R, t, frame.K, 640, 480)
    rays, box_o3d = B.render_depths(model.rmesh, R, t, frame.K, 640, 480, backend="open3d")
    assert box == box_o3d and ours.shape == (2, box[3], box[2])
    both = (ours > 0) & (rays > 0)
    assert ((ours > 0) != (rays > 0)).sum() <= 0.002 * both.sum()  # pixel centres on an edge may go either way
    assert np.abs(ours[both] - rays[both]).max() < 1e-5  # metres
    # the window is a whole-pixel crop holding every rendered pixel: the full-image render has the same depths
    from poserefine.render import render

    x0, y0, w, h = box
    assert w < 640 and h < 480
    full = render(model.rmesh, R, t, frame.K, 640, 480, cull_backfaces=False).depth.numpy()
    placed = np.zeros_like(full)
    placed[:, y0:y0 + h, x0:x0 + w] = ours
    assert ((full > 0) == (placed > 0)).all() and np.abs(full - placed).max() < 1e-6


def test_vsd_of_an_estimate_behind_the_truth(brick):
    """The test depth is the render at the truth: an estimate 3 cm further is hidden behind it but takes the truth's
    visible pixels it covers, so VSD = 1 at tau 0.05 (every pixel 3 cm = 0.29 diameters off or more along its ray,
    give or take the surface's slope) and, at tau 0.5, the share of the union that only one render covers."""
    model, gt, frame = brick
    shift = gt.t + np.array([0.0, 0.0, 0.03])
    depths, (x0, y0, w, h) = B.render_depths(model.rmesh, np.stack([gt.R, gt.R]), np.stack([shift, gt.t]),
                                             frame.K, 640, 480)
    test = np.zeros((480, 640), np.float32)
    test[y0:y0 + h, x0:x0 + w] = depths[1]
    e = B.vsd(gt.R, shift, gt.R, gt.t, test, frame.K, model)
    est, truth = depths[0] > 0, depths[1] > 0
    assert e[0] == 1.0
    assert e[-1] == pytest.approx(((est | truth).sum() - (est & truth).sum()) / (est | truth).sum(), rel=1e-12)
    assert 0.0 < e[-1] < 0.3
