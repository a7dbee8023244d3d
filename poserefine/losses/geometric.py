"""L_geom: symmetric chamfer distance between the observed and the rendered visible surfaces (Self6D Eq. 8).

P^S = backproject(D^S, M^P, K) and P^R = backproject(D^R, M^R, K) in camera space (metres). Nearest neighbours are
found without gradient (a SciPy KD-tree on CPU, a chunked ``cdist`` on other devices); the distances to them are
differentiable, so gradients reach R and t through the rendered depth. Both clouds are subsampled to a cap by pixel
with one seeded key per window pixel (:func:`sample_pixels`): a silhouette one pixel larger changes the sample by a
point, not all of it, and where both surfaces are seen both clouds hold the same pixels. Two optional
robustifications, for imperfect masks and noisy depth: ``max_extent`` drops sensor points farther than it from the
median observed point (M^P pixels that spill onto a background lie farther from the object than the object is
large), and ``max_distance`` drops pairs farther apart than it.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from ..geometry import backproject_depth

__all__ = ["nearest_neighbors", "chamfer_distance", "geom_loss", "SensorCloud", "sensor_clouds", "within_extent",
           "sample_pixels", "pixel_keys"]


def nearest_neighbors(query: Tensor, reference: Tensor, chunk: int = 4096, tree=None) -> Tensor:
    """Index into ``reference`` ``(M, 3)`` of the nearest point of every ``query`` ``(N, 3)`` point, no gradient.

    ``tree``: a prebuilt ``scipy.spatial.cKDTree`` of ``reference`` (CPU), for a reference used many times.
    """
    q, r = query.detach(), reference.detach()
    if q.device.type == "cpu":
        from scipy.spatial import cKDTree

        tree = tree if tree is not None else cKDTree(r.double().numpy())
        _, idx = tree.query(q.double().numpy(), k=1)
        return torch.from_numpy(idx).to(torch.long)
    out = [torch.cdist(q[i : i + chunk], r).argmin(1) for i in range(0, len(q), chunk)]
    return torch.cat(out)


def chamfer_distance(a: Tensor, b: Tensor, max_distance: float | None = None, tree_a=None) -> Tensor:
    """Symmetric chamfer distance ``mean_a min_b |a - b| + mean_b min_a |a - b|`` (metres, not squared).

    Args:
        a, b: ``(N, 3)`` and ``(M, 3)`` point clouds.
        max_distance: if given, pairs farther apart are left out of each mean (outlier rejection).
        tree_a: a prebuilt KD-tree of ``a`` (when ``a`` is fixed over many calls, on CPU).
    """
    if a.ndim != 2 or a.shape[1] != 3 or b.ndim != 2 or b.shape[1] != 3:
        raise ValueError(f"point clouds must be (N, 3), got {tuple(a.shape)} and {tuple(b.shape)}")
    if len(a) == 0 or len(b) == 0:
        raise ValueError("chamfer distance of an empty point cloud")
    total = a.new_zeros(())
    for src, dst, tree in ((a, b, None), (b, a, tree_a)):
        d = (src - dst[nearest_neighbors(src, dst, tree=tree)]).norm(dim=1)
        if max_distance is not None:
            keep = d < max_distance
            d = d[keep] if keep.any() else d  # all outliers: keep them rather than return a zero loss
        total = total + d.mean()
    return total


def pixel_keys(height: int, width: int, seed: int = 0, device: str | torch.device = "cpu") -> Tensor:
    """``(height, width)`` int64: a seeded random permutation of a window's pixels, the keys of :func:`sample_pixels`."""
    gen = torch.Generator().manual_seed(seed)
    return torch.randperm(height * width, generator=gen).reshape(height, width).to(device)


def sample_pixels(valid: Tensor, cap: int, seed: int = 0, keys: Tensor | None = None) -> Tensor:
    """At most ``cap`` of the True pixels of ``valid`` ``(H, W)``: those with the smallest keys of a seeded random
    permutation of the image's pixels (all of them when there are at most ``cap``).

    A pixel's key depends only on its place and the seed, so a mask one pixel larger or smaller changes the sample by
    at most two pixels. Drawing ``cap`` of the mask's pixel list at random instead draws a new sample whenever the
    count changes, and the loss jumps with it. ``keys``: ``pixel_keys(H, W, seed)`` when they are at hand (a
    window's :class:`SensorCloud` keeps them), else they are drawn here.
    """
    if int(valid.sum()) <= cap:
        return valid
    if keys is None:
        keys = pixel_keys(valid.shape[0], valid.shape[1], seed, valid.device)
    threshold = torch.kthvalue(keys[valid], cap).values  # keys are distinct: exactly cap pixels pass
    return valid & (keys <= threshold)


def _within_extent_mask(points: Tensor, max_extent: float | None) -> Tensor | None:
    """Which of the points ``(N, 3)`` are within ``max_extent`` of their median (None: all)."""
    if max_extent is None or len(points) == 0:
        return None
    keep = (points - points.median(dim=0).values).norm(dim=1) <= max_extent
    return keep if keep.any() else None


def within_extent(points: Tensor, max_extent: float | None) -> Tensor:
    """The points of ``(N, 3)`` no farther than ``max_extent`` (metres) from their coordinate-wise median; all of them
    when ``max_extent`` is None or none would be left. The median lies on the object while most points do."""
    keep = _within_extent_mask(points, max_extent)
    return points if keep is None else points[keep]


@dataclass
class SensorCloud:
    """The observed visible surface of one image, subsampled once, with its KD-tree (CPU) for repeated queries, and
    the window's :func:`pixel_keys` (the rendered cloud is sampled with the same ones)."""

    points: Tensor
    tree: object | None = None
    keys: Tensor | None = None


def sensor_clouds(
    sensor_depth: Tensor, target_mask: Tensor, K: Tensor, max_points: int = 2000, seed: int = 0,
    max_extent: float | None = None,
) -> list[SensorCloud]:
    """P^S = backproject(D^S, M^P, K) per image of the batch, :func:`within_extent` ``max_extent``, subsampled to
    ``max_points`` by :func:`sample_pixels` with ``seed``: at a pose that fits, both clouds then hold the same
    pixels' points, rather than two independent samples of the surface, whose nearest-neighbour distances a small
    turn can shorten."""
    B = sensor_depth.shape[0]
    Ks = K.expand(B, 3, 3) if K.ndim == 2 else K
    keys = pixel_keys(sensor_depth.shape[1], sensor_depth.shape[2], seed, sensor_depth.device)
    out = []
    for i in range(B):
        depth = sensor_depth[i].detach()
        valid = (target_mask[i] > 0.5) & (depth > 0)
        keep = _within_extent_mask(backproject_depth(depth, Ks[i], valid), max_extent)
        if keep is not None:  # the points are in row-major pixel order, as the True pixels of `valid`
            rows, cols = torch.nonzero(valid, as_tuple=True)
            valid = torch.zeros_like(valid)
            valid[rows[keep], cols[keep]] = True
        # the same pixels as the rendered cloud's sample where both surfaces are seen (sample_pixels, same seed)
        pts = backproject_depth(depth, Ks[i], sample_pixels(valid, max_points, seed, keys))
        tree = None
        if pts.device.type == "cpu" and len(pts):
            from scipy.spatial import cKDTree

            tree = cKDTree(pts.double().numpy())
        out.append(SensorCloud(pts, tree, keys))
    return out


def geom_loss(
    sensor_depth: Tensor,
    target_mask: Tensor,
    rendered_depth: Tensor,
    rendered_mask: Tensor,
    K: Tensor,
    max_points: int = 2000,
    max_distance: float | None = None,
    seed: int = 0,
    sensor: list[SensorCloud] | None = None,
    max_extent: float | None = None,
) -> Tensor:
    """Chamfer distance between back-projected sensor and rendered depth, ``(B,)`` metres.

    Args:
        sensor_depth: ``(B, H, W)`` D^S in metres (0 = invalid).
        target_mask: ``(B, H, W)`` M^P.
        rendered_depth: ``(B, H, W)`` D^R in metres (0 where empty), differentiable.
        rendered_mask: ``(B, H, W)`` M^R (the hard mask).
        K: ``(3, 3)`` or ``(B, 3, 3)`` intrinsics of these images (of the crop, for crops).
        max_points: cap on each cloud (seeded subsampling).
        max_distance: optional outlier threshold in metres.
        sensor: ``sensor_clouds(sensor_depth, target_mask, K, max_points, seed, max_extent)`` when the sensor side is fixed over
            many calls (the sensor cloud is then subsampled once; without it they are made here: the same result).
        max_extent: drop sensor points farther than this (metres) from their median (:func:`within_extent`).

    An image whose sensor or rendered cloud is empty gets 0 (the mask term still acts on it). No gradient flows into
    the sensor depth.
    """
    if sensor is None:
        sensor = sensor_clouds(sensor_depth, target_mask, K, max_points, seed, max_extent)
    B = sensor_depth.shape[0]
    Ks = K.expand(B, 3, 3) if K.ndim == 2 else K
    out = []
    for i in range(B):
        ps, tree = sensor[i].points, sensor[i].tree
        # per image (a result does not depend on its place in the batch), and by pixel (sample_pixels)
        rendered = sample_pixels((rendered_mask[i] > 0.5) & (rendered_depth[i] > 0), max_points, seed, sensor[i].keys)
        pr = backproject_depth(rendered_depth[i], Ks[i], rendered)
        if len(ps) == 0 or len(pr) == 0:
            out.append(rendered_depth.new_zeros(()) + 0.0 * rendered_depth[i].sum())
            continue
        out.append(chamfer_distance(ps, pr, max_distance, tree_a=tree))
    return torch.stack(out)

