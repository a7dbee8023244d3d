"""The render-and-compare step shared by single-frame refinement and stage-2 fine-tuning.

Chain: target mask M^P -> crop box -> sensor RGB / depth / M^P resampled into the window, the window's K, the loss's
sensor cache, and from the loss's objective the render's silhouette aggregation and the object's occlusion tolerance
(all once: :class:`ComparisonWindow`) -> per pose batch: render in the window and evaluate L_self (:func:`compare`).

Crop box (one rule for both users, :func:`window_box`): a square of side ``crop_scale`` x the larger side of the union
of M^P's box and, when given, the initial silhouette's box, centred on that union (the official Self6D crop,
:func:`poserefine.geometry.square_crop_box`); it may extend past the image, which reads as 0 there. Refinement passes
the initial silhouette (the object may start far from M^P and must stay in view); fine-tuning passes none (the
student's pose is where it is, the window follows the teacher's mask). The window is resampled to ``S x S``; the
renderer draws the same window by the change of K of :func:`poserefine.geometry.crop_camera`.

Two constructors: :meth:`ComparisonWindow.from_frame` crops numpy frames with cv2
(:func:`poserefine.geometry.image.crop_image`, the refiner's numbers), :meth:`ComparisonWindow.from_tensors` crops
tensors already on the device with the same affine in torch (:func:`crop_windows`; fine-tuning, no copy to the host).
Poses are model-to-camera, metres, OpenCV camera (x right, y down, z forward).
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Sequence

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor

from ..geometry import crop_camera, square_crop_box
from ..geometry.image import crop_image, mask_bbox
from ..io.frame import Frame
from ..losses import LossInputs, SelfLoss, SensorCache
from ..render import RenderMesh, RenderOutput, render

__all__ = ["Box", "ComparisonWindow", "compare", "render_window", "crop_windows", "window_box"]

Box = tuple[float, float, float, float]


def window_box(target_box: Box | None, init_box: Box | None = None, crop_scale: float = 1.5) -> Box:
    """The crop window ``(x0, y0, side, side)`` (image pixels, pixel-corner convention) of the module's rule.

    Args:
        target_box: ``(x, y, w, h)`` of M^P (:func:`~poserefine.geometry.image.mask_bbox`), or None when empty.
        init_box: the same of the initial silhouette, or None (fine-tuning: the window follows M^P alone).
        crop_scale: side of the square relative to the larger side of the union of the boxes.
    """
    boxes = [b for b in (target_box, init_box) if b is not None]
    if not boxes:
        raise ValueError("no box to build a crop window from (empty masks)")
    x0 = min(b[0] for b in boxes)
    y0 = min(b[1] for b in boxes)
    x1 = max(b[0] + b[2] for b in boxes)
    y1 = max(b[1] + b[3] for b in boxes)
    return square_crop_box((x0, y0, x1 - x0, y1 - y0), crop_scale)


def _tensor_mask_boxes(masks: Tensor) -> list[Box]:
    """``(x, y, w, h)`` of each ``(N, H, W)`` mask as :func:`mask_bbox` gives it (one transfer for all)."""
    if not bool(masks.flatten(1).any(1).all()):
        raise ValueError("a target mask is empty (no object pixel)")
    cols, rows = masks.any(1), masks.any(2)  # (N, W), (N, H)
    W, H = cols.shape[1], rows.shape[1]
    x0 = cols.int().argmax(1)
    x1 = W - 1 - cols.flip(1).int().argmax(1)
    y0 = rows.int().argmax(1)
    y1 = H - 1 - rows.flip(1).int().argmax(1)
    spans = torch.stack([x0, y0, x1 - x0 + 1, y1 - y0 + 1], 1).tolist()
    return [tuple(int(v) for v in s) for s in spans]


def _blur_like_cv2(image: Tensor, k: int) -> Tensor:
    """``cv2.blur`` with a ``k x k`` box (``(C, H, W)``); its default border, reflect-101, is torch's ``reflect``."""
    p = k // 2
    return F.avg_pool2d(F.pad(image[None], (p, p, p, p), mode="reflect"), k, stride=1)[0]


def _nearest_source(start: float, side: float, size: int, extent: int, device: torch.device) -> tuple[Tensor, Tensor]:
    """Source index along one axis of each output pixel, and whether it lies in the image.

    The pixel containing the sample point ``start + (i + 0.5) side / size`` (a point on a pixel edge belongs to the
    right / lower pixel), summed in the order ``cv2.warpAffine`` sums the affine, so that points on an edge land on
    the same side as in ``crop_image``.
    """
    step = side / size
    u = step * torch.arange(size, dtype=torch.float64, device=device) + (start + 0.5 * step - 0.5) + 0.5
    # cv2 reads a point exactly on the far image edge now as the last pixel, now as outside; here it is outside
    return u.floor().long().clamp(0, extent - 1), (u >= 0) & (u < extent)


def crop_windows(images: Tensor, boxes: Sequence[Box], size: int, nearest: bool = False) -> Tensor:
    """Resample window ``boxes[n]`` of ``images[n]`` to ``size x size``: the torch twin of ``crop_image``.

    Same affine (output pixel ``(i, j)`` samples the full-image point ``(x0 + (i + 0.5) w / S, y0 + (j + 0.5) h / S)``)
    and same area pre-filter (a box blur when the window shrinks the image by more than 1.5) as
    :func:`~poserefine.geometry.image.crop_image`; outside the image is 0.

    Args:
        images: ``(N, C, H, W)`` floating point, any device.
        boxes: ``N`` windows ``(x0, y0, w, h)`` in full-image pixels.
        size: output side ``S``.
        nearest: nearest neighbour (depth, masks), the pixel containing the sample point; else bilinear (``grid_sample``,
            ``align_corners=False``: -1 / 1 are the outer image edges).

    Returns:
        ``(N, C, S, S)``; equal to ``crop_image`` for nearest (but at a sample point exactly on the far image edge,
        which cv2 reads now as the last pixel, now as outside), within float rounding for bilinear on float images
        (``tests/refine/test_window.py``).
    """
    H, W = images.shape[-2:]
    centres = torch.arange(size, dtype=torch.float64, device=images.device) + 0.5
    out = []
    for n, (x0, y0, w, h) in enumerate(boxes):
        if nearest:
            (cols, in_x), (rows, in_y) = (_nearest_source(x0, w, size, W, images.device),
                                          _nearest_source(y0, h, size, H, images.device))
            out.append(images[n][:, rows][:, :, cols] * (in_y[:, None] & in_x[None, :]).to(images.dtype))
            continue
        u, v = x0 + centres * (w / size), y0 + centres * (h / size)  # (S,) sample points, pixel-corner convention
        src = images[n]
        scale = max(w / size, h / size)
        if scale > 1.5:
            src = _blur_like_cv2(src, int(round(scale)) | 1)
        grid = torch.stack(torch.broadcast_tensors(2 * u[None, :] / W - 1, 2 * v[:, None] / H - 1), -1)
        out.append(F.grid_sample(src[None], grid[None].to(images.dtype), mode="bilinear", padding_mode="zeros",
                                 align_corners=False)[0])
    return torch.stack(out)


@dataclass
class ComparisonWindow:
    """``B`` crop windows (one per hypothesis or detection) in which poses are rendered and compared.

    Attributes:
        boxes: ``B`` windows ``(x0, y0, side, side)`` in full-image pixels, by :func:`window_box`.
        size: side ``S`` of the resampled windows, pixels.
        K: ``(B, 3, 3)`` intrinsics of the windows (``crop_camera`` of the frame's K).
        sensor_rgb: ``(B, 3, S, S)`` in [0, 1].
        target_mask: ``(B, S, S)`` float 0 / 1, M^P.
        sensor_depth: ``(B, S, S)`` metres (0: no measurement), or None without depth (L_geom off).
        cache: ``SelfLoss.prepare`` of the sensor side, fixed while the poses change.
        sigma: the silhouette blur rendered into these windows, squared window pixels (None: the renderer's
            default); the cache's soft target was made with the same blur.
        aggregate: the renderer's soft-silhouette aggregation in these windows, as the loss's objective fixes it
            (:meth:`~poserefine.losses.SelfLoss.silhouette_aggregate`): what :func:`compare` renders with.
        occlusion_tolerance: metres of the loss's occlusion test for this object (the objective's for its
            diameter), None when it has none; the cache holds it only where there is depth.
    """

    boxes: list[Box]
    size: int
    K: Tensor
    sensor_rgb: Tensor
    target_mask: Tensor
    sensor_depth: Tensor | None
    cache: SensorCache
    sigma: float | None = None
    aggregate: str = "product"
    occlusion_tolerance: float | None = None

    def select(self, rows: list[int]) -> "ComparisonWindow":
        """The windows ``rows`` only (the hypotheses still running, say), with their part of the cache."""
        idx = torch.as_tensor(rows, dtype=torch.long, device=self.K.device)
        return ComparisonWindow([self.boxes[k] for k in rows], self.size, self.K[idx], self.sensor_rgb[idx],
                                self.target_mask[idx], None if self.sensor_depth is None else self.sensor_depth[idx],
                                self.cache.select(rows), self.sigma, self.aggregate, self.occlusion_tolerance)

    @classmethod
    def from_frame(
        cls,
        frame: Frame,
        target_masks: Sequence[np.ndarray],
        init_masks: Sequence[np.ndarray] | None,
        size: int,
        crop_scale: float,
        loss: SelfLoss,
        seed: int = 0,
        geom_max_extent: float | None = None,
        device: str | torch.device = "cpu",
        occlusion_tolerance: float | None = None,
        silhouette_sigma: float | None = None,
        geom_max_points: int | None = None,
        diameter: float | None = None,
        aggregate: str = "product",
    ) -> "ComparisonWindow":
        """Windows of one numpy frame, cropped with cv2 (``crop_image``).

        Args:
            frame: RGB uint8, depth metres or None, K.
            target_masks: ``B`` ``(H, W)`` bool M^P.
            init_masks: ``B`` ``(H, W)`` bool initial silhouettes (joined into the box), or None.
            size, crop_scale: window side ``S`` (pixels) and box scale (see :func:`window_box`).
            loss: the L_self module whose sensor cache is prepared; its objective fixes the window's ``aggregate``
                and, given the object's ``diameter``, its occlusion tolerance.
            seed: seed of the cache's point subsampling.
            geom_max_extent: L_geom's point extent in **metres** (None: every M^P point).
            device: where the tensors live.
            occlusion_tolerance: metres, for the loss's occlusion test (None: the loss's objective's for
                ``diameter`` when it is given, else the loss's own setting).
            silhouette_sigma: the render blur of these windows in squared window pixels, rendered by
                :func:`compare` and used for the loss's soft target (None: the renderer's default and the loss's
                own setting).
            geom_max_points: the cap on L_geom's clouds in these windows (None: the loss's own).
            diameter: the object's diameter in metres (the objective's occlusion tolerance), or None.
            aggregate: the soft-silhouette aggregation asked for (the objective may fix another one).
        """
        inits = init_masks if init_masks is not None else [None] * len(target_masks)
        boxes = [window_box(mask_bbox(m), None if i is None else mask_bbox(i), crop_scale) for m, i in zip(target_masks, inits)]
        f32 = dict(dtype=torch.float32, device=torch.device(device))
        K_full = torch.as_tensor(frame.K, **f32)
        K_win = torch.stack([crop_camera(K_full, box, size) for box in boxes])
        rgb = torch.stack([torch.as_tensor(crop_image(frame.rgb, box, size), **f32) for box in boxes]).permute(0, 3, 1, 2) / 255.0
        target = torch.stack([torch.as_tensor(crop_image(m, box, size, nearest=True), **f32) for m, box in zip(target_masks, boxes)])
        depth = None
        if frame.depth is not None:
            depth = torch.stack([torch.as_tensor(crop_image(frame.depth, box, size, nearest=True), **f32) for box in boxes])
        tolerance = _tolerance(loss, occlusion_tolerance, diameter)
        cache = loss.prepare(rgb, target, depth, K_win, seed, geom_max_extent=geom_max_extent,
                             occlusion_tolerance=tolerance, silhouette_sigma=silhouette_sigma,
                             geom_max_points=geom_max_points)
        return cls(boxes, size, K_win, rgb, target, depth, cache, silhouette_sigma, loss.silhouette_aggregate(aggregate),
                   loss.occlusion_tolerance if tolerance is None else tolerance)

    @classmethod
    @torch.no_grad()
    def from_tensors(
        cls, images: Tensor, depth: Tensor, K: Tensor, target_masks: Tensor, size: int, crop_scale: float,
        loss: SelfLoss, seed: int = 0, geom_max_extent: float | None = None, occlusion_tolerance: float | None = None,
        diameter: float | None = None, aggregate: str = "product",
    ) -> "ComparisonWindow":
        """Windows of frames already on the device, cropped in torch (:func:`crop_windows`); no initial silhouette.

        Args:
            images: ``(B, 3, H, W)`` [0, 1], the frame of each window (repeat a frame for several windows).
            depth: ``(B, H, W)`` metres; 0 is no measurement, and windows with no depth at all drop L_geom.
            K: ``(B, 3, 3)`` intrinsics of the frames.
            target_masks: ``(B, H, W)`` bool M^P, none empty.
            size, crop_scale, loss, seed, geom_max_extent, occlusion_tolerance, diameter, aggregate: as in
                :meth:`from_frame` (metres).
        """
        boxes = [window_box(b, None, crop_scale) for b in _tensor_mask_boxes(target_masks)]
        K_win = torch.stack([crop_camera(K[n].float(), box, size) for n, box in enumerate(boxes)])
        rgb = crop_windows(images.float(), boxes, size)
        target = crop_windows(target_masks[:, None].float(), boxes, size, nearest=True)[:, 0]
        sensor_depth = crop_windows(depth[:, None].float(), boxes, size, nearest=True)[:, 0]
        sensor_depth = sensor_depth if bool((sensor_depth > 0).any()) else None
        tolerance = _tolerance(loss, occlusion_tolerance, diameter)
        cache = loss.prepare(rgb, target, sensor_depth, K_win, seed, geom_max_extent=geom_max_extent,
                             occlusion_tolerance=tolerance)
        return cls(boxes, size, K_win, rgb, target, sensor_depth, cache, None, loss.silhouette_aggregate(aggregate),
                   loss.occlusion_tolerance if tolerance is None else tolerance)


def _tolerance(loss: SelfLoss, tolerance: float | None, diameter: float | None) -> float | None:
    """The occlusion tolerance asked for, else the loss's objective's for ``diameter`` (None: the loss's own)."""
    if tolerance is None and diameter is not None:
        return loss.occlusion_tolerance_for(diameter)
    return tolerance


def compare(
    window: ComparisonWindow,
    render_mesh: RenderMesh,
    R: Tensor,
    t: Tensor,
    loss: SelfLoss,
    seed: int = 0,
    *,
    aggregate: str | None = None,
    timings: dict[str, float] | None = None,
) -> tuple[Tensor, dict[str, Tensor], RenderOutput]:
    """Render the ``B`` poses in their windows and evaluate L_self against the window's sensor side.

    Args:
        window: ``B`` windows.
        render_mesh: the object (metres).
        R: ``(B, 3, 3)``, t: ``(B, 3)`` model-to-camera poses (differentiable).
        loss: the module that prepared ``window.cache``.
        seed: seed of this evaluation's rendered-point subsampling (L_geom).
        aggregate: the renderer's soft-silhouette aggregation (None: the window's; the blur is the window's
            ``sigma``).
        timings: if given, accumulates seconds under ``render`` and ``loss_<term>``.

    Returns:
        Weighted total ``(B,)``, each unweighted term ``(B,)``, and the render.
    """
    start = time.perf_counter()
    out = render_window(window, render_mesh, R, t, aggregate)
    if timings is not None:
        timings["render"] = timings.get("render", 0.0) + time.perf_counter() - start
    has_depth = window.sensor_depth is not None
    inputs = LossInputs(window.sensor_rgb, window.target_mask, out.rgb, out.soft_mask, out.hard_mask, window.K,
                        window.sensor_depth, out.depth if has_depth else None)
    total, terms = loss(inputs, seed=seed, timings=timings, cache=window.cache)
    return total, terms, out


def render_window(window: ComparisonWindow, render_mesh: RenderMesh, R: Tensor, t: Tensor,
                  aggregate: str | None = None) -> RenderOutput:
    """Render the ``B`` poses (model-to-camera, metres) into their windows with the windows' silhouette blur and
    (``aggregate`` None) aggregation."""
    kw = {} if window.sigma is None else {"sigma": window.sigma}
    return render(render_mesh, R, t, window.K, window.size, window.size,
                  aggregate=window.aggregate if aggregate is None else aggregate, **kw)
