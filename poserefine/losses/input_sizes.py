"""The smallest inputs the image terms take: how many MS-SSIM levels fit a window, and AlexNet's smallest input
(:mod:`.msssim` and :mod:`.perceptual` use them; the settings check their sizes against them without loading torch)."""

from __future__ import annotations

__all__ = ["MS_SSIM_WEIGHTS", "WINDOW_SIZE", "levels_that_fit", "MIN_INPUT_SIZE"]

MS_SSIM_WEIGHTS = (0.0448, 0.2856, 0.3001, 0.2363, 0.1333)  # the published five-scale weights (Wang et al. 2003)
WINDOW_SIZE = 11  # MS-SSIM's Gaussian window, taps
MIN_INPUT_SIZE = 32  # pixels: the smallest side AlexNet's five layers leave a feature map on (1 x 1 at relu3-5)


def levels_that_fit(side: int) -> int:
    """The most levels (at most five) whose coarsest image still holds one 11-tap window, for a short side of ``side``
    pixels (0 when not even one level fits)."""
    levels = 0
    while levels < len(MS_SSIM_WEIGHTS) and side >= (WINDOW_SIZE - 1) * 2**levels + 1:
        levels += 1
    return levels
