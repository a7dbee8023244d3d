"""The 'valid' separable Gaussian blur: compiled loops and matrix form against SciPy, and their backward."""

import numpy as np
import pytest
import torch
from scipy.ndimage import correlate1d

from poserefine.losses.blur import blur_valid
from poserefine.losses.msssim import gaussian_window


@pytest.mark.parametrize("compiled", [False, True])
def test_matches_scipy_valid_correlation(compiled):
    g = gaussian_window(dtype=torch.float64)
    x = torch.rand(2, 3, 40, 29, dtype=torch.float64, generator=torch.Generator().manual_seed(0))
    out = blur_valid(x, g, compiled=compiled)
    full = correlate1d(correlate1d(x.numpy(), g.numpy(), axis=-1, mode="constant"), g.numpy(), axis=-2, mode="constant")
    ref = full[..., 5:-5, 5:-5]  # the positions where the 11-tap window fits
    assert out.shape == (2, 3, 30, 19)
    assert np.abs(out.numpy() - ref).max() < 1e-12


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_compiled_equals_matrix_form_with_gradients(dtype):
    g = gaussian_window(dtype=dtype)
    gen = torch.Generator().manual_seed(1)
    x = torch.rand(4, 9, 64, 48, dtype=dtype, generator=gen)
    w = torch.rand(4, 9, 54, 38, dtype=dtype, generator=gen)
    grads, outs = [], []
    for compiled in (False, True):
        xx = x.clone().requires_grad_(True)
        out = blur_valid(xx, g, compiled=compiled)
        (out * w).sum().backward()
        outs.append(out.detach())
        grads.append(xx.grad)
    tol = 1e-5 if dtype == torch.float32 else 1e-12
    assert torch.allclose(outs[0], outs[1], atol=tol) and torch.allclose(grads[0], grads[1], atol=tol)


def test_compiled_backward_matches_gradcheck():
    g = gaussian_window(dtype=torch.float64)
    x = torch.rand(2, 1, 14, 12, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(lambda a: blur_valid(a, g, compiled=True), (x,))


def test_too_small_an_image_raises():
    with pytest.raises(ValueError, match="at least 11 px"):
        blur_valid(torch.zeros(1, 10, 20), gaussian_window())
