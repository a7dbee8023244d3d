"""Where the target mask M^P comes from when none is given: a documented fallback from depth and the initial pose.

Fallback (``"depth-fallback"``): take the initial pose's rendered silhouette, dilate it by a margin (a quarter of its
larger box side, at least 8 px) to cover the initial error, and keep the pixels whose sensor depth lies within the
rendered depth range widened by half the object diameter. The supporting surface is then removed: a plane is fitted
(RANSAC, 5 mm) to the ring of region pixels outside the initial silhouette, where the table dominates, and its inliers
are dropped everywhere. The largest connected component is the mask. This is right when the object stands apart from
its surroundings in depth or on a plane and the initial pose overlaps it; it cannot separate two objects in contact. Without depth the
fallback is the initial silhouette itself (``"init-render"``), which only anchors the other terms.
"""

from __future__ import annotations

import numpy as np

from ..geometry.image import dilate_mask, largest_component, mask_bbox

__all__ = ["fallback_mask"]


def fallback_mask(
    init_mask: np.ndarray,
    init_depth: np.ndarray,
    sensor_depth: np.ndarray | None,
    diameter: float,
    K: np.ndarray | None = None,
) -> tuple[np.ndarray, str]:
    """``(mask, source)`` estimated from the initial render and the sensor depth (see the module docstring).

    Args:
        init_mask: ``(H, W)`` bool rendered silhouette at the initial pose.
        init_depth: ``(H, W)`` rendered depth at the initial pose, metres (0 = empty).
        sensor_depth: ``(H, W)`` sensor depth in metres or None.
        diameter: object diameter, metres.
        K: ``(3, 3)`` intrinsics, needed for the plane removal (skipped without it).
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
    keep = region & (sensor_depth > max(lo, 0.0)) & (sensor_depth < hi)
    keep &= ~_support_plane(sensor_depth, keep & ~init_mask, keep, K)
    if not keep.any():
        return init_mask.copy(), "init-render"
    return largest_component(keep), "depth-fallback"


def _support_plane(depth: np.ndarray, ring: np.ndarray, region: np.ndarray, K: np.ndarray | None,
                   threshold: float = 0.005) -> np.ndarray:
    """Pixels of ``region`` on the dominant plane of the ``ring`` pixels (empty when there is no clear plane)."""
    out = np.zeros_like(region)
    if K is None or ring.sum() < 50:
        return out
    import open3d as o3d
    import torch

    from ..geometry import backproject_depth

    d = torch.as_tensor(depth, dtype=torch.float64)
    Kt = torch.as_tensor(K, dtype=torch.float64)
    ring_pts = backproject_depth(d, Kt, torch.as_tensor(ring)).numpy()
    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(ring_pts))
    o3d.utility.random.seed(0)
    plane, inliers = cloud.segment_plane(threshold, 3, 200)
    if len(inliers) < 0.3 * len(ring_pts):
        return out
    region = region & (depth > 0)  # backproject_depth skips invalid depth: keep the pixel lists aligned
    vs, us = np.nonzero(region)
    pts = backproject_depth(d, Kt, torch.as_tensor(region)).numpy()
    dist = np.abs(pts @ np.asarray(plane[:3]) + plane[3])
    out[vs[dist < threshold], us[dist < threshold]] = True
    return out
