"""Single-frame test-time refinement: minimise L_self over (R, t) by rendering and comparing.

Data path: frame + mesh + initial pose -> target mask M^P (given, or the depth fallback) -> a fixed crop window
around the object (1.5 x the larger side of the union of M^P's box and the initial silhouette's box, resampled to
256 x 256 as in the official code; the renderer draws the same window by changing K; :mod:`.window`) -> per
iteration: render at (R, t) and compare (:func:`.window.compare`) -> record -> optimiser step. The best pose by loss
is kept; NaN, an empty render or an object leaving the frame stops the run and returns the best valid pose with a
status.

Coarse to fine (``RefineConfig.coarse_crop_size``, with the converge schedule): a hypothesis first compares in the
same window resampled to fewer pixels (128 x 128 by default), with the silhouette blur scaled so that it is the same
in the image, and moves to the full-size window at its first plateau (``StepSchedule.coarse_plateaus``); the far
part of the descent is then about 2x cheaper per step, and the pose is finished, and chosen, at full size.

Parametrisation: ``R = exp([w]_x) R_0`` with the increment ``w`` (axis-angle, radians, camera frame, starting at 0) and
``t`` in metres. The increment is a minimal, unconstrained chart centred on the initial pose, where its gradient is
that of SO(3) itself; a quaternion would add a fourth, gauge direction (its norm) that the optimiser must drift
along or be renormalised against.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from typing import Callable

import numpy as np
import torch
from torch import Tensor

from ..errors import InputError
from ..geometry import rotvec_to_matrix
from ..geometry.pose import Pose
from ..io.frame import Frame
from ..io.mesh import Mesh
from ..losses import APPEARANCE_TERMS, LossWeights, PerceptualLoss, SelfLoss
from ..losses.objective import make_self_loss
from ..render import RenderMesh, RenderOutput, render
from ..render.mesh_data import cached_render_mesh
from ..render.silhouette import DIBR_SIGMA_PX2
from .confidence import Confidence, assess
from .config import RefineConfig
from .hypotheses import spread_hypotheses
from .masks import fallback_mask
from .multistart import best_of, prune_starts
from .optim import PoseAdam, make_pose_optimizer, scale_last_step
from .result import GroundTruth, IterationRecord, RefineResult, ground_truth_errors
from .schedule import StepSchedule
from .stages import COARSE, FINE, Stage, StagedComparison
from .start_state import StartState
from .window import ComparisonWindow, render_window

__all__ = ["Refiner"]


def _target_mask(mask: np.ndarray | None, init_mask: np.ndarray, init_depth: np.ndarray, frame: Frame,
                 mesh: Mesh) -> tuple[np.ndarray, str]:
    """M^P and where it came from: the given mask, or the fallback from the initial render and the depth."""
    if mask is not None:
        return mask.astype(bool), "given"
    return fallback_mask(init_mask, init_depth, frame.depth, mesh.diameter, frame.K)


def _running(starts: list[StartState], device: torch.device) -> Tensor:
    return torch.tensor([s.running for s in starts], dtype=torch.bool, device=device)


def _pose_tensors(poses: list[Pose], device: torch.device) -> tuple[Tensor, Tensor]:
    """``(B, 3, 3)`` R and ``(B, 3)`` t, float32."""
    f32 = dict(dtype=torch.float32, device=device)
    return torch.as_tensor(np.stack([p.R for p in poses]), **f32), torch.as_tensor(np.stack([p.t for p in poses]), **f32)


def _tick(timings: dict[str, float], stage: str, since: float) -> float:
    now = time.perf_counter()
    timings[stage] = timings.get(stage, 0.0) + now - since
    return now


def _check_mask(mask: np.ndarray | None, frame: Frame) -> None:
    if mask is None:
        return
    if mask.shape != (frame.height, frame.width):
        raise InputError("mask", f"mask is {mask.shape[1]}x{mask.shape[0]}, the frame {frame.width}x{frame.height}")
    if not mask.any():
        raise InputError("mask", "mask is empty (no object pixel)")


@dataclass
class _Prepared:
    """What every entry point checks and renders once before the loop: the starts' labels and their initial
    full-frame silhouettes and depths."""

    poses: list[Pose]
    labels: list[str]
    rmesh: RenderMesh
    init_masks: np.ndarray
    init_depths: np.ndarray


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
        self.loss = self._make_loss(self.config.weights, perceptual)
        self._flat_loss: SelfLoss | None = None  # the same without the appearance terms, made on first use
        self._coarse_losses: dict[int, SelfLoss] = {}  # the coarse window's, per full-size loss, made on first use

    def _make_loss(self, weights: LossWeights, perceptual: PerceptualLoss | None) -> SelfLoss:
        cfg = self.config
        return make_self_loss(cfg.objective, weights, perceptual, cfg.geom_max_points, cfg.geom_max_distance,
                              cfg.sigma, cfg.perceptual_size).to(cfg.device)

    def _loss_for(self, mesh: Mesh) -> tuple[SelfLoss, list[str]]:
        """The loss for this mesh, and the notes saying what was switched off for it."""
        flat = mesh.vertex_colors is None and mesh.texture is None
        active = [term for term in APPEARANCE_TERMS if getattr(self.config.weights, term) > 0]
        if not (flat and active and self.config.appearance == "auto"):
            return self.loss, []
        if self._flat_loss is None:
            self._flat_loss = self._make_loss(self.config.weights.without(*APPEARANCE_TERMS), self.loss.perceptual)
        return self._flat_loss, [f"the mesh has neither vertex colours nor a texture: {', '.join(active)} off "
                                 "(its render is flat; appearance='on' compares it all the same)"]

    def _coarse_loss(self, loss: SelfLoss) -> SelfLoss:
        """The coarse window's L_self for the full-size ``loss``: the same without L_perceptual unless
        ``config.coarse_perceptual``."""
        if self.config.coarse_perceptual or loss.weights.perceptual <= 0:
            return loss
        if id(loss) not in self._coarse_losses:
            self._coarse_losses[id(loss)] = self._make_loss(loss.weights.without("perceptual"), loss.perceptual)
        return self._coarse_losses[id(loss)]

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
        """Refine ``init_pose`` of ``mesh`` in ``frame``: alone (see :meth:`refine_hypotheses`), or with
        ``config.hypotheses > 1`` together with the starts derived from it (:meth:`refine_multistart`)."""
        if self.config.hypotheses > 1:
            return self.refine_multistart(frame, mesh, init_pose, mask, gt, on_iteration)
        return self.refine_hypotheses(frame, mesh, [init_pose], mask, gt, on_iteration)[0]

    def refine_multistart(self, frame: Frame, mesh: Mesh, init_pose: Pose, mask: np.ndarray | None = None,
                          gt: GroundTruth | None = None, on_iteration: Callable[[int], None] | None = None,
                          hypotheses: int | None = None) -> RefineResult:
        """Refine ``hypotheses`` (default ``config.hypotheses``) starts derived from ``init_pose``
        (:func:`.hypotheses.spread_hypotheses`) together, pruning the worse half every ``config.prune_every``
        iterations, and return the result of the lowest final loss, with every start's summary in
        ``result.hypotheses`` (:func:`.multistart.best_of`).

        All starts share M^P (given, or the fallback of the initial pose) and one comparison window (the initial
        pose's), so their losses compare. Arguments as in :meth:`refine_hypotheses`.
        """
        k = self.config.hypotheses if hypotheses is None else hypotheses
        first = self._prepare(frame, mesh, [init_pose], ["initial pose"], mask)
        target, source = _target_mask(mask, first.init_masks[0], first.init_depths[0], frame, mesh)
        starts = spread_hypotheses(init_pose, k, mesh, first.init_masks[0], first.init_depths[0], target,
                                   frame.depth, frame.K)
        prepared = first
        if k > 1:  # the derived starts are rendered once too (none may be empty); the initial pose is not again
            labels = [f"initial pose {j}" for j in range(k)]
            for pose, label in zip(starts[1:], labels[1:]):
                pose.check(label)
            rest = self._initial_render(first.rmesh, starts[1:], frame, labels[1:])
            prepared = _Prepared(starts, labels, first.rmesh,
                                 np.concatenate([first.init_masks, rest.hard_mask.cpu().numpy()]),
                                 np.concatenate([first.init_depths, rest.depth.cpu().numpy()]))
        results = self._refine_prepared(frame, mesh, prepared, target, gt, on_iteration,
                                        window_masks=[first.init_masks[0]] * k, mask_source=source, prune=k > 1)
        init_errors = {} if gt is None else ground_truth_errors(gt, mesh)(init_pose)
        return best_of(results, starts, init_pose, init_errors, self.config.prune_every)

    def refine_hypotheses(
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
        if not init_poses:
            raise ValueError("no initial pose given")
        labels = [f"initial pose {k}" if len(init_poses) > 1 else "initial pose" for k in range(len(init_poses))]
        prepared = self._prepare(frame, mesh, init_poses, labels, mask)
        return self._refine_prepared(frame, mesh, prepared, mask, gt, on_iteration)

    def _prepare(self, frame: Frame, mesh: Mesh, poses: list[Pose], labels: list[str],
                 mask: np.ndarray | None) -> _Prepared:
        """Check the poses, render them in the full frame (none may be empty) and check the mask."""
        for pose, label in zip(poses, labels):
            pose.check(label)
        rmesh = cached_render_mesh(mesh, torch.device(self.config.device))
        init_render = self._initial_render(rmesh, poses, frame, labels)
        _check_mask(mask, frame)
        return _Prepared(poses, labels, rmesh, init_render.hard_mask.cpu().numpy(), init_render.depth.cpu().numpy())

    def _refine_prepared(self, frame: Frame, mesh: Mesh, prepared: _Prepared, mask: np.ndarray | None,
                         gt: GroundTruth | None, on_iteration: Callable[[int], None] | None,
                         window_masks: list[np.ndarray] | None = None, mask_source: str = "given",
                         prune: bool = False) -> list[RefineResult]:
        """The refinement of prepared starts: their targets, stages and notes, the loop, the results. The windows'
        boxes come from ``window_masks`` (default: each start's initial silhouette); ``mask_source`` names where a
        given mask came from; ``prune`` stops the worse half now and then (:meth:`refine_multistart`)."""
        cfg = self.config
        starts = self._start_states(frame, mesh, prepared, mask, mask_source)
        loss, notes = self._loss_for(mesh)
        stages = self._stages(frame, mesh, starts,
                              prepared.init_masks if window_masks is None else window_masks, loss)
        window = stages[0].window
        tolerance = window.occlusion_tolerance  # the loss's objective's, for this object
        active_terms = loss.active_terms(window.sensor_depth is not None)
        if cfg.weights.perceptual > 0 and "perceptual" not in active_terms and loss is self.loss:
            notes.append("perceptual term off: no ImageNet AlexNet weights")
        if tolerance is not None and window.sensor_depth is None:
            notes.append("no depth: occlusion cannot be told (rendered pixels outside M^P count against the pose)")
        for s in starts:
            s.notes.extend(notes)
        pose_errors = None if gt is None else ground_truth_errors(gt, mesh)
        start = time.perf_counter()
        timings = self._optimise(starts, stages, prepared.rmesh, frame, pose_errors, on_iteration, prune)
        seconds = (time.perf_counter() - start) / len(starts)
        confidences = self._confidences(starts, window, prepared.rmesh, mesh)
        results = [s.result(box, active_terms, seconds, timings, c)
                   for s, box, c in zip(starts, window.boxes, confidences)]
        for r in results if pose_errors is not None else ():
            r.init_errors = pose_errors(r.init_pose)
        return results

    def _confidences(self, starts: list[StartState], window: ComparisonWindow, rmesh: RenderMesh,
                     mesh: Mesh) -> list[Confidence | None]:
        """Each start's :class:`Confidence` at its returned pose, rendered in the full-size window."""
        if not any(s.log for s in starts):
            return [None] * len(starts)
        R, t = _pose_tensors([s.best_pose for s in starts], rmesh.device)
        with torch.no_grad():
            out = render_window(window, rmesh, R, t)  # with the window's (the objective's) aggregation
        geom = [s.log[s.best_iter].terms.get("geom") if s.log else None for s in starts]
        return assess(out, window.target_mask, window.sensor_depth, geom, mesh.diameter, window.occlusion_tolerance)

    def _stages(self, frame: Frame, mesh: Mesh, starts: list[StartState], init_masks: np.ndarray | list[np.ndarray],
                loss: SelfLoss) -> list[Stage]:
        """The full-size stage (compared with ``loss``) and, with a coarse size and a schedule, the same boxes at the
        coarse size (with :meth:`_coarse_loss`), where every start then begins; the coarse blur is the full-size one
        scaled to the coarse pixels, so the silhouette is the same in the image. Each window takes the render's
        aggregation and the object's occlusion tolerance from its loss's objective."""
        cfg = self.config
        extent = None if cfg.geom_extent is None else cfg.geom_extent * mesh.diameter  # diameters -> metres

        def stage(name: str, size: int, sigma: float | None, stage_loss: SelfLoss, points: int | None = None) -> Stage:
            return Stage(name, ComparisonWindow.from_frame(
                frame, [s.target_mask for s in starts], init_masks, size, cfg.crop_scale, stage_loss, cfg.seed,
                geom_max_extent=extent, device=cfg.device, silhouette_sigma=sigma, geom_max_points=points,
                diameter=mesh.diameter, aggregate=cfg.aggregate), stage_loss)

        stages = [stage(FINE, cfg.crop_size, cfg.sigma, loss)]
        coarse = cfg.coarse_size_used
        if coarse is not None:
            base = DIBR_SIGMA_PX2 if cfg.sigma is None else cfg.sigma
            stages.append(stage(COARSE, coarse, base * (coarse / cfg.crop_size) ** 2, self._coarse_loss(loss),
                                cfg.coarse_geom_max_points))
            for s in starts:
                s.stage = COARSE
        return stages

    def _initial_render(self, rmesh: RenderMesh, init_poses: list[Pose], frame: Frame, labels: list[str]) -> RenderOutput:
        """Full-frame render at the initial poses (the box and the fallback mask start from it); none may be empty."""
        R0, t0 = _pose_tensors(init_poses, rmesh.device)
        K = torch.as_tensor(frame.K, dtype=torch.float32, device=rmesh.device)
        with torch.no_grad():
            full = render(rmesh, R0, t0, K, frame.width, frame.height)
        for label, covered in zip(labels, full.hard_mask.flatten(1).any(1).tolist()):
            if not covered:
                raise InputError(label, "the object is not visible at the initial pose (empty render)")
        return full

    def _start_states(self, frame: Frame, mesh: Mesh, prepared: _Prepared, mask: np.ndarray | None,
                      mask_source: str = "given") -> list[StartState]:
        """Per start: the target mask M^P (given, or the fallback from its initial render) and the notes."""
        states = []
        for k, pose in enumerate(prepared.poses):
            notes: list[str] = []
            target, source = _target_mask(mask, prepared.init_masks[k], prepared.init_depths[k], frame, mesh)
            source = mask_source if mask is not None else source
            if source != "given":
                notes.append(f"no mask given: using the {source} estimate of M^P")
            if frame.depth is None and self.config.weights.geom > 0:
                notes.append("no depth: the geometric term is off (RGB-only refinement)")
            states.append(StartState(prepared.labels[k], pose, target, source, notes,
                                     f"completed {self.config.iters} iterations", pose))
        return states

    def _optimise(self, hyps: list[StartState], stages: list[Stage], rmesh: RenderMesh, frame: Frame,
                  pose_errors: Callable[[Pose], dict] | None, on_iteration: Callable[[int], None] | None,
                  prune: bool = False) -> dict[str, float]:
        """The loop: check / stop, render and compare, record, update; returns the seconds per stage."""
        cfg = self.config
        R0, t_init = _pose_tensors([h.init_pose for h in hyps], rmesh.device)
        torch.manual_seed(cfg.seed)
        w = torch.zeros(len(hyps), 3, dtype=torch.float32, device=rmesh.device, requires_grad=True)
        t = t_init.clone().requires_grad_(True)
        opt = make_pose_optimizer([{"params": [w], "lr": cfg.lr_rot}, {"params": [t], "lr": cfg.lr_trans}],
                                  cfg.optimizer)
        timings: dict[str, float] = {}
        running = StagedComparison(hyps, stages, rmesh, cfg.seed)  # each stage's window has its aggregation
        for it in range(cfg.iters + 1):
            R = rotvec_to_matrix(w) @ R0
            self._check_poses(hyps, R, t, frame, it)
            if not any(h.running for h in hyps):
                break
            total, terms, covered_rows = running.compare(R, t, timings)
            for h, covered in zip(hyps, covered_rows):
                if h.running and not covered:
                    h.stop("empty-render", f"iteration {it}: the object left the crop window (empty render)")
            if not any(h.running for h in hyps):
                break
            self._record(hyps, total, terms, it, pose_errors, cfg.schedule)
            if it == cfg.last_coarse_iter:
                for h in hyps:
                    if h.stage == COARSE:
                        h.move_to_full_size()
            if prune and it and it % cfg.prune_every == 0:
                prune_starts(hyps, it)
            if on_iteration is not None:
                on_iteration(it)
            if it == cfg.iters or not any(h.running for h in hyps):
                break  # the last pose is evaluated, not stepped from
            self._update(hyps, opt, w, t, total, it, timings)
        return timings

    def _check_poses(self, hyps: list[StartState], R: Tensor, t: Tensor, frame: Frame, it: int) -> None:
        """Read the current poses; stop the hypotheses whose object left the frame."""
        Rs, ts = R.detach().cpu().double().numpy(), t.detach().cpu().double().numpy()
        for h, Rk, tk in zip(hyps, Rs, ts):
            h.pose = Pose(Rk, tk)
            reason = self._out_of_frame(h.pose, frame) if h.running else None
            if reason:
                h.stop("out-of-frame", f"iteration {it}: {reason}")

    @staticmethod
    def _record(hyps: list[StartState], total: Tensor, terms: dict[str, Tensor], it: int,
                pose_errors: Callable[[Pose], dict] | None, schedule: StepSchedule | None) -> None:
        """Log the loss (and pose errors) of the running hypotheses, then follow the step schedule; a non-finite
        loss stops one."""
        values = total.detach().cpu().numpy()
        term_values = {name: v.detach().cpu().numpy() for name, v in terms.items()}
        for k, h in enumerate(hyps):
            if not h.running:
                continue
            if not math.isfinite(float(values[k])):
                h.stop("diverged", f"iteration {it}: the loss is not finite")
                continue
            errors = {} if pose_errors is None else pose_errors(h.pose)
            h.record(IterationRecord(it, h.stage, float(values[k]),
                                     {name: float(v[k]) for name, v in term_values.items() if not math.isnan(v[k])},
                                     **errors))
            if schedule is not None:
                h.follow_schedule(schedule, it)

    def _update(self, hyps: list[StartState], opt: torch.optim.Optimizer | PoseAdam, w: Tensor, t: Tensor, total: Tensor,
                it: int, timings: dict[str, float]) -> None:
        """Backward the running hypotheses' losses, cap each gradient, step; stopped ones keep their parameters."""
        t0 = time.perf_counter()
        opt.zero_grad()
        keep = _running(hyps, total.device).to(total.dtype)
        torch.where(torch.isfinite(total), total, torch.zeros_like(total)).mul(keep).sum().backward()
        t0 = _tick(timings, "backward", t0)
        with torch.no_grad():
            for k, h in enumerate(hyps):
                if h.running and not (torch.isfinite(w.grad[k]).all() and torch.isfinite(t.grad[k]).all()):
                    h.stop("diverged", f"iteration {it}: non-finite gradient")
            for param in (w, t):
                param.grad.nan_to_num_(0.0)
                norm = param.grad.norm(dim=1, keepdim=True)
                param.grad.mul_((self.config.max_grad_norm / norm.clamp(min=1e-12)).clamp(max=1.0))
            before_w, before_t = w.detach().clone(), t.detach().clone()
            opt.step()
            # each hypothesis's own step size; stopped ones keep their parameters (momentum would move them on)
            schedule = self.config.schedule
            ramp = 1.0 if schedule is None else schedule.warmup_factor(it)
            scale = torch.tensor([ramp * h.step_scale if h.running else 0.0 for h in hyps], device=w.device)
            scale_last_step(opt, w, before_w, scale)
            scale_last_step(opt, t, before_t, scale)
        _tick(timings, "optimizer", t0)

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
