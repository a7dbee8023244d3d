"""Interpolation: perspective-correct depth and attributes, texture lookup, vertex colours vs texture."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from poserefine.io.mesh import Mesh
from poserefine.io.mesh import sample_texture_colors as sample_texture_np
from poserefine.render import RenderMesh, Renderer, fragments, interpolate, render, render_mesh, sample_texture
from poserefine.render.mesh_data import texture_tensor


def _tilted_quad() -> tuple[Mesh, np.ndarray, np.ndarray]:
    """A square 0.2 m wide, strongly tilted (z from 0.3 m to 0.9 m across it), facing the camera."""
    v = np.array([[-0.1, -0.1, 0.3], [0.1, -0.1, 0.9], [0.1, 0.1, 0.9], [-0.1, 0.1, 0.3]], np.float64)
    faces = np.array([[0, 3, 2], [0, 2, 1]])  # normal towards -z: front-facing from the origin
    tri = v[faces]
    assert (np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])[:, 2] < 0).all()
    return Mesh(v, faces, vertex_colors=np.clip(v - v.min(0), 0, 1)), np.eye(3), np.zeros(3)


def test_depth_and_attributes_are_perspective_correct():
    """Interpolated depth and camera-x equal the exact ray-plane intersection (screen-space linear would not)."""
    mesh, R, t = _tilted_quad()
    K = np.array([[300.0, 0, 80], [0, 300.0, 60], [0, 0, 1]])
    rm = RenderMesh.from_mesh(mesh)
    out = render(rm, torch.tensor(R), torch.tensor(t), torch.tensor(K), 160, 120)
    hit = out.hard_mask[0]
    assert hit.sum() > 3000
    # plane through the quad: n . X = c
    v = mesh.vertices.astype(np.float64)
    n = np.cross(v[1] - v[0], v[3] - v[0])
    c = n @ v[0]
    vv, uu = np.nonzero(hit.numpy())
    d = np.stack([(uu + 0.5 - K[0, 2]) / K[0, 0], (vv + 0.5 - K[1, 2]) / K[1, 1], np.ones(len(uu))], 1)
    z_exact = c / (d @ n)
    z = out.depth[0].numpy()[vv, uu]
    assert np.abs(z - z_exact).max() < 1e-9
    # a vertex attribute that is linear on the surface: the camera x coordinate
    verts = torch.tensor(v)
    xy = (verts / verts[:, 2:]) @ torch.tensor(K).T
    frags = fragments(xy[None, :, :2], verts[None, :, 2], rm.faces, out.face_index)
    x_exact = d[:, 0] * z_exact
    assert np.abs(interpolate(verts[:, :1], frags)[:, 0].numpy() - x_exact).max() < 1e-9
    # screen-space (affine) barycentrics, b_k ~ w_k z_k, are visibly wrong on this plane: the check above can fail
    z_k = verts[:, 2][frags.vertex_ids]
    b_screen = frags.bary * z_k
    b_screen = b_screen / b_screen.sum(1, keepdim=True)
    x_screen = (b_screen * verts[:, 0][frags.vertex_ids]).sum(1).numpy()
    assert np.abs(x_screen - x_exact).max() > 1e-3


def test_compiled_fragments_equal_torch_ops_and_gradcheck(brick, brick_gt_pose, camera_K):
    """The compiled loop's barycentrics, depth and hand-written backward against the torch ops (autograd), on a
    batch of two brick views, and against finite differences on a small random case."""
    from poserefine.geometry import project_points, transform_points
    from poserefine.render import rasterize

    R, t = brick_gt_pose
    rm = RenderMesh.from_mesh(brick)
    Rb = torch.tensor(np.stack([R, R.T]))
    tb = torch.tensor(np.stack([t, t + [0.01, 0.0, 0.05]]))
    K = torch.tensor(camera_K)[None].expand(2, 3, 3)
    face_index = rasterize(rm.vertices, rm.faces, Rb.float(), tb.float(), K.float(), 640, 480)
    gen = torch.Generator().manual_seed(0)
    outs = []
    for compiled in (False, True):
        vc = transform_points(Rb, tb, rm.vertices.double()).detach().requires_grad_(True)
        fr = fragments(project_points(vc, K), vc[..., 2], rm.faces, face_index, compiled=compiled)
        w = torch.rand(fr.bary.shape, generator=gen.manual_seed(1), dtype=torch.float64)
        ((fr.bary * w).sum() + (fr.depth * w[:, 0]).sum()).backward()
        outs.append((fr.bary.detach(), fr.depth.detach(), vc.grad))
    assert outs[0][0].shape[0] > 5000
    for a, b in zip(*outs):
        assert torch.allclose(a, b, rtol=1e-9, atol=1e-9)

    xy = (torch.rand(2, 5, 2, dtype=torch.float64, generator=gen) * 8).requires_grad_()
    z = (torch.rand(2, 5, dtype=torch.float64, generator=gen) + 0.5).requires_grad_()
    faces = torch.tensor([[0, 1, 2], [1, 3, 2], [2, 3, 4]])
    fi = torch.randint(-1, 3, (2, 6, 6), generator=gen)
    fn = lambda p, q: (lambda f: (f.bary, f.depth))(fragments(p, q, faces, fi, compiled=True))  # noqa: E731
    assert torch.autograd.gradcheck(fn, (xy, z))


def test_compiled_interpolation_and_images_equal_torch_ops_and_gradcheck():
    """Attributes at the fragments and the fragments' values as images: the compiled loops against the torch ops
    (values and gradients, attributes that require grad included), and against finite differences."""
    from poserefine.render.barycentric import Fragments

    gen = torch.Generator().manual_seed(0)
    B, H, W, V = 2, 7, 9, 6
    index = torch.randperm(B * H * W, generator=gen)[:40]
    vid = torch.randint(0, V, (40, 3), generator=gen)
    bary = torch.rand(40, 3, generator=gen, dtype=torch.float64)
    attr = torch.rand(V, 4, generator=gen, dtype=torch.float64)
    frags = Fragments(index, torch.zeros(40, dtype=torch.long), vid, bary, bary[:, 0], (B, H, W))
    weights = torch.rand(B, 4, H, W, generator=gen, dtype=torch.float64)
    outs = []
    for compiled in (False, True):
        a, b = attr.clone().requires_grad_(True), bary.clone().requires_grad_(True)
        f = Fragments(index, frags.face, vid, b, frags.depth, (B, H, W))
        image = f.to_image(interpolate(a, f, compiled=compiled), fill=0.25, compiled=compiled)
        (image * weights).sum().backward()
        outs.append((image.detach(), a.grad, b.grad))
    assert outs[0][0].shape == (B, 4, H, W) and float(outs[0][0].max()) > 0.25
    for x, y in zip(*outs):
        assert torch.allclose(x, y, rtol=1e-12, atol=1e-12)

    def fn(a, b):
        f = Fragments(index, frags.face, vid, b, frags.depth, (B, H, W))
        return f.to_image(interpolate(a, f, compiled=True), compiled=True)

    assert torch.autograd.gradcheck(fn, (attr.clone().requires_grad_(True), bary.clone().requires_grad_(True)))


def test_texture_lookup_matches_numpy_reference(brick_textured):
    tex = texture_tensor(brick_textured.texture[:512, :512].copy(), max_size=None)
    rng = np.random.default_rng(0)
    uv = rng.uniform(-0.2, 1.2, (2000, 2)).astype(np.float32)
    inside = ((uv > 0.01) & (uv < 0.99)).all(1)  # the numpy reference wraps at exactly 1.0; compare away from it
    ours = sample_texture(tex, torch.from_numpy(uv)).numpy()
    ref = sample_texture_np(brick_textured.texture[:512, :512], uv)
    assert np.abs(ours[inside] - ref[inside]).max() < 1e-5
    wrapped = ((uv < -0.01) | (uv > 1.01)).any(1) & ((uv % 1 > 0.01) & (uv % 1 < 0.99)).all(1)
    assert wrapped.sum() > 100
    assert np.abs(ours[wrapped] - ref[wrapped]).max() < 1e-5


def test_textured_render_matches_vertex_colours(brick, brick_textured, brick_gt_pose, camera_K):
    """The PLY's vertex colours were baked from this texture: the two renders agree on average, not per texel."""
    R, t = (torch.tensor(x) for x in brick_gt_pose)
    crop = (330, 160, 160, 160)
    a = render_mesh(brick, R, t, camera_K, 640, 480, crop=crop, size=128)
    b = render_mesh(brick_textured, R, t, camera_K, 640, 480, crop=crop, size=128)
    both = a.hard_mask & b.hard_mask
    assert both.sum() > 5000
    diff = (a.rgb - b.rgb).abs().permute(0, 2, 3, 1)[both]
    assert diff.mean() < 0.02
    # the texture shows detail the 8k vertex colours cannot: the per-pixel difference is not zero
    assert diff.max() > 0.05
    assert (a.face_index == b.face_index).float().mean() > 0.99  # same geometry, same visibility


def test_texture_is_downsampled_once(brick_textured):
    rm = RenderMesh.from_mesh(brick_textured, max_texture_size=256)
    assert rm.texture.shape == (1, 3, 256, 256) and rm.texture.dtype == torch.float32
    assert 0 <= float(rm.texture.min()) and float(rm.texture.max()) <= 1


def test_untextured_mesh_renders_white(cube_mesh):
    bare = Mesh(cube_mesh.vertices, cube_mesh.faces)
    K = np.array([[300.0, 0, 32], [0, 300, 32], [0, 0, 1]])
    out = render_mesh(bare, np.eye(3), np.array([0, 0, 0.3]), K, 64, 64)
    assert torch.all(out.rgb[0][:, out.hard_mask[0]] == 1)


def test_shader_hook_and_module(brick, brick_gt_pose, camera_K):
    R, t = (torch.tensor(x, dtype=torch.float32) for x in brick_gt_pose)
    crop = (330, 160, 160, 160)
    plain = Renderer(brick)(R, t, camera_K, 640, 480, crop=crop, size=96)
    half = Renderer(brick, shader=lambda albedo, frags, verts_cam: 0.5 * albedo)(R, t, camera_K, 640, 480, crop, 96)
    assert torch.allclose(half.rgb, 0.5 * plain.rgb)
    direct = render_mesh(brick, R, t, camera_K, 640, 480, crop=crop, size=96)
    assert torch.equal(direct.face_index, plain.face_index) and torch.allclose(direct.rgb, plain.rgb)
    assert plain.rgb.shape == (1, 3, 96, 96) and plain.depth.shape == (1, 96, 96)
    assert plain.hard_mask.dtype == torch.bool and plain.face_index.dtype == torch.int64
    assert plain.K.shape == (1, 3, 3)
    with pytest.raises(TypeError, match="unknown render options"):
        Renderer(brick, sigm=2.0)  # a misspelt option fails when the module is built, not at its first call


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_output_dtype_follows_pose(dtype, cube_mesh):
    K = torch.tensor([[300.0, 0, 32], [0, 300, 32], [0, 0, 1]])
    out = render_mesh(cube_mesh, torch.eye(3, dtype=dtype), torch.tensor([0, 0, 0.3], dtype=dtype), K, 64, 64)
    assert out.rgb.dtype == dtype and out.depth.dtype == dtype and out.soft_mask.dtype == dtype


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_compiled_camera_vertices_equal_geometry_and_gradcheck(brick, brick_gt_pose, camera_K, dtype):
    """The compiled transform-and-project loop and its backward against ``geometry``'s tensor ops (autograd) on the
    brick's vertices at two poses, one vertex behind the camera (the depth clamp), with gradients reaching R, t and
    the vertices from all three outputs; and against finite differences in float64."""
    from poserefine.render import camera_vertices

    R, t = brick_gt_pose
    rm = RenderMesh.from_mesh(brick)
    verts = rm.vertices.to(dtype).clone()
    verts[0] = torch.tensor([0.0, 0.0, -2.0], dtype=dtype)  # ends up behind the camera at the first pose
    K = torch.tensor(camera_K, dtype=dtype)[None].expand(2, 3, 3)
    gen = torch.Generator().manual_seed(3)
    outs = []
    for compiled in (False, True):
        Rb = torch.tensor(np.stack([R, R.T]), dtype=dtype).requires_grad_()
        tb = torch.tensor(np.stack([t, t + [0.01, 0.0, 0.05]]), dtype=dtype).requires_grad_()
        v = verts.clone().requires_grad_()
        cam, z, xy = camera_vertices(Rb, tb, K, v, compiled=compiled)
        gen.manual_seed(1)
        weights = [torch.randn(x.shape, generator=gen, dtype=torch.float64).to(dtype) for x in (cam, z, xy)]
        sum((x * w).sum() for x, w in zip((cam, z, xy), weights)).backward()
        outs.append([cam.detach(), z.detach(), xy.detach(), Rb.grad, tb.grad, v.grad])
    assert float(outs[0][1][0, 0]) < 0
    tol = 2e-6 if dtype == torch.float32 else 1e-12
    for a, b in zip(*outs):
        assert float((a - b).abs().max() / b.abs().max()) < tol

    Rs = torch.tensor(np.stack([R, R.T])).requires_grad_()
    ts = torch.tensor(np.stack([t, t + [0.01, 0.0, 0.05]])).requires_grad_()
    vs = (0.05 * torch.randn(12, 3, generator=gen, dtype=torch.float64)).requires_grad_()
    Ks = torch.tensor(camera_K)[None].expand(2, 3, 3)
    assert torch.autograd.gradcheck(lambda a, b, c: camera_vertices(a, b, Ks, c, compiled=True), (Rs, ts, vs))
    with pytest.raises(ValueError, match="K without grad"):
        camera_vertices(Rs, ts, Ks.clone().requires_grad_(), vs, compiled=True)
