"""Seeded photometric augmentation of float RGB images: intensity and contrast jitter, per-channel colour shift, hue
rotation, Gaussian blur and Gaussian noise.

Usable when writing synthetic images (``poserefine synth --augment``) and at training time (``PoseDataset(augment=)``):
``aug(image, rng)`` with ``image`` ``(H, W, 3)`` float32 RGB in ``[0, 1]`` (a ``(3, H, W)`` torch tensor works too).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import cv2
import numpy as np
import torch

__all__ = ["PhotometricAugment"]


@dataclass
class PhotometricAugment:
    """Random photometric changes; each is applied with probability ``p`` (ranges are sampled uniformly).

    Attributes:
        p: probability of each transform.
        intensity: multiplicative brightness range.
        contrast: contrast factor range (about the image mean).
        color_shift: per-channel gain in ``1 +- color_shift`` and offset in ``+- color_shift / 2``.
        hue_deg: hue rotation range in degrees, ``+-``.
        blur_sigma: Gaussian blur sigma range, pixels.
        noise_std: Gaussian noise std range (image units).
        seed: seed of the generator used when ``__call__`` gets no ``rng``.
    """

    p: float = 0.5
    intensity: tuple[float, float] = (0.7, 1.3)
    contrast: tuple[float, float] = (0.7, 1.3)
    color_shift: float = 0.08
    hue_deg: float = 8.0
    blur_sigma: tuple[float, float] = (0.3, 1.5)
    noise_std: tuple[float, float] = (0.005, 0.03)
    seed: int = 0

    def __post_init__(self) -> None:
        self._rng = np.random.default_rng(self.seed)

    def config(self) -> dict:
        return asdict(self)

    def __call__(self, image, rng: np.random.Generator | None = None):
        """Augment one image; returns the same type and shape, values clipped to ``[0, 1]``.

        Args:
            image: ``(H, W, 3)`` float numpy array or ``(3, H, W)`` float torch tensor, RGB in ``[0, 1]``.
            rng: generator to draw from (the object's own seeded one when None).
        """
        rng = self._rng if rng is None else rng
        if isinstance(image, torch.Tensor):
            out = self._apply(image.detach().cpu().permute(1, 2, 0).numpy().astype(np.float32), rng)
            return torch.from_numpy(np.ascontiguousarray(out.transpose(2, 0, 1))).to(image.device, image.dtype)
        return self._apply(np.asarray(image, np.float32), rng)

    def _apply(self, img: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        if img.ndim != 3 or img.shape[2] != 3:
            raise ValueError(f"image must have shape (H, W, 3), got {img.shape}")
        img = img.copy()
        # draw every number whether or not the transform fires, so one change of p does not reshuffle the rest
        fire = rng.random(6) < self.p
        gain = rng.uniform(*self.intensity)
        contrast = rng.uniform(*self.contrast)
        ch_gain = 1.0 + rng.uniform(-self.color_shift, self.color_shift, 3)
        ch_off = rng.uniform(-self.color_shift / 2, self.color_shift / 2, 3)
        hue = rng.uniform(-self.hue_deg, self.hue_deg)
        sigma = rng.uniform(*self.blur_sigma)
        noise_std = rng.uniform(*self.noise_std)
        noise_seed = int(rng.integers(2**31))
        if fire[0]:
            img *= gain
        if fire[1]:
            mean = img.mean()
            img = (img - mean) * contrast + mean
        if fire[2]:
            img = img * ch_gain.astype(np.float32) + ch_off.astype(np.float32)
        if fire[3] and self.hue_deg > 0:
            hsv = cv2.cvtColor(np.clip(img, 0, 1).astype(np.float32), cv2.COLOR_RGB2HSV)  # H in [0, 360)
            hsv[..., 0] = np.mod(hsv[..., 0] + hue, 360.0)
            img = cv2.cvtColor(hsv, cv2.COLOR_HSV2RGB)
        if fire[4] and sigma > 0:
            img = cv2.GaussianBlur(img, (0, 0), sigmaX=sigma, borderType=cv2.BORDER_REFLECT)
        if fire[5] and noise_std > 0:
            img = img + np.random.default_rng(noise_seed).normal(0.0, noise_std, img.shape).astype(np.float32)
        return np.clip(img, 0.0, 1.0).astype(np.float32)
