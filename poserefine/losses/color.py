"""L_ab: colour agreement on the a and b channels of CIELAB, with the lightness dropped (Self6D Eq. 4).

``L_ab = 1/|N+| sum_{j in N} || rho(I^S)_j M^P_j - rho(I^R)_j ||_1`` with rho = RGB -> (a, b). a and b are divided by
128 so they lie in about [-1, 1] with neutral grey at 0: the black background of the render and the masked-out
sensor pixels then both map to 0 and cancel, instead of leaving a constant offset outside the object.

On CPU (numba imports), with the sensor's a, b prepared and the render's mask given, one compiled loop computes the
loss of each image and another its gradient, in place of kornia's two dozen tensor ops and their autograd nodes (the
same conversion: sRGB curve, D65 XYZ, CIELAB's cube root; tested against kornia and with ``gradcheck``).
"""

from __future__ import annotations

import kornia
import numpy as np
import torch
from torch import Tensor

from . import blur

__all__ = ["rgb_to_ab", "ab_loss"]

AB_SCALE = 128.0
# kornia's conversion (kornia.color.rgb_to_lab): sRGB -> linear RGB -> XYZ (D65) / white -> f -> a, b
_RGB_TO_XYZ = np.array([[0.412453, 0.357580, 0.180423],
                        [0.212671, 0.715160, 0.072169],
                        [0.019334, 0.119193, 0.950227]])
_WHITE = np.array([0.95047, 1.0, 1.08883])
_XYZ_OVER_WHITE = _RGB_TO_XYZ / _WHITE[:, None]


def rgb_to_ab(rgb: Tensor) -> Tensor:
    """``(B, 3, H, W)`` RGB in [0, 1] to ``(B, 2, H, W)`` CIELAB a, b divided by 128 (kornia's D65 conversion)."""
    if rgb.ndim != 4 or rgb.shape[1] != 3:
        raise ValueError(f"rgb must be (B, 3, H, W), got {tuple(rgb.shape)}")
    return kornia.color.rgb_to_lab(rgb.clamp(0.0, 1.0))[:, 1:] / AB_SCALE


def _rendered_ab(rendered_rgb: Tensor, rendered_mask: Tensor | None) -> Tensor:
    """``rgb_to_ab`` of the render, converting only the pixels of ``rendered_mask`` when it is given: black maps to
    a = b = 0 exactly, and a render is black off its mask, so this is the same image for a third of the work."""
    if rendered_mask is None:
        return rgb_to_ab(rendered_rgb)
    B, _, H, W = rendered_rgb.shape
    index = torch.nonzero(rendered_mask.reshape(-1)).squeeze(1)
    pixels = rendered_rgb.permute(0, 2, 3, 1).reshape(B * H * W, 3).index_select(0, index)
    ab = rgb_to_ab(pixels.T[None, :, :, None])[0, :, :, 0].T  # (N, 2), as a 1-pixel-wide image
    out = ab.new_zeros(B * H * W, 2).index_put((index,), ab)
    return out.reshape(B, H, W, 2).permute(0, 3, 1, 2)


@blur.jit
def _linear(c):  # pragma: no cover - compiled
    """sRGB to linear of one channel value, and its derivative (0 outside [0, 1], where kornia clamps)."""
    inside = 0.0 <= c <= 1.0  # torch's clamp passes the gradient at its ends too
    c = min(max(c, 0.0), 1.0)
    if c > 0.04045:
        lin = ((c + 0.055) / 1.055) ** 2.4
        return lin, (2.4 * lin / (c + 0.055) if inside else 0.0)
    return c / 12.92, (1.0 / 12.92 if inside else 0.0)


@blur.jit
def _lab_f(t):  # pragma: no cover - compiled
    """CIELAB's f of one XYZ-over-white value, and its derivative."""
    if t > 0.008856:
        f = np.cbrt(t)
        return f, f / (3.0 * t)
    return 7.787 * t + 4.0 / 29.0, 7.787


@blur.jit
def _lab_ab(r, g, b, m):  # pragma: no cover - compiled
    """a / 128, b / 128 of one sRGB pixel, and their derivatives in r, g, b (``m``: XYZ-over-white matrix)."""
    l0, d0 = _linear(r)
    l1, d1 = _linear(g)
    l2, d2 = _linear(b)
    fx, ex = _lab_f(m[0, 0] * l0 + m[0, 1] * l1 + m[0, 2] * l2)
    fy, ey = _lab_f(m[1, 0] * l0 + m[1, 1] * l1 + m[1, 2] * l2)
    fz, ez = _lab_f(m[2, 0] * l0 + m[2, 1] * l1 + m[2, 2] * l2)
    ka, kb = 500.0 / 128.0, 200.0 / 128.0
    a = ka * (fx - fy)
    bb = kb * (fy - fz)
    da = (ka * (ex * m[0, 0] - ey * m[1, 0]) * d0, ka * (ex * m[0, 1] - ey * m[1, 1]) * d1,
          ka * (ex * m[0, 2] - ey * m[1, 2]) * d2)
    db = (kb * (ey * m[1, 0] - ez * m[2, 0]) * d0, kb * (ey * m[1, 1] - ez * m[2, 1]) * d1,
          kb * (ey * m[1, 2] - ez * m[2, 2]) * d2)
    return a, bb, da, db


@blur.jit
def _ab_loss_loops(rendered, rendered_mask, sensor_ab, target, m, out, grad):  # pragma: no cover - compiled
    """Per image the loss (``out``) and the gradient of each image's loss in the render (``grad``, on the mask)."""
    B, _, H, W = rendered.shape
    for n in range(B):
        total, count = 0.0, 0.0
        for h in range(H):
            for w in range(W):
                t = target[n, h, w]
                count += t
                sa, sb = sensor_ab[n, 0, h, w] * t, sensor_ab[n, 1, h, w] * t
                if rendered_mask[n, h, w]:
                    a, b, da, db = _lab_ab(rendered[n, 0, h, w], rendered[n, 1, h, w], rendered[n, 2, h, w], m)
                    ua, ub = sa - a, sb - b
                    total += abs(ua) + abs(ub)
                    # d|u|/du = sign(u) (0 at 0, as torch's abs), du/d(ab) = -1
                    ga = -1.0 if ua > 0 else (1.0 if ua < 0 else 0.0)
                    gb = -1.0 if ub > 0 else (1.0 if ub < 0 else 0.0)
                    grad[n, 0, h, w] = ga * da[0] + gb * db[0]
                    grad[n, 1, h, w] = ga * da[1] + gb * db[1]
                    grad[n, 2, h, w] = ga * da[2] + gb * db[2]
                else:
                    total += abs(sa) + abs(sb)
        scale = 1.0 / max(count, 1.0)
        out[n] = total * scale
        for j in range(3):
            for h in range(H):
                for w in range(W):
                    grad[n, j, h, w] *= scale


class _CompiledAb(torch.autograd.Function):
    """:func:`ab_loss` with the sensor's a, b given and the render's mask, by compiled loops; gradient in the render."""

    @staticmethod
    def forward(ctx, rendered: Tensor, rendered_mask: Tensor, sensor_ab: Tensor, target_mask: Tensor) -> Tensor:
        rn = rendered.detach().contiguous().numpy()
        out = np.empty(rn.shape[0], np.float64)
        grad = np.zeros(rn.shape, rn.dtype)
        _ab_loss_loops(rn, rendered_mask.contiguous().numpy(), sensor_ab.detach().contiguous().numpy(),
                       target_mask.detach().to(rendered.dtype).contiguous().numpy(), _XYZ_OVER_WHITE, out, grad)
        ctx.grad = torch.from_numpy(grad)
        return torch.from_numpy(out).to(rendered.dtype)

    @staticmethod
    def backward(ctx, g_out: Tensor):
        return ctx.grad * g_out.to(ctx.grad.dtype)[:, None, None, None], None, None, None


def _compiled_ab_usable(rendered_rgb: Tensor, sensor_ab: Tensor | None, rendered_mask: Tensor | None) -> bool:
    return (sensor_ab is not None and rendered_mask is not None and blur.compiled_for(rendered_rgb)
            and not sensor_ab.requires_grad and rendered_mask.dtype == torch.bool and rendered_rgb.ndim == 4
            and sensor_ab.dtype == rendered_rgb.dtype)


def ab_loss(
    sensor_rgb: Tensor, rendered_rgb: Tensor, target_mask: Tensor, sensor_ab: Tensor | None = None,
    rendered_mask: Tensor | None = None,
) -> Tensor:
    """L1 between masked sensor a,b and rendered a,b, summed over pixels and divided by the mask's pixel count.

    Args:
        sensor_rgb: ``(B, 3, H, W)`` I^S in [0, 1].
        rendered_rgb: ``(B, 3, H, W)`` I^R in [0, 1], black (0) where the object is not rendered.
        target_mask: ``(B, H, W)`` M^P.
        sensor_ab: ``rgb_to_ab(sensor_rgb)`` when it is fixed over many calls.
        rendered_mask: ``(B, H, W)`` bool pixels where the render may be non-black (its hard mask): only these are
            converted; the render must be black elsewhere.

    Returns:
        ``(B,)``. With ``sensor_ab`` and ``rendered_mask`` on CPU, by the compiled loops (module doc; the same value).
    """
    if sensor_rgb.shape != rendered_rgb.shape:
        raise ValueError(f"sensor and rendered images differ in shape: {tuple(sensor_rgb.shape)} vs {tuple(rendered_rgb.shape)}")
    if _compiled_ab_usable(rendered_rgb, sensor_ab, rendered_mask):
        return _CompiledAb.apply(rendered_rgb, rendered_mask, sensor_ab, target_mask)
    m = target_mask.to(sensor_rgb.dtype)[:, None]
    ab_s = rgb_to_ab(sensor_rgb) if sensor_ab is None else sensor_ab
    diff = (ab_s * m - _rendered_ab(rendered_rgb, rendered_mask)).abs()
    return diff.sum((1, 2, 3)) / m.sum((1, 2, 3)).clamp(min=1.0)

