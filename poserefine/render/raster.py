"""Visibility: which face is seen at each pixel centre (non-differentiable), by a torch z-buffer or by Open3D rays.

Both backends answer the same question for the pixel centres ``(u + 0.5, v + 0.5)`` of the output window: the nearest
front-facing triangle hit by the ray through the centre, with ``z > near``.

* ``"torch"``: per-face pixel bounding boxes are enumerated in chunks (never a pixels x faces tensor), the pixel
  centre is tested against the face's edge functions, and the nearest face wins a ``scatter_reduce("amin")`` on a
  packed int64 key ``(float32 bits of z) << 32 | face id`` (the bits of a positive float sort like the float). Runs on
  CPU and CUDA.
* ``"open3d"``: Embree ray casting (``open3d.t.geometry.RaycastingScene``). The scene is built once in the **model**
  frame and the rays are moved into the model frame (origin ``-R^T t``, direction ``R^T d``), so a new pose costs no
  rebuild. Rays are cast only inside the projected bounding box of the mesh. Back faces are culled by continuing the
  rays that hit one. CPU only.

Culling sign: faces are counter-clockwise seen from outside, so a face is front-facing when its outward normal
``n = (v1 - v0) x (v2 - v0)`` points to the camera, ``dot(v0_cam, n_cam) < 0``. In OpenCV image coordinates (y down)
the projection of a front face is then **clockwise**: its signed area ``(x1 - x0)(y2 - y0) - (x2 - x0)(y1 - y0)`` is
negative (``tests/render/test_raster.py::test_culling_sign`` pins this down).
"""

from __future__ import annotations

from typing import Literal

import numpy as np
import torch
from torch import Tensor

from ..geometry import project_points, transform_points

__all__ = ["rasterize", "Raycaster", "resolve_backend", "bbox_pixels", "signed_area", "take_rows", "Backend", "DEFAULT_NEAR"]

Backend = Literal["auto", "torch", "open3d"]

DEFAULT_NEAR = 1e-3  # metres; geometry closer than 1 mm to the camera plane is dropped
_MAX_PAIRS = 1 << 21  # face-pixel candidates per chunk of the torch rasterizer (a few tens of MB of temporaries)
_INT64_MAX = torch.iinfo(torch.int64).max


def _open3d_available() -> bool:
    try:
        import open3d  # noqa: F401
    except Exception:  # a broken open3d install must not break rendering on the torch backend
        return False
    return True


def resolve_backend(backend: Backend, device: torch.device) -> str:
    """``"auto"`` means Open3D on CPU when it imports, torch otherwise; Open3D on a CUDA device is an error."""
    if backend not in ("auto", "torch", "open3d"):
        raise ValueError(f"unknown backend {backend!r}; use 'auto', 'torch' or 'open3d'")
    if backend == "auto":
        return "open3d" if device.type == "cpu" and _open3d_available() else "torch"
    if backend == "open3d" and device.type != "cpu":
        raise ValueError("the open3d backend runs on CPU only; use backend='torch' for CUDA tensors")
    return backend


def bbox_pixels(u0: Tensor, u1: Tensor, v0: Tensor, v1: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """Enumerate the pixels of many integer boxes ``[u0, u1) x [v0, v1)`` without loops.

    Args:
        u0, u1, v0, v1: ``(M,)`` int64; empty boxes are allowed.

    Returns:
        ``(item, u, v)``, each ``(P,)`` int64 with ``P`` the total box area; ``item`` says which box.
    """
    nx = (u1 - u0).clamp(min=0)
    n = nx * (v1 - v0).clamp(min=0)
    total = int(n.sum())
    item = torch.repeat_interleave(torch.arange(len(n), device=n.device), n, output_size=total)
    start = torch.cumsum(n, 0) - n
    local = torch.arange(total, device=n.device) - take_rows(start, item)
    nxi = take_rows(nx, item)
    return item, take_rows(u0, item) + local % nxi, take_rows(v0, item) + torch.div(local, nxi, rounding_mode="floor")


def take_rows(x: Tensor, index: Tensor) -> Tensor:
    """``x[index]`` along dim 0 for an integer index of any shape; ``index_select`` is several times faster than
    advanced indexing for row gathers on CPU, and its backward is a plain ``index_add``."""
    return x.index_select(0, index.reshape(-1)).reshape(*index.shape, *x.shape[1:])


def _chunks(counts: Tensor, max_pairs: int) -> list[tuple[int, int]]:
    """Split items into consecutive ranges of at most ``max_pairs`` pairs (an item larger than that goes alone)."""
    csum = torch.cumsum(counts, 0).cpu()
    out, start, done = [], 0, 0
    n = len(csum)
    while start < n:
        end = int(torch.searchsorted(csum, done + max_pairs, right=True))
        end = max(end, start + 1)
        out.append((start, end))
        done = int(csum[end - 1])
        start = end
    return out


def _edge_functions(tri: Tensor, px: Tensor, py: Tensor) -> Tensor:
    """``(P, 3)`` edge functions of ``(P, 3, 2)`` triangles at points ``(P,)``: twice the signed sub-triangle areas.

    ``e_k`` is opposite vertex ``k``; they sum to the signed area of the triangle, and ``e_k / sum`` are the
    screen-space barycentrics.
    """
    qx = tri[..., 0] - px[:, None]
    qy = tri[..., 1] - py[:, None]
    qx1, qy1 = qx.roll(-1, 1), qy.roll(-1, 1)
    qx2, qy2 = qx.roll(-2, 1), qy.roll(-2, 1)
    return qx1 * qy2 - qy1 * qx2


def signed_area(tri: Tensor) -> Tensor:
    """Twice the signed area of ``(..., 3, 2)`` image triangles; negative for front faces (y-down image)."""
    d1 = tri[..., 1, :] - tri[..., 0, :]
    d2 = tri[..., 2, :] - tri[..., 0, :]
    return d1[..., 0] * d2[..., 1] - d2[..., 0] * d1[..., 1]


def _rasterize_torch(
    verts_cam: Tensor, faces: Tensor, K: Tensor, width: int, height: int, cull_backfaces: bool, near: float
) -> Tensor:
    B, V = verts_cam.shape[:2]
    F = faces.shape[0]
    dev = verts_cam.device
    xy = project_points(verts_cam, K)
    z = verts_cam[..., 2]
    flat = (torch.arange(B, device=dev)[:, None, None] * V + faces[None]).reshape(-1)
    tri = take_rows(xy.reshape(B * V, 2), flat).reshape(B * F, 3, 2)
    tz = take_rows(z.reshape(B * V), flat).reshape(B * F, 3)
    area = signed_area(tri)
    keep = (tz.min(1).values > near) & (area != 0)
    if cull_backfaces:
        keep &= area < 0
    lo = tri.min(1).values
    hi = tri.max(1).values
    # pixel u's centre u + 0.5 lies in [xmin, xmax]  <=>  ceil(xmin - 0.5) <= u <= floor(xmax - 0.5)
    u0 = torch.ceil(lo[:, 0] - 0.5).clamp(0, width)
    u1 = (torch.floor(hi[:, 0] - 0.5) + 1).clamp(0, width)
    v0 = torch.ceil(lo[:, 1] - 0.5).clamp(0, height)
    v1 = (torch.floor(hi[:, 1] - 0.5) + 1).clamp(0, height)
    keep &= (u1 > u0) & (v1 > v0)
    idx = torch.nonzero(keep).squeeze(1)
    u0, u1, v0, v1 = (take_rows(a, idx).long() for a in (u0, u1, v0, v1))
    tri, tz, sgn = take_rows(tri, idx), take_rows(tz, idx), torch.sign(take_rows(area, idx))
    counts = (u1 - u0) * (v1 - v0)

    zbuf = torch.full((B * height * width,), _INT64_MAX, dtype=torch.int64, device=dev)
    for s, e in _chunks(counts, _MAX_PAIRS):
        item, u, v = bbox_pixels(u0[s:e], u1[s:e], v0[s:e], v1[s:e])
        item_g = item + s
        t_ = take_rows(tri, item_g)
        ef = _edge_functions(t_, u.to(t_.dtype) + 0.5, v.to(t_.dtype) + 0.5)
        inside = ((ef * sgn[item_g, None]) >= 0).all(1)
        ef, item_g, u, v = ef[inside], item_g[inside], u[inside], v[inside]
        # perspective-correct depth: 1/z is affine in screen space
        zpix = ef.sum(1) / (ef / take_rows(tz, item_g)).sum(1)
        bf = take_rows(idx, item_g)
        b, f = torch.div(bf, F, rounding_mode="floor"), bf % F
        key = (zpix.float().view(torch.int32).long() << 32) | f
        zbuf.scatter_reduce_(0, (b * height + v) * width + u, key, reduce="amin")
    face = torch.where(zbuf == _INT64_MAX, torch.full_like(zbuf, -1), zbuf & 0xFFFFFFFF)
    return face.reshape(B, height, width)


class Raycaster:
    """An Open3D ray-casting scene of a model-frame mesh plus its face normals (for culling)."""

    def __init__(self, vertices: Tensor, faces: Tensor):
        import open3d as o3d

        v = vertices.detach().cpu().float().numpy()
        f = faces.cpu().numpy()
        self.scene = o3d.t.geometry.RaycastingScene()
        self.scene.add_triangles(o3d.core.Tensor(np.ascontiguousarray(v)), o3d.core.Tensor(f.astype(np.uint32)))
        tri = v[f]
        self.normals = torch.from_numpy(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]).astype(np.float32))
        self.invalid_id = self.scene.INVALID_ID

    def cast(self, rays: Tensor) -> tuple[Tensor, Tensor]:
        """Cast ``(N, 6)`` float32 CPU rays (origin, direction); returns ``t_hit (N,)`` and face ids ``(N,)`` (-1 miss)."""
        import open3d as o3d

        hit = self.scene.cast_rays(o3d.core.Tensor.from_numpy(rays.contiguous().numpy()))
        prim = torch.from_numpy(hit["primitive_ids"].numpy().astype(np.int64))
        t_hit = torch.from_numpy(hit["t_hit"].numpy())
        prim[prim == self.invalid_id] = -1
        return t_hit, prim


def _window_boxes(verts_cam: Tensor, K: Tensor, width: int, height: int, near: float) -> list[tuple[int, int, int, int]]:
    """Per batch element, the pixel box ``(u0, u1, v0, v1)`` that can see the mesh (the whole window if it straddles
    the camera plane, where projections are meaningless)."""
    xy = project_points(verts_cam, K)
    lo = torch.floor(xy.min(1).values).long()
    hi = torch.ceil(xy.max(1).values).long() + 1
    behind = verts_cam[..., 2].min(1).values <= near
    boxes = []
    for b in range(verts_cam.shape[0]):
        if bool(behind[b]):
            boxes.append((0, width, 0, height))
            continue
        u0, v0 = (int(x) for x in lo[b].clamp(min=0))
        u1, v1 = int(hi[b, 0].clamp(max=width)), int(hi[b, 1].clamp(max=height))
        boxes.append((u0, max(u0, u1), v0, max(v0, v1)))
    return boxes


def _rasterize_open3d(
    raycaster: Raycaster,
    verts_cam: Tensor,
    R: Tensor,
    t: Tensor,
    K: Tensor,
    width: int,
    height: int,
    cull_backfaces: bool,
    near: float,
    max_layers: int = 8,
) -> Tensor:
    B = verts_cam.shape[0]
    Kinv = torch.linalg.inv(K.double()).float()
    R32, t32 = R.float(), t.float()
    origin_m = -(t32[:, None, :] @ R32)[:, 0]  # -R^T t, as row vectors
    pix_list, ray_list = [], []
    for b, (u0, u1, v0, v1) in enumerate(_window_boxes(verts_cam, K, width, height, near)):
        if u1 <= u0 or v1 <= v0:
            continue
        vv, uu = torch.meshgrid(torch.arange(v0, v1), torch.arange(u0, u1), indexing="ij")
        uv1 = torch.stack([uu.float() + 0.5, vv.float() + 0.5, torch.ones(uu.shape)], -1).reshape(-1, 3)
        d_cam = uv1 @ Kinv[b].T  # z = 1, so the hit parameter is the camera-space depth
        d_cam = d_cam / d_cam[:, 2:3]
        d_m = d_cam @ R32[b]  # R^T d as row vectors
        ray_list.append(torch.cat([origin_m[b].expand_as(d_m), d_m], 1))
        pix_list.append(((b * height + vv) * width + uu).reshape(-1))
    face = torch.full((B * height * width,), -1, dtype=torch.int64)
    if not ray_list:
        return face.reshape(B, height, width)
    rays = torch.cat(ray_list)
    pix = torch.cat(pix_list)
    depth = torch.zeros(len(rays))
    prim = torch.full((len(rays),), -1, dtype=torch.int64)
    todo = torch.arange(len(rays))
    cur = rays
    for _ in range(max_layers):
        t_hit, hit = raycaster.cast(cur)
        depth_t = depth[todo] + torch.where(hit >= 0, t_hit, torch.zeros_like(t_hit))
        reject = (hit >= 0) & (depth_t < near)
        if cull_backfaces:
            n = raycaster.normals[hit.clamp(min=0)]
            reject |= (hit >= 0) & ((n * cur[:, 3:]).sum(1) > 0)
        accept = (hit >= 0) & ~reject
        prim[todo[accept]] = hit[accept]
        depth[todo] = depth_t
        if not bool(reject.any()):
            break
        # continue the rejected rays just past the face they hit (Embree's tnear does not apply to a new origin)
        step = t_hit[reject] + 1e-6
        nxt = cur[reject].clone()
        nxt[:, :3] += step[:, None] * nxt[:, 3:]
        depth[todo[reject]] += 1e-6
        todo, cur = todo[reject], nxt
    face[pix] = prim
    return face.reshape(B, height, width)


def rasterize(
    vertices: Tensor,
    faces: Tensor,
    R: Tensor,
    t: Tensor,
    K: Tensor,
    width: int,
    height: int,
    *,
    backend: Backend = "auto",
    cull_backfaces: bool = True,
    near: float = DEFAULT_NEAR,
    raycaster: Raycaster | None = None,
) -> Tensor:
    """Face seen at each pixel centre of the window (z-buffer, back faces culled). Not differentiable.

    Args:
        vertices: ``(V, 3)`` model-frame vertices, metres.
        faces: ``(F, 3)`` int64, counter-clockwise from outside.
        R: ``(B, 3, 3)`` model-to-camera rotations.
        t: ``(B, 3)`` translations, metres.
        K: ``(B, 3, 3)`` intrinsics of the output window.
        width, height: window size in pixels.
        backend: ``"auto"`` (Open3D on CPU when available, else torch), ``"torch"`` or ``"open3d"``.
        cull_backfaces: skip faces whose outward normal points away from the camera.
        near: faces (torch) or hits (open3d) closer than this camera-space z are dropped.
        raycaster: a prebuilt :class:`Raycaster` of ``(vertices, faces)`` to reuse (open3d backend).

    Returns:
        ``(B, H, W)`` int64 face index, -1 where no face is seen.
    """
    if vertices.ndim != 2 or vertices.shape[1] != 3:
        raise ValueError(f"vertices must have shape (V, 3), got {tuple(vertices.shape)}")
    if faces.ndim != 2 or faces.shape[1] != 3:
        raise ValueError(f"faces must have shape (F, 3), got {tuple(faces.shape)}")
    if R.ndim != 3 or R.shape[1:] != (3, 3) or t.shape != (R.shape[0], 3) or K.shape != R.shape:
        raise ValueError(f"need R (B, 3, 3), t (B, 3), K (B, 3, 3); got {tuple(R.shape)}, {tuple(t.shape)}, {tuple(K.shape)}")
    if width <= 0 or height <= 0:
        raise ValueError(f"window must have positive size, got {width} x {height}")
    which = resolve_backend(backend, vertices.device)
    with torch.no_grad():
        verts_cam = transform_points(R, t, vertices.detach().to(R.dtype))
        if which == "torch":
            return _rasterize_torch(verts_cam, faces, K.to(R.dtype), width, height, cull_backfaces, near)
        if raycaster is None:
            raycaster = Raycaster(vertices, faces)
        return _rasterize_open3d(raycaster, verts_cam, R, t, K, width, height, cull_backfaces, near)
