"""Differentiable shading inputs at the covered pixels: perspective-correct barycentrics, depth, attributes.

Only the ``N`` covered pixels are processed, as flat lists (:class:`Fragments`); images are assembled at the end with
:meth:`Fragments.to_image`. Visibility (which face) comes from :func:`~poserefine.render.raster.rasterize` and is a
constant here; everything else is recomputed in torch from the projected vertices, so gradients flow to the vertex
positions and through them to the pose.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor

from . import cpu_kernels
from .raster import edge_functions, take_rows

__all__ = ["Fragments", "fragments", "interpolate"]


@dataclass
class Fragments:
    """The covered pixels of a batch of ``B`` windows of ``H x W`` pixels.

    Attributes:
        index: ``(N,)`` int64 flat pixel index into ``B * H * W`` (row-major, batch first).
        face: ``(N,)`` int64 visible face.
        vertex_ids: ``(N, 3)`` int64 mesh vertex ids of that face.
        bary: ``(N, 3)`` perspective-correct barycentric weights (sum to 1; differentiable).
        depth: ``(N,)`` camera-space z in metres (differentiable).
        shape: ``(B, H, W)``.
    """

    index: Tensor
    face: Tensor
    vertex_ids: Tensor
    bary: Tensor
    depth: Tensor
    shape: tuple[int, int, int]

    @property
    def batch(self) -> Tensor:
        """``(N,)`` batch element of each fragment."""
        _, h, w = self.shape
        return torch.div(self.index, h * w, rounding_mode="floor")

    def to_image(self, values: Tensor, fill: float = 0.0, compiled: bool | None = None) -> Tensor:
        """Scatter ``(N, C)`` per-fragment values into ``(B, C, H, W)`` images, ``fill`` elsewhere (differentiable).

        ``compiled``: one compiled loop each way (:func:`~.cpu_kernels.scatter_planes`; None: for float CPU tensors
        when numba imports) or torch ops (False); the same images.
        """
        if values.ndim != 2 or values.shape[0] != self.index.shape[0]:
            raise ValueError(f"values must have shape ({self.index.shape[0]}, C), got {tuple(values.shape)}")
        if compiled is None:
            compiled = cpu_kernels.serves(values, floats=True)
        if compiled:
            return _CompiledScatter.apply(values, self.index, self.shape, fill)
        b, h, w = self.shape
        out = values.new_full((b * h * w, values.shape[1]), fill)
        out = out.index_put((self.index,), values)
        return out.reshape(b, h, w, -1).permute(0, 3, 1, 2).contiguous()


class _CompiledScatter(torch.autograd.Function):
    """:meth:`Fragments.to_image` as compiled loops: scatter forward, gather backward."""

    @staticmethod
    def forward(ctx, values: Tensor, index: Tensor, shape: tuple[int, int, int], fill: float) -> Tensor:
        ctx.index = index.contiguous().numpy()
        return torch.from_numpy(cpu_kernels.scatter_planes(values.detach().contiguous().numpy(), ctx.index, shape,
                                                           fill))

    @staticmethod
    def backward(ctx, grad: Tensor):
        return torch.from_numpy(cpu_kernels.gather_planes(grad.contiguous().numpy(), ctx.index)), None, None, None


class _CompiledInterpolate(torch.autograd.Function):
    """:func:`interpolate` of ``(V, C)`` attributes as compiled loops, gradient onto barycentrics and attributes."""

    @staticmethod
    def forward(ctx, attributes: Tensor, vertex_ids: Tensor, bary: Tensor) -> Tensor:
        ctx.args = (attributes.detach().to(bary.dtype).contiguous().numpy(), vertex_ids.contiguous().numpy(),
                    bary.detach().contiguous().numpy())
        ctx.attr_dtype = attributes.dtype
        return torch.from_numpy(cpu_kernels.interpolate_rows(*ctx.args))

    @staticmethod
    def backward(ctx, grad: Tensor):
        want_attr = ctx.needs_input_grad[0]
        g_bary, g_attr = cpu_kernels.interpolate_rows_grad(*ctx.args, grad.contiguous().numpy(), want_attr)
        g_attr = None if g_attr is None else torch.from_numpy(g_attr).to(ctx.attr_dtype)
        return g_attr, None, torch.from_numpy(g_bary)


def fragments(xy: Tensor, z: Tensor, faces: Tensor, face_index: Tensor, compiled: bool | None = None) -> Fragments:
    """Perspective-correct barycentrics and depth at the centres of the covered pixels.

    Screen-space barycentrics ``b_k`` (edge functions of the projected triangle at the pixel centre) are corrected
    with the vertex depths, ``w_k = (b_k / z_k) / sum_j (b_j / z_j)``, and ``z = 1 / sum_j (b_j / z_j)``; this is
    exactly the barycentric coordinate of the point where the pixel's ray meets the triangle's plane.

    Args:
        xy: ``(B, V, 2)`` projected vertices in window pixel coordinates (centre of pixel ``u`` at ``u + 0.5``).
        z: ``(B, V)`` camera-space vertex depths, metres.
        faces: ``(F, 3)`` int64.
        face_index: ``(B, H, W)`` int64 from :func:`~poserefine.render.raster.rasterize`, -1 where empty.
        compiled: the compiled CPU loop of :mod:`.cpu_kernels` with its hand-written backward (same values; None:
            whenever the tensors are on CPU and numba imports), or torch ops (False; any device).

    Returns:
        :class:`Fragments` for the pixels with ``face_index >= 0``.
    """
    if xy.ndim != 3 or xy.shape[2] != 2:
        raise ValueError(f"xy must have shape (B, V, 2), got {tuple(xy.shape)}")
    if z.shape != xy.shape[:2]:
        raise ValueError(f"z must have shape {tuple(xy.shape[:2])}, got {tuple(z.shape)}")
    if face_index.ndim != 3 or face_index.shape[0] != xy.shape[0]:
        raise ValueError(f"face_index must have shape ({xy.shape[0]}, H, W), got {tuple(face_index.shape)}")
    B, V = z.shape
    _, H, W = face_index.shape
    if compiled is None:
        compiled = cpu_kernels.serves(xy)
    if compiled:
        dtype = torch.empty(0, dtype=xy.dtype).numpy().dtype
        index, face, b, vid, cx, cy = (torch.from_numpy(a) for a in cpu_kernels.covered_pixels(
            face_index.contiguous().numpy(), faces.contiguous().numpy(), dtype))
        bary, depth = _CompiledFragments.apply(xy, z, b, vid, cx, cy)
    else:
        flat = face_index.reshape(-1)
        index = torch.nonzero(flat >= 0).squeeze(1)
        face = take_rows(flat, index)
        b = torch.div(index, H * W, rounding_mode="floor")
        pix = index - b * (H * W)
        py = torch.div(pix, W, rounding_mode="floor")
        px = pix - py * W
        vid = take_rows(faces, face)
        cx, cy = px.to(xy.dtype) + 0.5, py.to(xy.dtype) + 0.5
        bary, depth = _fragments_tensors(xy, z, b, vid, cx, cy)
    return Fragments(index=index, face=face, vertex_ids=vid, bary=bary, depth=depth, shape=(B, H, W))


def _fragments_tensors(xy: Tensor, z: Tensor, b: Tensor, vid: Tensor, cx: Tensor, cy: Tensor) -> tuple[Tensor, Tensor]:
    """Barycentrics ``(N, 3)`` and depth ``(N,)`` as torch ops (autograd backward)."""
    B, V = z.shape
    g = b[:, None] * V + vid
    # per-channel gathers of 1-D tables: their backward is an index_add each, where slicing a gathered (N, 3, 3)
    # table would allocate and fill a zero tensor of that size per channel
    x, y = xy.unbind(-1)
    tx, ty, inv_z = (take_rows(c.reshape(B * V), g) for c in (x, y, z.reciprocal()))  # (N, 3) each
    ef = edge_functions(tx, ty, cx, cy)
    w = ef * inv_z
    s = w.sum(1, keepdim=True)
    # An edge-on face can be hit by a ray exactly on its line; keep the division finite there.
    tiny = torch.finfo(s.dtype).tiny
    s = torch.where(s.abs() < tiny, torch.full_like(s, tiny), s)
    return w / s, ef.sum(1) / s[:, 0]


class _CompiledFragments(torch.autograd.Function):
    """:func:`_fragments_tensors` as the compiled loops of :mod:`.cpu_kernels` (one pass forward, one backward)."""

    @staticmethod
    def forward(ctx, xy: Tensor, z: Tensor, b: Tensor, vid: Tensor, cx: Tensor, cy: Tensor):
        args = (xy.detach().contiguous().numpy(), z.detach().contiguous().numpy(), b.numpy(),
                vid.contiguous().numpy(), cx.numpy(), cy.numpy())
        ctx.args, ctx.dtype = args, xy.dtype
        bary, depth = cpu_kernels.fragment_weights(*args)
        return torch.from_numpy(bary), torch.from_numpy(depth)

    @staticmethod
    def backward(ctx, g_bary: Tensor, g_depth: Tensor):
        n = ctx.args[3].shape[0]
        # the loop reads float32 or float64 and computes in float64: no converted copies
        gb = np.zeros((n, 3)) if g_bary is None else g_bary.contiguous().numpy()
        gd = np.zeros(n) if g_depth is None else g_depth.contiguous().numpy()
        g_xy, g_z = cpu_kernels.fragment_weights_grad(*ctx.args, gb, gd)
        return torch.from_numpy(g_xy).to(ctx.dtype), torch.from_numpy(g_z).to(ctx.dtype), None, None, None, None


def interpolate(attributes: Tensor, frags: Fragments, compiled: bool | None = None) -> Tensor:
    """Interpolate per-vertex attributes at the fragments with their perspective-correct barycentrics.

    Args:
        attributes: ``(V, C)`` shared by the batch, or ``(B, V, C)`` per batch element.
        frags: from :func:`fragments`.
        compiled: for ``(V, C)`` float attributes on CPU, a compiled loop (:func:`~.cpu_kernels.interpolate_rows`;
            None: when numba imports) or torch ops (False); the same values.

    Returns:
        ``(N, C)``; differentiable w.r.t. the attributes and the barycentrics.
    """
    usable = (attributes.ndim == 2 and attributes.is_floating_point() and cpu_kernels.serves(attributes)
              and cpu_kernels.serves(frags.bary, floats=True))
    if compiled is None:
        compiled = usable
    elif compiled and not usable:
        raise ValueError("compiled=True needs (V, C) float attributes on CPU and numba")
    if compiled:
        return _CompiledInterpolate.apply(attributes, frags.vertex_ids, frags.bary)
    if attributes.ndim == 2:
        a = take_rows(attributes, frags.vertex_ids)
    elif attributes.ndim == 3 and attributes.shape[0] == frags.shape[0]:
        B, V, C = attributes.shape
        a = take_rows(attributes.reshape(B * V, C), frags.batch[:, None] * V + frags.vertex_ids)
    else:
        raise ValueError(
            f"attributes must have shape (V, C) or ({frags.shape[0]}, V, C), got {tuple(attributes.shape)}"
        )
    return (frags.bary[..., None] * a.to(frags.bary.dtype)).sum(1)
