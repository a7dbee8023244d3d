"""Single-frame test-time refinement: minimise L_self over (R, t) by rendering and comparing.

Data path: frame + mesh + initial pose -> target mask M^P (given, or the depth fallback) -> a fixed crop window
around the object (1.5 x the larger side of the union of M^P's box and the initial silhouette's box, resampled to
256 x 256 as in the official code; the renderer draws the same window by changing K) -> per iteration: render at
(R, t) -> loss terms -> optimiser step. The best pose by loss is kept; NaN, an empty render or an object leaving the
frame stops the run and returns the best valid pose with a status.

Parametrisation: ``R = exp([w]_x) R_0`` with the increment ``w`` (axis-angle, radians, camera frame, starting at 0) and
``t`` in metres. The increment is a minimal, unconstrained chart centred on the initial pose, where its gradient is
that of SO(3) itself; a quaternion would add a fourth, gauge direction (its norm) that the optimiser must drift
along or be renormalised against.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from typing import Callable, Literal

import numpy as np
import torch

from ..errors import InputError
from ..geometry import crop_camera, rotvec_to_matrix, square_crop_box
from ..geometry.image import crop_image, mask_bbox
from ..io.frame import Frame
from ..io.mesh import Mesh
from ..losses import LossInputs, LossWeights, PerceptualLoss, SelfLoss
from ..eval.metrics import add_or_adds_error, rotation_error_deg, translation_error
from ..geometry.pose import Pose
from ..render import render
from ..render.mesh_data import cached_render_mesh
from .masks import fallback_mask
from .optim import make_optimizer

__all__ = ["RefineConfig", "RefineResult", "Refiner", "GroundTruth"]

Status = Literal["completed", "diverged", "empty-render", "out-of-frame"]


@dataclass
class RefineConfig:
    """Settings of the refinement loop (defaults: the paper's loss weights, 200 iterations, RAdam + Lookahead)."""

    iters: int = 200
    optimizer: str = "radam_lookahead"
    lr_rot: float = 0.03
    lr_trans: float = 0.002
    weights: LossWeights = field(default_factory=LossWeights)
    crop_size: int = 256
    crop_scale: float = 1.5
    geom_max_points: int = 2000
    geom_max_distance: float | None = None
    # L_geom keeps the observed points within this many object diameters of their median (None: all, as in the
    # paper); predicted masks that spill onto a background behind the object otherwise pull it backwards
    geom_extent: float | None = None
    seed: int = 0
    device: str = "cpu"
    # silhouette blur in squared crop pixels (None: the renderer's DIB-R default)
    sigma: float | None = None
    # soft-silhouette aggregation: DIB-R's product over contour edges, or the nearest edge only (see render)
    aggregate: str = "product"
    # gradient norm cap per parameter: RAdam's first steps are plain momentum SGD, scaled by the raw gradient
    max_grad_norm: float = 1.0


@dataclass
class GroundTruth:
    """Optional ground truth, used only to log pose errors (never by the loss)."""

    pose: Pose
    symmetric: bool = False


@dataclass
class RefineResult:
    """Outcome of one refinement.

    Attributes:
        pose: the best pose by loss (model-to-camera, metres).
        init_pose: the starting pose.
        status: ``completed`` or why the run stopped early (``diverged``, ``empty-render``, ``out-of-frame``).
        message: a human sentence about the status.
        best_iter: iteration whose pose is returned (0 = the initial pose).
        best_loss: its total loss.
        iterations: one dict per evaluated pose: ``iter``, ``total``, each active term, and with ground truth
            ``rot_err_deg``, ``trans_err_mm``, ``add_mm``.
        mask_source: ``given``, ``depth-fallback`` or ``init-render``.
        active_terms: the loss terms that contributed.
        notes: warnings for the user (terms switched off and why).
        seconds: wall time of the optimisation (shared equally among hypotheses refined together).
        crop_box: the crop window ``(x0, y0, w, h)`` in image coordinates.
        timings: seconds spent per stage over the run (render, loss_<term>, backward, optimizer); for a batch, of
            the whole batch (the same dict in every result).
    """

    pose: Pose
    init_pose: Pose
    status: Status
    message: str
    best_iter: int
    best_loss: float
    iterations: list[dict]
    mask_source: str
    active_terms: tuple[str, ...]
    notes: list[str]
    seconds: float
    crop_box: tuple[float, float, float, float]
    target_mask: np.ndarray | None = None
    timings: dict[str, float] = field(default_factory=dict)


class Refiner:
    """Refines object poses in single frames with L_self (Self6D).

    Example:
        >>> refiner = Refiner(RefineConfig(iters=200))
        >>> result = refiner.refine(frame, mesh, init_pose)          # doctest: +SKIP
        >>> result.pose.R, result.pose.t, result.status               # doctest: +SKIP

    Args:
        config: loop settings.
        perceptual: a shared :class:`PerceptualLoss` (built once when the weight is non-zero; off with a warning when
            no AlexNet weights can be loaded).
    """

    def __init__(self, config: RefineConfig | None = None, perceptual: PerceptualLoss | None = None):
        self.config = config or RefineConfig()
        if self.config.weights.perceptual > 0 and perceptual is None:
            perceptual = PerceptualLoss()
        self.loss = SelfLoss(
            self.config.weights, perceptual, self.config.geom_max_points, self.config.geom_max_distance
        ).to(self.config.device)

    # ------------------------------------------------------------------------------------------------------------
    def refine(
        self,
        frame: Frame,
        mesh: Mesh,
        init_pose: Pose,
        mask: np.ndarray | None = None,
        gt: GroundTruth | None = None,
        on_iteration: Callable[[int], None] | None = None,
    ) -> RefineResult:
        """Refine ``init_pose`` of ``mesh`` in ``frame``; see :meth:`refine_batch`."""
        return self.refine_batch(frame, mesh, [init_pose], mask, gt, on_iteration)[0]

    def refine_batch(
        self,
        frame: Frame,
        mesh: Mesh,
        init_poses: list[Pose],
        mask: np.ndarray | None = None,
        gt: GroundTruth | None = None,
        on_iteration: Callable[[int], None] | None = None,
    ) -> list[RefineResult]:
        """Refine several initial poses of one object in one frame, independently but in one batched optimisation.

        Each hypothesis has its own parameters, crop window, loss and stopping status; the optimisers work
        element-wise, so the results equal separate runs (up to floating-point summation order).

        Args:
            frame: RGB (and optionally depth, metres) with K.
            mesh: the object model in metres.
            init_poses: model-to-camera starting poses.
            mask: ``(H, W)`` bool target mask M^P shared by all hypotheses, or None for the per-hypothesis fallback
                (see :mod:`.masks`).
            gt: ground truth for logging pose errors.
            on_iteration: called with the iteration number after each evaluated pose (progress bars).

        Raises:
            InputError: a NaN / behind-camera initial pose, an empty or mis-sized mask, an initial pose that renders
                nothing.
        """
        cfg = self.config
        dev = torch.device(cfg.device)
        if not init_poses:
            raise ValueError("no initial pose given")
        for k, p in enumerate(init_poses):
            p.check(f"initial pose {k}" if len(init_poses) > 1 else "initial pose")
        B = len(init_poses)
        H, W = frame.height, frame.width
        rmesh = cached_render_mesh(mesh, dev)
        render_kw = {"aggregate": cfg.aggregate} if cfg.sigma is None else {"sigma": cfg.sigma, "aggregate": cfg.aggregate}
        f32 = dict(dtype=torch.float32, device=dev)
        K_full = torch.as_tensor(frame.K, **f32)

        R0 = torch.as_tensor(np.stack([p.R for p in init_poses]), **f32)
        t_init = torch.as_tensor(np.stack([p.t for p in init_poses]), **f32)
        with torch.no_grad():
            full = render(rmesh, R0, t_init, K_full, W, H)
        init_masks = full.hard_mask.cpu().numpy()
        init_depths = full.depth.cpu().numpy()
        for k in range(B):
            if not init_masks[k].any():
                raise InputError(f"initial pose {k}" if B > 1 else "initial pose", "the object is not visible at the initial pose (empty render)")
        if mask is not None:
            if mask.shape != (H, W):
                raise InputError("mask", f"mask is {mask.shape[1]}x{mask.shape[0]}, the frame {W}x{H}")
            if not mask.any():
                raise InputError("mask", "mask is empty (no object pixel)")

        notes: list[list[str]] = [[] for _ in range(B)]
        targets, sources, boxes = [], [], []
        for k in range(B):
            if mask is not None:
                target, source = mask.astype(bool), "given"
            else:
                target, source = fallback_mask(init_masks[k], init_depths[k], frame.depth, mesh.diameter, frame.K)
                notes[k].append(f"no mask given: using the {source} estimate of M^P")
            if frame.depth is None and cfg.weights.geom > 0:
                notes[k].append("no depth: the geometric term is off (RGB-only refinement)")
            targets.append(target)
            sources.append(source)
            boxes.append(self._crop_box(target, init_masks[k]))

        S = cfg.crop_size
        K_win = torch.stack([crop_camera(K_full, box, S) for box in boxes])
        sensor_rgb = torch.stack([torch.as_tensor(crop_image(frame.rgb, box, S), **f32) for box in boxes]).permute(0, 3, 1, 2) / 255.0
        target_t = torch.stack([torch.as_tensor(crop_image(m, box, S, nearest=True), **f32) for m, box in zip(targets, boxes)])
        sensor_depth = None
        if frame.depth is not None:
            sensor_depth = torch.stack([torch.as_tensor(crop_image(frame.depth, box, S, nearest=True), **f32) for box in boxes])
        active_terms = self.loss.active_terms(sensor_depth is not None)
        if cfg.weights.perceptual > 0 and "perceptual" not in active_terms:
            for n in notes:
                n.append("perceptual term off: no ImageNet AlexNet weights")

        extent = None if cfg.geom_extent is None else cfg.geom_extent * mesh.diameter
        cache = self.loss.prepare(sensor_rgb, target_t, sensor_depth, K_win, cfg.seed, geom_max_extent=extent)
        torch.manual_seed(cfg.seed)
        w = torch.zeros(B, 3, **f32, requires_grad=True)
        t = t_init.clone().requires_grad_(True)
        opt = make_optimizer([{"params": [w], "lr": cfg.lr_rot}, {"params": [t], "lr": cfg.lr_trans}], cfg.optimizer)

        points = mesh.vertices.astype(np.float64) if gt is not None else None
        logs: list[list[dict]] = [[] for _ in range(B)]
        best = [(math.inf, 0, p) for p in init_poses]
        status: list[Status] = ["completed"] * B
        messages = [f"completed {cfg.iters} iterations"] * B
        running = torch.ones(B, dtype=torch.bool, device=dev)
        timings: dict[str, float] = {}

        def tick(stage: str, since: float) -> float:
            now = time.perf_counter()
            timings[stage] = timings.get(stage, 0.0) + now - since
            return now

        def stop(k: int, why: Status, message: str) -> None:
            status[k], messages[k] = why, message
            running[k] = False

        start = time.perf_counter()
        for it in range(cfg.iters + 1):
            R = rotvec_to_matrix(w) @ R0
            poses = [Pose(Rk, tk) for Rk, tk in zip(R.detach().cpu().double().numpy(), t.detach().cpu().double().numpy())]
            for k in range(B):
                reason = self._out_of_frame(poses[k], frame) if running[k] else None
                if reason:
                    stop(k, "out-of-frame", f"iteration {it}: {reason}")
            if not running.any():
                break
            t0 = time.perf_counter()
            out = render(rmesh, R, t, K_win, S, S, **render_kw)
            tick("render", t0)
            covered = out.hard_mask.flatten(1).any(1)
            for k in range(B):
                if running[k] and not covered[k]:
                    stop(k, "empty-render", f"iteration {it}: the object left the crop window (empty render)")
            if not running.any():
                break
            inputs = LossInputs(sensor_rgb, target_t, out.rgb, out.soft_mask, out.hard_mask, K_win, sensor_depth, out.depth)
            total, terms = self.loss(inputs, seed=cfg.seed + it, timings=timings, cache=cache)
            values = total.detach().cpu().numpy()
            term_values = {name: v.detach().cpu().numpy() for name, v in terms.items()}
            for k in range(B):
                if not running[k]:
                    continue
                if not math.isfinite(float(values[k])):
                    stop(k, "diverged", f"iteration {it}: the loss is not finite")
                    continue
                record = {"iter": it, "total": float(values[k]), **{name: float(v[k]) for name, v in term_values.items()}}
                if gt is not None:
                    pk = poses[k]
                    record["rot_err_deg"] = rotation_error_deg(pk.R, gt.pose.R)
                    record["trans_err_mm"] = 1e3 * translation_error(pk.t, gt.pose.t)
                    record["add_mm"] = 1e3 * add_or_adds_error(pk.R, pk.t, gt.pose.R, gt.pose.t, points, gt.symmetric)
                logs[k].append(record)
                if record["total"] < best[k][0]:
                    best[k] = (record["total"], it, poses[k])
            if on_iteration is not None:
                on_iteration(it)
            if it == cfg.iters or not running.any():
                break  # the last pose is evaluated, not stepped from
            t0 = time.perf_counter()
            opt.zero_grad()
            keep = running.to(total.dtype)
            torch.where(torch.isfinite(total), total, torch.zeros_like(total)).mul(keep).sum().backward()
            t0 = tick("backward", t0)
            with torch.no_grad():
                for k in range(B):
                    if running[k] and not (torch.isfinite(w.grad[k]).all() and torch.isfinite(t.grad[k]).all()):
                        stop(k, "diverged", f"iteration {it}: non-finite gradient")
                for param in (w, t):
                    param.grad.nan_to_num_(0.0)
                    norm = param.grad.norm(dim=1, keepdim=True)
                    param.grad.mul_((cfg.max_grad_norm / norm.clamp(min=1e-12)).clamp(max=1.0))
                frozen_w, frozen_t = w.detach().clone(), t.detach().clone()
                opt.step()
                # stopped hypotheses keep their parameters (momentum would otherwise move them on)
                w.copy_(torch.where(running[:, None], w, frozen_w))
                t.copy_(torch.where(running[:, None], t, frozen_t))
            tick("optimizer", t0)
        seconds = time.perf_counter() - start

        results = []
        for k in range(B):
            if not logs[k]:
                raise InputError(f"initial pose {k}" if B > 1 else "initial pose", messages[k])
            results.append(RefineResult(
                pose=best[k][2], init_pose=init_poses[k], status=status[k], message=messages[k], best_iter=best[k][1],
                best_loss=best[k][0], iterations=logs[k], mask_source=sources[k], active_terms=active_terms,
                notes=notes[k], seconds=seconds / B, crop_box=boxes[k], target_mask=targets[k], timings=timings,
            ))
        return results

    def _crop_box(self, target: np.ndarray, init_mask: np.ndarray) -> tuple[float, float, float, float]:
        """The fixed crop window: ``crop_scale`` x the larger side of the union of the mask and initial boxes."""
        boxes = [b for b in (mask_bbox(target), mask_bbox(init_mask)) if b is not None]
        x0 = min(b[0] for b in boxes)
        y0 = min(b[1] for b in boxes)
        x1 = max(b[0] + b[2] for b in boxes)
        y1 = max(b[1] + b[3] for b in boxes)
        return square_crop_box((x0, y0, x1 - x0, y1 - y0), self.config.crop_scale)

    @staticmethod
    def _out_of_frame(pose: Pose, frame: Frame) -> str | None:
        """A reason when the object centre is behind the camera or projects far outside the image."""
        if not (np.isfinite(pose.R).all() and np.isfinite(pose.t).all()):
            return "the pose is not finite"
        if pose.t[2] <= 1e-3:
            return "the object went behind the camera"
        u = frame.K[0, 0] * pose.t[0] / pose.t[2] + frame.K[0, 2]
        v = frame.K[1, 1] * pose.t[1] / pose.t[2] + frame.K[1, 2]
        margin = 0.25 * max(frame.width, frame.height)
        if not (-margin <= u <= frame.width + margin and -margin <= v <= frame.height + margin):
            return f"the object centre projects to ({u:.0f}, {v:.0f}), outside the image"
        return None
