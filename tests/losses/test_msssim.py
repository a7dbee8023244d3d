"""MS-SSIM against an independent float64 NumPy/SciPy implementation written here from Wang et al. (2003)."""

import numpy as np
import pytest
import torch
from scipy.ndimage import correlate1d

from poserefine.losses.msssim import (MS_SSIM_WEIGHTS, level_weights, levels_that_fit, ms_ssim, ms_ssim_loss,
                                      reference_pyramid)


def reference_ms_ssim(x: np.ndarray, y: np.ndarray, weights=MS_SSIM_WEIGHTS) -> float:
    """x, y: (C, H, W) float64 in [0, 1]. Per channel MS-SSIM, averaged over channels."""
    r = np.arange(11) - 5.0
    g = np.exp(-r**2 / (2 * 1.5**2))
    g /= g.sum()
    c1, c2 = 0.01**2, 0.03**2

    def filt(img):  # 'valid' separable Gaussian filter
        out = correlate1d(correlate1d(img, g, axis=0, mode="constant"), g, axis=1, mode="constant")
        return out[5:-5, 5:-5]

    def down(img):
        h, w = img.shape
        img = np.pad(img, ((0, h % 2), (0, w % 2)), mode="edge")
        return img.reshape(img.shape[0] // 2, 2, img.shape[1] // 2, 2).mean((1, 3))

    vals = []
    for a, b in zip(x, y):
        prod = 1.0
        for level, wgt in enumerate(weights):
            mx, my = filt(a), filt(b)
            sxx, syy, sxy = filt(a * a) - mx**2, filt(b * b) - my**2, filt(a * b) - mx * my
            cs = (2 * sxy + c2) / (sxx + syy + c2)
            if level < len(weights) - 1:
                prod *= max(cs.mean(), 1e-6) ** wgt
                a, b = down(a), down(b)
            else:
                lum = (2 * mx * my + c1) / (mx**2 + my**2 + c1)
                prod *= max((lum * cs).mean(), 1e-6) ** wgt
        vals.append(prod)
    return float(np.mean(vals))


@pytest.mark.parametrize("size", [(161, 161), (256, 256), (200, 171)])
def test_matches_independent_reference(size):
    rng = np.random.default_rng(0)
    base = rng.random((3, *size))
    # smooth-ish content plus noise so every level has structure
    x = np.clip(base, 0, 1)
    y = np.clip(0.7 * x + 0.3 * rng.random((3, *size)) + 0.05, 0, 1)
    ours = ms_ssim(torch.from_numpy(x)[None], torch.from_numpy(y)[None]).item()
    ref = reference_ms_ssim(x, y)
    assert ours == pytest.approx(ref, rel=1e-9, abs=1e-12)
    # float32, as the refiner uses it
    ours32 = ms_ssim(torch.from_numpy(x).float()[None], torch.from_numpy(y).float()[None]).item()
    assert ours32 == pytest.approx(ref, rel=1e-4)


def test_identical_images_score_one_and_loss_zero():
    x = torch.rand(2, 3, 256, 256)
    assert torch.allclose(ms_ssim(x, x), torch.ones(2), atol=1e-6)
    mask = torch.ones(2, 256, 256)
    assert torch.allclose(ms_ssim_loss(x, x, mask), torch.zeros(2), atol=1e-6)


def test_loss_grows_with_misalignment_and_has_finite_gradients():
    x = torch.zeros(1, 3, 256, 256)
    x[..., 80:170, 90:160] = torch.tensor([0.8, 0.2, 0.1]).view(1, 3, 1, 1)
    mask = torch.ones(1, 256, 256)
    losses = []
    for shift in (0, 2, 6, 12):
        y = torch.roll(x, shift, dims=-1).requires_grad_(True)
        loss = ms_ssim_loss(x, y, mask)
        loss.sum().backward()
        assert torch.isfinite(y.grad).all()
        losses.append(loss.item())
    assert losses == sorted(losses) and losses[0] < 1e-6 and losses[-1] > 0.05


def test_too_small_and_mismatched_inputs_raise():
    with pytest.raises(ValueError, match="at least 161 px"):
        ms_ssim(torch.rand(1, 3, 128, 256), torch.rand(1, 3, 128, 256))
    with pytest.raises(ValueError, match=r"\(B, C, H, W\)"):
        ms_ssim(torch.rand(1, 3, 256, 256), torch.rand(1, 3, 256, 200))


def test_reference_pyramid_gives_the_same_value_and_gradient():
    from poserefine.losses.msssim import reference_pyramid

    x = torch.rand(2, 3, 200, 200, dtype=torch.float64)
    y1 = torch.rand(2, 3, 200, 200, dtype=torch.float64, requires_grad=True)
    y2 = y1.detach().clone().requires_grad_(True)
    a = ms_ssim(x, y1)
    b = ms_ssim(x, y2, x_pyramid=reference_pyramid(x))
    a.sum().backward()
    b.sum().backward()
    assert torch.allclose(a, b, rtol=1e-12) and torch.allclose(y1.grad, y2.grad, rtol=1e-9, atol=1e-15)


def test_levels_that_fit_and_their_weights():
    # level L needs (11 - 1) * 2**(L - 1) + 1 px on the short side
    assert [levels_that_fit(n) for n in (10, 11, 20, 21, 80, 81, 128, 160, 161, 256)] == [0, 1, 1, 2, 3, 4, 4, 4, 5, 5]
    assert level_weights(5) == MS_SSIM_WEIGHTS
    w4 = level_weights(4)
    assert sum(w4) == pytest.approx(1.0) and w4[1] / w4[0] == pytest.approx(MS_SSIM_WEIGHTS[1] / MS_SSIM_WEIGHTS[0])
    with pytest.raises(ValueError, match="levels"):
        level_weights(0)


def test_a_small_window_uses_the_levels_it_holds():
    """At 128 px (the refiner's coarse window) four levels with the first four weights scaled to sum 1, equal to the
    independent reference with those weights, through the prepared pyramid as the loss uses it."""
    rng = np.random.default_rng(1)
    x = np.clip(rng.random((3, 128, 128)), 0, 1)
    y = np.clip(0.6 * x + 0.4 * rng.random((3, 128, 128)), 0, 1)
    xt, yt = torch.from_numpy(x)[None], torch.from_numpy(y)[None]
    ref = reference_ms_ssim(x, y, level_weights(4))
    assert ms_ssim(xt, yt, weights=level_weights(4)).item() == pytest.approx(ref, rel=1e-9)
    mask = torch.ones(1, 128, 128, dtype=torch.float64)
    loss = ms_ssim_loss(xt, yt, mask, reference_pyramid(xt, 4), levels=4)
    assert loss.item() == pytest.approx(1.0 - ref, rel=1e-9)
    with pytest.raises(ValueError, match="levels"):
        ms_ssim_loss(xt, yt, mask, reference_pyramid(xt, 3), levels=4)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_compiled_level_equals_tensor_ops_with_gradients(dtype):
    """One SSIM level against a fixed, prepared x: the compiled loops give the tensor ops' values and gradient."""
    from poserefine.losses.msssim import gaussian_window, ssim_components

    gen = torch.Generator().manual_seed(3)
    x = torch.rand(2, 3, 48, 40, dtype=dtype, generator=gen)
    y0 = torch.rand(2, 3, 48, 40, dtype=dtype, generator=gen)
    g = gaussian_window(dtype=dtype)
    pyr = reference_pyramid(x, levels=1)
    w_s, w_c = torch.rand(2, 3, dtype=dtype, generator=gen), torch.rand(2, 3, dtype=dtype, generator=gen)
    outs = []
    for compiled in (False, True):
        y = y0.clone().requires_grad_(True)
        s, c = ssim_components(x, y, g, 1.0, pyr.means[0], pyr.squares[0], compiled=compiled)
        ((s * w_s).sum() + (c * w_c).sum()).backward()
        outs.append((s.detach(), c.detach(), y.grad))
    tol = 1e-5 if dtype == torch.float32 else 1e-12
    for a, b in zip(*outs):
        assert torch.allclose(a, b, atol=tol, rtol=tol)


def test_compiled_level_backward_matches_gradcheck():
    from poserefine.losses.msssim import gaussian_window, ssim_components

    x = torch.rand(1, 2, 16, 13, dtype=torch.float64)
    g = gaussian_window(dtype=torch.float64)
    pyr = reference_pyramid(x, levels=1)
    y = torch.rand(1, 2, 16, 13, dtype=torch.float64, requires_grad=True)
    fn = lambda p: ssim_components(x, p, g, 1.0, pyr.means[0], pyr.squares[0], compiled=True)  # noqa: E731
    assert torch.autograd.gradcheck(fn, (y,))


@pytest.mark.parametrize("side, dtype", [(256, torch.float64), (203, torch.float64), (128, torch.float32)])
def test_a_support_box_gives_the_same_loss_and_the_same_gradient_on_it(side, dtype):
    """With the render's mask, the compiled loops blur and differentiate only what sees its bounding box at each
    level: the loss equals the full computation and the tensor ops, the gradient does on the box (odd sides, fewer
    levels and a box touching the border included)."""
    levels = levels_that_fit(side)
    gen = torch.Generator().manual_seed(side)
    sensor = torch.rand(2, 3, side, side, generator=gen, dtype=dtype)
    target = (torch.rand(2, side, side, generator=gen) > 0.3).to(dtype)
    mask = torch.zeros(2, side, side, dtype=torch.bool)
    mask[0, 40:170, 55:side] = True
    mask[1, side // 3:side // 2, 3:side // 2] = True
    mask &= torch.rand(2, side, side, generator=gen) > 0.1
    rendered = torch.rand(2, 3, side, side, generator=gen, dtype=dtype) * mask[:, None]
    pyramid = reference_pyramid(sensor * target[:, None], levels)
    runs = {}
    for name, pyr, support in (("full", pyramid, None), ("box", pyramid, mask), ("tensor", None, None)):
        y = rendered.clone().requires_grad_(True)
        loss = ms_ssim_loss(sensor, y, target, pyr, levels, rendered_mask=support)
        (grad,) = torch.autograd.grad((loss * torch.tensor([1.0, -0.5], dtype=dtype)).sum(), y)
        runs[name] = loss, grad
    box = torch.zeros_like(mask)
    for b in range(2):
        rows, cols = torch.nonzero(mask[b].any(1)).flatten(), torch.nonzero(mask[b].any(0)).flatten()
        box[b, rows[0]:rows[-1] + 1, cols[0]:cols[-1] + 1] = True
    tol = 1e-12 if dtype == torch.float64 else 1e-6
    for name in ("full", "tensor"):
        assert torch.allclose(runs["box"][0], runs[name][0], atol=tol, rtol=0)
        assert torch.allclose(runs["box"][1] * box[:, None], runs[name][1] * box[:, None], atol=tol * 1e-3, rtol=0)
    assert float(runs["box"][1].abs().max()) > 1e-5


def test_an_empty_support_is_the_blank_render():
    sensor = torch.rand(1, 3, 176, 176, generator=torch.Generator().manual_seed(3))
    pyramid = reference_pyramid(sensor, 5)
    y = torch.zeros(1, 3, 176, 176, requires_grad=True)
    loss = ms_ssim_loss(sensor, y, torch.ones(1, 176, 176), pyramid, 5, rendered_mask=torch.zeros(1, 176, 176, dtype=torch.bool))
    assert torch.equal(loss, ms_ssim_loss(sensor, y, torch.ones(1, 176, 176), pyramid, 5))
    loss.sum().backward()
    assert float(y.grad.abs().max()) == 0.0


@pytest.mark.parametrize("shape", [(2, 3, 16, 12), (1, 3, 15, 9)])
def test_compiled_pooling_equals_padding_and_pooling_with_gradients(shape):
    """The 2 x 2 pooling between levels: the compiled loops against torch's replicate padding and average pooling,
    even and odd sides, values and gradients, and against finite differences."""
    from poserefine.losses.msssim import _downsample

    gen = torch.Generator().manual_seed(0)
    x = torch.rand(shape, generator=gen, dtype=torch.float64)
    w = torch.rand((shape[0], shape[1], (shape[2] + 1) // 2, (shape[3] + 1) // 2), generator=gen, dtype=torch.float64)
    outs = []
    for compiled in (False, True):
        xi = x.clone().requires_grad_()
        y = _downsample(xi, compiled=compiled)
        (y * w).sum().backward()
        outs.append((y.detach(), xi.grad))
    assert outs[0][0].shape == w.shape
    for a, b in zip(*outs):
        assert torch.allclose(a, b, rtol=1e-12, atol=1e-14)
    small = x[:, :, :5, :7].clone().requires_grad_()
    assert torch.autograd.gradcheck(lambda v: _downsample(v, compiled=True), (small,))
