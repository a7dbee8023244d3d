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
part of the descent is then cheaper per step, and the pose is finished, and chosen, at full size.

Second-order steps (``RefineConfig.fine_step``): with depth, a start that has left the coarse window goes on from
its best coarse pose by Levenberg-Marquardt steps (:mod:`.gauss_newton`: L_geom's Gauss-Newton matrix, the whole
loss's gradient), which decide when it has converged; the optimizer's normalised steps circle the optimum there.

Parametrisation: ``R = exp([w]_x) R_0`` with the increment ``w`` (axis-angle, radians, camera frame, starting at 0) and
``t`` in metres. The increment is a minimal, unconstrained chart centred on the initial pose, where its gradient is
that of SO(3) itself; a quaternion would add a fourth, gauge direction (its norm) that the optimiser must drift
along or be renormalised against.
"""

from __future__ import annotations

import time
from typing import Callable

import numpy as np
import torch
from torch import Tensor

from ..geometry import rotvec_to_matrix
from ..geometry.pose import Pose
from ..io.frame import Frame
from ..io.mesh import Mesh
from ..losses import PerceptualLoss, SelfLoss
from ..render import RenderMesh
from .confidence import Confidence, assess
from .gauss_newton import LevenbergMarquardt, geom_gauss_newton
from .config import RefineConfig
from .hypotheses import spread_hypotheses
from .multistart import best_of, prune_starts
from .optim import backward_capped, make_pose_optimizer, scaled_step
from .result import GroundTruth, RefineResult, ground_truth_errors
from .setup import (PreparedStarts, RefineLosses, add_starts, build_stages, pose_tensors, prepare_starts,
                    start_states, target_mask)
from .stages import COARSE, FINE, Stage, StagedComparison
from .start_state import StartState, record_losses
from .window import ComparisonWindow, render_window

__all__ = ["Refiner"]


def _tick(timings: dict[str, float], stage: str, since: float) -> float:
    now = time.perf_counter()
    timings[stage] = timings.get(stage, 0.0) + now - since
    return now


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
        self.losses = RefineLosses(self.config, perceptual)

    @property
    def loss(self) -> SelfLoss:
        """The settings' L_self (a mesh without colours is compared without the appearance terms)."""
        return self.losses.full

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
        entry = time.perf_counter()
        k = self.config.hypotheses if hypotheses is None else hypotheses
        first = prepare_starts(frame, mesh, [init_pose], ["initial pose"], mask, self.config.device)
        target, source = target_mask(mask, first.init_masks[0], first.init_depths[0], frame, mesh)
        starts = spread_hypotheses(init_pose, k, mesh, first.init_masks[0], first.init_depths[0], target,
                                   frame.depth, frame.K)
        prepared = first if k == 1 else add_starts(first, starts[1:], [f"initial pose {j}" for j in range(k)], frame)
        # the given pose and its re-centred start first; the turned and flipped ones must be clearly better to win
        handicaps = [1.0 if j < 2 else 1.0 + self.config.turn_margin for j in range(k)]
        results = self._refine_prepared(frame, mesh, prepared, target, gt, on_iteration, entry,
                                        box_masks=[first.init_masks[0]] * k, mask_source=source, prune=k > 1,
                                        handicaps=handicaps)
        init_errors = {} if gt is None else ground_truth_errors(gt, mesh)(init_pose)
        return best_of(results, starts, init_pose, init_errors, self.config.prune_every, handicaps)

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
        entry = time.perf_counter()
        if not init_poses:
            raise ValueError("no initial pose given")
        labels = [f"initial pose {k}" if len(init_poses) > 1 else "initial pose" for k in range(len(init_poses))]
        prepared = prepare_starts(frame, mesh, init_poses, labels, mask, self.config.device)
        return self._refine_prepared(frame, mesh, prepared, mask, gt, on_iteration, entry)

    def _refine_prepared(self, frame: Frame, mesh: Mesh, prepared: PreparedStarts, mask: np.ndarray | None,
                         gt: GroundTruth | None, on_iteration: Callable[[int], None] | None, entry: float,
                         box_masks: list[np.ndarray] | None = None, mask_source: str = "given",
                         prune: bool = False, handicaps: list[float] | None = None) -> list[RefineResult]:
        """Set up the prepared starts (targets, notes, loss, stages), run the loop, return the results. The windows'
        boxes come from ``box_masks`` (default: each start's initial silhouette); ``mask_source`` names where a
        given mask came from; ``prune`` stops the worse half now and then, comparing losses times ``handicaps``
        (:meth:`refine_multistart`); ``entry`` is when the call began (``perf_counter``), where its ``phases``
        start."""
        starts = start_states(frame, mesh, prepared, mask, self.config, mask_source)
        for s, handicap in zip(starts, handicaps or ()):
            s.handicap = handicap
        loss, notes = self.losses.for_mesh(mesh)
        stages = build_stages(frame, mesh, starts, prepared.init_masks if box_masks is None else box_masks, loss,
                              self.losses, self.config)
        window = stages[0].window
        active_terms = loss.active_terms(window.sensor_depth is not None)
        notes += self.losses.notes(loss, active_terms, window)
        for s in starts:
            s.notes.extend(notes)
        pose_errors = None if gt is None else ground_truth_errors(gt, mesh)
        start = time.perf_counter()
        timings, first_done = self._optimise(starts, stages, prepared.rmesh, frame, pose_errors, on_iteration, prune)
        end = time.perf_counter()
        confidences = self._confidences(starts, window, prepared.rmesh, mesh)
        results = [s.result(box, active_terms, (end - start) / len(starts), timings, c)
                   for s, box, c in zip(starts, window.boxes, confidences)]
        for r in results if pose_errors is not None else ():
            r.init_errors = pose_errors(r.init_pose)
        phases = {"setup": start - entry, "first_iteration": first_done - start, "iterations": end - first_done,
                  "finish": time.perf_counter() - end}
        for r in results:
            r.phases = phases
        return results

    def _optimise(self, starts: list[StartState], stages: list[Stage], rmesh: RenderMesh, frame: Frame,
                  pose_errors: Callable[[Pose], dict] | None, on_iteration: Callable[[int], None] | None,
                  prune: bool = False) -> tuple[dict[str, float], float]:
        """The loop: check / stop, render and compare, record, update; returns the seconds per stage and when the
        first iteration ended (``perf_counter``)."""
        cfg = self.config
        R0, t_init = pose_tensors([s.init_pose for s in starts], rmesh.device)
        torch.manual_seed(cfg.seed)
        w = torch.zeros(len(starts), 3, dtype=torch.float32, device=rmesh.device, requires_grad=True)
        t = t_init.clone().requires_grad_(True)
        opt = make_pose_optimizer([{"params": [w], "lr": cfg.lr_rot}, {"params": [t], "lr": cfg.lr_trans}],
                                  cfg.optimizer)
        timings: dict[str, float] = {}
        comparison = StagedComparison(starts, stages, rmesh, cfg.seed)
        lm = self._levenberg_marquardt(starts, stages)
        first_done = None
        for it in range(cfg.iters + 1):
            if it == 1:
                first_done = time.perf_counter()
            # check: read the poses; stop the starts whose object left the frame
            R = rotvec_to_matrix(w) @ R0
            Rs, ts = R.detach().cpu().double().numpy(), t.detach().cpu().double().numpy()
            for s, Rk, tk in zip(starts, Rs, ts):
                s.move_to(Pose(Rk, tk), frame, it)
            if not any(s.running for s in starts):
                break
            # render and compare, each running start in its stage's window
            total, terms, covered_rows = comparison.compare(R, t, timings)
            for s, covered in zip(starts, covered_rows):
                if s.running and not covered:
                    s.stop("empty-render", f"iteration {it}: the object left the crop window (empty render)")
            if not any(s.running for s in starts):
                break
            # record, follow the schedule, move from the coarse window, prune
            record_losses(starts, total, terms, it, pose_errors, cfg.schedule)
            if it == cfg.last_coarse_iter:
                for s in starts:
                    if s.stage == COARSE:
                        s.move_to_full_size()
            if prune and it and it % cfg.prune_every == 0:
                prune_starts(starts, it)
            if on_iteration is not None:
                on_iteration(it)
            if it == cfg.iters or not any(s.running for s in starts):
                break  # the last pose is evaluated, not stepped from
            # update: each running start's capped gradient, its own step size; stopped ones stay where they are
            self._update(opt, lm, starts, comparison, R, R0, w, t, total, it, timings)
        return timings, time.perf_counter() if first_done is None else first_done

    def _update(self, opt, lm: LevenbergMarquardt | None, starts: list[StartState], comparison: StagedComparison,
                R: Tensor, R0: Tensor, w: Tensor, t: Tensor, total: Tensor, it: int, timings: dict[str, float]) -> None:
        """The loop's update: the gradients (a non-finite one stops its start), the optimizer's step scaled per start
        (0 for stopped ones and for those the second-order step drives), then that step."""
        cfg = self.config
        t0 = time.perf_counter()
        keep = torch.tensor([s.running for s in starts], dtype=torch.bool, device=total.device)
        finite, raw = backward_capped(opt, (w, t), total, keep, cfg.max_grad_norm)
        t0 = _tick(timings, "backward", t0)
        for s, ok in zip(starts, finite):
            if s.running and not ok:
                s.stop("diverged", f"iteration {it}: non-finite gradient")
        ramp = 1.0 if cfg.schedule is None else cfg.schedule.warmup_factor(it)
        second = [s.running and s.second_order and s.stage == FINE for s in starts]
        scaled_step(opt, (w, t), [ramp * s.step_scale if s.running and not so else 0.0 for s, so in zip(starts, second)])
        t0 = _tick(timings, "optimizer", t0)
        if any(second):
            self._second_order_step(lm, [k for k, so in enumerate(second) if so], starts, comparison, R, R0, w, t, raw,
                                    total, it)
            _tick(timings, "gauss_newton", t0)

    def _levenberg_marquardt(self, starts: list[StartState], stages: list[Stage]) -> LevenbergMarquardt | None:
        """The second-order stepper of the full-size stage (``config.fine_step``), marking the starts it drives;
        None where it does not apply: no coarse stage first (no schedule, or none asked for: the steps from far off
        are the optimizer's), no depth, L_geom off."""
        fine = stages[0]
        if (self.config.fine_step != "gauss_newton" or len(stages) < 2 or fine.window.sensor_depth is None
                or fine.window.cache["geom"] is None):
            return None
        for s in starts:
            s.second_order = True
        return LevenbergMarquardt()

    @torch.no_grad()
    def _second_order_step(self, lm: LevenbergMarquardt, rows: list[int], starts: list[StartState],
                           comparison: StagedComparison, R: Tensor, R0: Tensor, w: Tensor, t: Tensor,
                           raw: list[Tensor], total: Tensor, it: int) -> None:
        """Step ``rows`` (running, in the full-size window) by Levenberg-Marquardt; the rotation increment ``w`` of
        each is kept at 0 (the chart's origin ``R0`` follows the pose), so that its gradient is the left one."""
        fresh = [k for k in rows if starts[k].log[-1].stage != FINE]
        for k in fresh:  # just moved: go on from the coarse window's best pose (Adam's last one circles it)
            best = starts[k].best_pose
            R0[k] = torch.as_tensor(best.R, dtype=R0.dtype, device=R0.device)
            t[k] = torch.as_tensor(best.t, dtype=t.dtype, device=t.device)
            w[k] = 0.0
        stepping = [k for k in rows if k not in fresh]
        if not stepping:
            return
        fine_rows, window, out = comparison.last[FINE]  # the render the loss just compared, rows fine_rows
        where = {k: i for i, k in enumerate(fine_rows)}
        H = geom_gauss_newton(out, window.target_mask, window.sensor_depth, window.cache["geom"], R[fine_rows],
                              t[fine_rows], comparison.rmesh.face_planes()[0], comparison.stages[0].loss.weights.geom,
                              rows=[where[k] for k in stepping])
        for j, k in enumerate(stepping):
            grad = torch.cat([raw[0][k], raw[1][k]])
            step = lm.step(k, R[k].detach(), t[k].detach(), float(total[k]), grad, H[j])
            R0[k], t[k], w[k] = step.R.to(R0.dtype), step.t.to(t.dtype), 0.0
            if step.status == "converged":
                starts[k].stop("converged", f"at iteration {it} no Gauss-Newton step lowered the loss further")
            elif step.status == "stuck":  # a kink: the optimizer's steps, shrunk by the schedule, from here on
                starts[k].second_order = False

    def _confidences(self, starts: list[StartState], window: ComparisonWindow, rmesh: RenderMesh,
                     mesh: Mesh) -> list[Confidence | None]:
        """Each start's :class:`Confidence` at its returned pose, rendered in the full-size window."""
        if not any(s.log for s in starts):
            return [None] * len(starts)
        R, t = pose_tensors([s.best_pose for s in starts], rmesh.device)
        with torch.no_grad():
            out = render_window(window, rmesh, R, t)  # with the window's (the objective's) aggregation
        geom = [s.log[s.best_iter].terms.get("geom") if s.log else None for s in starts]
        return assess(out, window.target_mask, window.sensor_depth, geom, mesh.diameter, window.occlusion_tolerance)
