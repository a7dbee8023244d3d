"""Image-side helpers: resampling a crop window out of an image (the image twin of ``geometry.crop_camera``),
mask boxes, and a few morphology steps.

The window ``(x0, y0, w, h)`` resampled to ``S_w x S_h`` is the same window a renderer draws with
``crop_camera(K, box, (S_w, S_h))``: pixel ``(i, j)`` of the window has its centre at the full-image point
``(x0 + (i + 0.5) w / S_w, y0 + (j + 0.5) h / S_h)`` (pixel-corner convention of :mod:`poserefine.geometry`).
"""

from __future__ import annotations

import cv2
import numpy as np

__all__ = ["crop_image", "mask_bbox", "dilate_mask", "largest_component"]


def _window_to_image_affine(box: tuple[float, float, float, float], out_w: int, out_h: int) -> np.ndarray:
    x0, y0, w, h = box
    sx, sy = w / out_w, h / out_h
    # cv2 puts pixel centres at integer coordinates, ours at +0.5: shift on both sides
    return np.array([[sx, 0.0, x0 + 0.5 * sx - 0.5], [0.0, sy, y0 + 0.5 * sy - 0.5]], np.float64)


def crop_image(
    image: np.ndarray, box: tuple[float, float, float, float], size: int | tuple[int, int], nearest: bool = False
) -> np.ndarray:
    """Resample the window ``box`` of ``image`` to ``size``; outside the image is 0.

    Args:
        image: ``(H, W)`` or ``(H, W, C)``, any dtype cv2 handles (uint8, uint16, float32, bool via uint8).
        box: ``(x0, y0, w, h)`` in full-image coordinates.
        size: ``S`` or ``(S_w, S_h)``.
        nearest: nearest-neighbour sampling (for depth and masks: never blend across object edges); else bilinear,
            with an area pre-filter when the window shrinks the image.
    """
    out_w, out_h = (size, size) if isinstance(size, int) else size
    src = image.astype(np.uint8) if image.dtype == bool else image
    scale = max(box[2] / out_w, box[3] / out_h)
    if not nearest and scale > 1.5:
        k = int(round(scale)) | 1  # odd box filter about the size of one output pixel
        src = cv2.blur(src, (k, k))
    M = _window_to_image_affine(box, out_w, out_h)
    out = cv2.warpAffine(
        src, M, (out_w, out_h),
        flags=(cv2.INTER_NEAREST if nearest else cv2.INTER_LINEAR) | cv2.WARP_INVERSE_MAP,
        borderMode=cv2.BORDER_CONSTANT, borderValue=0,
    )
    return out.astype(bool) if image.dtype == bool else out


def mask_bbox(mask: np.ndarray) -> tuple[int, int, int, int] | None:
    """``(x, y, w, h)`` of the non-zero pixels (BOP's ``w = x_max - x_min + 1`` pixel span), or None when empty."""
    ys, xs = np.nonzero(mask)
    if len(xs) == 0:
        return None
    return int(xs.min()), int(ys.min()), int(xs.max() - xs.min() + 1), int(ys.max() - ys.min() + 1)


def dilate_mask(mask: np.ndarray, radius: int) -> np.ndarray:
    """Dilate a bool mask by a disc of ``radius`` pixels."""
    if radius <= 0:
        return mask.copy()
    k = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * radius + 1, 2 * radius + 1))
    return cv2.dilate(mask.astype(np.uint8), k).astype(bool)


def largest_component(mask: np.ndarray) -> np.ndarray:
    """The largest 8-connected component of a bool mask (the mask itself when empty)."""
    n, labels, stats, _ = cv2.connectedComponentsWithStats(mask.astype(np.uint8), connectivity=8)
    if n <= 1:
        return mask.copy()
    best = 1 + int(np.argmax(stats[1:, cv2.CC_STAT_AREA]))
    return labels == best
