"""The grid nearest-neighbour search against SciPy's KD-tree: same distances on surfaces, volumes, far queries,
duplicates and degenerate clouds."""

import numpy as np
import pytest
from scipy.spatial import cKDTree

from poserefine.geometry.neighbors import PointGrid


def _cases(rng):
    sphere = rng.normal(size=(2000, 3))
    sphere = 0.05 * sphere / np.linalg.norm(sphere, axis=1, keepdims=True) + [0.0, 0.0, 0.8]
    yield "surface", sphere, sphere + rng.normal(scale=0.01, size=sphere.shape)
    yield "volume", rng.random((1500, 3)), rng.random((700, 3))
    yield "far queries", rng.random((300, 3)), rng.random((200, 3)) * 40 - 20
    line = np.zeros((500, 3))
    line[:, 0] = np.linspace(0, 1, 500)
    yield "a line", line, rng.random((100, 3))
    yield "one point", np.array([[0.1, 0.2, 0.3]]), rng.random((50, 3))
    dup = np.repeat(rng.random((10, 3)), 30, axis=0)
    yield "duplicates", dup, rng.random((100, 3))
    stretched = rng.random((3000, 3)) * [1.0, 1e-3, 1e-3]  # cells capped per axis
    yield "stretched", stretched, rng.random((300, 3)) * [1.0, 1e-3, 1e-3]


def test_grid_finds_the_kd_tree_distances():
    rng = np.random.default_rng(0)
    for name, ref, queries in _cases(rng):
        idx = PointGrid(ref).nearest(queries)
        d_grid = np.linalg.norm(ref[idx] - queries, axis=1)
        d_tree, _ = cKDTree(ref).query(queries, k=1)
        assert idx.dtype == np.int64 and idx.shape == (len(queries),), name
        assert np.allclose(d_grid, d_tree, rtol=0, atol=1e-12), name


def test_bad_inputs_raise():
    with pytest.raises(ValueError, match="non-empty"):
        PointGrid(np.zeros((0, 3)))
    with pytest.raises(ValueError, match="queries"):
        PointGrid(np.zeros((4, 3))).nearest(np.zeros((4, 2)))
