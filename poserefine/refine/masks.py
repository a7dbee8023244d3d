"""Where the target mask M^P comes from when none is given: a documented fallback from depth and the initial pose.

Fallback (``"depth-fallback"``): take the initial pose's rendered silhouette, dilate it by a margin (a quarter of its
larger box side, at least 8 px) to cover the initial error, and keep the pixels whose sensor depth lies within the
rendered depth range widened by half the object diameter; the largest connected component is the mask. This is right
when the object stands apart in depth from its surroundings and the initial pose overlaps it; it leaks onto a table
top that touches the object at the same depth, and it cannot separate two objects in contact. Without depth the
fallback is the initial silhouette itself (``"init-render"``), which only anchors the other terms.
"""

from __future__ import annotations

import numpy as np

from ..imaging import dilate_mask, largest_component, mask_bbox

__all__ = ["fallback_mask"]


def fallback_mask(
    init_mask: np.ndarray,
    init_depth: np.ndarray,
    sensor_depth: np.ndarray | None,
    diameter: float,
) -> tuple[np.ndarray, str]:
    """``(mask, source)`` estimated from the initial render and the sensor depth (see the module docstring).

    Args:
        init_mask: ``(H, W)`` bool rendered silhouette at the initial pose.
        init_depth: ``(H, W)`` rendered depth at the initial pose, metres (0 = empty).
        sensor_depth: ``(H, W)`` sensor depth in metres or None.
        diameter: object diameter, metres.
    """
    box = mask_bbox(init_mask)
    if box is None:
        return init_mask.copy(), "init-render"
    if sensor_depth is None:
        return init_mask.copy(), "init-render"
    margin = max(8, int(round(0.25 * max(box[2], box[3]))))
    region = dilate_mask(init_mask, margin)
    z = init_depth[init_mask]
    lo, hi = float(z.min()) - 0.5 * diameter, float(z.max()) + 0.5 * diameter
    keep = region & (sensor_depth > lo) & (sensor_depth < hi)
    if not keep.any():
        return init_mask.copy(), "init-render"
    return largest_component(keep), "depth-fallback"
