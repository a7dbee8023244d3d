"""Symmetry transformations as bop_toolkit's ``misc.get_symmetry_transformations`` (max_sym_disc_step 0.01)."""

import math

import numpy as np
import pytest
from scipy.spatial import cKDTree

from poserefine.geometry.symmetry import symmetry_transformations

# a 180 deg turn about the model z axis, as a models_info entry holds it (translation in metres here)
HALF_TURN_Z = np.array([[-1, 0, 0, 0], [0, -1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]], float)


def test_no_symmetry_is_the_identity_alone():
    R, t = symmetry_transformations()
    assert R.shape == (1, 3, 3) and t.shape == (1, 3)
    np.testing.assert_array_equal(R[0], np.eye(3))
    np.testing.assert_array_equal(t[0], np.zeros(3))


def test_discrete_symmetries_follow_the_identity():
    R, t = symmetry_transformations([HALF_TURN_Z])
    assert len(R) == 2
    np.testing.assert_array_equal(R[1], HALF_TURN_Z[:3, :3])


def test_continuous_symmetry_is_315_turns_about_the_axis_through_the_offset():
    offset = np.array([0.01, -0.02, 0.0])
    R, t = symmetry_transformations(continuous=[{"axis": [0, 0, 2.0], "offset": offset}])
    assert len(R) == math.ceil(math.pi / 0.01) == 315  # the toolkit's discrete_steps_count
    step = 2 * math.pi / 315
    for i in (0, 1, 100, 314):
        c, s = math.cos(i * step), math.sin(i * step)
        np.testing.assert_allclose(R[i], [[c, -s, 0], [s, c, 0], [0, 0, 1]], atol=1e-12)
        np.testing.assert_allclose(t[i], offset - R[i] @ offset, atol=1e-15)
    # a point on the axis stays where it is
    on_axis = offset + np.array([0, 0, 0.05])
    np.testing.assert_allclose(on_axis @ R.transpose(0, 2, 1)[5] + t[5], on_axis, atol=1e-12)


def test_discrete_and_continuous_combine_discrete_major():
    R, t = symmetry_transformations([HALF_TURN_Z], [{"axis": [1, 0, 0], "offset": [0, 0, 0]}])
    assert len(R) == 2 * 315
    Rc = symmetry_transformations(continuous=[{"axis": [1, 0, 0], "offset": [0, 0, 0]}])[0]
    # the toolkit's order: for each discrete one, every continuous one applied after it
    np.testing.assert_allclose(R[315 + 7], Rc[7] @ HALF_TURN_Z[:3, :3], atol=1e-12)
    np.testing.assert_allclose(R[7], Rc[7], atol=1e-12)


def test_every_transformation_maps_a_symmetric_vertex_set_onto_itself():
    # a ring of 315 points about z (the grid of the discretisation), mirrored at z = +-0.03: discrete and continuous
    phi = 2 * math.pi * np.arange(315) / 315
    ring = np.stack([0.04 * np.cos(phi), 0.04 * np.sin(phi), np.zeros(315)], 1)
    pts = np.concatenate([ring + [0, 0, 0.03], ring - [0, 0, 0.03]])
    flip_x = np.diag([1.0, -1.0, -1.0, 1.0])  # 180 deg about x swaps the two rings
    R, t = symmetry_transformations([flip_x], [{"axis": [0, 0, 1], "offset": [0, 0, 0]}])
    tree = cKDTree(pts)
    worst = max(tree.query(pts @ Ri.T + ti)[0].max() for Ri, ti in zip(R, t))
    assert worst == pytest.approx(0.0, abs=1e-12)
