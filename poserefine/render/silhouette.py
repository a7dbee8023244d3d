"""DIB-R soft silhouette, evaluated only where it matters: background pixels near the silhouette contour.

DIB-R gives a background pixel the probability ``1 - prod_k (1 - p_k)``, ``p_k = exp(-d_k^2 / sigma)``, of being
covered, ``d_k`` the 2D distance from the pixel centre to projected face ``k``; covered pixels have probability 1.

Here:

* ``sigma`` is in **squared output-window pixels**.
* The product runs over the **contour edges** only: edges between a front face and a back-facing (or culled, or
  missing) one, i.e. the projected outline of the object (outer outline, holes, self-occluding folds). ``d_k`` is the
  distance to the edge segment, which for a background pixel is the distance to the contour face carrying the edge
  (the face lies on the inner side of it) except in the wedge beyond a concave corner. Faces further inside the
  silhouette are further from every background pixel; leaving them out (and measuring to one segment, not three)
  keeps the value less dependent on the tessellation than DIB-R's all-faces product, and is cheaper.
* Each edge only reaches the background pixels of its bounding box grown by ``band * sqrt(sigma)``, and
  ``p_k = exp(-d_k^2 / sigma) - exp(-band^2)`` there (0 beyond): the term fades to 0 at the cut-off instead of jumping
  (a shift of ``1.2e-4`` at the default ``band = 3``), which keeps losses continuous as the pose moves.
* The product is a per-pixel sum of ``log(1 - p_k)`` (``index_add``) over (edge, background pixel) pairs: memory and
  time scale with the contour length times the band, never with pixels x faces.

The product still depends on the tessellation: a pixel near an outline made of many short edges collects many
factors, so the band widens with the mesh resolution (median soft value 5 px outside the full-image silhouette: 0.18
for a single edge, 0.33 / 0.45 / 0.62 for the foam brick at 1k / 5k / 16k faces, 0.78 / 0.98 for the can at 5k / 45k).
``aggregate="nearest"`` keeps only the nearest edge, ``p = exp(-D^2 / sigma) - exp(-band^2)`` with ``D`` the distance
to the outline, which is what "1 px away -> 0.93, 5 px -> 0.18" means for any mesh; its gradient reaches only the
nearest edge of each pixel.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import torch
from torch import Tensor

from . import cpu_kernels
from .raster import DEFAULT_NEAR, bbox_pixels, take_rows
from .silhouette_params import AGGREGATES, DEFAULT_BAND, DIBR_SIGMA_PX2, Aggregate

__all__ = ["DIBR_SIGMA_PX2", "DEFAULT_BAND", "Aggregate", "AGGREGATES", "front_facing", "contour_edges", "soft_silhouette"]



def front_facing(verts_cam: Tensor, faces: Tensor, near: float = DEFAULT_NEAR) -> Tensor:
    """Faces whose outward normal points to the camera, all corners beyond ``near``.

    Args:
        verts_cam: ``(B, V, 3)`` camera-frame vertices.
        faces: ``(F, 3)`` int64, counter-clockwise from outside.

    Returns:
        ``(B, F)`` bool.
    """
    if verts_cam.ndim != 3 or verts_cam.shape[2] != 3:
        raise ValueError(f"verts_cam must have shape (B, V, 3), got {tuple(verts_cam.shape)}")
    v = take_rows(verts_cam.detach().transpose(0, 1), faces)  # (F, 3 corners, B, 3)
    n = torch.cross(v[:, 1] - v[:, 0], v[:, 2] - v[:, 0], dim=-1)
    front = ((v[:, 0] * n).sum(-1) < 0) & (v[..., 2].min(1).values > near)
    return front.T


def contour_edges(front: Tensor, neighbors: Tensor, compiled: bool | None = None) -> Tensor:
    """Edges of front faces whose neighbour across the edge is back-facing, culled or missing.

    Args:
        front: ``(B, F)`` bool front-facing faces (:func:`front_facing`, or
            :func:`~poserefine.render.raster.front_faces_from_pose`).
        neighbors: ``(F, 3)`` from :func:`~poserefine.render.mesh_data.face_neighbors` (-1 = open border).
        compiled: a compiled CPU loop (None: on CPU when numba imports) or tensor ops (False); the same result.

    Returns:
        ``(B, F, 3)`` bool; ``[b, f, k]`` is edge ``(faces[f, k], faces[f, (k + 1) % 3])``. Each contour edge is
        reported once, by its front face.
    """
    if front.ndim != 2 or neighbors.shape != (front.shape[1], 3):
        raise ValueError(f"need front (B, F) and neighbors (F, 3), got {tuple(front.shape)}, {tuple(neighbors.shape)}")
    if compiled is None:
        compiled = cpu_kernels.serves(front)
    if compiled:  # one loop instead of a (B, F, 3) gather and two boolean passes, several times faster
        return torch.from_numpy(cpu_kernels.contour_table(front.contiguous().numpy(), neighbors.contiguous().numpy()))
    padded = torch.cat([front, torch.zeros_like(front[:, :1])], 1)  # neighbour -1 reads the appended False column
    nb_front = padded[:, neighbors]
    return front[..., None] & ~nb_front


class _Pairs(NamedTuple):
    """(segment, background pixel) pairs, sorted by segment."""

    seg: Tensor  # (P,) segment id, non-decreasing
    seg_count: Tensor  # (M,) pairs per segment
    pixel: Tensor  # (P,) flat index into B * H * W
    px: Tensor  # (P,) pixel-centre x in window pixels
    py: Tensor  # (P,) pixel-centre y


def _band_rows(seg: Tensor, radius: float, width: int, height: int) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """Per (segment, pixel row), the columns whose pixel centres are within ``radius`` of the segment.

    The band around a segment is a capsule (the convex hull of two disks); a row meets it in one interval whose ends
    lie on the end disks or on the two offset lines. Enumerating these intervals instead of bounding boxes skips the
    box corners, about a quarter of the candidates.

    Args:
        seg: ``(M, 2, 2)`` segment end points in window pixels.

    Returns:
        ``(run_seg, row, u0, u1)``, each ``(R,)`` int64: segment, row, and columns ``[u0, u1)``; sorted by segment.
    """
    a, b = seg[:, 0], seg[:, 1]
    v0 = torch.ceil(torch.minimum(a[:, 1], b[:, 1]) - radius - 0.5).clamp(0, height).long()
    v1 = (torch.floor(torch.maximum(a[:, 1], b[:, 1]) + radius - 0.5) + 1).clamp(0, height).long()
    run_seg, _, row = bbox_pixels(torch.zeros_like(v0), torch.ones_like(v0), v0, torch.maximum(v0, v1))
    y = row.to(seg.dtype) + 0.5
    ax, ay, bx, by = (take_rows(c.contiguous(), run_seg) for c in (a[:, 0], a[:, 1], b[:, 0], b[:, 1]))
    inf = torch.full_like(y, math.inf)
    lo, hi = inf, -inf
    for cx, cy in ((ax, ay), (bx, by)):
        chord2 = radius * radius - (y - cy) ** 2
        half = chord2.clamp(min=0).sqrt()
        inside = chord2 >= 0
        lo = torch.where(inside, torch.minimum(lo, cx - half), lo)
        hi = torch.where(inside, torch.maximum(hi, cx + half), hi)
    ex, ey = bx - ax, by - ay
    length = (ex * ex + ey * ey).sqrt().clamp(min=1e-12)
    nx, ny = -ey / length * radius, ex / length * radius
    safe_ey = torch.where(ey.abs() > 1e-9, ey, torch.ones_like(ey))
    for sgn in (1.0, -1.0):
        s = (y - ay - sgn * ny) / safe_ey
        x = ax + s * ex + sgn * nx
        ok = (ey.abs() > 1e-9) & (s >= 0) & (s <= 1)
        lo = torch.where(ok, torch.minimum(lo, x), lo)
        hi = torch.where(ok, torch.maximum(hi, x), hi)
    u0 = torch.ceil(lo - 0.5).clamp(0, width)
    u1 = (torch.floor(hi - 0.5) + 1).clamp(0, width)
    u0 = torch.where(torch.isfinite(lo), u0, torch.zeros_like(u0)).long()
    u1 = torch.where(torch.isfinite(hi), u1, torch.zeros_like(u1)).long()
    return run_seg, row, u0, torch.maximum(u0, u1)


def _bg_pixels_in_runs(
    background: Tensor, n_seg: int, seg_batch: Tensor, run_seg: Tensor, row: Tensor, u0: Tensor, u1: Tensor,
    dtype: torch.dtype,
) -> _Pairs:
    """All (segment, background pixel) pairs with the pixel in row ``row``, columns ``[u0, u1)`` of a run.

    Each run's background pixels are a contiguous stretch of the row-major list of background pixels (an exclusive
    prefix count gives it), so covered pixels are never visited: a contour edge's band is about half inside the
    silhouette.

    Args:
        background: ``(B, H, W)`` bool.
        n_seg: number of segments ``M``; ``seg_batch`` ``(M,)`` their batch element.
        run_seg, row, u0, u1: ``(R,)`` int64 runs from :func:`_band_rows`, sorted by segment.
        dtype: of the pixel coordinates.
    """
    B, H, W = background.shape
    dev = background.device
    nonempty = torch.nonzero(u1 > u0).squeeze(1)
    run_seg, row, u0, u1 = (take_rows(x, nonempty) for x in (run_seg, row, u0, u1))
    if len(row) == 0:
        r0 = r1 = c0 = c1 = 0
    else:  # only the rectangle the bands reach: a small object in a full frame touches a fraction of it
        r0, r1 = int(row.min()), int(row.max()) + 1
        c0, c1 = int(u0.min()), int(u1.max())
    h, w = r1 - r0, max(c1 - c0, 0)
    flat = background[:, r0:r1, c0:c1].reshape(-1)
    bg_list = torch.nonzero(flat).squeeze(1)
    in_roi = bg_list % (h * w) if h * w else bg_list
    ry = torch.div(in_roi, max(w, 1), rounding_mode="floor")
    rx = in_roi - ry * w
    bg_pixel = (torch.div(bg_list, max(h * w, 1), rounding_mode="floor") * H + ry + r0) * W + rx + c0
    bg_x = (rx + c0).to(dtype) + 0.5
    bg_y = (ry + r0).to(dtype) + 0.5
    before = torch.zeros(flat.numel() + 1, dtype=torch.int64, device=dev)
    torch.cumsum(flat, 0, out=before[1:])
    row_start = (take_rows(seg_batch, run_seg) * h + row - r0) * w - c0
    first = take_rows(before, row_start + u0)
    count = take_rows(before, row_start + u1) - first
    total = int(count.sum())
    run = torch.repeat_interleave(torch.arange(len(count), device=dev), count, output_size=total)
    where = torch.arange(total, device=dev) + take_rows(first - (torch.cumsum(count, 0) - count), run)
    seg_count = torch.zeros(n_seg, dtype=torch.int64, device=dev).index_add_(0, run_seg, count)
    return _Pairs(
        seg=torch.repeat_interleave(torch.arange(n_seg, device=dev), seg_count, output_size=total),
        seg_count=seg_count,
        pixel=take_rows(bg_pixel, where),
        px=take_rows(bg_x, where),
        py=take_rows(bg_y, where),
    )


def _closest_points(seg: Tensor, pairs: _Pairs) -> tuple[Tensor, Tensor, Tensor]:
    """Per pair, the closest point of the segment to the pixel centre: its parameter ``s`` in ``[0, 1]`` and the offset
    ``(dx, dy)`` from it to the pixel centre (so ``d^2 = dx^2 + dy^2``). No autograd: see :func:`_segment_grad`."""
    ax, ay = seg[:, 0, 0], seg[:, 0, 1]
    ex, ey = seg[:, 1, 0] - ax, seg[:, 1, 1] - ay
    inv_len2 = (ex * ex + ey * ey).clamp_(min=1e-12).reciprocal_()
    ax, ay, ex, ey, inv_len2 = (take_rows(c.contiguous(), pairs.seg) for c in (ax, ay, ex, ey, inv_len2))
    dx = pairs.px - ax
    dy = pairs.py - ay
    s = (dx * ex + dy * ey).mul_(inv_len2).clamp_(0.0, 1.0)
    dx.sub_(s * ex)
    dy.sub_(s * ey)
    return s, dx, dy


def _segment_grad(count: Tensor, s: Tensor, gx: Tensor, gy: Tensor) -> Tensor:
    """Gradient on the ``(M, 2, 2)`` segment end points from ``(gx, gy)`` = d loss / d closest point, per pair.

    The closest point is ``(1 - s) a + s b``, and ``s`` is stationary (interior) or clamped (end point), so its own
    derivative drops out. Pairs come sorted by segment, so the sums are ``segment_reduce`` calls, not scatters.
    """
    sums = [torch.segment_reduce(c, "sum", lengths=count) for c in (gx, gy, gx * s, gy * s)]
    grad_b = torch.stack(sums[2:], 1)
    grad_a = torch.stack(sums[:2], 1) - grad_b
    return torch.stack([grad_a, grad_b], 1)


class _EdgeLogQ(torch.autograd.Function):
    """``log(1 - p)`` for (segment, pixel) pairs, ``p = exp(-d^2 / sigma) - exp(-band^2)``, ``d`` the
    pixel-to-segment distance.

    Hand-written backward: autograd would keep a dozen intermediates per pair for hundreds of thousands of pairs,
    while the closest point is all the backward needs: ``d(d^2)/da = -2 (1 - s) d``, ``d(d^2)/db = -2 s d``. Pairs
    farther than ``band * sqrt(sigma)`` contribute 0 and no gradient; inside, the ``exp(-band^2)`` offset makes a pair
    crossing the cut-off change nothing abruptly (a shift of at most 1.2e-4 at ``band = 3``), and keeps
    ``1 - p >= exp(-band^2)``, so the log is finite for a pixel on the segment.
    """

    @staticmethod
    def forward(ctx, seg: Tensor, pairs: _Pairs, sigma: float, band: float) -> Tensor:
        s, dx, dy = _closest_points(seg, pairs)
        x = (dx * dx + dy * dy).mul_(1.0 / sigma)
        far = x >= band * band
        gauss = torch.exp(x.neg_())
        one_minus_p = (1.0 + math.exp(-band * band)) - gauss
        log_q = torch.log(one_minus_p).masked_fill_(far, 0.0)
        coef = gauss.div_(one_minus_p).mul_(-2.0 / sigma).masked_fill_(far, 0.0)  # d log(1 - p) / d d^2, times -2
        ctx.save_for_backward(pairs.seg_count, s, dx.mul_(coef), dy.mul_(coef))
        return log_q

    @staticmethod
    def backward(ctx, grad: Tensor):
        count, s, gx, gy = ctx.saved_tensors
        return _segment_grad(count, s, grad * gx, grad * gy), None, None, None


class _EdgeDist2(torch.autograd.Function):
    """Squared pixel-to-segment distance for (segment, pixel) pairs, with the closest-point backward."""

    @staticmethod
    def forward(ctx, seg: Tensor, pairs: _Pairs) -> Tensor:
        s, dx, dy = _closest_points(seg, pairs)
        ctx.save_for_backward(pairs.seg_count, s, dx, dy)
        return dx * dx + dy * dy

    @staticmethod
    def backward(ctx, grad: Tensor):
        count, s, dx, dy = ctx.saved_tensors
        g = grad * -2.0
        return _segment_grad(count, s, g * dx, g * dy), None


def soft_silhouette(
    xy: Tensor,
    faces: Tensor,
    contour: Tensor,
    face_index: Tensor,
    sigma: float = DIBR_SIGMA_PX2,
    band: float = DEFAULT_BAND,
    aggregate: Aggregate = "product",
    compiled: bool | None = None,
) -> Tensor:
    """DIB-R soft silhouette: 1 on covered pixels, ``1 - prod_k (1 - p_k)`` on background pixels (module doc).

    Args:
        xy: ``(B, V, 2)`` projected vertices in window pixels (differentiable).
        faces: ``(F, 3)``.
        contour: ``(B, F, 3)`` bool edges entering the product (see :func:`contour_edges`).
        face_index: ``(B, H, W)`` hard visibility; pixels with a face are 1.
        sigma: squared pixels of the output window.
        band: edges are evaluated up to ``band * sqrt(sigma)`` pixels away.
        aggregate: ``"product"`` (DIB-R) or ``"nearest"``: ``p`` of the nearest contour edge only, i.e.
            ``exp(-D^2 / sigma) - exp(-band^2)`` with ``D`` the distance to the outline, whatever the tessellation.
        compiled: walk the band with the compiled CPU loops of :mod:`.cpu_kernels` (same values; None: whenever
            the tensors are on CPU and numba imports), or as tensors of (edge, pixel) pairs (False; any device).

    Returns:
        ``(B, H, W)`` probabilities, differentiable (first order) w.r.t. ``xy``.
    """
    if xy.ndim != 3 or xy.shape[2] != 2:
        raise ValueError(f"xy must have shape (B, V, 2), got {tuple(xy.shape)}")
    B, V, _ = xy.shape
    if contour.shape != (B, faces.shape[0], 3):
        raise ValueError(f"contour must have shape ({B}, {faces.shape[0]}, 3), got {tuple(contour.shape)}")
    if face_index.ndim != 3 or face_index.shape[0] != B:
        raise ValueError(f"face_index must have shape ({B}, H, W), got {tuple(face_index.shape)}")
    if not sigma > 0 or not band > 0:
        raise ValueError(f"sigma and band must be positive, got {sigma}, {band}")
    if aggregate not in AGGREGATES:
        raise ValueError(f"aggregate must be 'product' or 'nearest', got {aggregate!r}")
    _, H, W = face_index.shape
    if compiled is None:
        compiled = cpu_kernels.serves(xy)
    elif compiled and not cpu_kernels.serves(xy):
        raise ValueError("compiled=True needs CPU tensors and numba")
    if compiled:
        return _CompiledBand.apply(xy, contour, faces, face_index, float(sigma), float(band), aggregate)
    covered = face_index >= 0
    cb, cf, ck = torch.nonzero(contour, as_tuple=True)
    corners = take_rows(faces, cf)
    ends = torch.cat([corners.gather(1, ck[:, None]), corners.gather(1, ((ck + 1) % 3)[:, None])], 1)
    seg = take_rows(xy.reshape(B * V, 2), cb[:, None] * V + ends)  # (M, 2, 2)
    soft_bg = _soft_background_tensors(seg, cb, covered, float(sigma), float(band), aggregate).reshape(B, H, W)
    return torch.where(covered, torch.ones_like(soft_bg), soft_bg)


def _soft_background_tensors(
    seg: Tensor, seg_batch: Tensor, covered: Tensor, sigma: float, band: float, aggregate: Aggregate
) -> Tensor:
    """The band as tensors of (segment, pixel) pairs (any device): ``(B * H * W,)`` soft values of the background."""
    B, H, W = covered.shape
    radius = band * math.sqrt(sigma)
    with torch.no_grad():
        run_seg, row, u0, u1 = _band_rows(seg.detach(), radius, W, H)
        pairs = _bg_pixels_in_runs(~covered, len(seg), seg_batch, run_seg, row, u0, u1, seg.dtype)
    if aggregate == "product":
        log_q = _EdgeLogQ.apply(seg, pairs, sigma, band)
        log_bg = torch.zeros(B * H * W, dtype=seg.dtype, device=seg.device).index_add(0, pairs.pixel, log_q)
        return -torch.expm1(log_bg)
    x = _EdgeDist2.apply(seg, pairs) / sigma
    # the band edge as the initial value: pixels out of every band get exactly 0
    x_min = torch.full((B * H * W,), band * band, dtype=seg.dtype, device=seg.device)
    x_min = x_min.scatter_reduce(0, pairs.pixel, x, reduce="amin", include_self=True)
    return torch.exp(-x_min) - math.exp(-band * band)


class _CompiledBand(torch.autograd.Function):
    """The soft silhouette ``(B, H, W)`` by the compiled CPU loops of :mod:`.cpu_kernels`, from the projected
    vertices ``xy`` and the contour table directly (no tensor of segments), with their backward onto ``xy``."""

    @staticmethod
    def forward(ctx, xy: Tensor, contour: Tensor, faces: Tensor, face_index: Tensor, sigma: float, band: float,
                aggregate: str):
        seg_np, batch_np, ends = cpu_kernels.contour_segments(
            contour.contiguous().numpy(), faces.contiguous().numpy(), xy.detach().contiguous().numpy()
        )  # the loops read float32 or float64 and compute in float64: no converted copy of every vertex
        face_np = face_index.contiguous().numpy()
        dtype = torch.empty(0, dtype=xy.dtype).numpy().dtype
        if aggregate == "product":
            soft = cpu_kernels.product_band(seg_np, batch_np, face_np, sigma, band, dtype)
            ctx.saved = (seg_np, batch_np, face_np)
        else:
            soft, ctx.saved = cpu_kernels.nearest_band(seg_np, batch_np, face_np, sigma, band, dtype)
        ctx.soft, ctx.opts, ctx.segments, ctx.xy = soft, (sigma, band, aggregate), (batch_np, ends), xy.shape
        return torch.from_numpy(soft)

    @staticmethod
    def backward(ctx, grad: Tensor):
        sigma, band, aggregate = ctx.opts
        batch_np, ends = ctx.segments
        g = grad.contiguous().numpy()  # read as float64 by the loops
        if aggregate == "product":
            g_seg = cpu_kernels.product_band_grad(*ctx.saved, sigma, band, ctx.soft, g)
        else:
            g_seg = cpu_kernels.nearest_band_grad(len(batch_np), sigma, band, ctx.soft, ctx.saved, g)
        g_xy = cpu_kernels.scatter_segment_grad(g_seg, batch_np, ends, tuple(ctx.xy))
        return torch.from_numpy(g_xy).to(grad.dtype), None, None, None, None, None, None
