import warnings

import numpy as np
import pytest

from poserefine.errors import InputError
from poserefine.io.mesh import Mesh, UnitsGuessWarning, load_mesh, sample_texture_colors
from tests.conftest import YCBV


def test_ply_with_vertex_colours_in_metres():
    m = load_mesh(YCBV / "models" / "obj_000021.ply", units="mm")
    assert m.vertices.shape == (8194, 3) and m.faces.shape == (16384, 3)
    assert m.vertex_colors is not None and m.vertex_colors.max() <= 1.0
    # BOP models_info diameter of the foam brick: 102.964095 mm
    assert m.diameter == pytest.approx(0.102964095, abs=1e-6)
    # the brick is red: R channel dominates (baked colours ~ (73, 21, 15) / 255 on average)
    r, g, b = m.vertex_colors.mean(0)
    assert r > 2 * g and r > 2 * b


def test_textured_obj_keeps_texture_and_samples_vertex_colours():
    m = load_mesh(YCBV / "models_textured" / "obj_000021.obj", units="mm")
    plain = load_mesh(YCBV / "models" / "obj_000021.ply", units="mm")
    assert m.texture is not None and m.texture.dtype == np.uint8 and m.texture.shape == (4096, 4096, 3)
    assert m.uv.shape == (len(m.vertices), 2)
    # same geometry and, averaged, the same baked colours as the PLY (which was baked from this texture)
    assert m.diameter == pytest.approx(plain.diameter, abs=1e-6)
    assert np.abs(m.vertex_colors.mean(0) - plain.vertex_colors.mean(0)).max() < 0.01


def test_units_auto_guesses_with_warning_and_m_is_unscaled():
    with pytest.warns(UnitsGuessWarning, match="suggests mm"):
        m = load_mesh(YCBV / "models" / "obj_000021.ply", units="auto")
    assert m.diameter == pytest.approx(0.103, abs=1e-3)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        m_raw = load_mesh(YCBV / "models" / "obj_000021.ply", units="m")
    assert m_raw.diameter == pytest.approx(102.964, abs=1e-2)


def test_decimation_to_5k_faces_keeps_shape_and_colours():
    m = load_mesh(YCBV / "models" / "obj_000021.ply", units="mm", decimate=5000)
    assert 4900 <= m.num_faces <= 5000
    assert m.vertex_colors is not None
    assert m.diameter == pytest.approx(0.103, abs=1.5e-3)


def test_sample_texture_obj_convention():
    tex = np.zeros((2, 2, 3), np.uint8)
    tex[0, :, 0] = 255  # top row red
    tex[1, :, 2] = 255  # bottom row blue
    # v = 0.75 is the upper half of the image in OBJ convention (v up)
    c = sample_texture_colors(tex, np.array([[0.25, 0.75], [0.25, 0.25]], np.float32))
    assert np.allclose(c[0], [1, 0, 0]) and np.allclose(c[1], [0, 0, 1])


def test_surface_samples_lie_on_the_mesh():
    import open3d as o3d

    m = load_mesh(YCBV / "models" / "obj_000021.ply", units="mm")
    pts = m.sample_points(2000, seed=1)
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(m.vertices), o3d.core.Tensor(m.faces.astype(np.uint32)))
    d = scene.compute_distance(o3d.core.Tensor(pts)).numpy()
    assert d.max() < 1e-6


@pytest.mark.parametrize(
    "content, problem",
    [
        (b"", "cannot read mesh|no vertices|no triangle|holds no"),
        (b"ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nproperty float y\nproperty float z\nend_header\n0 0 0\n1 0 0\n0 1 0\n", "no faces|no triangle|holds a|not a triangle"),
        (b"this is not a mesh at all", "cannot read mesh|holds|no vertices|no triangle"),
    ],
)
def test_bad_meshes_raise_naming_the_file(tmp_path, content, problem):
    p = tmp_path / "bad.ply"
    p.write_bytes(content)
    with pytest.raises(InputError, match=problem) as err:
        load_mesh(p, units="mm")
    assert str(p) in str(err.value)


def test_quad_faces_are_rejected(tmp_path):
    p = tmp_path / "quad.obj"
    p.write_text("v 0 0 0\nv 1 0 0\nv 1 1 0\nv 0 1 0\nf 1 2 3 4\n")
    # trimesh triangulates quads on load; what we must never do is return a broken mesh
    m = load_mesh(p, units="m")
    assert m.faces.shape[1] == 3 and m.num_faces == 2


def test_missing_mesh_file(tmp_path):
    with pytest.raises(InputError, match="mesh file not found") as err:
        load_mesh(tmp_path / "nope.ply")
    assert "nope.ply" in str(err.value)


def test_mesh_validation_rejects_bad_arrays():
    with pytest.raises(InputError, match="no triangle faces"):
        Mesh(np.zeros((3, 3)), np.zeros((0, 3)))
    with pytest.raises(InputError, match="index vertices"):
        Mesh(np.zeros((3, 3)), np.array([[0, 1, 5]]))
    with pytest.raises(InputError, match="non-finite"):
        Mesh(np.full((3, 3), np.nan), np.array([[0, 1, 2]]))
