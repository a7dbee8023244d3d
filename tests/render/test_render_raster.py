"""Visibility: culling sign, agreement with an independent Open3D render, the torch / compiled / open3d backends."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from poserefine.io.mesh import Mesh
from poserefine.render import RenderMesh, face_neighbors, rasterize, render, render_mesh, resolve_backend
from poserefine.geometry import transform_points
from poserefine.render import front_facing
from poserefine.render.raster import face_planes, front_faces_from_pose, signed_area
from tests.render.conftest import pose

BACKENDS = ["open3d", "torch", "compiled"]


def _batched(R, t, K):
    f = lambda x: torch.as_tensor(x, dtype=torch.float32)[None]  # noqa: E731
    return f(R), f(t), f(K)


@pytest.mark.parametrize("backend", BACKENDS)
def test_culling_sign(backend):
    """A triangle CCW seen from the camera side (normal towards the camera) is front-facing; reversed, it is culled.

    In the y-down image that front face projects clockwise: negative signed area.
    """
    # Camera at the origin looking down +z; the normal (v1 - v0) x (v2 - v0) must point to -z (towards the camera).
    v = np.array([[-0.05, -0.05, 0.5], [-0.05, 0.05, 0.5], [0.05, -0.05, 0.5]], np.float32)
    n = np.cross(v[1] - v[0], v[2] - v[0])
    assert n[2] < 0
    K = np.array([[500.0, 0, 32], [0, 500.0, 32], [0, 0, 1]])
    R, t, Kt = _batched(np.eye(3), np.zeros(3), K)
    verts = torch.from_numpy(v)
    front = torch.tensor([[0, 1, 2]])
    back = torch.tensor([[0, 2, 1]])
    xy = Kt[0] @ (verts / verts[:, 2:]).T
    assert signed_area(xy[:2].T[front[0]]) < 0
    kw = dict(backend=backend)
    assert (rasterize(verts, front, R, t, Kt, 64, 64, **kw) == 0).sum() > 500
    assert (rasterize(verts, back, R, t, Kt, 64, 64, **kw) >= 0).sum() == 0
    assert (rasterize(verts, back, R, t, Kt, 64, 64, cull_backfaces=False, **kw) == 0).sum() > 500


def _cases(brick, brick_gt_pose, cube_mesh, sphere_mesh):
    R_gt, t_gt = brick_gt_pose
    R2, _ = pose([0.4, -0.9, 0.3], [0, 0, 0])
    R3, _ = pose([2.0, 0.5, -1.0], [0, 0, 0])
    return [
        ("brick-gt", brick, R_gt, t_gt),
        ("brick-rot", brick, R2 @ R_gt, t_gt + [0.01, -0.02, 0.1]),
        ("brick-near", brick, R3, np.array([-0.03, 0.02, 0.3])),
        ("cube", cube_mesh, *pose([0.5, 0.7, 0.1], [0.02, -0.01, 0.45])),
        ("sphere", sphere_mesh, *pose([0.1, 0.2, 0.3], [-0.05, 0.03, 0.6])),
    ]


@pytest.mark.parametrize("backend", BACKENDS)
def test_matches_open3d_reference(backend, brick, brick_gt_pose, cube_mesh, sphere_mesh, camera_K, reference):
    for name, mesh, R, t in _cases(brick, brick_gt_pose, cube_mesh, sphere_mesh):
        out = render_mesh(mesh, torch.tensor(R), torch.tensor(t), camera_K, 640, 480, backend=backend)
        hit_ref, depth_ref = reference(mesh, R, t, camera_K, 640, 480)
        hit = out.hard_mask[0].numpy()
        assert hit_ref.sum() > 2000, name
        iou = (hit & hit_ref).sum() / (hit | hit_ref).sum()
        assert iou >= 0.995, (name, iou)
        both = hit & hit_ref
        err = np.abs(out.depth[0].detach().numpy()[both] - depth_ref[both])
        assert np.median(err) < 2e-4, (name, np.median(err))
        assert np.percentile(err, 99) < 1e-3, (name, np.percentile(err, 99))
        # depth is 0 exactly where nothing is seen, and rgb too
        assert (out.depth[0][~out.hard_mask[0]] == 0).all() and (out.rgb[0][:, ~out.hard_mask[0]] == 0).all()


def test_backends_agree(brick, brick_gt_pose, sphere_mesh, camera_K):
    R, t = brick_gt_pose
    for mesh in (brick, sphere_mesh):
        tt = t if mesh is brick else np.array([0.0, 0.0, 0.4])
        a = render_mesh(mesh, torch.tensor(R), torch.tensor(tt), camera_K, 640, 480, backend="open3d")
        b = render_mesh(mesh, torch.tensor(R), torch.tensor(tt), camera_K, 640, 480, backend="torch")
        union = a.hard_mask | b.hard_mask
        same = (a.face_index == b.face_index) & union
        # differences can only be pixel centres on a shared edge (either face is right there)
        assert same.sum() / union.sum() > 0.995
        both = a.hard_mask & b.hard_mask
        assert (a.depth - b.depth)[both].abs().max() < 1e-5
        assert (a.soft_mask - b.soft_mask).abs().mean() < 1e-3


@pytest.mark.parametrize("backend", BACKENDS)
def test_open_box_culls_inner_walls(backend, cube_mesh):
    """Looking into a box without its near lid: the inner walls are back faces, culled unless asked otherwise."""
    faces = cube_mesh.faces
    v = cube_mesh.vertices
    centroid_z = v[faces].mean(1)[:, 2]
    lidless = Mesh(v, faces[centroid_z > -0.029])  # drop the two faces of the -z side (towards the camera)
    rm = RenderMesh.from_mesh(lidless)
    K = np.array([[400.0, 0, 64], [0, 400.0, 64], [0, 0, 1]])
    R, t = np.eye(3), np.array([0.0, 0.0, 0.3])
    culled = render(rm, R, t, K, 128, 128, backend=backend)
    full = render(rm, R, t, K, 128, 128, backend=backend, cull_backfaces=False)
    centre = (slice(54, 74), slice(54, 74))  # inside the opening, looking at the far wall's inside
    assert not culled.hard_mask[0][centre].any()
    assert full.hard_mask[0][centre].all()
    far_wall = 0.3 + 0.03
    assert torch.allclose(full.depth[0][centre], torch.full((20, 20), far_wall, dtype=full.depth.dtype), atol=1e-5)


def test_batch_equals_separate_renders(brick, brick_gt_pose, camera_K):
    """Bit for bit, gradients included: batched refinement must not drift from one-pose runs."""
    R, t = brick_gt_pose
    Rs = torch.stack([torch.tensor(R), torch.tensor(pose([0.2, 0.1, 0], [0, 0, 0])[0] @ R), torch.tensor(R)])
    ts = torch.tensor(np.stack([t, t + [0.01, 0, 0.02], t + [0, 0.01, -0.05]])).requires_grad_(True)
    crop = (250, 100, 320, 240)
    batch = render_mesh(brick, Rs, ts, camera_K, 640, 480, crop=crop)
    (batch.rgb.sum() + batch.depth.sum() + batch.soft_mask.sum()).backward()
    for i in range(3):
        ti = ts.detach()[i].clone().requires_grad_(True)
        one = render_mesh(brick, Rs[i], ti, camera_K, 640, 480, crop=crop)
        (one.rgb.sum() + one.depth.sum() + one.soft_mask.sum()).backward()
        assert torch.equal(batch.face_index[i], one.face_index[0])
        assert torch.equal(batch.rgb[i], one.rgb[0]) and torch.equal(batch.depth[i], one.depth[0])
        assert torch.equal(batch.soft_mask[i], one.soft_mask[0])
        assert torch.equal(ts.grad[i], ti.grad)


def test_face_neighbors_weld_uv_seams(brick, brick_textured, cube_mesh):
    # the textured OBJ splits vertices along UV seams; welded, it is as closed as the PLY
    assert len(brick_textured.vertices) > len(brick.vertices)
    assert (face_neighbors(brick_textured.vertices, brick_textured.faces) >= 0).all()
    nb = face_neighbors(cube_mesh.vertices, cube_mesh.faces)
    assert (nb >= 0).all()
    # symmetric: if g is across edge k of f, then f is across some edge of g
    for f in range(len(nb)):
        for g in nb[f]:
            assert f in nb[g]
    open_nb = face_neighbors(cube_mesh.vertices, cube_mesh.faces[2:])
    assert (open_nb < 0).sum() == 4  # the removed quad leaves a square hole of 4 border edges


def test_front_faces_from_pose_matches_camera_frame_test(brick, brick_gt_pose):
    R, t = (torch.tensor(x)[None] for x in brick_gt_pose)
    rm = RenderMesh.from_mesh(brick)
    verts = rm.vertices.double()
    fast = front_faces_from_pose(*face_planes(verts, rm.faces), R, t)
    ref = front_facing(transform_points(R, t, verts), rm.faces)
    assert 0.3 < ref.float().mean() < 0.7
    assert torch.equal(fast, ref)


def test_compiled_backend_equals_torch_zbuffer(brick, brick_gt_pose, sphere_mesh, camera_K):
    """The compiled loop is the torch z-buffer's test in float32: the same face at every pixel, batched or not, in
    a full frame and in a small crop."""
    R, t = brick_gt_pose
    for mesh, tt in ((brick, t), (sphere_mesh, np.array([0.0, 0.0, 0.4]))):
        rm = RenderMesh.from_mesh(mesh)
        Rb = torch.as_tensor(np.stack([R, R.T]), dtype=torch.float32)
        tb = torch.as_tensor(np.stack([tt, tt + [0.01, -0.02, 0.03]]), dtype=torch.float32)
        for K, w, h in ((camera_K, 640, 480), (camera_K * np.array([[0.15], [0.15], [1.0]]), 96, 72)):
            Kb = torch.as_tensor(K, dtype=torch.float32).expand(2, 3, 3)
            ref = rasterize(rm.vertices, rm.faces, Rb, tb, Kb, w, h, backend="torch")
            fast = rasterize(rm.vertices, rm.faces, Rb, tb, Kb, w, h, backend="compiled")
            assert (ref >= 0).sum() > 100
            assert torch.equal(fast, ref)


def test_backend_resolution():
    assert resolve_backend("auto", torch.device("cpu")) == "compiled"
    assert resolve_backend("auto", torch.device("cuda")) == "torch"
    assert resolve_backend("torch", torch.device("cpu")) == "torch"
    for cpu_only in ("open3d", "compiled"):
        with pytest.raises(ValueError, match="CPU only"):
            resolve_backend(cpu_only, torch.device("cuda"))
    with pytest.raises(ValueError):
        resolve_backend("embree", torch.device("cpu"))


def test_bad_shapes_raise(brick, camera_K):
    rm = RenderMesh.from_mesh(brick)
    R, t = np.eye(3), np.array([0, 0, 0.5])
    with pytest.raises(ValueError):
        render(rm, np.eye(3)[:2], t, camera_K, 64, 64)
    with pytest.raises(ValueError):
        render(rm, R, np.zeros(4), camera_K, 64, 64)
    with pytest.raises(ValueError):
        render(rm, np.stack([R, R]), np.stack([t, t, t]), camera_K, 64, 64)
    with pytest.raises(ValueError):
        render(rm, np.stack([R, R]), np.stack([t, t]), np.stack([camera_K] * 3), 64, 64)
    with pytest.raises(ValueError):
        rasterize(rm.vertices, rm.faces[:, :2], *_batched(R, t, camera_K), 64, 64)
    with pytest.raises(ValueError):
        rasterize(rm.vertices, rm.faces, *_batched(R, t, camera_K), 0, 64)
    with pytest.raises(ValueError):
        render_mesh(brick, R, t, camera_K, 640, 480, crop=(0, 0, 10))
    with pytest.raises(ValueError):
        RenderMesh(rm.vertices, rm.faces, vertex_colors=rm.vertex_colors[:10])


def test_compiled_front_faces_and_given_projection_equal_tensor_ops(brick, brick_gt_pose, camera_K):
    """The compiled front-facing table equals the plane test as tensor ops (but for faces seen edge-on, within
    rounding of the plane), and ``rasterize`` given the vertices projected by ``camera_vertices`` returns the faces it
    finds projecting them itself."""
    from poserefine.render import camera_vertices, cpu_kernels

    R, t = brick_gt_pose
    rm = RenderMesh.from_mesh(brick)
    Rb = torch.as_tensor(np.stack([R, R.T, np.eye(3)]), dtype=torch.float32)
    tb = torch.as_tensor(np.stack([t, t + [0.01, -0.02, 0.03], [0.0, 0.0, 0.5]]), dtype=torch.float32)
    normals, offsets = face_planes(rm.vertices, rm.faces)
    fast = front_faces_from_pose(normals, offsets, Rb, tb)
    origin = -(tb[:, None, :] @ Rb)[:, 0]
    margin = origin @ normals.T - offsets
    ref = margin > 0
    edge_on = margin.abs() <= 1e-6 * (origin.norm(dim=1, keepdim=True) * normals.norm(dim=1) + offsets.abs())
    assert cpu_kernels.AVAILABLE and 0.2 < float(ref.float().mean()) < 0.8
    assert torch.equal(fast[~edge_on], ref[~edge_on]) and int(edge_on.sum()) < 10

    K = torch.as_tensor(camera_K, dtype=torch.float32).expand(3, 3, 3)
    given = rasterize(rm.vertices, rm.faces, Rb, tb, K, 640, 480, front=fast,
                      projected=camera_vertices(Rb, tb, K, rm.vertices))
    assert (given >= 0).sum() > 1000
    assert torch.equal(given, rasterize(rm.vertices, rm.faces, Rb, tb, K, 640, 480, front=fast))
