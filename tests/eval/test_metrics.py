import math

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from poserefine.eval import metrics as M


@pytest.fixture
def cloud():
    return np.random.default_rng(0).normal(size=(500, 3)) * 0.05


def test_identity_gives_zero(cloud):
    R, t = np.eye(3), np.array([0.1, 0.0, 0.8])
    assert M.add_error(R, t, R, t, cloud) == 0.0
    assert M.adds_error(R, t, R, t, cloud) == 0.0
    assert M.rotation_error_deg(R, R) == 0.0
    assert M.translation_error(t, t) == 0.0


def test_known_rotation_and_translation_errors(cloud):
    R_g, t_g = np.eye(3), np.array([0.0, 0.0, 1.0])
    R_e = Rotation.from_euler("z", 30, degrees=True).as_matrix() @ R_g
    assert M.rotation_error_deg(R_e, R_g) == pytest.approx(30.0, abs=1e-9)
    assert M.rotation_error_deg(Rotation.from_rotvec([0, math.pi, 0]).as_matrix(), R_g) == pytest.approx(180.0)
    t_e = t_g + np.array([0.003, -0.004, 0.0])
    assert M.translation_error(t_e, t_g) == pytest.approx(0.005, abs=1e-12)
    # pure translation: every point moves by exactly |dt|
    assert M.add_error(R_g, t_e, R_g, t_g, cloud) == pytest.approx(0.005, abs=1e-12)


def test_add_of_rotated_ring_is_chord_length():
    theta = np.linspace(0, 2 * np.pi, 360, endpoint=False)
    ring = np.stack([0.05 * np.cos(theta), 0.05 * np.sin(theta), np.zeros_like(theta)], 1)
    R_e = Rotation.from_euler("z", 20, degrees=True).as_matrix()
    t = np.array([0.0, 0.0, 1.0])
    assert M.add_error(R_e, t, np.eye(3), t, ring) == pytest.approx(2 * 0.05 * math.sin(math.radians(10)), rel=1e-9)
    # the rotated ring is the same point set (shifted by 20 samples): ADD-S is 0
    assert M.adds_error(R_e, t, np.eye(3), t, ring) == pytest.approx(0.0, abs=1e-9)


def test_adds_never_exceeds_add(cloud):
    rng = np.random.default_rng(1)
    for _ in range(20):
        R_e = Rotation.random(random_state=rng.integers(1e9)).as_matrix()
        t_e = rng.normal(size=3) * 0.02 + [0, 0, 1]
        add = M.add_error(R_e, t_e, np.eye(3), np.array([0, 0, 1.0]), cloud)
        adds = M.adds_error(R_e, t_e, np.eye(3), np.array([0, 0, 1.0]), cloud)
        assert adds <= add + 1e-12


def test_symmetric_cylinder_rotated_about_axis_scores_adds_zero():
    rng = np.random.default_rng(2)
    # a dense cylinder surface about the model z axis
    phi = np.repeat(np.linspace(0, 2 * np.pi, 720, endpoint=False), 20)
    z = np.tile(np.linspace(-0.05, 0.05, 20), 720)
    pts = np.stack([0.03 * np.cos(phi), 0.03 * np.sin(phi), z], 1)
    R_g = Rotation.random(random_state=3).as_matrix()
    t = np.array([0.05, -0.02, 0.7])
    R_e = R_g @ Rotation.from_euler("z", 77, degrees=True).as_matrix()  # about the object's own axis
    assert M.adds_error(R_e, t, R_g, t, pts) < 2e-4  # below the sampling spacing (0.26 mm)
    assert M.add_error(R_e, t, R_g, t, pts) > 0.03  # ADD sees a 77 degree turn
    assert M.add_or_adds_error(R_e, t, R_g, t, pts, symmetric=True) == M.adds_error(R_e, t, R_g, t, pts)
    assert M.add_or_adds_error(R_e, t, R_g, t, pts, symmetric=False) == M.add_error(R_e, t, R_g, t, pts)


def test_recall_threshold_is_strict():
    assert M.is_correct_add(0.0099, 0.1)
    assert not M.is_correct_add(0.1 * 0.1, 0.1)  # equal to the threshold is a failure
    assert M.is_correct_add(0.019, 0.1, k=0.2)
    assert M.is_correct_5deg5cm(4.99, 0.0499)
    assert not M.is_correct_5deg5cm(5.0, 0.01)
    assert not M.is_correct_5deg5cm(1.0, 0.05)


def test_rotation_error_clips_cosine():
    R = np.eye(3) * (1 + 1e-12)  # trace slightly above 3 from round-off
    assert M.rotation_error_deg(R, np.eye(3)) == 0.0
