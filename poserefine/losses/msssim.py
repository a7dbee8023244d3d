"""L_ms-ssim = 1 - MS-SSIM(I^S * M^P, I^R): the standard multi-scale SSIM (Wang, Simoncelli and Bovik 2003).

Five dyadic levels (2x2 average pooling between them, odd sides padded by repeating the last row / column), an 11-tap Gaussian window with sigma 1.5 applied separably
without padding ("valid", as in the reference implementation), K1 = 0.01, K2 = 0.03 for a data range of 1, and the
level weights 0.0448, 0.2856, 0.3001, 0.2363, 0.1333: ``MS-SSIM = ssim_5^w5 * prod_{j<5} cs_j^wj`` with the maps
averaged over each level's pixels. cs is clamped at a small positive value so the fractional powers keep finite
gradients (the reference clamps at 0). Inputs must be at least 161 px on their short side (5 levels of an 11-tap
window); the refiner's 256 x 256 crops are. Smaller windows (the refiner's coarse stage) can use fewer levels, the
first ``L`` of the standard weights scaled to sum 1 (:func:`level_weights`, :func:`levels_that_fit`). As in Wang's
reference code, the last level uses the mean of the full SSIM map (l * cs); as in the common PyTorch
implementations, colour channels are scored separately and the final values averaged over channels.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor

from ..geometry import mask_bbox
from . import blur
from .blur import blur_valid
from .input_sizes import MS_SSIM_WEIGHTS, WINDOW_SIZE, levels_that_fit

__all__ = [
    "MS_SSIM_WEIGHTS", "gaussian_window", "ssim_components", "ms_ssim", "ms_ssim_loss",
    "ReferencePyramid", "reference_pyramid", "level_weights", "levels_that_fit",
]

WINDOW_SIGMA = 1.5
K1, K2 = 0.01, 0.03


def level_weights(levels: int = len(MS_SSIM_WEIGHTS)) -> tuple[float, ...]:
    """The standard weights for ``levels`` levels: all five as published, fewer as the first ``levels`` scaled to sum
    to 1 (so identical images still score 1 and the exponents keep their proportions)."""
    if not 1 <= levels <= len(MS_SSIM_WEIGHTS):
        raise ValueError(f"MS-SSIM levels must be 1..{len(MS_SSIM_WEIGHTS)}, got {levels}")
    if levels == len(MS_SSIM_WEIGHTS):
        return MS_SSIM_WEIGHTS
    head = MS_SSIM_WEIGHTS[:levels]
    return tuple(w / sum(head) for w in head)


def gaussian_window(size: int = WINDOW_SIZE, sigma: float = WINDOW_SIGMA, dtype=torch.float32, device=None) -> Tensor:
    """Normalised 1D Gaussian, ``(size,)``."""
    x = torch.arange(size, dtype=dtype, device=device) - (size - 1) / 2.0
    g = torch.exp(-(x * x) / (2.0 * sigma * sigma))
    return g / g.sum()


@blur.jit
def _pool_loops(x, out):  # pragma: no cover - compiled
    n_img, H, W = x.shape
    for n in range(n_img):
        for r in range(out.shape[1]):
            r0, r1 = 2 * r, min(2 * r + 1, H - 1)  # an odd side repeats its last row / column
            for c in range(out.shape[2]):
                c0, c1 = 2 * c, min(2 * c + 1, W - 1)
                out[n, r, c] = 0.25 * (x[n, r0, c0] + x[n, r0, c1] + x[n, r1, c0] + x[n, r1, c1])


@blur.jit
def _pool_adjoint_loops(grad, out):  # pragma: no cover - compiled
    n_img, H, W = out.shape
    for n in range(n_img):
        for r in range(H):
            for c in range(W):
                out[n, r, c] = 0.0
        for r in range(grad.shape[1]):
            r0, r1 = 2 * r, min(2 * r + 1, H - 1)
            for c in range(grad.shape[2]):
                c0, c1 = 2 * c, min(2 * c + 1, W - 1)
                v = 0.25 * grad[n, r, c]
                out[n, r0, c0] += v
                out[n, r0, c1] += v
                out[n, r1, c0] += v
                out[n, r1, c1] += v


class _CompiledPool(torch.autograd.Function):
    """:func:`_downsample` as one compiled loop each way (in place of padding, pooling and their two backwards)."""

    @staticmethod
    def forward(ctx, x: Tensor) -> Tensor:
        *lead, H, W = x.shape
        flat = x.detach().reshape(-1, H, W).contiguous().numpy()
        out = np.empty((flat.shape[0], (H + 1) // 2, (W + 1) // 2), flat.dtype)
        _pool_loops(flat, out)
        ctx.shape = x.shape
        return torch.from_numpy(out).reshape(*lead, out.shape[1], out.shape[2])

    @staticmethod
    def backward(ctx, grad: Tensor):
        *_, H, W = ctx.shape
        g = grad.reshape(-1, grad.shape[-2], grad.shape[-1]).contiguous().numpy()
        out = np.empty((g.shape[0], H, W), g.dtype)
        _pool_adjoint_loops(g, out)
        return torch.from_numpy(out).reshape(ctx.shape)


def _downsample(x: Tensor, compiled: bool | None = None) -> Tensor:
    """2x2 average pooling; an odd side first repeats its last row / column (no darkening zero padding).

    ``compiled``: one compiled loop each way on CPU (None: whenever numba imports and ``x`` is a float CPU tensor),
    or torch's padding and pooling (False); the same values to rounding.
    """
    if compiled if compiled is not None else blur.compiled_for(x):
        return _CompiledPool.apply(x)
    h, w = x.shape[-2:]
    if h % 2 or w % 2:
        x = F.pad(x, (0, w % 2, 0, h % 2), mode="replicate")
    return F.avg_pool2d(x, 2)


@dataclass
class ReferencePyramid:
    """The fixed image ``x`` of MS-SSIM, prepared once: per level the image, its local mean and second moment.

    When one image stays the same over many calls (the sensor crop during refinement) this saves two of the five
    blurred moments and the pooling of ``x`` at every level.
    """

    images: list[Tensor]
    means: list[Tensor]
    squares: list[Tensor]

    def select(self, rows: Tensor) -> "ReferencePyramid":
        """The pyramid of the images ``rows`` (a ``(K,)`` long index) of the batch."""
        return ReferencePyramid(*([x[rows] for x in xs] for xs in (self.images, self.means, self.squares)))


def reference_pyramid(x: Tensor, levels: int = len(MS_SSIM_WEIGHTS)) -> ReferencePyramid:
    """Prepare ``x`` ``(B, C, H, W)`` for :func:`ms_ssim` (no gradient is kept through it)."""
    _check_size(x, levels)
    g = gaussian_window(dtype=x.dtype, device=x.device)
    images, means, squares = [], [], []
    x = x.detach()
    for level in range(levels):
        mu, sq = blur_valid(torch.cat([x, x * x], 1), g).chunk(2, dim=1)
        images.append(x)
        means.append(mu)
        squares.append(sq)
        if level < levels - 1:
            x = _downsample(x)
    return ReferencePyramid(images, means, squares)


def ssim_components(
    x: Tensor, y: Tensor, g: Tensor, data_range: float = 1.0, mu_x: Tensor | None = None, xx: Tensor | None = None,
    compiled: bool | None = None, support: np.ndarray | None = None,
) -> tuple[Tensor, Tensor]:
    """Mean SSIM (l * cs) and mean contrast-structure term cs per image and channel, ``(B, C)`` each.

    ``mu_x`` and ``xx`` (the blurred ``x`` and ``x * x``) may be given when ``x`` is fixed. Then, on CPU, compiled
    loops replace the two dozen element-wise tensor ops and their autograd nodes (``compiled``: None = whenever they
    can; False: tensor ops; the same values either way). The gradient flows into ``y`` only in that case.

    ``support``: ``(B, 4)`` int rows ``[r0, r1)`` and columns ``[c0, c1)`` per image outside which ``y`` is 0 and a
    constant of the caller (a render off its silhouette). The compiled loops then blur and differentiate only the
    window positions that see the box: the same values, and the gradient in ``y`` exact inside the box and 0 outside
    it. The tensor ops ignore it (their gradient is exact everywhere).
    """
    c1, c2 = (K1 * data_range) ** 2, (K2 * data_range) ** 2
    usable = (mu_x is not None and xx is not None and not x.requires_grad and blur.compiled_for(y) and y.ndim == 4
              and y.dtype == x.dtype == mu_x.dtype == xx.dtype)
    if compiled is None:
        compiled = usable
    elif compiled and not usable:
        raise ValueError("compiled=True needs a fixed x with its moments, float CPU tensors and numba")
    if compiled:
        return _CompiledSsim.apply(y, x, mu_x, xx, g, c1, c2, support)
    # one batched blur of the moments instead of separate convolutions
    if mu_x is None or xx is None:
        mu_x, mu_y, xx, yy, xy = blur_valid(torch.cat([x, y, x * x, y * y, x * y], 1), g).chunk(5, dim=1)
    else:
        mu_y, yy, xy = blur_valid(torch.cat([y, y * y, x * y], 1), g).chunk(3, dim=1)
    sxx, syy, sxy = xx - mu_x * mu_x, yy - mu_y * mu_y, xy - mu_x * mu_y
    cs = (2 * sxy + c2) / (sxx + syy + c2)
    lum = (2 * mu_x * mu_y + c1) / (mu_x * mu_x + mu_y * mu_y + c1)
    return (lum * cs).mean((2, 3)), cs.mean((2, 3))


@blur.jit
def _ssim_row_blank(mx, xx, c1, c2, w0, w1, zero):  # pragma: no cover - compiled
    # SSIM and cs summed over positions w0 .. w1 of one row where y's moments are 0
    s_row, c_row = zero, zero
    for w in range(w0, w1):
        a = mx[w]
        cs = c2 / (xx[w] - a * a + c2)
        s_row += c1 / (a * a + c1) * cs
        c_row += cs
    return s_row, c_row


@blur.jit
def _ssim_means(mx, xx, my, yy, xy, oa, pa, c1, c2, ssim_mean, cs_mean):  # pragma: no cover - compiled
    # Means over the whole (n_img, H, W) output grid; the blurred moments of y are given on a region of it only,
    # starting at (oa, pa): y's moments are 0 elsewhere. c1, c2 come in the arrays' dtype, and each row sums in it:
    # float64 constants would turn every operation into a float64 one (half the vector width). Each row is split
    # into its blank and its computed stretch, so the inner loops have no branch (they vectorise).
    n_img, H, W = mx.shape
    _, Hr, Wr = my.shape
    zero = c1 - c1
    for n in range(n_img):
        s_sum, c_sum = 0.0, 0.0
        for h in range(H):
            if not (oa <= h < oa + Hr) or Wr == 0:
                s_row, c_row = _ssim_row_blank(mx[n, h], xx[n, h], c1, c2, 0, W, zero)
            else:
                s_row, c_row = _ssim_row_blank(mx[n, h], xx[n, h], c1, c2, 0, pa, zero)
                s_end, c_end = _ssim_row_blank(mx[n, h], xx[n, h], c1, c2, pa + Wr, W, zero)
                s_row += s_end
                c_row += c_end
                r = h - oa
                for j in range(Wr):
                    a, b = mx[n, h, pa + j], my[n, r, j]
                    cs = (2 * (xy[n, r, j] - a * b) + c2) / (xx[n, h, pa + j] - a * a + yy[n, r, j] - b * b + c2)
                    s_row += (2 * a * b + c1) / (a * a + b * b + c1) * cs
                    c_row += cs
            s_sum += s_row
            c_sum += c_row
        ssim_mean[n] = s_sum / (H * W)
        cs_mean[n] = c_sum / (H * W)


@blur.jit
def _ssim_means_grad(mx, xx, my, yy, xy, count, c1, c2, g_ssim, g_cs, g_my, g_yy, g_xy):  # pragma: no cover
    # on a region of the output grid (all arrays cut to it); ``count`` = the whole grid's pixels (the means' divisor)
    n_img, H, W = mx.shape
    for n in range(n_img):
        gs, gc = g_ssim[n] / count, g_cs[n] / count  # the arrays' dtype, as c1 and c2 (see _ssim_means)
        for h in range(H):
            for w in range(W):
                a, b = mx[n, h, w], my[n, h, w]
                num1 = 2 * (xy[n, h, w] - a * b) + c2
                den1 = xx[n, h, w] - a * a + yy[n, h, w] - b * b + c2
                num2 = 2 * a * b + c1
                den2 = a * a + b * b + c1
                cs, lum = num1 / den1, num2 / den2
                d_cs = gs * lum + gc  # d loss / d cs at this pixel
                d_lum = gs * cs
                d_sxy = d_cs * 2 / den1  # cs = (2 sxy + c2) / (sxx + syy + c2)
                d_syy = -d_cs * cs / den1
                # sxy = xy - a b, syy = yy - b^2, lum = (2 a b + c1) / (a^2 + b^2 + c1)
                g_xy[n, h, w] = d_sxy
                g_yy[n, h, w] = d_syy
                g_my[n, h, w] = -a * d_sxy - 2 * b * d_syy + d_lum * (2 * a - 2 * b * lum) / den2


@blur.jit
def _blur_moments(y, x, g, out):  # pragma: no cover - compiled
    # out[:C], out[C:2C], out[2C:] = the 'valid' blur of y, y * y and x * y, each (C, H - k + 1, W - k + 1): the
    # products are formed row by row, not as three whole images (blur.valid_row / valid_columns do the taps)
    C, H, W = y.shape
    Wo = W - g.shape[0] + 1
    rows = np.empty((3, W), dtype=y.dtype)
    tmp = np.empty((3, H, Wo), dtype=y.dtype)
    for c in range(C):
        for h in range(H):
            for j in range(W):
                v = y[c, h, j]
                rows[0, j] = v
                rows[1, j] = v * v
                rows[2, j] = x[c, h, j] * v
            for m in range(3):
                blur.valid_row(rows[m], g, tmp[m, h])
        for m in range(3):
            blur.valid_columns(tmp[m], g, out[m * C + c])


@blur.jit
def _moments_adjoint(gm, y, x, g, r0, r1, c0, c1, gy):  # pragma: no cover - compiled
    # the adjoint of _blur_moments at y: gy = A'(g_my) + 2 y A'(g_yy) + x A'(g_xy), on rows r0 .. r1 and columns
    # c0 .. c1 of y only (gy is (C, r1 - r0, c1 - c0))
    C, H, W = y.shape
    Wo = W - g.shape[0] + 1
    tmp = np.empty((3, H, Wo), dtype=y.dtype)
    up = np.empty((3, W), dtype=y.dtype)
    for c in range(C):
        for m in range(3):
            blur.valid_columns_adjoint(gm[m * C + c], g, tmp[m])
        for h in range(r0, r1):  # the adjoint of the row pass, then the products' derivatives
            for m in range(3):
                blur.valid_row_adjoint(tmp[m, h], g, up[m])
            for j in range(c0, c1):
                gy[c, h - r0, j - c0] = up[0, j] + 2.0 * y[c, h, j] * up[1, j] + x[c, h, j] * up[2, j]


_Box = tuple[int, int, int, int]


def _regions(support: np.ndarray | None, B: int, H: int, W: int, k: int) -> list[tuple[_Box, _Box]]:
    """Per image: the support box ``(r0, r1, c0, c1)`` (the whole image without one) and the output positions whose
    ``k x k`` window meets it, ``(oa, ob, pa, pb)`` (empty for an empty box)."""
    Ho, Wo = H - k + 1, W - k + 1
    out = []
    for b in range(B):
        r0, r1, c0, c1 = (0, H, 0, W) if support is None else (int(v) for v in support[b])
        r0, c0, r1, c1 = max(r0, 0), max(c0, 0), min(r1, H), min(c1, W)
        if r1 <= r0 or c1 <= c0:
            out.append(((0, 0, 0, 0), (0, 0, 0, 0)))
            continue
        out.append(((r0, r1, c0, c1), (max(0, r0 - k + 1), min(Ho, r1), max(0, c0 - k + 1), min(Wo, c1))))
    return out


class _CompiledSsim(torch.autograd.Function):
    """:func:`ssim_components` for a fixed ``x`` (its blurred moments given) by compiled loops; gradient in ``y``,
    on each image's support box (:func:`ssim_components`)."""

    @staticmethod
    def forward(ctx, y: Tensor, x: Tensor, mu_x: Tensor, xx: Tensor, g: Tensor, c1: float, c2: float,
                support: np.ndarray | None = None):
        B, C, H, W = y.shape
        yn = y.detach().reshape(B, C, H, W).contiguous().numpy()
        xn = x.detach().reshape(B, C, H, W).contiguous().numpy()
        taps = g.detach().to(y.dtype).numpy()
        k = taps.shape[0]
        mx = mu_x.detach().reshape(B, C, H - k + 1, W - k + 1).contiguous().numpy()
        xxn = xx.detach().reshape(B, C, H - k + 1, W - k + 1).contiguous().numpy()
        c1, c2 = yn.dtype.type(c1), yn.dtype.type(c2)  # the constants in the images' precision (see _ssim_means)
        ssim_mean, cs_mean = np.empty((B, C), yn.dtype), np.empty((B, C), yn.dtype)
        regions = _regions(support, B, H, W, k)
        saved = []
        for b, (_, (oa, ob, pa, pb)) in enumerate(regions):
            if ob > oa and pb > pa:
                moments = np.empty((3 * C, ob - oa, pb - pa), yn.dtype)
                _blur_moments(np.ascontiguousarray(yn[b, :, oa:ob + k - 1, pa:pb + k - 1]),
                              np.ascontiguousarray(xn[b, :, oa:ob + k - 1, pa:pb + k - 1]), taps, moments)
            else:
                moments = np.zeros((3 * C, 0, 0), yn.dtype)
            my, yy, xy = np.split(moments, 3)
            _ssim_means(mx[b], xxn[b], my, yy, xy, oa, pa, c1, c2, ssim_mean[b], cs_mean[b])
            saved.append((my, yy, xy))
        ctx.saved = (yn, xn, mx, xxn, saved, regions, taps, c1, c2)
        return torch.from_numpy(ssim_mean), torch.from_numpy(cs_mean)

    @staticmethod
    def backward(ctx, g_ssim: Tensor, g_cs: Tensor):
        yn, xn, mx, xxn, saved, regions, taps, c1, c2 = ctx.saved
        B, C, H, W = yn.shape
        k = taps.shape[0]
        dtype = yn.dtype
        gs = np.zeros((B, C), dtype) if g_ssim is None else g_ssim.numpy().astype(dtype)
        gc = np.zeros((B, C), dtype) if g_cs is None else g_cs.numpy().astype(dtype)
        count = dtype.type((H - k + 1) * (W - k + 1))
        g_y = np.zeros_like(yn)
        for b, ((r0, r1, q0, q1), (oa, ob, pa, pb)) in enumerate(regions):
            if ob <= oa or pb <= pa:
                continue  # nothing rendered: no gradient
            my, yy, xy = saved[b]
            g_moments = np.empty((3 * C,) + my.shape[1:], dtype)
            g_my, g_yy, g_xy = np.split(g_moments, 3)
            _ssim_means_grad(mx[b, :, oa:ob, pa:pb], xxn[b, :, oa:ob, pa:pb], my, yy, xy, count, c1, c2, gs[b], gc[b],
                             g_my, g_yy, g_xy)
            # the input rows oa .. ob + k - 1 hold the support box; only its pixels get their whole gradient here
            box = np.empty((C, r1 - r0, q1 - q0), dtype)
            _moments_adjoint(g_moments, np.ascontiguousarray(yn[b, :, oa:ob + k - 1, pa:pb + k - 1]),
                             np.ascontiguousarray(xn[b, :, oa:ob + k - 1, pa:pb + k - 1]), taps,
                             r0 - oa, r1 - oa, q0 - pa, q1 - pa, box)
            g_y[b, :, r0:r1, q0:q1] = box
        return torch.from_numpy(g_y), None, None, None, None, None, None, None


def _check_size(x: Tensor, levels: int) -> None:
    min_side = (WINDOW_SIZE - 1) * 2 ** (levels - 1) + 1
    if min(x.shape[-2:]) < min_side:
        raise ValueError(f"MS-SSIM with {levels} levels needs images of at least {min_side} px, got {tuple(x.shape[-2:])}")


def ms_ssim(
    x: Tensor,
    y: Tensor,
    data_range: float = 1.0,
    weights: tuple[float, ...] = MS_SSIM_WEIGHTS,
    x_pyramid: ReferencePyramid | None = None,
    y_support: Tensor | None = None,
) -> Tensor:
    """MS-SSIM of two image batches.

    Args:
        x, y: ``(B, C, H, W)`` in ``[0, data_range]``, ``min(H, W) >= (11 - 1) * 2**(levels - 1) + 1``.
        x_pyramid: ``reference_pyramid(x)`` when ``x`` is fixed over many calls (same result, less work).
        y_support: ``(B, H, W)`` bool, the pixels where ``y`` may be non-zero (a render's silhouette); ``y`` must be 0
            elsewhere. With ``x_pyramid`` on CPU, the compiled loops then work on its bounding box at each level
            (:func:`ssim_components`): the same value, and the gradient in ``y`` exact on the box (off it ``y`` is
            the caller's constant, and its gradient is left incomplete).

    Returns:
        ``(B,)``, 1 for identical images.
    """
    if x.shape != y.shape or x.ndim != 4:
        raise ValueError(f"x and y must both be (B, C, H, W), got {tuple(x.shape)} and {tuple(y.shape)}")
    levels = len(weights)
    _check_size(x, levels)
    g = gaussian_window(dtype=x.dtype, device=x.device)
    w = torch.tensor(weights, dtype=x.dtype, device=x.device)
    cs_levels = []
    boxes = None if y_support is None or x_pyramid is None else _support_boxes(y_support)
    for level in range(levels):
        if x_pyramid is not None:
            x = x_pyramid.images[level]
            ssim_mean, cs = ssim_components(x, y, g, data_range, x_pyramid.means[level], x_pyramid.squares[level],
                                            support=boxes)
            if boxes is not None:  # 2 x 2 pooling: a pixel of the next level sees rows 2i, 2i + 1
                boxes = np.stack([boxes[:, 0] // 2, (boxes[:, 1] + 1) // 2, boxes[:, 2] // 2, (boxes[:, 3] + 1) // 2], 1)
        else:
            ssim_mean, cs = ssim_components(x, y, g, data_range)
        cs_levels.append(cs)
        if level < levels - 1:
            y = _downsample(y)
            if x_pyramid is None:
                x = _downsample(x)
    terms = torch.stack(cs_levels[:-1] + [ssim_mean], -1).clamp(min=1e-6)  # (B, C, levels)
    return torch.prod(terms ** w, -1).mean(1)


def _support_boxes(mask: Tensor) -> np.ndarray:
    """``(B, 4)`` int64 ``[r0, r1, c0, c1]``: the bounding box of each image's True pixels (empty: all zeros)."""
    m = mask.detach().bool().cpu().numpy()
    out = np.zeros((m.shape[0], 4), np.int64)
    for b in range(m.shape[0]):
        box = mask_bbox(m[b])
        if box is not None:
            x, y, w, h = box
            out[b] = y, y + h, x, x + w
    return out


def ms_ssim_loss(
    sensor_rgb: Tensor, rendered_rgb: Tensor, target_mask: Tensor, sensor_pyramid: ReferencePyramid | None = None,
    levels: int = len(MS_SSIM_WEIGHTS), rendered_mask: Tensor | None = None,
) -> Tensor:
    """``1 - MS-SSIM(I^S * M^P, I^R)``, ``(B,)``; images ``(B, 3, H, W)`` in [0, 1], mask ``(B, H, W)``.

    ``sensor_pyramid`` = ``reference_pyramid(I^S * M^P, levels)`` may be passed when the sensor side is fixed;
    ``levels`` below five use :func:`level_weights` (small windows). ``rendered_mask``: ``(B, H, W)`` bool, where the
    render may be non-black (its hard mask; the render must be black elsewhere): with the pyramid, on CPU, only the
    window positions that see its bounding box are computed (``y_support`` of :func:`ms_ssim`).
    """
    if sensor_pyramid is not None and len(sensor_pyramid.images) != levels:
        raise ValueError(f"the sensor pyramid has {len(sensor_pyramid.images)} levels, expected {levels}")
    masked = sensor_rgb * target_mask.to(sensor_rgb.dtype)[:, None]
    return 1.0 - ms_ssim(masked, rendered_rgb, weights=level_weights(levels), x_pyramid=sensor_pyramid,
                         y_support=rendered_mask)

