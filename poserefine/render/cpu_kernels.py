"""Compiled CPU loops (numba) for the renderer's per-pixel work, each with the tensor path it replaces as reference.

The tensor paths materialise every candidate as a tensor entry and run a dozen ops over it, which on a CPU costs far
more than the arithmetic: a 16k-face mesh in a 256 px window has hundreds of thousands of (contour edge, band pixel)
pairs, about 15 per band pixel. These loops visit the same candidates without storing them:

* :func:`camera_vertices` / :func:`camera_vertices_grad`: the mesh's vertices moved into the camera and projected
  (``geometry.transform_points`` and ``project_points``, about 30 tensor ops forward and 60 backward on every vertex)
  as one loop each way, the backward reducing straight onto R, t (and the vertices when they need it).
* :func:`front_faces`: the front-facing table of :func:`~.raster.front_faces_from_pose` (a plane test per face).
* :func:`zbuffer`: the torch z-buffer of :mod:`.raster` (per-face box, edge-function test at the pixel centre,
  perspective-correct depth, nearest wins) as one loop over faces, in float32 like it.
* :func:`covered_pixels`, :func:`fragment_weights` / :func:`fragment_weights_grad`: the covered pixels,
  perspective-correct barycentrics and depth there (:mod:`.interpolate`) and their hand-written backward onto the
  projected vertices and depths.
* :func:`nearest_band` / :func:`nearest_band_grad`: the ``"nearest"`` soft silhouette (:mod:`.silhouette`): per
  background pixel the nearest contour edge within the band; each pixel's gradient goes to that edge only.
* :func:`product_band` / :func:`product_band_grad`: DIB-R's product ``1 - prod_k (1 - p_k)`` and its gradient on
  the edge end points; the backward walks the pairs again rather than storing them.
* :func:`contour_table`: the contour table of :mod:`.silhouette` from the front-facing table.
* :func:`contour_segments` / :func:`scatter_segment_grad`: the contour table to segments and the segments' gradient
  back onto the projected vertices (no tensor of segments in between).
* :func:`interpolate_rows` / :func:`interpolate_rows_grad`: per-vertex attributes at the fragments (a gather and a
  weighted sum of three rows) and the gradient onto the barycentrics and the attributes.
* :func:`scatter_planes` / :func:`gather_planes`: fragments' values into ``(B, C, H, W)`` images and back (the
  images of :meth:`~.interpolate.Fragments.to_image` without a pixel-major image and its transposed copy).

A pixel belongs to an edge's band when its centre ``(u + 0.5, v + 0.5)`` is closer than ``radius`` to the segment,
as in the tensor path; the band loops compute in float64. Single-threaded (the refiner batches its hypotheses into
one call), but for the product band: when torch may use two threads its two halves of the segments run side by side
(:func:`split_in_two`; the same bits either way). Compiled once per machine (``cache=True``: a few seconds the first
time, then loaded from ``__pycache__``). Tests check every loop against its tensor path and its backward with
``gradcheck``.
"""

from __future__ import annotations

import math
import os

import numpy as np

try:
    import numba

    AVAILABLE = True
except Exception:  # a broken numba install must not break rendering: the torch path takes over
    numba = None
    AVAILABLE = False

__all__ = [
    "AVAILABLE", "serves", "camera_vertices", "camera_vertices_grad", "front_faces", "zbuffer", "covered_pixels",
    "fragment_weights", "fragment_weights_grad", "contour_table",
    "contour_segments", "scatter_segment_grad", "nearest_band", "nearest_band_grad", "product_band",
    "product_band_grad", "split_in_two", "interpolate_rows", "interpolate_rows_grad", "scatter_planes",
    "gather_planes",
]


def _jit(fn):
    return numba.njit(cache=True, nogil=True)(fn) if AVAILABLE else fn


def serves(tensor, floats: bool = False) -> bool:
    """Whether these loops can take ``tensor``: numba imports and it is on the CPU (with ``floats``: and float32 or
    float64, the dtypes the float loops are compiled for)."""
    if not (AVAILABLE and tensor.device.type == "cpu"):
        return False
    return not floats or (tensor.is_floating_point() and tensor.element_size() in (4, 8))


_OUTLINE_REACH = 3  # pixels: contour edges farther than this from every background pixel cannot be the nearest


@_jit
def _pixel_range(lo: float, hi: float, radius: float, size: int) -> tuple[int, int]:
    """Pixels ``[p0, p1)`` whose centres ``p + 0.5`` lie within ``[lo - radius, hi + radius]``, clipped to the image."""
    p0 = max(0, int(math.ceil(lo - radius - 0.5)))
    p1 = min(size, int(math.floor(hi + radius - 0.5)) + 1)
    return p0, p1


@_jit
def _segment_reach(seg, m, radius, H, W):  # pragma: no cover - compiled
    """Segment ``m``'s start ``(ax, ay)``, direction ``(ex, ey)``, ``1 / |e|^2`` and the pixel box ``[u0, u1) x
    [v0, v1)`` whose centres lie within ``radius`` of its bounding box."""
    ax, ay, bx, by = seg[m, 0, 0], seg[m, 0, 1], seg[m, 1, 0], seg[m, 1, 1]
    ex, ey = bx - ax, by - ay
    inv = 1.0 / max(ex * ex + ey * ey, 1e-12)
    u0, u1 = _pixel_range(min(ax, bx), max(ax, bx), radius, W)
    v0, v1 = _pixel_range(min(ay, by), max(ay, by), radius, H)
    return ax, ay, ex, ey, inv, u0, u1, v0, v1


@_jit
def _closest_offset(px, py, ex, ey, inv):  # pragma: no cover - compiled
    """For a pixel centre at ``(px, py)`` from the segment's start: the closest point's parameter ``s`` in [0, 1] and
    the offset ``(dx, dy)`` from it to the pixel centre."""
    s = min(max((px * ex + py * ey) * inv, 0.0), 1.0)
    return s, px - s * ex, py - s * ey


@_jit
def _near_background(face_index, reach):  # pragma: no cover - compiled
    """``(B, H, W)`` bool: a background pixel lies within ``reach`` pixels (Chebyshev), by two 1-D passes."""
    B, H, W = face_index.shape
    rows = np.zeros((B, H, W), dtype=np.bool_)
    for b in range(B):
        for v in range(H):
            last = -(1 << 30)  # column of the last background pixel seen, sweeping right then left
            for u in range(W):
                if face_index[b, v, u] < 0:
                    last = u
                rows[b, v, u] = u - last <= reach
            last = 1 << 30
            for u in range(W - 1, -1, -1):
                if face_index[b, v, u] < 0:
                    last = u
                rows[b, v, u] |= last - u <= reach
    out = np.zeros((B, H, W), dtype=np.bool_)
    for b in range(B):
        for v in range(H):
            for u in range(W):
                if rows[b, v, u]:
                    for w in range(max(v - reach, 0), min(v + reach, H - 1) + 1):
                        out[b, w, u] = True
    return out


@_jit
def _touches(near, b, ax, ay, bx, by):  # pragma: no cover - compiled
    """Whether the segment passes a pixel of ``near[b]`` or leaves the window, sampled at most 1 px apart."""
    H, W = near.shape[1], near.shape[2]
    steps = int(math.ceil(math.sqrt((bx - ax) ** 2 + (by - ay) ** 2))) + 1
    for i in range(steps + 1):
        f = i / steps
        u, v = int(math.floor(ax + f * (bx - ax))), int(math.floor(ay + f * (by - ay)))
        if u < 0 or v < 0 or u >= W or v >= H or near[b, v, u]:
            return True
    return False


@_jit
def _nearest_band(seg, seg_batch, face_index, sigma, band, out, owner, s_at, dx_at, dy_at):  # pragma: no cover
    radius = band * math.sqrt(sigma)
    floor = math.exp(-band * band)
    H, W = face_index.shape[1], face_index.shape[2]
    best = np.full(face_index.shape, radius * radius)
    # A background pixel's nearest contour edge lies on the outline: the straight way to an edge inside the
    # silhouette crosses the outline first. Edges more than 3 px from every background pixel are skipped (on a
    # 45k-face can most of its 1600 contour edges are folds inside the silhouette).
    near = _near_background(face_index, _OUTLINE_REACH)
    for m in range(seg.shape[0]):
        b = seg_batch[m]
        if not _touches(near, b, seg[m, 0, 0], seg[m, 0, 1], seg[m, 1, 0], seg[m, 1, 1]):
            continue
        ax, ay, ex, ey, inv, u0, u1, v0, v1 = _segment_reach(seg, m, radius, H, W)
        for v in range(v0, v1):
            py = v + 0.5 - ay
            for u in range(u0, u1):
                if face_index[b, v, u] >= 0:
                    continue
                s, dx, dy = _closest_offset(u + 0.5 - ax, py, ex, ey, inv)
                d2 = dx * dx + dy * dy
                if d2 < best[b, v, u]:  # strictly nearer: ties keep the lower segment index
                    best[b, v, u] = d2
                    owner[b, v, u] = m
                    s_at[b, v, u], dx_at[b, v, u], dy_at[b, v, u] = s, dx, dy
    for b in range(face_index.shape[0]):
        for v in range(H):
            for u in range(W):
                if face_index[b, v, u] >= 0:
                    out[b, v, u] = 1.0
                elif owner[b, v, u] >= 0:
                    out[b, v, u] = math.exp(-best[b, v, u] / sigma) - floor
                else:
                    out[b, v, u] = 0.0


def nearest_band(
    seg: np.ndarray, seg_batch: np.ndarray, face_index: np.ndarray, sigma: float, band: float, dtype
) -> tuple[np.ndarray, tuple[np.ndarray, ...]]:
    """The ``"nearest"`` soft silhouette: 1 on covered pixels, ``exp(-D^2 / sigma) - exp(-band^2)`` within the band,
    ``D`` the distance to the nearest segment, 0 beyond.

    Args:
        seg: ``(M, 2, 2)`` float64 segment end points in window pixels; ``seg_batch`` ``(M,)`` int64 batch element.
        face_index: ``(B, H, W)`` int64, ``>= 0`` on covered pixels (never in a band).
        sigma, band: as in :func:`~poserefine.render.silhouette.soft_silhouette`.
        dtype: of the returned image.

    Returns:
        ``(B, H, W)`` image and what :func:`nearest_band_grad` needs: the nearest segment per pixel (-1: none; ties
        go to the lower index), the closest point's parameter on it and the offset from it to the pixel centre.
    """
    shape = face_index.shape
    out = np.empty(shape, dtype=dtype)
    owner = np.full(shape, -1, dtype=np.int64)
    s_at, dx_at, dy_at = np.empty(shape), np.empty(shape), np.empty(shape)
    _nearest_band(seg, seg_batch, face_index, float(sigma), float(band), out, owner, s_at, dx_at, dy_at)
    return out, (owner, s_at, dx_at, dy_at)


@_jit
def _nearest_band_grad(sigma, gauss, owner, s_at, dx_at, dy_at, grad, out):  # pragma: no cover
    for b in range(owner.shape[0]):
        for v in range(owner.shape[1]):
            for u in range(owner.shape[2]):
                m = owner[b, v, u]
                g = grad[b, v, u]
                if m < 0 or g == 0.0:
                    continue
                # soft = exp(-d^2 / sigma) - floor: d soft / d(closest point) = (2 / sigma) exp(-d^2 / sigma) (dx, dy)
                c = g * (2.0 / sigma) * gauss[b, v, u]
                gx, gy = c * dx_at[b, v, u], c * dy_at[b, v, u]
                s = s_at[b, v, u]
                out[m, 0, 0] += (1.0 - s) * gx
                out[m, 0, 1] += (1.0 - s) * gy
                out[m, 1, 0] += s * gx
                out[m, 1, 1] += s * gy


def nearest_band_grad(
    n_seg: int, sigma: float, band: float, soft: np.ndarray, saved: tuple[np.ndarray, ...], grad: np.ndarray
) -> np.ndarray:
    """``(M, 2, 2)`` float64 gradient on the segment end points of ``sum(grad * soft)`` for :func:`nearest_band`'s
    ``soft`` and ``saved``; the closest point's parameter is stationary or clamped, so its own derivative drops out."""
    out = np.zeros((n_seg, 2, 2))
    # exp(-d^2 / sigma) = soft + exp(-band^2) inside the band
    _nearest_band_grad(float(sigma), soft.astype(np.float64) + math.exp(-band * band), *saved, grad, out)
    return out


@_jit
def _product_factors(seg, seg_batch, face_index, sigma, band, ranges, q):  # pragma: no cover - compiled
    # q *= (1 - p_k) for the segments of the [m0, m1) rows of ranges: a running product, not a sum of logs (a log
    # per pair was a third of the loop). The factors are at least exp(-band^2) (1.2e-4 at band 3), so float64
    # underflows only under about 80 segments' full weight, where the soft value is 1 to rounding anyway.
    radius = band * math.sqrt(sigma)
    r2 = radius * radius
    floor = math.exp(-band * band)
    H, W = face_index.shape[1], face_index.shape[2]
    for r in range(ranges.shape[0]):
        for m in range(ranges[r, 0], ranges[r, 1]):
            b = seg_batch[m]
            ax, ay, ex, ey, inv, u0, u1, v0, v1 = _segment_reach(seg, m, radius, H, W)
            for v in range(v0, v1):
                py = v + 0.5 - ay
                for u in range(u0, u1):
                    if face_index[b, v, u] >= 0:
                        continue
                    _, dx, dy = _closest_offset(u + 0.5 - ax, py, ex, ey, inv)
                    d2 = dx * dx + dy * dy
                    if d2 < r2:
                        q[b, v, u] *= 1.0 + floor - math.exp(-d2 / sigma)


@_jit
def _product_finish(face_index, q_a, q_b, out):  # pragma: no cover - compiled
    for b in range(face_index.shape[0]):
        for v in range(face_index.shape[1]):
            for u in range(face_index.shape[2]):
                out[b, v, u] = 1.0 if face_index[b, v, u] >= 0 else 1.0 - q_a[b, v, u] * q_b[b, v, u]


def product_band(
    seg: np.ndarray, seg_batch: np.ndarray, face_index: np.ndarray, sigma: float, band: float, dtype
) -> np.ndarray:
    """DIB-R's ``"product"`` soft silhouette: 1 on covered pixels, ``1 - prod_k (1 - p_k)`` over the segments whose
    band reaches a background pixel, ``p_k = exp(-d_k^2 / sigma) - exp(-band^2)``; arguments as :func:`nearest_band`.

    Each image's segments (``seg_batch`` is sorted) are multiplied up in two halves apart (:func:`split_in_two`), so
    the value is the same bits whether they run one after the other or side by side, and in a batch or alone.
    """
    ends = np.searchsorted(seg_batch, np.arange(face_index.shape[0] + 1))
    mid = (ends[:-1] + ends[1:]) // 2
    first, second = np.stack([ends[:-1], mid], 1), np.stack([mid, ends[1:]], 1)
    q_a, q_b = np.ones(face_index.shape), np.ones(face_index.shape)
    opts = (float(sigma), float(band))
    split_in_two(lambda: _product_factors(seg, seg_batch, face_index, *opts, first, q_a),
                 lambda: _product_factors(seg, seg_batch, face_index, *opts, second, q_b), seg.shape[0])
    out = np.empty(face_index.shape, dtype=dtype)
    _product_finish(face_index, q_a, q_b, out)
    return out


@_jit
def _product_band_grad(seg, seg_batch, face_index, sigma, band, grad_log_q, m0, m1, out):  # pragma: no cover
    radius = band * math.sqrt(sigma)
    r2 = radius * radius
    floor = math.exp(-band * band)
    H, W = face_index.shape[1], face_index.shape[2]
    for m in range(m0, m1):
        b = seg_batch[m]
        ax, ay, ex, ey, inv, u0, u1, v0, v1 = _segment_reach(seg, m, radius, H, W)
        gax = gay = gbx = gby = 0.0
        for v in range(v0, v1):
            py = v + 0.5 - ay
            for u in range(u0, u1):
                g = grad_log_q[b, v, u]
                if g == 0.0 or face_index[b, v, u] >= 0:
                    continue
                s, dx, dy = _closest_offset(u + 0.5 - ax, py, ex, ey, inv)
                d2 = dx * dx + dy * dy
                if d2 < r2:
                    gauss = math.exp(-d2 / sigma)
                    # d log(1 - p) / d(closest point) = -(2 / sigma) gauss / (1 - p) (dx, dy)
                    c = g * (-2.0 / sigma) * gauss / (1.0 + floor - gauss)
                    gx, gy = c * dx, c * dy
                    gax += (1.0 - s) * gx
                    gay += (1.0 - s) * gy
                    gbx += s * gx
                    gby += s * gy
        out[m, 0, 0] = gax
        out[m, 0, 1] = gay
        out[m, 1, 0] = gbx
        out[m, 1, 1] = gby


def product_band_grad(
    seg: np.ndarray, seg_batch: np.ndarray, face_index: np.ndarray, sigma: float, band: float, soft: np.ndarray,
    grad: np.ndarray,
) -> np.ndarray:
    """``(M, 2, 2)`` float64 gradient on the segment end points of ``sum(grad * soft)`` for :func:`product_band`'s
    ``soft``: ``soft = 1 - exp(L)`` with ``L = sum_k log(1 - p_k)``, so ``dsoft / dL = soft - 1`` (each half of the
    segments apart, as the forward)."""
    grad_log_q = grad.astype(np.float64) * (soft.astype(np.float64) - 1.0)
    out = np.zeros(seg.shape)
    half, n = seg.shape[0] // 2, seg.shape[0]
    args = (seg, seg_batch, face_index, float(sigma), float(band), grad_log_q)
    split_in_two(lambda: _product_band_grad(*args, 0, half, out), lambda: _product_band_grad(*args, half, n, out), n)
    return out


# below this many segments a second thread costs more than it saves
_MIN_SPLIT_SEGMENTS = 512
_SECOND_THREAD = None


def _forget_second_thread() -> None:
    global _SECOND_THREAD
    _SECOND_THREAD = None  # a forked child has no copy of the thread: its pool would wait for ever


os.register_at_fork(after_in_child=_forget_second_thread)


def split_in_two(first, second, size: int) -> None:
    """Run two independent halves of a compiled loop (which release the GIL): side by side on a second thread when
    torch may use more than one (``torch.get_num_threads()``) and the work is large enough, else one after the
    other. The results must not depend on which."""
    global _SECOND_THREAD
    import torch

    if size < _MIN_SPLIT_SEGMENTS or torch.get_num_threads() < 2:
        first()
        second()
        return
    if _SECOND_THREAD is None:
        from concurrent.futures import ThreadPoolExecutor

        _SECOND_THREAD = ThreadPoolExecutor(1, thread_name_prefix="poserefine-band")
    pending = _SECOND_THREAD.submit(second)
    first()
    pending.result()


@_jit
def _camera_vertices(R, t, K, v, min_depth, cam, z, xy):  # pragma: no cover - compiled
    for b in range(R.shape[0]):
        fx, skew, cx, fy, cy = K[b, 0, 0], K[b, 0, 1], K[b, 0, 2], K[b, 1, 1], K[b, 1, 2]
        for n in range(v.shape[0]):
            x, y, w = v[n, 0], v[n, 1], v[n, 2]
            px = R[b, 0, 0] * x + R[b, 0, 1] * y + R[b, 0, 2] * w + t[b, 0]
            py = R[b, 1, 0] * x + R[b, 1, 1] * y + R[b, 1, 2] * w + t[b, 1]
            pz = R[b, 2, 0] * x + R[b, 2, 1] * y + R[b, 2, 2] * w + t[b, 2]
            cam[b, n, 0], cam[b, n, 1], cam[b, n, 2] = px, py, pz
            z[b, n] = pz
            zc = max(pz, min_depth)
            xn, yn = px / zc, py / zc
            xy[b, n, 0] = fx * xn + skew * yn + cx
            xy[b, n, 1] = fy * yn + cy


def camera_vertices(R: np.ndarray, t: np.ndarray, K: np.ndarray, vertices: np.ndarray,
                    min_depth: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``R (B, 3, 3)``, ``t (B, 3)``, ``K (B, 3, 3)`` and model ``vertices (V, 3)`` (one dtype) to the camera-frame
    vertices ``(B, V, 3)``, their depths ``(B, V)`` and their projections ``(B, V, 2)``: ``X = R v + t`` and
    ``project_points(X, K, min_depth)`` (depths clamped to ``min_depth`` in the division only)."""
    B, V = R.shape[0], vertices.shape[0]
    cam = np.empty((B, V, 3), dtype=vertices.dtype)
    z = np.empty((B, V), dtype=vertices.dtype)
    xy = np.empty((B, V, 2), dtype=vertices.dtype)
    _camera_vertices(R, t, K, vertices, vertices.dtype.type(min_depth), cam, z, xy)
    return cam, z, xy


@_jit
def _camera_vertices_grad(R, K, v, cam, min_depth, g_cam, has_cam, g_z, has_z, g_xy, has_xy, want_v, g_R, g_t,
                          g_v):  # pragma: no cover - compiled
    for b in range(R.shape[0]):
        fx, skew, fy = K[b, 0, 0], K[b, 0, 1], K[b, 1, 1]
        r = np.zeros(9)  # the sums over vertices in float64: tens of thousands of terms
        s = np.zeros(3)
        for n in range(v.shape[0]):
            gx = gy = gz = 0.0
            if has_cam:
                gx, gy, gz = g_cam[b, n, 0], g_cam[b, n, 1], g_cam[b, n, 2]
            if has_z:
                gz += g_z[b, n]
            if has_xy:
                pz = cam[b, n, 2]
                zc = max(pz, min_depth)
                xn, yn = cam[b, n, 0] / zc, cam[b, n, 1] / zc
                gxn = fx * g_xy[b, n, 0]
                gyn = skew * g_xy[b, n, 0] + fy * g_xy[b, n, 1]
                gx += gxn / zc
                gy += gyn / zc
                if pz >= min_depth:  # torch's clamp passes the gradient at its bound too
                    gz -= (gxn * xn + gyn * yn) / zc
            if gx == 0.0 and gy == 0.0 and gz == 0.0:
                continue  # most vertices are hidden: nothing reaches them
            x, y, w = v[n, 0], v[n, 1], v[n, 2]
            r[0] += gx * x
            r[1] += gx * y
            r[2] += gx * w
            r[3] += gy * x
            r[4] += gy * y
            r[5] += gy * w
            r[6] += gz * x
            r[7] += gz * y
            r[8] += gz * w
            s[0] += gx
            s[1] += gy
            s[2] += gz
            if want_v:
                for j in range(3):
                    g_v[n, j] += R[b, 0, j] * gx + R[b, 1, j] * gy + R[b, 2, j] * gz
        for i in range(3):
            g_t[b, i] = s[i]
            for j in range(3):
                g_R[b, i, j] = r[3 * i + j]


def camera_vertices_grad(
    R: np.ndarray, K: np.ndarray, vertices: np.ndarray, cam: np.ndarray, min_depth: float,
    g_cam: np.ndarray | None, g_z: np.ndarray | None, g_xy: np.ndarray | None, want_vertices: bool,
) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    """Gradients on ``R (B, 3, 3)``, ``t (B, 3)`` and (``want_vertices``) ``vertices (V, 3)``, float64, of
    ``sum(g_cam * cam) + sum(g_z * z) + sum(g_xy * xy)`` for :func:`camera_vertices`' outputs (None: no gradient
    reaches that output)."""
    B, V = R.shape[0], vertices.shape[0]
    g_R, g_t = np.empty((B, 3, 3)), np.empty((B, 3))
    g_v = np.zeros((V, 3) if want_vertices else (0, 3))
    empty3, empty2 = np.zeros((0, 0, 3)), np.zeros((0, 0))
    _camera_vertices_grad(R, K, vertices, cam, float(min_depth),
                          empty3 if g_cam is None else g_cam, g_cam is not None,
                          empty2 if g_z is None else g_z, g_z is not None,
                          np.zeros((0, 0, 2)) if g_xy is None else g_xy, g_xy is not None,
                          want_vertices, g_R, g_t, g_v)
    return g_R, g_t, (g_v if want_vertices else None)


@_jit
def _front_faces(normals, offsets, origin, out):  # pragma: no cover - compiled
    for b in range(origin.shape[0]):
        ox, oy, oz = origin[b, 0], origin[b, 1], origin[b, 2]
        for f in range(normals.shape[0]):
            out[b, f] = ox * normals[f, 0] + oy * normals[f, 1] + oz * normals[f, 2] > offsets[f]


def front_faces(normals: np.ndarray, offsets: np.ndarray, origin: np.ndarray) -> np.ndarray:
    """``(B, F)`` bool: ``origin (B, 3)`` (the camera centres in the model frame) is on the outer side of each face's
    plane ``n . x = offset`` (``normals (F, 3)``, ``offsets (F,)``, one dtype)."""
    out = np.empty((origin.shape[0], normals.shape[0]), dtype=np.bool_)
    _front_faces(normals, offsets, origin, out)
    return out


@_jit
def _zbuffer(xy, z, faces, front, use_front, cull, near, zbuf, face_out):  # pragma: no cover - compiled
    H, W = face_out.shape[1], face_out.shape[2]
    half = np.float32(0.5)
    for b in range(xy.shape[0]):
        for f in range(faces.shape[0]):
            if use_front and not front[b, f]:
                continue
            i0, i1, i2 = faces[f, 0], faces[f, 1], faces[f, 2]
            z0, z1, z2 = z[b, i0], z[b, i1], z[b, i2]
            if min(z0, min(z1, z2)) <= near:
                continue
            ax, ay = xy[b, i0, 0], xy[b, i0, 1]
            bx, by = xy[b, i1, 0], xy[b, i1, 1]
            cx, cy = xy[b, i2, 0], xy[b, i2, 1]
            area = (bx - ax) * (cy - ay) - (cx - ax) * (by - ay)
            if area == 0 or (cull and not use_front and area > 0):
                continue
            sgn = np.float32(1.0) if area > 0 else np.float32(-1.0)
            u0, u1 = _pixel_range(min(ax, min(bx, cx)), max(ax, max(bx, cx)), 0.0, W)
            v0, v1 = _pixel_range(min(ay, min(by, cy)), max(ay, max(by, cy)), 0.0, H)
            for v in range(v0, v1):
                py = np.float32(v) + half
                y0, y1, y2 = ay - py, by - py, cy - py
                for u in range(u0, u1):
                    px = np.float32(u) + half
                    x0, x1, x2 = ax - px, bx - px, cx - px
                    e0 = x1 * y2 - y1 * x2
                    e1 = x2 * y0 - y2 * x0
                    e2 = x0 * y1 - y0 * x1
                    if sgn * e0 < 0 or sgn * e1 < 0 or sgn * e2 < 0:
                        continue
                    zp = (e0 + e1 + e2) / (e0 / z0 + e1 / z1 + e2 / z2)  # perspective-correct: 1/z is affine
                    old = zbuf[b, v, u]
                    if zp < old or (zp == old and f < face_out[b, v, u]):
                        zbuf[b, v, u] = zp
                        face_out[b, v, u] = f


def zbuffer(
    xy: np.ndarray, z: np.ndarray, faces: np.ndarray, front: np.ndarray | None, cull: bool, near: float, width: int,
    height: int,
) -> np.ndarray:
    """Nearest face at each pixel centre, the torch z-buffer of :mod:`.raster` as one loop over faces.

    Args:
        xy: ``(B, V, 2)`` float32 projected vertices in window pixels; ``z`` ``(B, V)`` float32 camera-space depth.
        faces: ``(F, 3)`` int64.
        front: optional ``(B, F)`` bool front-facing table (culls by it); without it ``cull`` culls by the projected
            winding (front faces are clockwise in the y-down image).
        near: faces with a corner at ``z <= near`` are dropped.

    Returns:
        ``(B, H, W)`` int64 face index, -1 where empty; equal depths go to the lower face index.
    """
    B = xy.shape[0]
    zbuf = np.full((B, height, width), np.inf, dtype=xy.dtype)
    face = np.full((B, height, width), -1, dtype=np.int64)
    table = front if front is not None else np.zeros((B, 0), dtype=np.bool_)
    _zbuffer(xy, z, faces, table, front is not None, bool(cull), xy.dtype.type(near), zbuf, face)
    return face


@_jit
def _fragments(xy, z, batch, vid, px, py, bary, depth):  # pragma: no cover - compiled
    tiny = np.finfo(bary.dtype).tiny
    for n in range(vid.shape[0]):
        b, i0, i1, i2 = batch[n], vid[n, 0], vid[n, 1], vid[n, 2]
        x0, y0 = xy[b, i0, 0] - px[n], xy[b, i0, 1] - py[n]
        x1, y1 = xy[b, i1, 0] - px[n], xy[b, i1, 1] - py[n]
        x2, y2 = xy[b, i2, 0] - px[n], xy[b, i2, 1] - py[n]
        e0, e1, e2 = x1 * y2 - y1 * x2, x2 * y0 - y2 * x0, x0 * y1 - y0 * x1
        w0, w1, w2 = e0 / z[b, i0], e1 / z[b, i1], e2 / z[b, i2]
        s = w0 + w1 + w2
        if abs(s) < tiny:  # an edge-on face hit exactly on its line: keep the division finite
            s = tiny
        bary[n, 0], bary[n, 1], bary[n, 2] = w0 / s, w1 / s, w2 / s
        depth[n] = (e0 + e1 + e2) / s


def fragment_weights(
    xy: np.ndarray, z: np.ndarray, batch: np.ndarray, vid: np.ndarray, px: np.ndarray, py: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Perspective-correct barycentrics ``(N, 3)`` and depth ``(N,)`` at pixel centres ``(px, py)`` of the faces with
    vertex ids ``vid`` ``(N, 3)`` in batch element ``batch`` ``(N,)``; ``xy`` ``(B, V, 2)``, ``z`` ``(B, V)``; the
    formulas of :func:`~poserefine.render.barycentric.fragments`."""
    bary = np.empty(vid.shape, dtype=xy.dtype)
    depth = np.empty(vid.shape[0], dtype=xy.dtype)
    _fragments(xy, z, batch, vid, px, py, bary, depth)
    return bary, depth


@_jit
def _fragments_grad(xy, z, batch, vid, px, py, g_bary, g_depth, g_xy, g_z):  # pragma: no cover - compiled
    tiny = np.finfo(xy.dtype).tiny
    for n in range(vid.shape[0]):
        b, i0, i1, i2 = batch[n], vid[n, 0], vid[n, 1], vid[n, 2]
        x0, y0 = xy[b, i0, 0] - px[n], xy[b, i0, 1] - py[n]
        x1, y1 = xy[b, i1, 0] - px[n], xy[b, i1, 1] - py[n]
        x2, y2 = xy[b, i2, 0] - px[n], xy[b, i2, 1] - py[n]
        e0, e1, e2 = x1 * y2 - y1 * x2, x2 * y0 - y2 * x0, x0 * y1 - y0 * x1
        iz0, iz1, iz2 = 1.0 / z[b, i0], 1.0 / z[b, i1], 1.0 / z[b, i2]
        w0, w1, w2 = e0 * iz0, e1 * iz1, e2 * iz2
        s = w0 + w1 + w2
        gb0, gb1, gb2, gd = g_bary[n, 0], g_bary[n, 1], g_bary[n, 2], g_depth[n]
        if abs(s) < tiny:  # s was replaced by a constant: no gradient through it
            s = tiny
            common = 0.0
        else:  # bary_k = w_k / s and depth = sum(e) / s, differentiated through s = sum(w)
            common = -(gb0 * w0 + gb1 * w1 + gb2 * w2) / (s * s) - gd * (e0 + e1 + e2) / (s * s)
        gw0, gw1, gw2 = gb0 / s + common, gb1 / s + common, gb2 / s + common
        ge0, ge1, ge2 = gw0 * iz0 + gd / s, gw1 * iz1 + gd / s, gw2 * iz2 + gd / s
        # w_k = e_k / z_k: d w_k / d z_k = -w_k / z_k
        g_z[b, i0] -= gw0 * w0 * iz0
        g_z[b, i1] -= gw1 * w1 * iz1
        g_z[b, i2] -= gw2 * w2 * iz2
        g_xy[b, i0, 0] += ge2 * y1 - ge1 * y2
        g_xy[b, i1, 0] += ge0 * y2 - ge2 * y0
        g_xy[b, i2, 0] += ge1 * y0 - ge0 * y1
        g_xy[b, i0, 1] += ge1 * x2 - ge2 * x1
        g_xy[b, i1, 1] += ge2 * x0 - ge0 * x2
        g_xy[b, i2, 1] += ge0 * x1 - ge1 * x0


def fragment_weights_grad(
    xy: np.ndarray, z: np.ndarray, batch: np.ndarray, vid: np.ndarray, px: np.ndarray, py: np.ndarray,
    g_bary: np.ndarray, g_depth: np.ndarray,
) -> tuple[np.ndarray, np.ndarray]:
    """Gradients ``(B, V, 2)`` and ``(B, V)`` on ``xy`` and ``z`` of ``sum(g_bary * bary) + sum(g_depth * depth)``
    for :func:`fragment_weights`' outputs (float64)."""
    g_xy = np.zeros(xy.shape)
    g_z = np.zeros(z.shape)
    _fragments_grad(xy, z, batch, vid, px, py, g_bary, g_depth, g_xy, g_z)
    return g_xy, g_z


@_jit
def _contour_segments(contour, faces, xy, seg, seg_batch, ends):  # pragma: no cover - compiled
    m = 0
    for b in range(contour.shape[0]):
        for f in range(contour.shape[1]):
            for k in range(3):
                if contour[b, f, k]:
                    i, j = faces[f, k], faces[f, (k + 1) % 3]
                    seg[m, 0, 0], seg[m, 0, 1] = xy[b, i, 0], xy[b, i, 1]
                    seg[m, 1, 0], seg[m, 1, 1] = xy[b, j, 0], xy[b, j, 1]
                    seg_batch[m], ends[m, 0], ends[m, 1] = b, i, j
                    m += 1


def contour_segments(
    contour: np.ndarray, faces: np.ndarray, xy: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The contour edges as segments: ``(M, 2, 2)`` float64 end points taken from ``xy`` ``(B, V, 2)``, their batch
    element ``(M,)`` and vertex ids ``(M, 2)``, for ``contour`` ``(B, F, 3)`` bool over ``faces`` ``(F, 3)`` (edge
    ``k`` of face ``f`` runs from corner ``k`` to corner ``k + 1``)."""
    n = int(np.count_nonzero(contour))
    seg = np.empty((n, 2, 2))
    seg_batch = np.empty(n, dtype=np.int64)
    ends = np.empty((n, 2), dtype=np.int64)
    _contour_segments(contour, faces, xy, seg, seg_batch, ends)
    return seg, seg_batch, ends


@_jit
def _scatter_segment_grad(g_seg, seg_batch, ends, out):  # pragma: no cover - compiled
    for m in range(g_seg.shape[0]):
        b = seg_batch[m]
        for e in range(2):
            v = ends[m, e]
            out[b, v, 0] += g_seg[m, e, 0]
            out[b, v, 1] += g_seg[m, e, 1]


def scatter_segment_grad(g_seg: np.ndarray, seg_batch: np.ndarray, ends: np.ndarray, shape: tuple) -> np.ndarray:
    """The ``(B, V, 2)`` gradient on the projected vertices from the ``(M, 2, 2)`` gradient on the segments of
    :func:`contour_segments`."""
    out = np.zeros(shape)
    _scatter_segment_grad(g_seg, seg_batch, ends, out)
    return out


@_jit
def _contour_edges(front, neighbors, out):  # pragma: no cover - compiled
    for b in range(front.shape[0]):
        for f in range(front.shape[1]):
            on = front[b, f]
            for k in range(3):
                n = neighbors[f, k]
                out[b, f, k] = on and (n < 0 or not front[b, n])


def contour_table(front: np.ndarray, neighbors: np.ndarray) -> np.ndarray:
    """``(B, F, 3)`` bool: edge ``k`` of a front face whose neighbour across it is not front-facing or missing (-1);
    the loop form of :func:`poserefine.render.silhouette.contour_edges`."""
    out = np.empty(front.shape + (3,), dtype=np.bool_)
    _contour_edges(front, neighbors, out)
    return out


@_jit
def _covered_pixels(face_index, faces, index, face, batch, vid, px, py):  # pragma: no cover - compiled
    n = 0
    B, H, W = face_index.shape
    for b in range(B):
        for v in range(H):
            for u in range(W):
                f = face_index[b, v, u]
                if f >= 0:
                    index[n] = (b * H + v) * W + u
                    face[n], batch[n] = f, b
                    vid[n, 0], vid[n, 1], vid[n, 2] = faces[f, 0], faces[f, 1], faces[f, 2]
                    px[n], py[n] = u + 0.5, v + 0.5
                    n += 1


def covered_pixels(face_index: np.ndarray, faces: np.ndarray, dtype) -> tuple[np.ndarray, ...]:
    """The covered pixels of ``face_index`` ``(B, H, W)`` in row-major order: flat index, face, batch element, the
    face's vertex ids ``(N, 3)`` and the pixel centre ``(px, py)`` in ``dtype``."""
    n = int(np.count_nonzero(face_index >= 0))
    index, face, batch = (np.empty(n, dtype=np.int64) for _ in range(3))
    vid = np.empty((n, 3), dtype=np.int64)
    px, py = np.empty(n, dtype=dtype), np.empty(n, dtype=dtype)
    _covered_pixels(face_index, faces, index, face, batch, vid, px, py)
    return index, face, batch, vid, px, py


@_jit
def _interpolate_rows(attr, vid, bary, out):  # pragma: no cover - compiled
    N, C = out.shape
    for n in range(N):
        for c in range(C):
            out[n, c] = bary[n, 0] * attr[vid[n, 0], c] + bary[n, 1] * attr[vid[n, 1], c] + bary[n, 2] * attr[vid[n, 2], c]


def interpolate_rows(attr: np.ndarray, vid: np.ndarray, bary: np.ndarray) -> np.ndarray:
    """``out[n] = sum_k bary[n, k] attr[vid[n, k]]``: ``attr`` ``(V, C)``, ``vid`` ``(N, 3)``, ``bary`` ``(N, 3)`` of
    ``attr``'s dtype; ``(N, C)``."""
    out = np.empty((vid.shape[0], attr.shape[1]), dtype=bary.dtype)
    _interpolate_rows(attr, vid, bary, out)
    return out


@_jit
def _interpolate_rows_grad(attr, vid, bary, grad, want_attr, g_bary, g_attr):  # pragma: no cover - compiled
    N, C = grad.shape
    for n in range(N):
        for k in range(3):
            v = vid[n, k]
            acc = 0.0
            for c in range(C):
                acc += grad[n, c] * attr[v, c]
                if want_attr:
                    g_attr[v, c] += bary[n, k] * grad[n, c]
            g_bary[n, k] = acc


def interpolate_rows_grad(attr: np.ndarray, vid: np.ndarray, bary: np.ndarray, grad: np.ndarray,
                          want_attr: bool) -> tuple[np.ndarray, np.ndarray | None]:
    """The gradient of :func:`interpolate_rows` onto ``bary`` ``(N, 3)`` and (``want_attr``) ``attr`` ``(V, C)``."""
    g_bary = np.empty(bary.shape, dtype=bary.dtype)
    g_attr = np.zeros(attr.shape if want_attr else (1, attr.shape[1]), dtype=bary.dtype)
    _interpolate_rows_grad(attr, vid, bary, grad, want_attr, g_bary, g_attr)
    return g_bary, (g_attr if want_attr else None)


@_jit
def _scatter_planes(values, index, fill, out):  # pragma: no cover - compiled
    B, C, H, W = out.shape
    hw = H * W
    for b in range(B):
        for c in range(C):
            for h in range(H):
                for w in range(W):
                    out[b, c, h, w] = fill
    for n in range(index.shape[0]):
        b, p = index[n] // hw, index[n] % hw
        h, w = p // W, p % W
        for c in range(C):
            out[b, c, h, w] = values[n, c]


def scatter_planes(values: np.ndarray, index: np.ndarray, shape: tuple[int, int, int], fill: float) -> np.ndarray:
    """``(B, C, H, W)`` images holding ``values[n]`` ``(N, C)`` at flat pixel ``index[n]`` of ``B * H * W``, ``fill``
    elsewhere."""
    B, H, W = shape
    out = np.empty((B, values.shape[1], H, W), dtype=values.dtype)
    _scatter_planes(values, index, fill, out)
    return out


@_jit
def _gather_planes(images, index, out):  # pragma: no cover - compiled
    B, C, H, W = images.shape
    hw = H * W
    for n in range(index.shape[0]):
        b, p = index[n] // hw, index[n] % hw
        h, w = p // W, p % W
        for c in range(C):
            out[n, c] = images[b, c, h, w]


def gather_planes(images: np.ndarray, index: np.ndarray) -> np.ndarray:
    """The adjoint of :func:`scatter_planes` in ``values``: ``(N, C)`` read at the flat pixel indices."""
    out = np.empty((index.shape[0], images.shape[1]), dtype=images.dtype)
    _gather_planes(images, index, out)
    return out
