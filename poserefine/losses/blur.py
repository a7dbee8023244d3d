"""Separable Gaussian blur, 'valid' (no padding): the local moments of SSIM.

Two implementations of one linear map, differentiable:

* on CPU (numba imports): compiled loops, 11 multiply-adds per output and pass, forward and adjoint. At a 256 px
  window this is several times faster than the matrix form, which spends 246 multiply-adds per output on a banded matrix;
* elsewhere (CUDA, or without numba): two matrix products with banded matrices (grouped convolutions are two
  orders of magnitude slower on CPU with oneDNN, which is why the matrix form was chosen in the first place).

Both give the same values (tests check them against each other and the backward with ``gradcheck``).
"""

from __future__ import annotations

import numpy as np
import torch
from torch import Tensor

try:
    import numba

    _COMPILED = True
except Exception:  # a broken numba install must not break the loss: the matrix form takes over
    numba = None
    _COMPILED = False

__all__ = ["blur_valid", "blur_arrays", "blur_adjoint_arrays", "compiled_for", "jit", "valid_row",
           "valid_row_adjoint", "valid_columns", "valid_columns_adjoint"]


def jit(fn):
    """numba's ``njit`` (cached, no GIL, fast math) when numba imports, else the plain Python function."""
    return numba.njit(cache=True, nogil=True, fastmath=True)(fn) if _COMPILED else fn


def compiled_for(x: Tensor) -> bool:
    """Whether the compiled loops serve ``x``: a float32/float64 CPU tensor, and numba imports."""
    return _COMPILED and x.device.type == "cpu" and x.dtype in (torch.float32, torch.float64)


@jit
def valid_row(src, g, out):  # pragma: no cover - compiled
    """One row: ``out[j] = sum_i g[i] src[i + j]`` for the ``len(src) - k + 1`` positions where the taps fit."""
    k = g.shape[0]
    n = out.shape[0]
    for j in range(n):
        out[j] = 0.0
    for i in range(k):
        gi = g[i]
        for j in range(n):
            out[j] += gi * src[i + j]


@jit
def valid_row_adjoint(grad, g, out):  # pragma: no cover - compiled
    """The adjoint of :func:`valid_row`: ``out[i + j] += g[i] grad[j]``, ``out`` of ``len(grad) + k - 1`` (zeroed
    here)."""
    k = g.shape[0]
    n = grad.shape[0]
    for j in range(out.shape[0]):
        out[j] = 0.0
    for i in range(k):
        gi = g[i]
        for j in range(n):
            out[i + j] += gi * grad[j]


@jit
def valid_columns(tmp, g, out):  # pragma: no cover - compiled
    """Along columns: ``out[h, j] = sum_i g[i] tmp[h + i, j]`` for ``out`` of ``H - k + 1`` rows."""
    k = g.shape[0]
    Ho, Wo = out.shape
    for h in range(Ho):
        for j in range(Wo):
            out[h, j] = 0.0
        for i in range(k):
            gi = g[i]
            for j in range(Wo):
                out[h, j] += gi * tmp[h + i, j]


@jit
def valid_columns_adjoint(grad, g, out):  # pragma: no cover - compiled
    """The adjoint of :func:`valid_columns`: ``out[h + i, j] += g[i] grad[h, j]`` (``out`` zeroed here)."""
    k = g.shape[0]
    Ho, Wo = grad.shape
    for h in range(out.shape[0]):
        for j in range(Wo):
            out[h, j] = 0.0
    for h in range(Ho):
        for i in range(k):
            gi = g[i]
            for j in range(Wo):
                out[h + i, j] += gi * grad[h, j]


@jit
def _blur_loops(x, g, out):  # pragma: no cover - compiled
    n_img, H, W = x.shape
    tmp = np.empty((H, W - g.shape[0] + 1), dtype=x.dtype)
    for n in range(n_img):
        for h in range(H):  # along rows, then along columns
            valid_row(x[n, h], g, tmp[h])
        valid_columns(tmp, g, out[n])


@jit
def _blur_adjoint_loops(grad, g, out):  # pragma: no cover - compiled
    n_img, Ho, Wo = grad.shape
    tmp = np.empty((Ho + g.shape[0] - 1, Wo), dtype=grad.dtype)
    for n in range(n_img):
        valid_columns_adjoint(grad[n], g, tmp)  # the adjoint of the column pass, then of the row pass
        for h in range(tmp.shape[0]):
            valid_row_adjoint(tmp[h], g, out[n, h])


def blur_arrays(x: np.ndarray, g: np.ndarray) -> np.ndarray:
    """The blur of ``(N, H, W)`` arrays: ``(N, H - k + 1, W - k + 1)`` (``g`` of ``x``'s dtype)."""
    k = g.shape[0]
    out = np.empty((x.shape[0], x.shape[1] - k + 1, x.shape[2] - k + 1), dtype=x.dtype)
    _blur_loops(np.ascontiguousarray(x), g, out)
    return out


def blur_adjoint_arrays(grad: np.ndarray, g: np.ndarray) -> np.ndarray:
    """The adjoint (transpose) of :func:`blur_arrays`: ``(N, Ho, Wo)`` to ``(N, Ho + k - 1, Wo + k - 1)``."""
    k = g.shape[0]
    out = np.empty((grad.shape[0], grad.shape[1] + k - 1, grad.shape[2] + k - 1), dtype=grad.dtype)
    _blur_adjoint_loops(np.ascontiguousarray(grad), g, out)
    return out


class _CompiledBlur(torch.autograd.Function):
    @staticmethod
    def forward(ctx, x: Tensor, g: Tensor) -> Tensor:
        shape = x.shape
        flat = x.detach().reshape(-1, shape[-2], shape[-1]).contiguous().numpy()
        taps = g.detach().to(x.dtype).contiguous().numpy()
        out = blur_arrays(flat, taps)
        ctx.taps, ctx.shape = taps, shape
        return torch.from_numpy(out).reshape(*shape[:-2], out.shape[1], out.shape[2])

    @staticmethod
    def backward(ctx, grad: Tensor):
        shape = ctx.shape
        flat = grad.reshape(-1, grad.shape[-2], grad.shape[-1]).contiguous().numpy()
        return torch.from_numpy(blur_adjoint_arrays(flat, ctx.taps)).reshape(shape), None


def _valid_filter_matrix(n: int, g: Tensor) -> Tensor:
    """``(n, n - k + 1)`` banded matrix M such that ``x @ M`` is the 'valid' correlation of rows of x with g."""
    k = g.numel()
    m = g.new_zeros(n, n - k + 1)
    idx = torch.arange(n - k + 1, device=g.device)
    for i in range(k):
        m[idx + i, idx] = g[i]
    return m


def _blur_matrices(x: Tensor, g: Tensor) -> Tensor:
    mw = _valid_filter_matrix(x.shape[-1], g)
    mh = _valid_filter_matrix(x.shape[-2], g)
    return mh.transpose(0, 1) @ (x @ mw)


def blur_valid(x: Tensor, g: Tensor, compiled: bool | None = None) -> Tensor:
    """Correlate the last two dimensions of ``x`` ``(..., H, W)`` with the 1-D window ``g`` ``(k,)`` along each,
    keeping only the positions where the window fits: ``(..., H - k + 1, W - k + 1)``. Differentiable in ``x``.

    ``compiled``: the compiled CPU loops (None: whenever ``x`` is a float CPU tensor and numba imports) or the
    matrix form (False).
    """
    if x.ndim < 2 or min(x.shape[-2:]) < g.numel():
        raise ValueError(f"need images of at least {g.numel()} px a side, got {tuple(x.shape)}")
    usable = compiled_for(x)
    if compiled is None:
        compiled = usable
    elif compiled and not usable:
        raise ValueError("compiled=True needs a float32/float64 CPU tensor and numba")
    return _CompiledBlur.apply(x, g) if compiled else _blur_matrices(x, g)
