"""Render a mesh at a batch of poses: rasterize, interpolate, texture/colour, soft silhouette, assemble images."""

from __future__ import annotations

import inspect
from dataclasses import dataclass
from typing import Callable

import numpy as np
import torch
from torch import Tensor, nn

from ..geometry import crop_camera, project_points, transform_points
from ..io.mesh import Mesh
from . import cpu_kernels
from .barycentric import Fragments, fragments, interpolate
from .mesh_data import DEFAULT_MAX_TEXTURE_SIZE, RenderMesh, cached_render_mesh
from .raster import DEFAULT_NEAR, Backend, front_faces_from_pose, rasterize, resolve_backend, take_rows
from .silhouette import DEFAULT_BAND, DIBR_SIGMA_PX2, Aggregate, contour_edges, soft_silhouette
from .texture import sample_texture

__all__ = ["RenderOutput", "Shader", "render", "render_mesh", "Renderer", "window_camera", "camera_vertices"]

Shader = Callable[[Tensor, Fragments, Tensor], Tensor]
"""``shader(albedo (N, 3), fragments, verts_cam (B, V, 3)) -> (N, 3)``: a hook for a lighting term."""


@dataclass
class RenderOutput:
    """A batch of ``B`` renders of an ``H x W`` window.

    Attributes:
        rgb: ``(B, 3, H, W)`` in ``[0, 1]``, 0 on background.
        depth: ``(B, H, W)`` camera-space z in metres, 0 on background.
        soft_mask: ``(B, H, W)`` DIB-R coverage probability (1 on covered pixels).
        hard_mask: ``(B, H, W)`` bool, a face is seen.
        face_index: ``(B, H, W)`` int64 visible face, -1 on background.
        K: ``(B, 3, 3)`` intrinsics of the window (the crop camera for a crop).

    ``rgb`` and ``depth`` are views into one ``(B, 4, H, W)`` buffer (one scatter for both), so for ``B > 1`` they are
    not contiguous: use ``reshape``, not ``view``.
    """

    rgb: Tensor
    depth: Tensor
    soft_mask: Tensor
    hard_mask: Tensor
    face_index: Tensor
    K: Tensor


def _as_tensor(x, dtype: torch.dtype | None, device: torch.device) -> Tensor:
    if isinstance(x, Tensor):
        return x.to(device=device, dtype=dtype if dtype is not None else x.dtype)
    return torch.as_tensor(np.asarray(x), dtype=dtype, device=device)


def _batch_inputs(R, t, K, device: torch.device) -> tuple[Tensor, Tensor, Tensor]:
    """Poses ``(3, 3)``/``(B, 3, 3)``, ``(3,)``/``(B, 3)`` and K ``(3, 3)``/``(B, 3, 3)`` as batched tensors.

    The compute dtype is R's when R is a floating-point tensor (float64 for gradient checks), else float32.
    """
    R = _as_tensor(R, None, device)
    dtype = R.dtype if R.is_floating_point() else torch.float32
    R, t, K = R.to(dtype), _as_tensor(t, dtype, device), _as_tensor(K, dtype, device)
    if R.ndim == 2:
        R = R[None]
    if t.ndim == 1:
        t = t[None]
    if R.ndim != 3 or R.shape[1:] != (3, 3):
        raise ValueError(f"R must have shape (3, 3) or (B, 3, 3), got {tuple(R.shape)}")
    if t.ndim != 2 or t.shape[1] != 3 or t.shape[0] != R.shape[0]:
        raise ValueError(f"t must have shape (3,) or ({R.shape[0]}, 3), got {tuple(t.shape)}")
    if K.ndim == 2:
        K = K[None]
    if K.ndim != 3 or K.shape[1:] != (3, 3) or K.shape[0] not in (1, R.shape[0]):
        raise ValueError(f"K must have shape (3, 3) or ({R.shape[0]}, 3, 3), got {tuple(K.shape)}")
    return R, t, K.expand(R.shape[0], 3, 3)


def window_camera(
    K: Tensor, width: int, height: int, crop: tuple[float, float, float, float] | None = None, size=None
) -> tuple[Tensor, int, int]:
    """Intrinsics and size of the output window.

    Args:
        K: ``(..., 3, 3)`` intrinsics of the full ``width x height`` image.
        crop: ``(x0, y0, w, h)`` box in full-image coordinates, or None for the full image.
        size: output size of the crop, ``S`` or ``(W, H)``; default: the box size rounded.

    Returns:
        ``(K_window, window_width, window_height)``; a crop is a change of K (``geometry.crop_camera``), so the
        window is rendered directly at its resolution, never resized.
    """
    if crop is None:
        if size is not None:
            raise ValueError("size is only meaningful with a crop box")
        return K, int(width), int(height)
    if len(crop) != 4:
        raise ValueError(f"crop must be (x0, y0, w, h), got {crop}")
    if size is None:
        size = (max(1, round(crop[2])), max(1, round(crop[3])))
    out_w, out_h = (size, size) if isinstance(size, int) else (int(size[0]), int(size[1]))
    if out_w <= 0 or out_h <= 0:
        raise ValueError(f"crop output size must be positive, got {size}")
    return crop_camera(K, tuple(float(c) for c in crop), (out_w, out_h)), out_w, out_h


class _CompiledCameraVertices(torch.autograd.Function):
    """:func:`camera_vertices` as the compiled loops of :mod:`.cpu_kernels`, gradient onto R, t and the vertices."""

    @staticmethod
    def forward(ctx, R: Tensor, t: Tensor, K: Tensor, vertices: Tensor, min_depth: float):
        arrays = [x.detach().contiguous().numpy() for x in (R, t, K, vertices)]
        cam, z, xy = cpu_kernels.camera_vertices(*arrays, min_depth)
        ctx.arrays, ctx.cam, ctx.min_depth = arrays, cam, min_depth
        ctx.set_materialize_grads(False)  # an output no loss reaches gets None, not a tensor of zeros
        return torch.from_numpy(cam), torch.from_numpy(z), torch.from_numpy(xy)

    @staticmethod
    def backward(ctx, g_cam: Tensor | None, g_z: Tensor | None, g_xy: Tensor | None):
        R, _, K, vertices = ctx.arrays
        grads = [None if g is None else g.detach().contiguous().numpy() for g in (g_cam, g_z, g_xy)]
        g_R, g_t, g_v = cpu_kernels.camera_vertices_grad(R, K, vertices, ctx.cam, ctx.min_depth, *grads,
                                                         want_vertices=ctx.needs_input_grad[3])
        dtype = torch.float32 if R.dtype == np.float32 else torch.float64
        return (torch.from_numpy(g_R).to(dtype), torch.from_numpy(g_t).to(dtype), None,
                None if g_v is None else torch.from_numpy(g_v).to(dtype), None)


def camera_vertices(R: Tensor, t: Tensor, K: Tensor, vertices: Tensor, min_depth: float = 1e-6,
                    compiled: bool | None = None) -> tuple[Tensor, Tensor, Tensor]:
    """Model vertices in the camera frame of B poses, their depths and their projections into the window.

    Poses are model-to-camera (``X = R v + t``, metres), OpenCV camera; the projection is
    :func:`~poserefine.geometry.project_points` (pixel centres at ``u + 0.5``, depths clamped to ``min_depth`` in
    the division).

    Args:
        R: ``(B, 3, 3)``; t: ``(B, 3)``; K: ``(B, 3, 3)`` window intrinsics; vertices: ``(V, 3)``, all one dtype.
        compiled: on CPU, one compiled loop forward and one backward (:func:`~.cpu_kernels.camera_vertices`; the same
            values to rounding; None: whenever numba imports, the tensors are float CPU tensors and K needs no
            gradient), or ``geometry``'s tensor ops (False; any device).

    Returns:
        ``(B, V, 3)`` camera-frame vertices, ``(B, V)`` their depths and ``(B, V, 2)`` image points; differentiable in
        R, t and the vertices (and K on the tensor path).
    """
    usable = (all(cpu_kernels.serves(x, floats=True) and x.dtype == R.dtype for x in (R, t, K, vertices))
              and not K.requires_grad)
    if compiled is None:
        compiled = usable
    elif compiled and not usable:
        raise ValueError("compiled=True needs float32/float64 CPU tensors of one dtype, numba, and K without grad")
    if compiled:
        return _CompiledCameraVertices.apply(R, t, K, vertices, min_depth)
    cam = transform_points(R, t, vertices)
    return cam, cam[..., 2], project_points(cam, K, min_depth)


def _albedo(mesh: RenderMesh, frags: Fragments) -> Tensor:
    """Flat colour per fragment: texture at the interpolated UV, else vertex colours, else white."""
    if mesh.texture is not None:
        return sample_texture(mesh.texture, interpolate(mesh.uv, frags))
    if mesh.vertex_colors is not None:
        return interpolate(mesh.vertex_colors, frags)
    return frags.bary.new_ones(frags.bary.shape[0], 3)


def _front_faces(mesh: RenderMesh, R: Tensor, t: Tensor, verts_z: Tensor, near: float) -> Tensor:
    """``(B, F)`` front faces with all corners beyond ``near`` (one table for culling and for the contour)."""
    front = front_faces_from_pose(*mesh.face_planes(), R.detach(), t.detach())
    z = verts_z.detach()
    if bool((z.min(1).values <= near).any()):  # rare: only then pay for the per-face test
        front &= take_rows(z.T, mesh.faces).min(1).values.T > near
    return front


def render(
    mesh: RenderMesh,
    R,
    t,
    K,
    width: int,
    height: int,
    *,
    sigma: float = DIBR_SIGMA_PX2,
    band: float = DEFAULT_BAND,
    aggregate: Aggregate = "product",
    backend: Backend = "auto",
    cull_backfaces: bool = True,
    near: float = DEFAULT_NEAR,
    shader: Shader | None = None,
) -> RenderOutput:
    """Render ``mesh`` at ``B`` poses into a ``width x height`` window with intrinsics ``K``.

    Args:
        mesh: a :class:`RenderMesh` (vertices may require grad).
        R: ``(3, 3)`` or ``(B, 3, 3)`` model-to-camera rotation (torch for gradients; numpy is accepted).
        t: ``(3,)`` or ``(B, 3)`` translation, metres.
        K: ``(3, 3)`` or ``(B, 3, 3)`` intrinsics **of the window** (see :func:`window_camera` for crops).
        width, height: window size, pixels.
        sigma: soft-silhouette sigma in squared window pixels (default: official DIB-R, 14.6 px^2).
        band: soft silhouette evaluated up to ``band * sqrt(sigma)`` px from the contour.
        aggregate: ``"product"`` (DIB-R: product over the nearby contour edges) or ``"nearest"`` (the nearest edge
            only, independent of the tessellation); see :func:`~poserefine.render.silhouette.soft_silhouette`.
        backend: visibility backend, ``"auto"`` / ``"compiled"`` / ``"open3d"`` / ``"torch"`` (see :mod:`.raster`).
        cull_backfaces: hide faces seen from behind.
        near: camera-space z below which geometry is dropped, metres.
        shader: optional lighting hook applied to the flat colour of the covered pixels.

    Returns:
        :class:`RenderOutput`; ``rgb``, ``depth`` and ``soft_mask`` are differentiable w.r.t. R, t and the vertices.
    """
    R, t, K = _batch_inputs(R, t, K, mesh.device)
    which = resolve_backend(backend, mesh.device)
    verts_cam, verts_z, xy = camera_vertices(R, t, K, mesh.vertices.to(R.dtype))
    front = _front_faces(mesh, R, t, verts_z, near)
    face_index = rasterize(
        mesh.vertices,
        mesh.faces,
        R,
        t,
        K,
        width,
        height,
        backend=which,
        cull_backfaces=cull_backfaces,
        near=near,
        raycaster=mesh.raycaster() if which == "open3d" else None,
        front=front,
        projected=(verts_cam, verts_z, xy),
    )
    frags = fragments(xy, verts_z, mesh.faces, face_index)
    color = _albedo(mesh, frags)
    if shader is not None:
        color = shader(color, frags, verts_cam)
    image = frags.to_image(torch.cat([color, frags.depth[:, None].to(color.dtype)], 1))  # one scatter for both
    rgb, depth = image.split([3, 1], 1)  # one backward cat, not a zero-filled image per slice
    depth = depth.squeeze(1)
    contour = contour_edges(front, mesh.neighbors)
    soft = soft_silhouette(xy, mesh.faces, contour, face_index, sigma, band, aggregate)
    return RenderOutput(rgb=rgb, depth=depth, soft_mask=soft, hard_mask=face_index >= 0, face_index=face_index, K=K)


# the keyword options of render(), which render_mesh and Renderer pass on
_RENDER_OPTIONS = tuple(p.name for p in inspect.signature(render).parameters.values() if p.kind is p.KEYWORD_ONLY)


def render_mesh(
    mesh: Mesh | RenderMesh,
    R,
    t,
    K,
    width: int,
    height: int,
    crop: tuple[float, float, float, float] | None = None,
    size: int | tuple[int, int] | None = None,
    *,
    max_texture_size: int | None = DEFAULT_MAX_TEXTURE_SIZE,
    device: torch.device | str | None = None,
    **kwargs,
) -> RenderOutput:
    """Render a :class:`~poserefine.io.mesh.Mesh` into the full image or a crop of it.

    Args:
        mesh: the mesh (its render tensors are cached per mesh object) or a :class:`RenderMesh`.
        R, t, K: as in :func:`render`, K of the **full** ``width x height`` image.
        crop: ``(x0, y0, w, h)`` window in full-image coordinates, or None for the full image.
        size: output size of the crop (``S`` or ``(W, H)``), default the box size.
        max_texture_size: textures are downsampled to at most this many texels a side (None: keep).
        device: where to render (default CPU); poses are moved there.
        **kwargs: passed to :func:`render` (sigma, band, aggregate, backend, cull_backfaces, near, shader).
    """
    rmesh = mesh if isinstance(mesh, RenderMesh) else cached_render_mesh(mesh, device, max_texture_size)
    if device is not None and rmesh.device != torch.device(device):
        rmesh = rmesh.to(device)
    K_t = _as_tensor(K, None, rmesh.device)
    K_win, w, h = window_camera(K_t, width, height, crop, size)
    return render(rmesh, R, t, K_win, w, h, **kwargs)


class Renderer(nn.Module):
    """:func:`render_mesh` as a module holding the mesh tensors as buffers (``.to(device)`` moves them).

    Args:
        mesh: the mesh, or a :class:`RenderMesh`.
        max_texture_size: as in :func:`render_mesh`.
        **options: keyword options of :func:`render` for every call (``sigma``, ``band``, ``aggregate``, ``backend``,
            ``cull_backfaces``, ``near``, ``shader``); the others keep :func:`render`'s defaults.
    """

    def __init__(
        self, mesh: Mesh | RenderMesh, *, max_texture_size: int | None = DEFAULT_MAX_TEXTURE_SIZE, **options
    ):
        super().__init__()
        unknown = sorted(set(options) - set(_RENDER_OPTIONS))
        if unknown:
            raise TypeError(f"unknown render options {unknown}; they are {_RENDER_OPTIONS}")
        rm = mesh if isinstance(mesh, RenderMesh) else RenderMesh.from_mesh(mesh, max_texture_size=max_texture_size)
        for name in ("vertices", "faces", "vertex_colors", "uv", "texture", "neighbors"):
            self.register_buffer(name, getattr(rm, name), persistent=False)
        self._mesh = rm
        self.options = options

    def as_render_mesh(self) -> RenderMesh:
        """The :class:`RenderMesh` view of the buffers (rebuilt after ``.to()``, keeping its ray-casting scene)."""
        if self._mesh.vertices is not self.vertices or self._mesh.texture is not self.texture:
            self._mesh = RenderMesh(
                self.vertices, self.faces, self.vertex_colors, self.uv, self.texture, self.neighbors
            )
        return self._mesh

    def forward(self, R, t, K, width: int, height: int, crop=None, size=None) -> RenderOutput:
        """See :func:`render_mesh`; ``K`` is the full-image intrinsics."""
        return render_mesh(self.as_render_mesh(), R, t, K, width, height, crop, size, **self.options)
