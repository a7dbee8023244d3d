"""Fixtures for the renderer tests: sample meshes, the sample camera and GT pose, synthetic meshes, and an independent
Open3D reference render (camera-frame scene, rays from ``create_rays_pinhole``)."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from poserefine.geometry import rotvec_to_matrix
from poserefine.io.mesh import Mesh, load_mesh
from tests.conftest import YCBV

FRAME = YCBV / "test" / "000001"


@pytest.fixture(autouse=True)
def _one_torch_thread():
    """Run the renderer tests on one intra-op thread (restored afterwards).

    They are thousands of small ops; on a shared 2-core machine with other busy processes, libgomp's spin-waiting
    second thread loses its core and each parallel op stalls, making the suite ~10x slower. Results do not depend on
    the thread count.
    """
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


@pytest.fixture(scope="session")
def brick() -> Mesh:
    return load_mesh(YCBV / "models" / "obj_000021.ply", units="mm")


@pytest.fixture(scope="session")
def brick_textured() -> Mesh:
    return load_mesh(YCBV / "models_textured" / "obj_000021.obj", units="mm")


@pytest.fixture(scope="session")
def camera_K() -> np.ndarray:
    cam = json.loads((FRAME / "scene_camera.json").read_text())
    return np.asarray(cam["1"]["cam_K"], np.float64).reshape(3, 3)


@pytest.fixture(scope="session")
def brick_gt_pose() -> tuple[np.ndarray, np.ndarray]:
    """GT pose of the foam brick in image 1 (R, t in metres)."""
    gt = json.loads((FRAME / "scene_gt.json").read_text())["1"]
    obj = next(o for o in gt if o["obj_id"] == 21)
    return np.asarray(obj["cam_R_m2c"], np.float64).reshape(3, 3), np.asarray(obj["cam_t_m2c"], np.float64) / 1000.0


def icosphere(subdivisions: int = 2, radius: float = 0.05) -> Mesh:
    """An icosphere (CCW from outside), built by subdividing an icosahedron."""
    p = (1 + 5**0.5) / 2
    v = np.array([[-1, p, 0], [1, p, 0], [-1, -p, 0], [1, -p, 0], [0, -1, p], [0, 1, p], [0, -1, -p], [0, 1, -p],
                  [p, 0, -1], [p, 0, 1], [-p, 0, -1], [-p, 0, 1]], np.float64)
    f = np.array([[0, 11, 5], [0, 5, 1], [0, 1, 7], [0, 7, 10], [0, 10, 11], [1, 5, 9], [5, 11, 4], [11, 10, 2],
                  [10, 7, 6], [7, 1, 8], [3, 9, 4], [3, 4, 2], [3, 2, 6], [3, 6, 8], [3, 8, 9], [4, 9, 5], [2, 4, 11],
                  [6, 2, 10], [8, 6, 7], [9, 8, 1]])
    verts = list(v / np.linalg.norm(v, axis=1, keepdims=True))
    for _ in range(subdivisions):
        cache: dict[tuple[int, int], int] = {}

        def mid(a: int, b: int) -> int:
            key = (min(a, b), max(a, b))
            if key not in cache:
                m = verts[a] + verts[b]
                verts.append(m / np.linalg.norm(m))
                cache[key] = len(verts) - 1
            return cache[key]

        nf = []
        for a, b, c in f:
            ab, bc, ca = mid(a, b), mid(b, c), mid(c, a)
            nf += [[a, ab, ca], [b, bc, ab], [c, ca, bc], [ab, bc, ca]]
        f = np.array(nf)
    verts = np.array(verts) * radius
    colors = 0.5 + 0.5 * verts / radius  # smooth colour field, so rgb gradients exist
    return Mesh(verts, f, vertex_colors=colors, name="icosphere")


def cube(half: float = 0.03) -> Mesh:
    """An axis-aligned cube, 12 faces, CCW from outside, a different colour per corner."""
    v = np.array([[x, y, z] for x in (-half, half) for y in (-half, half) for z in (-half, half)], np.float64)
    quads = [(0, 1, 3, 2), (4, 6, 7, 5), (0, 4, 5, 1), (2, 3, 7, 6), (0, 2, 6, 4), (1, 5, 7, 3)]
    f = []
    for a, b, c, d in quads:
        f += [[a, b, c], [a, c, d]]
    f = np.array(f)
    tri = v[f]
    outward = (np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]) * tri.mean(1)).sum(1)
    assert (outward > 0).all(), "cube faces must be CCW from outside"
    return Mesh(v, f, vertex_colors=(v > 0).astype(np.float64) * 0.8 + 0.1, name="cube")


@pytest.fixture(scope="session")
def sphere_mesh() -> Mesh:
    return icosphere(3)


@pytest.fixture(scope="session")
def cube_mesh() -> Mesh:
    return cube()


def pose(rotvec, t) -> tuple[np.ndarray, np.ndarray]:
    R = rotvec_to_matrix(torch.tensor(rotvec, dtype=torch.float64)).numpy()
    return R, np.asarray(t, np.float64)


def reference_render(mesh: Mesh, R: np.ndarray, t: np.ndarray, K: np.ndarray, width: int, height: int):
    """Independent Open3D render: a camera-frame scene, rays through pixel centres from ``create_rays_pinhole``.

    Returns ``(hit (H, W) bool, depth (H, W) metres)``. No culling: for the closed meshes used here the first hit is
    a front face.
    """
    import open3d as o3d

    verts = (mesh.vertices.astype(np.float64) @ R.T + t).astype(np.float32)
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(verts), o3d.core.Tensor(mesh.faces.astype(np.uint32)))
    rays = o3d.t.geometry.RaycastingScene.create_rays_pinhole(
        o3d.core.Tensor(K), o3d.core.Tensor(np.eye(4)), width, height
    )
    ans = scene.cast_rays(rays)
    hit = ans["primitive_ids"].numpy() != scene.INVALID_ID
    depth = np.where(hit, ans["t_hit"].numpy() * rays.numpy()[..., 5], 0.0)  # ray z component is 1 at unit t
    return hit, depth


@pytest.fixture(scope="session")
def reference():
    return reference_render
