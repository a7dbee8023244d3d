import numpy as np
import pytest

from poserefine.errors import InputError
from poserefine.eval.metrics import rotation_error_deg, translation_error
from poserefine.geometry.pose import Pose, perturb_pose, random_rotation_of_angle


def test_pose_check():
    with pytest.raises(InputError, match="init.csv: pose contains NaN"):
        Pose(np.eye(3), [np.nan, 0, 1]).check("init.csv")
    with pytest.raises(InputError, match="behind the camera"):
        Pose(np.eye(3), [0, 0, -0.5]).check("init.csv")
    with pytest.raises(InputError, match="not a rotation"):
        Pose(np.eye(3) * 2, [0, 0, 1]).check("init.csv")
    assert Pose(np.eye(3), [0, 0, 1]).check().matrix()[2, 3] == 1.0


def test_random_rotation_has_the_asked_angle():
    rng = np.random.default_rng(0)
    for angle in (0.5, 17.0, 90.0, 179.0):
        R = random_rotation_of_angle(angle, rng)
        assert np.allclose(R @ R.T, np.eye(3)) and np.isclose(np.linalg.det(R), 1)
        assert rotation_error_deg(R, np.eye(3)) == pytest.approx(angle, abs=1e-6)


def test_perturbation_errors_fall_in_their_ranges_and_are_seeded():
    gt = Pose(np.eye(3), [0.05, 0.0, 0.6])
    errs = []
    for seed in range(400):
        p = perturb_pose(gt, np.random.default_rng(seed), rot_deg=(10, 20), trans_m=(0.01, 0.03))
        errs.append((rotation_error_deg(p.R, gt.R), translation_error(p.t, gt.t), abs(p.t[2] - gt.t[2]), abs(p.t[0] - gt.t[0])))
    errs = np.array(errs)
    assert errs[:, 0].min() >= 10 and errs[:, 0].max() <= 20
    assert errs[:, 1].min() >= 0.01 and errs[:, 1].max() <= 0.03
    # z weighted by 2: E|dz| / E|dx| = 0.668 / 0.401 = 1.67 for a unit direction
    assert errs[:, 2].mean() > 1.4 * errs[:, 3].mean()
    a = perturb_pose(gt, np.random.default_rng(7))
    b = perturb_pose(gt, np.random.default_rng(7))
    assert np.array_equal(a.R, b.R) and np.array_equal(a.t, b.t)
