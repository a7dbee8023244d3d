import math

import numpy as np
import pytest
import torch

from poserefine import geometry as G


def random_rotvecs(n: int, seed: int = 0) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    axis = torch.nn.functional.normalize(torch.randn(n, 3, generator=g, dtype=torch.float64), dim=-1)
    angle = torch.rand(n, 1, generator=g, dtype=torch.float64) * (math.pi - 1e-3)
    return axis * angle


def test_rotvec_matrix_round_trip_and_orthonormal():
    rv = random_rotvecs(64)
    R = G.rotvec_to_matrix(rv)
    eye = torch.eye(3, dtype=torch.float64).expand(64, 3, 3)
    assert torch.allclose(R @ R.transpose(-1, -2), eye, atol=1e-12)
    assert torch.allclose(torch.linalg.det(R), torch.ones(64, dtype=torch.float64), atol=1e-12)
    assert torch.allclose(G.matrix_to_rotvec(R), rv, atol=1e-9)


def test_rotvec_known_rotation_about_z():
    R = G.rotvec_to_matrix(torch.tensor([0.0, 0.0, math.pi / 2], dtype=torch.float64))
    # x axis goes to y axis
    assert torch.allclose(R @ torch.tensor([1.0, 0, 0], dtype=torch.float64), torch.tensor([0.0, 1, 0], dtype=torch.float64), atol=1e-12)


def test_rotvec_gradcheck_including_zero():
    for rv in (random_rotvecs(3, 1), torch.zeros(2, 3, dtype=torch.float64)):
        assert torch.autograd.gradcheck(G.rotvec_to_matrix, (rv.clone().requires_grad_(True),))


def test_quaternion_round_trip_and_sign():
    R = G.rotvec_to_matrix(random_rotvecs(64, 2))
    q = G.matrix_to_quaternion(R)
    assert (q[:, 0] >= 0).all()
    assert torch.allclose(G.quaternion_to_matrix(q), R, atol=1e-12)
    assert torch.allclose(G.quaternion_to_matrix(-q), R, atol=1e-12)


def test_project_backproject_inverse_through_pixel_centres():
    K = torch.tensor([[500.0, 0, 320.0], [0, 510.0, 240.0], [0, 0, 1]], dtype=torch.float64)
    depth = torch.zeros(48, 64, dtype=torch.float64)
    depth[10:20, 30:40] = torch.linspace(0.5, 1.5, 100, dtype=torch.float64).reshape(10, 10)
    pts = G.backproject_depth(depth, K)
    assert pts.shape == (100, 3)
    uv = G.project_points(pts, K)
    vs, us = torch.nonzero(depth > 0, as_tuple=True)
    # each point projects onto the centre of the pixel it came from
    assert torch.allclose(uv[:, 0], us.double() + 0.5, atol=1e-9)
    assert torch.allclose(uv[:, 1], vs.double() + 0.5, atol=1e-9)


def test_principal_point_projects_to_cx_cy():
    K = torch.tensor([[600.0, 0, 312.5], [0, 600.0, 241.25], [0, 0, 1]])
    uv = G.project_points(torch.tensor([[0.0, 0.0, 2.0]]), K)
    assert uv.tolist() == [[312.5, 241.25]]


def test_crop_camera_maps_box_to_output_window():
    K = torch.tensor([[500.0, 0, 320.0], [0, 500.0, 240.0], [0, 0, 1]], dtype=torch.float64)
    box = (100.0, 50.0, 200.0, 200.0)
    Kc = G.crop_camera(K, box, 256)
    pts = torch.tensor([[0.1, -0.05, 1.0], [-0.2, 0.1, 2.0]], dtype=torch.float64)
    full = G.project_points(pts, K)
    crop = G.project_points(pts, Kc)
    expected = (full - torch.tensor([100.0, 50.0], dtype=torch.float64)) * 256 / 200
    assert torch.allclose(crop, expected, atol=1e-9)


def test_square_crop_box_is_official_1p5_scale():
    assert G.square_crop_box((10, 20, 40, 20)) == pytest.approx((0.0, 0.0, 60.0, 60.0))


def test_look_at_rotation_is_opencv_frame():
    R = G.look_at_rotation(torch.tensor([0.0, 1.0, 0.0], dtype=torch.float64))
    assert torch.allclose(R[:, 2], torch.tensor([0.0, 1.0, 0.0], dtype=torch.float64))
    assert torch.allclose(torch.linalg.det(R), torch.tensor(1.0, dtype=torch.float64))


def test_bad_shapes_raise():
    with pytest.raises(ValueError, match="last dimension 3"):
        G.rotvec_to_matrix(torch.zeros(4))
    with pytest.raises(ValueError, match=r"\(H, W\)"):
        G.backproject_depth(torch.zeros(2, 3, 4), torch.eye(3))
    with pytest.raises(ValueError, match="positive size"):
        G.crop_camera(torch.eye(3), (0, 0, 0, 10), 64)


def test_rotation_between_takes_a_to_b_and_equals_the_axis_angle_rotation():
    rng = np.random.default_rng(0)
    for _ in range(50):
        a, b = (v / np.linalg.norm(v) for v in rng.normal(size=(2, 3)))
        R = G.rotation_between(a, b)
        axis = np.cross(a, b)
        angle = np.arctan2(np.linalg.norm(axis), a @ b)
        expected = G.rotvec_to_matrix(torch.from_numpy(axis / np.linalg.norm(axis) * angle)).numpy()
        np.testing.assert_allclose(R @ a, b, atol=1e-12)
        np.testing.assert_allclose(R, expected, atol=1e-12)
    np.testing.assert_allclose(G.rotation_between(np.array([0, 0, 1.0]), np.array([0, 0, -1.0])) @ [0, 0, 1], [0, 0, -1], atol=1e-12)
