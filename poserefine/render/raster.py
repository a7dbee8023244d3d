"""Visibility: which face is seen at each pixel centre (non-differentiable), by a torch z-buffer or by Open3D rays.

Both backends answer the same question for the pixel centres ``(u + 0.5, v + 0.5)`` of the output window: the nearest
front-facing triangle hit by the ray through the centre, with ``z > near``.

* ``"torch"``: per-face pixel bounding boxes are enumerated in chunks (never a pixels x faces tensor), the pixel
  centre is tested against the face's edge functions, and the nearest face wins a ``scatter_reduce("amin")`` on a
  packed int64 key ``(float32 bits of z) << 32 | face id`` (the bits of a positive float sort like the float). Runs on
  CPU and CUDA.
* ``"compiled"``: the torch z-buffer's test as one compiled loop over faces (numba, :mod:`.cpu_kernels`), culling
  by the per-pose front-face table like ``"open3d"``. CPU only; the fastest there (faster than Open3D's ray cast
  alone: ``benchmarks/render.py``, docs/results.md).
* ``"open3d"``: Embree ray casting (``open3d.t.geometry.RaycastingScene``). The scene is built once in the **model**
  frame and the rays are moved into the model frame (origin ``-R^T t``, direction ``R^T d``), so a new pose costs no
  rebuild. Rays are cast only inside the projected bounding box of the mesh. Back faces are culled by continuing the
  rays that hit one; whether a face is front-facing does not depend on the ray, so it is read from a per-pose
  table (:func:`front_faces_from_pose`, one matrix-vector product). CPU only.

Culling sign: faces are counter-clockwise seen from outside, so a face is front-facing when its outward normal
``n = (v1 - v0) x (v2 - v0)`` points to the camera, ``dot(v0_cam, n_cam) < 0``. In OpenCV image coordinates (y down)
the projection of a front face is then **clockwise**: its signed area ``(x1 - x0)(y2 - y0) - (x2 - x0)(y1 - y0)`` is
negative (``tests/render/test_render_raster.py::test_culling_sign`` pins this down).
"""

from __future__ import annotations

from typing import Literal

import numpy as np
import torch
from torch import Tensor

from ..geometry import project_points, transform_points
from . import cpu_kernels

__all__ = [
    "rasterize",
    "Raycaster",
    "resolve_backend",
    "face_planes",
    "front_faces_from_pose",
    "bbox_pixels",
    "signed_area",
    "edge_functions",
    "take_rows",
    "Backend",
    "DEFAULT_NEAR",
]

Backend = Literal["auto", "torch", "compiled", "open3d"]

DEFAULT_NEAR = 1e-3  # metres; geometry closer than 1 mm to the camera plane is dropped
_MAX_PAIRS = 1 << 21  # face-pixel candidates per chunk of the torch rasterizer (~150 MB of temporaries at most)
_INT64_MAX = torch.iinfo(torch.int64).max


def _open3d_available() -> bool:
    try:
        import open3d  # noqa: F401
    except Exception:  # a broken open3d install must not break rendering on the torch backend
        return False
    return True


def resolve_backend(backend: Backend, device: torch.device) -> str:
    """``"auto"`` means the compiled loop on CPU when numba imports (else Open3D, else torch), torch on CUDA;
    ``"compiled"`` or ``"open3d"`` on a CUDA device is an error."""
    if backend not in ("auto", "torch", "compiled", "open3d"):
        raise ValueError(f"unknown backend {backend!r}; use 'auto', 'torch', 'compiled' or 'open3d'")
    if backend == "auto":
        if device.type != "cpu":
            return "torch"
        return "compiled" if cpu_kernels.AVAILABLE else "open3d" if _open3d_available() else "torch"
    if backend in ("open3d", "compiled") and device.type != "cpu":
        raise ValueError(f"the {backend} backend runs on CPU only; use backend='torch' for CUDA tensors")
    if backend == "compiled" and not cpu_kernels.AVAILABLE:
        raise ValueError("the compiled backend needs numba, which does not import here")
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


def edge_functions(cx: Tensor, cy: Tensor, px: Tensor, py: Tensor) -> Tensor:
    """``(P, 3)`` edge functions of triangles with corners ``(cx, cy)`` ``(P, 3)`` at points ``(px, py)`` ``(P,)``.

    Twice the signed sub-triangle areas: ``e_k`` is opposite corner ``k``; they sum to the signed area of the
    triangle, and ``e_k / sum`` are the screen-space barycentrics.
    """
    qx = cx - px[:, None]
    qy = cy - py[:, None]
    x0, x1, x2 = qx.unbind(1)
    y0, y1, y2 = qy.unbind(1)
    return torch.stack([x1 * y2 - y1 * x2, x2 * y0 - y2 * x0, x0 * y1 - y0 * x1], 1)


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
        ef = edge_functions(t_[..., 0], t_[..., 1], u.to(t_.dtype) + 0.5, v.to(t_.dtype) + 0.5)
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


def face_planes(vertices: Tensor, faces: Tensor) -> tuple[Tensor, Tensor]:
    """Model-frame plane of every face: outward normals ``n = (v1 - v0) x (v2 - v0)`` ``(F, 3)``, offsets ``n . v0``
    ``(F,)``."""
    v = take_rows(vertices.detach(), faces)
    n = torch.cross(v[:, 1] - v[:, 0], v[:, 2] - v[:, 0], dim=1)
    return n, (n * v[:, 0]).sum(1)


def front_faces_from_pose(normals: Tensor, offsets: Tensor, R: Tensor, t: Tensor) -> Tensor:
    """``(B, F)`` bool: the camera centre ``o = -R^T t`` is on the outer side of the face's plane.

    Equivalent to ``dot(v0_cam, n_cam) < 0`` in the camera frame, at the cost of one matrix-vector product per pose,
    and the same for every ray through the face, which is what culling needs.
    """
    origin = -(t[:, None, :].to(normals.dtype) @ R.to(normals.dtype))[:, 0]  # (B, 3)
    if cpu_kernels.serves(normals, floats=True) and offsets.dtype == normals.dtype:
        return torch.from_numpy(cpu_kernels.front_faces(normals.contiguous().numpy(), offsets.contiguous().numpy(),
                                                        origin.contiguous().numpy()))
    return (origin @ normals.T) > offsets


class Raycaster:
    """An Open3D ray-casting scene of a model-frame mesh."""

    def __init__(self, vertices: Tensor, faces: Tensor):
        import open3d as o3d

        v = vertices.detach().cpu().float().numpy()
        f = faces.cpu().numpy()
        self.scene = o3d.t.geometry.RaycastingScene()
        self.scene.add_triangles(o3d.core.Tensor(np.ascontiguousarray(v)), o3d.core.Tensor(f.astype(np.uint32)))

    def cast(self, rays: Tensor) -> tuple[Tensor, Tensor]:
        """Cast ``(N, 6)`` float32 CPU rays (origin, direction).

        Returns ``t_hit (N,)`` and face ids ``(N,)`` int64, -1 for a miss."""
        import open3d as o3d

        hit = self.scene.cast_rays(o3d.core.Tensor.from_numpy(rays.contiguous().numpy()))
        # uint32 ids < 2^31 and INVALID_ID = 2^32 - 1, so the int32 view is the id or -1 without a copy
        prim = torch.from_numpy(hit["primitive_ids"].numpy().view(np.int32)).long()
        return torch.from_numpy(hit["t_hit"].numpy()), prim


def _window_boxes(
    verts_cam: Tensor, K: Tensor, width: int, height: int, near: float
) -> list[tuple[int, int, int, int]]:
    """Per batch element, the pixel box ``(u0, u1, v0, v1)`` that can see the mesh (the whole window if it straddles
    the camera plane, where projections are meaningless)."""
    xy = project_points(verts_cam, K)
    lo = torch.floor(xy.min(1).values).long().clamp(min=0)
    hi = torch.ceil(xy.max(1).values).long() + 1
    hi[:, 0].clamp_(max=width)
    hi[:, 1].clamp_(max=height)
    behind = (verts_cam[..., 2].min(1).values <= near).tolist()
    boxes = []
    for b, ((u0, v0), (u1, v1)) in enumerate(zip(lo.tolist(), hi.tolist())):
        boxes.append((0, width, 0, height) if behind[b] else (u0, max(u0, u1), v0, max(v0, v1)))
    return boxes


def _window_rays(
    boxes: list[tuple[int, int, int, int]], R: Tensor, t: Tensor, K: Tensor
) -> tuple[Tensor, list[tuple[int, int, int, int, int]]]:
    """Model-frame rays through the pixel centres of each box: origin ``-R^T t``, direction ``R^T K^-1 (u, v, 1)``.

    The direction is affine and separable in (u, v), so each box is one broadcast add of a per-column and a per-row
    term. The camera-frame direction has z = 1, so a hit's ray parameter is its camera-space depth.

    Returns ``(rays (N, 6) float32, [(batch, ray offset, ...box)])``.
    """
    Kinv = torch.linalg.inv(K.double()).float()
    Rd = R.float()
    origin = -(t.double()[:, None, :] @ R.double())[:, 0].float()
    n_rays = sum((u1 - u0) * (v1 - v0) for u0, u1, v0, v1 in boxes)
    rays = torch.empty(n_rays, 6, dtype=torch.float32)
    spans, start = [], 0
    for b, (u0, u1, v0, v1) in enumerate(boxes):
        n = (u1 - u0) * (v1 - v0)
        if n == 0:
            continue
        u = torch.arange(u0, u1, dtype=torch.float32) + 0.5
        v = torch.arange(v0, v1, dtype=torch.float32) + 0.5
        ki, r = Kinv[b], Rd[b]
        col = (ki[0, 0] * u)[:, None] * r[0]
        row = (ki[0, 1] * v + ki[0, 2])[:, None] * r[0] + (ki[1, 1] * v + ki[1, 2])[:, None] * r[1] + r[2]
        block = rays[start : start + n].view(v1 - v0, u1 - u0, 6)
        block[..., 3:] = row[:, None, :] + col[None, :, :]
        block[..., :3] = origin[b]
        spans.append((b, start, u0, u1, v0, v1))
        start += n
    return rays, spans


def _rasterize_open3d(
    raycaster: Raycaster,
    verts_cam: Tensor,
    R: Tensor,
    t: Tensor,
    K: Tensor,
    width: int,
    height: int,
    front: Tensor | None,
    near: float,
    max_layers: int = 8,
) -> Tensor:
    B = verts_cam.shape[0]
    F = front.shape[1] if front is not None else 0
    face = torch.full((B, height, width), -1, dtype=torch.int64)
    rays, spans = _window_rays(_window_boxes(verts_cam, K, width, height, near), R, t, K)
    if not spans:
        return face
    ray_base = None
    if front is not None and B > 1:
        sizes = torch.tensor([(u1 - u0) * (v1 - v0) for _, _, u0, u1, v0, v1 in spans])
        ray_base = torch.repeat_interleave(torch.tensor([b * F for b, *_ in spans]), sizes)
    front_flat = None if front is None else front.reshape(-1)

    def rejected(hit: Tensor, depth: Tensor, idx: Tensor | None) -> Tensor:
        # back faces (when culling) and hits closer than the near plane are looked through
        bad = (hit >= 0) & (depth < near)
        if front_flat is not None:
            key = hit.clamp(min=0)
            if ray_base is not None:
                key = key + (ray_base if idx is None else ray_base[idx])
            bad |= (hit >= 0) & ~take_rows(front_flat, key)
        return bad

    depth, prim = raycaster.cast(rays)
    reject = rejected(prim, depth, None)
    if bool(reject.any()):
        todo = torch.nonzero(reject).squeeze(1)
        prim[todo] = -1
        cur = rays[todo]
        acc = depth[todo]
        for _ in range(max_layers):
            # continue just past the rejected face (a new origin, so Embree's own tnear does not help)
            cur[:, :3] += (depth[todo] + 1e-6)[:, None] * cur[:, 3:]
            acc = acc + 1e-6
            t_hit, hit = raycaster.cast(cur)
            depth[todo] = t_hit
            acc = acc + torch.where(hit >= 0, t_hit, torch.zeros_like(t_hit))
            bad = rejected(hit, acc, todo)
            ok = (hit >= 0) & ~bad
            prim[todo[ok]] = hit[ok]
            if not bool(bad.any()):
                break
            todo, cur, acc = todo[bad], cur[bad], acc[bad]
    for b, start, u0, u1, v0, v1 in spans:
        face[b, v0:v1, u0:u1] = prim[start : start + (u1 - u0) * (v1 - v0)].view(v1 - v0, u1 - u0)
    return face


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
    front: Tensor | None = None,
    projected: tuple[Tensor, Tensor, Tensor] | None = None,
) -> Tensor:
    """Face seen at each pixel centre of the window (z-buffer, back faces culled). Not differentiable.

    Args:
        vertices: ``(V, 3)`` model-frame vertices, metres.
        faces: ``(F, 3)`` int64, counter-clockwise from outside.
        R: ``(B, 3, 3)`` model-to-camera rotations.
        t: ``(B, 3)`` translations, metres.
        K: ``(B, 3, 3)`` intrinsics of the output window.
        width, height: window size in pixels.
        backend: ``"auto"`` (on CPU the compiled loop, else Open3D, else torch; torch on CUDA), ``"torch"``,
            ``"compiled"`` or ``"open3d"``.
        cull_backfaces: skip faces whose outward normal points away from the camera.
        near: faces (torch) or hits (open3d) closer than this camera-space z are dropped.
        raycaster: a prebuilt :class:`Raycaster` of ``(vertices, faces)`` to reuse (open3d backend).
        front: optional ``(B, F)`` bool front-facing table for this pose (:func:`front_faces_from_pose`), to share it
            with the caller (compiled and open3d backends; the torch backend culls by the projected winding).
        projected: the vertices at these poses when the caller has them, ``(B, V, 3)`` camera frame, ``(B, V)``
            depths and ``(B, V, 2)`` window points (:func:`~poserefine.render.renderer.camera_vertices`), instead of
            moving and projecting them again.

    Returns:
        ``(B, H, W)`` int64 face index, -1 where no face is seen.
    """
    if vertices.ndim != 2 or vertices.shape[1] != 3:
        raise ValueError(f"vertices must have shape (V, 3), got {tuple(vertices.shape)}")
    if faces.ndim != 2 or faces.shape[1] != 3:
        raise ValueError(f"faces must have shape (F, 3), got {tuple(faces.shape)}")
    if R.ndim != 3 or R.shape[1:] != (3, 3) or t.shape != (R.shape[0], 3) or K.shape != R.shape:
        raise ValueError(
            f"need R (B, 3, 3), t (B, 3), K (B, 3, 3); got {tuple(R.shape)}, {tuple(t.shape)}, {tuple(K.shape)}"
        )
    if width <= 0 or height <= 0:
        raise ValueError(f"window must have positive size, got {width} x {height}")
    which = resolve_backend(backend, vertices.device)
    with torch.no_grad():
        if projected is None:
            verts_cam = transform_points(R, t, vertices.detach().to(R.dtype))
            z, xy = verts_cam[..., 2], None
        else:
            verts_cam, z, xy = (p.detach() for p in projected)
        if which == "torch":
            return _rasterize_torch(verts_cam, faces, K.to(R.dtype), width, height, cull_backfaces, near)
        if which == "compiled":
            xy = (project_points(verts_cam, K.to(R.dtype)) if xy is None else xy).float().contiguous()
            table = None if not cull_backfaces or front is None else front.contiguous().numpy()
            face = cpu_kernels.zbuffer(
                xy.numpy(), z.float().contiguous().numpy(), faces.contiguous().numpy(), table,
                cull_backfaces, near, width, height,
            )
            return torch.from_numpy(face)
        if raycaster is None:
            raycaster = Raycaster(vertices, faces)
        if not cull_backfaces:
            front = None
        elif front is None:
            front = front_faces_from_pose(*face_planes(vertices, faces), R, t)
        elif front.shape != (R.shape[0], faces.shape[0]):
            raise ValueError(f"front must have shape ({R.shape[0]}, {faces.shape[0]}), got {tuple(front.shape)}")
        return _rasterize_open3d(raycaster, verts_cam, R, t, K, width, height, front, near)
