"""Photometric augmentation: shape, dtype and range kept, seeded, each transform doing what it says."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from poserefine.data.augment import PhotometricAugment


def _image(seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    img = np.zeros((48, 64, 3), np.float32)
    img[:, 32:] = [0.8, 0.3, 0.2]
    return np.clip(img + rng.uniform(0, 0.1, img.shape), 0, 1).astype(np.float32)


def test_shape_range_and_seeding():
    img = _image()
    aug = PhotometricAugment(p=1.0)
    a = aug(img, np.random.default_rng(5))
    b = aug(img, np.random.default_rng(5))
    c = aug(img, np.random.default_rng(6))
    assert a.shape == img.shape and a.dtype == np.float32
    assert a.min() >= 0 and a.max() <= 1
    assert np.array_equal(a, b) and not np.array_equal(a, c)
    # the object's own generator is seeded too
    assert np.array_equal(PhotometricAugment(p=1.0, seed=2)(img), PhotometricAugment(p=1.0, seed=2)(img))
    # a (3, H, W) tensor in, a tensor out, same numbers
    t = aug(torch.from_numpy(img).permute(2, 0, 1), np.random.default_rng(5))
    assert isinstance(t, torch.Tensor) and t.shape == (3, 48, 64)
    assert np.allclose(t.permute(1, 2, 0).numpy(), a)
    assert np.array_equal(PhotometricAugment(p=0.0)(img, np.random.default_rng(0)), img)


def test_each_transform():
    img = _image()
    off = dict(p=1.0, intensity=(1, 1), contrast=(1, 1), color_shift=0.0, hue_deg=0.0, blur_sigma=(0, 0), noise_std=(0, 0))
    rng = lambda: np.random.default_rng(1)  # noqa: E731
    assert np.allclose(PhotometricAugment(**off)(img, rng()), img, atol=1e-6)
    bright = PhotometricAugment(**{**off, "intensity": (0.5, 0.5)})(img, rng())
    assert np.allclose(bright, img * 0.5, atol=1e-6)
    low = PhotometricAugment(**{**off, "contrast": (0.5, 0.5)})(img, rng())
    assert low.std() == pytest.approx(img.std() * 0.5, rel=1e-3) and low.mean() == pytest.approx(img.mean(), abs=1e-4)
    noisy = PhotometricAugment(**{**off, "noise_std": (0.02, 0.02)})(np.full_like(img, 0.5), rng())
    assert noisy.std() == pytest.approx(0.02, rel=0.05)
    blurred = PhotometricAugment(**{**off, "blur_sigma": (1.5, 1.5)})(img, rng())
    assert np.abs(np.diff(blurred, axis=1)).max() < 0.6 * np.abs(np.diff(img, axis=1)).max()
    assert blurred.mean() == pytest.approx(img.mean(), abs=2e-3)
    hue = PhotometricAugment(**{**off, "hue_deg": 30.0})(img, rng())
    # a hue rotation keeps each pixel's max - min (HSV value and saturation) but changes the colour
    assert np.allclose(np.ptp(hue, axis=2), np.ptp(img, axis=2), atol=2e-3) and np.abs(hue - img).max() > 0.05
    shift = PhotometricAugment(**{**off, "color_shift": 0.1})(img, rng())
    ratio = (shift[:, 40:] / img[:, 40:]).reshape(-1, 3).std(0)
    assert np.abs(shift - img).max() > 0.005 and ratio.max() < 0.5  # a per-channel affine change, not noise
