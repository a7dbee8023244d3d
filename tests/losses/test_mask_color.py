import math

import kornia
import numpy as np
import pytest
import torch

from poserefine.losses import ab_loss, mask_loss, rgb_to_ab
from poserefine.losses.mask import _distance_to_inside, soft_target_mask


def test_mask_loss_matches_formula_by_hand():
    target = torch.zeros(1, 4, 4)
    target[0, :2, :2] = 1  # 4 positives, 12 negatives
    soft = torch.full((1, 4, 4), 0.2)
    soft[0, :2, :2] = 0.9
    expected = -math.log(0.9) - math.log(1 - 0.2)
    assert mask_loss(soft, target).item() == pytest.approx(expected, rel=1e-6)
    # positives and negatives each averaged over their own count: a bigger background does not change the value
    target_big = torch.zeros(1, 8, 8)
    target_big[0, :2, :2] = 1
    soft_big = torch.full((1, 8, 8), 0.2)
    soft_big[0, :2, :2] = 0.9
    assert mask_loss(soft_big, target_big).item() == pytest.approx(expected, rel=1e-6)


def test_mask_loss_is_finite_at_hard_values_and_rewards_overlap():
    target = torch.zeros(1, 10, 10)
    target[0, 2:6, 2:6] = 1
    good = target.clone()
    shifted = torch.roll(target, 2, dims=2)
    assert torch.isfinite(mask_loss(shifted, target)).all()
    assert mask_loss(good, target).item() < 1e-4 < mask_loss(shifted, target).item()


def test_mask_loss_gradient_direction():
    target = torch.zeros(1, 6, 6)
    target[0, 1:3, 1:3] = 1
    soft = torch.full((1, 6, 6), 0.5, requires_grad=True)
    mask_loss(soft, target).sum().backward()
    assert (soft.grad[0, 1:3, 1:3] < 0).all()  # raise probability inside M^P
    assert (soft.grad[0, 4:, 4:] > 0).all()  # lower it outside


def _blob(size: int = 40) -> torch.Tensor:
    yy, xx = torch.meshgrid(torch.arange(size), torch.arange(size), indexing="ij")
    return ((((yy - 17.3) / 9) ** 2 + ((xx - 21.6) / 13) ** 2) < 1) | ((yy > 25) & (xx > 8) & (xx < 14) & (yy < 33))


def test_soft_target_mask_is_the_formula_with_the_nearest_inside_pixel():
    target = _blob()[None]
    sigma, band = 14.6, 3.0
    inside = torch.nonzero(target[0]).double()
    every = torch.cartesian_prod(torch.arange(40.0), torch.arange(40.0)).double()
    d = torch.cdist(every, inside).min(1).values.reshape(40, 40)  # pixel centre to the nearest inside centre
    d = (d - 0.5).clamp(min=0)
    expected = torch.where(target[0], 1.0, ((-d * d / sigma).exp() - math.exp(-band * band)).clamp(min=0))
    got = soft_target_mask(target, sigma, band)[0].double()
    assert torch.allclose(got, expected, atol=1e-6)
    assert ((got > 0) & (got < 1)).sum() > 50  # a real band around the blob
    empty = soft_target_mask(torch.zeros(1, 8, 8, dtype=torch.bool))
    assert torch.equal(empty, torch.zeros(1, 8, 8))


def test_the_distance_transform_is_exact_to_the_last_bit():
    # OpenCV's distanceTransform gave other last bits for other memory alignments of its input (7 of 16 byte
    # offsets), and one refinement then differed from another of the same window by 1e-4 m after 30 steps. The exact
    # transform is sqrt(dx^2 + dy^2) of integers, correctly rounded, wherever the array sits.
    mask = _blob().numpy()
    inside = np.argwhere(mask)
    every = np.argwhere(np.ones_like(mask))
    squared = ((every[:, None, :] - inside[None, :, :]) ** 2).sum(-1).min(1).reshape(mask.shape)
    exact = np.sqrt(squared.astype(np.float64))
    for offset in range(16):
        moved = np.zeros(offset + mask.size, dtype=bool)[offset:].reshape(mask.shape)
        moved[:] = mask
        assert np.array_equal(_distance_to_inside(moved), exact)
    assert np.isinf(_distance_to_inside(np.zeros((3, 4), bool))).all()


def test_rgb_to_ab_neutral_is_zero_and_red_is_positive_a():
    grey = torch.full((1, 3, 2, 2), 0.5)
    black = torch.zeros(1, 3, 2, 2)
    assert rgb_to_ab(grey).abs().max() < 1e-3 and rgb_to_ab(black).abs().max() < 1e-6
    red = torch.zeros(1, 3, 1, 1)
    red[:, 0] = 1
    lab = kornia.color.rgb_to_lab(red)
    assert torch.allclose(rgb_to_ab(red), lab[:, 1:] / 128)
    assert rgb_to_ab(red)[0, 0].item() > 0.5


def test_ab_loss_formula_and_lightness_invariance():
    H = W = 8
    mask = torch.zeros(1, H, W)
    mask[0, 2:6, 2:6] = 1
    colour = torch.tensor([0.6, 0.3, 0.2]).view(1, 3, 1, 1)
    sensor = colour.expand(1, 3, H, W).clone()
    rendered = torch.zeros(1, 3, H, W)
    rendered[..., 2:6, 2:6] = colour
    assert ab_loss(sensor, rendered, mask).item() == pytest.approx(0.0, abs=1e-6)
    # darker render of the same hue: a, b shift far less than RGB does
    darker = rendered * 0.8
    l_dark = ab_loss(sensor, darker, mask).item()
    other_hue = torch.zeros(1, 3, H, W)
    other_hue[..., 2:6, 2:6] = torch.tensor([0.2, 0.3, 0.6]).view(1, 3, 1, 1)
    l_hue = ab_loss(sensor, other_hue, mask).item()
    assert l_dark < 0.25 * l_hue
    # by hand: per-pixel L1 of (a, b) summed, divided by |N+| = 16
    d = (rgb_to_ab(sensor) * mask[:, None] - rgb_to_ab(other_hue)).abs().sum() / 16
    assert l_hue == pytest.approx(d.item(), rel=1e-6)


def test_ab_loss_on_the_rendered_mask_only_equals_the_full_conversion():
    """A render is black off its hard mask, and black is a = b = 0: converting only the mask's pixels changes
    neither the loss nor its gradient."""
    gen = torch.Generator().manual_seed(0)
    mask = torch.rand(2, 20, 24, generator=gen) > 0.6
    rendered = (torch.rand(2, 3, 20, 24, generator=gen, dtype=torch.float64) * mask[:, None]).requires_grad_(True)
    sensor = torch.rand(2, 3, 20, 24, generator=gen, dtype=torch.float64)
    target = (torch.rand(2, 20, 24, generator=gen) > 0.5).double()
    full = ab_loss(sensor, rendered, target)
    (g_full,) = torch.autograd.grad(full.sum(), rendered)
    part = ab_loss(sensor, rendered, target, rendered_mask=mask)
    (g_part,) = torch.autograd.grad(part.sum(), rendered)
    assert torch.allclose(full, part, atol=1e-12)
    assert torch.allclose(g_full * mask[:, None], g_part, atol=1e-12)


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_compiled_ab_loss_equals_kornias_conversion(dtype):
    """With the sensor's a, b prepared and the render's mask, the compiled loops give kornia's loss and gradient,
    also for colours outside [0, 1] (clamped, no gradient) and for several images at once."""
    from poserefine.losses.color import _compiled_ab_usable

    gen = torch.Generator().manual_seed(1)
    mask = torch.rand(2, 20, 24, generator=gen) > 0.6
    rendered = (torch.rand(2, 3, 20, 24, generator=gen, dtype=dtype) * 1.2 - 0.1) * mask[:, None]
    sensor = torch.rand(2, 3, 20, 24, generator=gen, dtype=dtype)
    target = (torch.rand(2, 20, 24, generator=gen) > 0.5).to(dtype)
    sensor_ab = rgb_to_ab(sensor)
    assert _compiled_ab_usable(rendered, sensor_ab, mask)
    a, b = rendered.clone().requires_grad_(True), rendered.clone().requires_grad_(True)
    tensor_ops = ab_loss(sensor, a, target, None, mask)  # without the prepared a, b: kornia's path
    compiled = ab_loss(sensor, b, target, sensor_ab, mask)
    weights = torch.tensor([0.7, -1.3], dtype=dtype)
    (g_a,) = torch.autograd.grad((tensor_ops * weights).sum(), a)
    (g_b,) = torch.autograd.grad((compiled * weights).sum(), b)
    tol = 1e-12 if dtype == torch.float64 else 1e-6
    assert torch.allclose(tensor_ops, compiled, atol=tol, rtol=0) and compiled.dtype == dtype
    assert torch.allclose(g_a, g_b, atol=tol * 0.1, rtol=0) and float(g_b.abs().max()) > 1e-3


def test_compiled_ab_loss_gradcheck():
    gen = torch.Generator().manual_seed(2)
    mask = torch.rand(1, 8, 8, generator=gen) > 0.3
    sensor = torch.rand(1, 3, 8, 8, generator=gen, dtype=torch.float64)
    target = (torch.rand(1, 8, 8, generator=gen) > 0.4).double()
    rendered = (torch.rand(1, 3, 8, 8, generator=gen, dtype=torch.float64) * 0.9 + 0.05).requires_grad_(True)
    sensor_ab = rgb_to_ab(sensor)
    assert torch.autograd.gradcheck(lambda x: ab_loss(sensor, x * mask[:, None], target, sensor_ab, mask), (rendered,))
