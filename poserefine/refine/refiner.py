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
from dataclasses import dataclass, field
from typing import Callable, Literal

import numpy as np
import torch
from torch import Tensor

from ..errors import InputError
from ..eval.metrics import add_or_adds_error, rotation_error_deg, translation_error
from ..geometry import rotvec_to_matrix
from ..geometry.pose import Pose
from ..io.frame import Frame
from ..io.mesh import Mesh
from ..io.pose_file import pose_to_json
from ..losses import LossWeights, PerceptualLoss, SelfLoss
from ..losses.objective import Objective, make_self_loss, resolve_objective
from ..losses.perceptual import MIN_INPUT_SIZE
from ..render import RenderMesh, RenderOutput, render
from ..render.mesh_data import cached_render_mesh
from ..render.silhouette import DIBR_SIGMA_PX2
from .confidence import Confidence, assess
from .hypotheses import MAX_HYPOTHESES, spread_hypotheses
from .masks import fallback_mask
from .optim import make_optimizer, scale_last_step
from .window import Box, ComparisonWindow, compare, render_window

__all__ = ["RefineConfig", "RefineResult", "Refiner", "GroundTruth", "StepSchedule", "StartOutcome"]

APPEARANCE_MODES = ("auto", "on")
APPEARANCE_TERMS = ("ab", "ms_ssim", "perceptual")
# The coarse window samples L_geom's clouds as densely (points per window pixel) as the full-size one: its cap is
# geom_max_points scaled by the windows' pixel areas (500 for 128 against 256 px), never below this.
COARSE_MIN_GEOM_POINTS = 250

Status = Literal["completed", "converged", "pruned", "diverged", "empty-render", "out-of-frame"]


@dataclass(frozen=True)
class StepSchedule:
    """Per hypothesis, the step shrinks when the loss stops falling, and the hypothesis stops once the step is small.

    Every ``patience`` evaluated poses, the mean loss of the last ``patience`` is compared with that of the
    ``patience`` before; when it has not fallen by more than ``min_improvement`` of it, the hypothesis's step (on
    top of the optimiser's learning rates) is multiplied by ``decay``; once it is below ``min_scale`` the hypothesis
    has converged. Window means, not the best loss: the optimisers' first steps overshoot, and the loss can take
    tens of iterations to come back under an early best while it is falling steadily. Smaller steps near the optimum
    also keep the pose from circling it as constant steps do.

    Attributes:
        patience: length of the compared windows, evaluated poses.
        warmup: the step grows linearly to full size over the first this many iterations (1: no ramp; RAdam has its
            own warm-up, Adam's first steps are full-size whatever the gradient, which throws a start at the optimum
            off).
        decay: factor applied at each plateau.
        min_scale: converged below this step scale.
        min_improvement: relative fall of the window mean that counts as progress.
        stop: stop a converged hypothesis (status ``converged``); False runs every iteration, the last ones at
            ``min_scale`` (fixed-length runs whose curves are compared, such as the study).
        coarse_plateaus: with a coarse window (``RefineConfig.coarse_crop_size``), a hypothesis moves to the
            full-size window at its this-many-th plateau (its step shrunk as at any plateau), and at the latest
            ``2 * patience`` iterations before the cap (so the returned pose is always chosen at full size; runs
            shorter than that use no coarse window);
            the schedule then goes on there from a fresh window mean (the two windows' losses are not comparable).
    """

    patience: int = 8
    warmup: int = 10
    decay: float = 0.3
    min_scale: float = 0.03
    min_improvement: float = 1e-3
    stop: bool = True
    # measured: leaving at the second plateau finishes too few steps at full size to stay at the truth
    coarse_plateaus: int = 1

    def __post_init__(self) -> None:
        if (self.patience < 1 or self.warmup < 1 or not 0.0 < self.decay < 1.0 or not 0.0 < self.min_scale <= 1.0
                or self.coarse_plateaus < 1):
            raise InputError("schedule", "needs patience >= 1, warmup >= 1, 0 < decay < 1, 0 < min_scale <= 1 and "
                                         f"coarse_plateaus >= 1, got {self}")

    def warmup_factor(self, it: int) -> float:
        """The fraction of the full step taken at step ``it`` (counting from 0) of the warm-up ramp."""
        return min(1.0, (it + 1) / self.warmup)


@dataclass
class RefineConfig:
    """Settings of the refinement loop (defaults: the paper's loss weights, the unbiased objective, Adam with the
    converge schedule and a coarse first stage, 4 starts per initial pose, at most 200 iterations).

    Attributes:
        iters: optimiser steps (``iters + 1`` poses are evaluated).
        optimizer: see :func:`.optim.make_optimizer`.
        lr_rot, lr_trans: learning rates of the rotation increment (radians) and the translation (metres).
        weights: the L_self weights.
        crop_size: side of the render/compare window, pixels.
        coarse_crop_size: side of the coarse window of the first stage (module doc), pixels; None: ``crop_size``
            throughout. Used only with a ``schedule`` (it decides when to move on).
        crop_scale: window side relative to the box of M^P and the initial silhouette (:func:`.window.window_box`).
        geom_max_points: cap on each L_geom point cloud in the full-size window (the coarse window's:
            :attr:`coarse_geom_max_points`).
        geom_max_distance: L_geom outlier threshold, metres (None: none).
        geom_extent: L_geom keeps the observed points within this many **object diameters** of their median (None:
            all, as in the paper); the loss gets it in metres as ``geom_max_extent``.
        seed: seed of the point subsampling.
        device: torch device.
        sigma: silhouette blur in squared crop pixels (None: the renderer's DIB-R default).
        aggregate: soft-silhouette aggregation (see :func:`poserefine.render.render`); ``objective="unbiased"``
            always uses ``"nearest"`` (the fall-off its soft target assumes).
        objective: a name of :data:`poserefine.losses.OBJECTIVES` or an :class:`~poserefine.losses.Objective`:
            ``"unbiased"`` (default): L_mask against M^P softened like the render, and with depth, rendered pixels the
            sensor shows occluded leave every term; ``"paper"``: Self6D's L_self exactly (hard M^P, no occlusion
            handling). See :mod:`poserefine.losses.objective`.
        appearance: ``"auto"``: a mesh with neither vertex colours nor a texture renders flat, so L_ab, L_ms-ssim
            and L_perceptual are switched off for it (with a note); ``"on"``: compare its flat render all the same.
        max_grad_norm: gradient norm cap per parameter and hypothesis.
        schedule: the per-hypothesis step schedule and convergence stop (:class:`StepSchedule`; ``iters`` stays the
            cap); None: constant steps for exactly ``iters`` iterations.
        hypotheses: starts derived from each initial pose and refined together by :meth:`Refiner.refine`
            (:mod:`.hypotheses`, :meth:`Refiner.refine_multistart`); 1: the initial pose alone.
        prune_every: with several hypotheses, every this many iterations the worse half of them (by the mean loss of
            their last few poses, among those in the same window) stops (status ``pruned``).
        perceptual_size: L_perceptual compares the window's two images area-averaged to at most this many pixels a
            side (:func:`poserefine.losses.perceptual_input`); None: at the window's resolution.
        coarse_perceptual: whether the coarse window's L_self includes L_perceptual; off by default, as the coarse
            window only finds the basin (it also caps L_geom's points) and AlexNet took most of its time. The
            full-size window, whose loss picks the returned pose, always has every active term.
    """

    iters: int = 200
    # with the converge schedule, Adam reaches the optimum in about half the steps of RAdam + Lookahead
    optimizer: str = "adam"
    lr_rot: float = 0.03
    lr_trans: float = 0.002
    weights: LossWeights = field(default_factory=LossWeights)
    crop_size: int = 256
    # measured: the same recall at every level, 1.1-1.9x faster (docs/results.md, "Coarse to fine")
    coarse_crop_size: int | None = 128
    crop_scale: float = 1.5
    geom_max_points: int = 2000
    geom_max_distance: float | None = None
    # predicted masks that spill onto a background behind the object otherwise pull it backwards
    geom_extent: float | None = None
    seed: int = 0
    device: str = "cpu"
    sigma: float | None = None
    # DIB-R's product over contour edges, or the nearest edge only
    aggregate: str = "product"
    # RAdam's first steps are plain momentum SGD, scaled by the raw gradient
    max_grad_norm: float = 1.0
    # the unbiased objective by default: its minimum stays at the true pose on real frames (docs/results.md)
    objective: str | Objective = "unbiased"
    appearance: str = "auto"
    # stop once converged; None: constant steps for exactly ``iters`` (the loop before the schedule existed)
    schedule: StepSchedule | None = field(default_factory=StepSchedule)
    # measured at 30-60 deg / 4-8 cm: ADD(-S) recall 75-85 % -> 100 % for 1.3-1.9x the time (docs/results.md)
    hypotheses: int = 4
    # measured: pruning every 8 iterations lost 3 of 20 box starts that every 16 keeps
    prune_every: int = 16
    # measured: AlexNet forward + backward 4-6 ms a pose at 64 px against 40-58 ms at 256 (docs/results.md)
    perceptual_size: int | None = 64
    coarse_perceptual: bool = False

    def __post_init__(self) -> None:
        if not 1 <= self.hypotheses <= MAX_HYPOTHESES:
            raise InputError("hypotheses", f"must be 1..{MAX_HYPOTHESES}, got {self.hypotheses}")
        if self.prune_every < 1:
            raise InputError("prune_every", f"must be at least 1, got {self.prune_every}")
        if self.perceptual_size is not None and self.perceptual_size < MIN_INPUT_SIZE:
            raise InputError("perceptual_size", f"must be at least {MIN_INPUT_SIZE} px (AlexNet's five layers) or "
                                                f"None, got {self.perceptual_size}")
        resolve_objective(self.objective)
        if self.coarse_crop_size is not None and not 11 <= self.coarse_crop_size < self.crop_size:
            raise InputError("coarse_crop_size", f"must be at least 11 and below crop_size ({self.crop_size}) px, or "
                                                 f"None; got {self.coarse_crop_size}")
        if self.appearance not in APPEARANCE_MODES:
            raise InputError("appearance", f"expected one of {', '.join(APPEARANCE_MODES)}, got {self.appearance!r}")

    @property
    def coarse_size_used(self) -> int | None:
        """The coarse window's side the refiner uses: ``coarse_crop_size``, or None without a schedule (nothing
        would tell it when to move on) or in runs too short to finish at full size (:attr:`last_coarse_iter`)."""
        return self.coarse_crop_size if self.last_coarse_iter is not None else None

    @property
    def coarse_geom_max_points(self) -> int | None:
        """L_geom's cap on each cloud in the coarse window (None without one): ``geom_max_points`` scaled by the
        windows' pixel areas, at least ``COARSE_MIN_GEOM_POINTS`` and at most ``geom_max_points``."""
        coarse = self.coarse_size_used
        if coarse is None:
            return None
        scaled = round(self.geom_max_points * (coarse / self.crop_size) ** 2)
        return min(self.geom_max_points, max(COARSE_MIN_GEOM_POINTS, scaled))

    @property
    def last_coarse_iter(self) -> int | None:
        """With a coarse window, the iteration after which every hypothesis is in the full-size one (two schedule
        windows before the cap), or None when there is no room for a coarse stage."""
        if self.schedule is None or self.coarse_crop_size is None or self.iters <= 2 * self.schedule.patience:
            return None
        return self.iters - 2 * self.schedule.patience

    @property
    def silhouette_aggregate(self) -> str:
        """The aggregation the renderer uses under this objective."""
        return resolve_objective(self.objective).silhouette_aggregate(self.aggregate)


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
        status: ``completed`` (ran ``iters`` steps), ``converged`` (stopped by the :class:`StepSchedule`) or why the
            run stopped early (``diverged``, ``empty-render``, ``out-of-frame``).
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
        timings: seconds spent per stage over the run (render, loss_<term>, backward, optimizer); for hypotheses
            refined together, of the whole run (the same dict in every result).
        confidence: agreement of the returned pose with M^P and the depth, and whether it is flagged as probably
            wrong (:mod:`.confidence`).
        init_errors: with ground truth, the errors of ``init_pose`` (the start the user gave, also when another
            start won): ``rot_err_deg``, ``trans_err_mm``, ``add_mm``.
        hypotheses: with several starts (:meth:`Refiner.refine_multistart`), one :class:`StartOutcome` per start;
            the returned pose is the lowest loss's.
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
    confidence: Confidence | None = None
    init_errors: dict[str, float] = field(default_factory=dict)
    hypotheses: list["StartOutcome"] = field(default_factory=list)


@dataclass(frozen=True)
class StartOutcome:
    """One start of a multi-start refinement (model-to-camera poses, metres).

    Attributes:
        start, end: the start and its returned pose.
        loss: its best loss in the window it ended in (the coarse one for a start pruned there; infinite for one
            pruned as it moved to full size).
        status: its :data:`Status` (``pruned`` for the starts stopped by pruning).
        iterations: steps it ran.
        stage: the window it ended in (``coarse`` or ``fine``).
    """

    start: Pose
    end: Pose
    loss: float
    status: Status
    iterations: int
    stage: str

    @classmethod
    def of(cls, result: RefineResult, start: Pose) -> "StartOutcome":
        return cls(start, result.pose, result.best_loss, result.status, len(result.iterations) - 1,
                   result.iterations[-1]["stage"])

    def as_json(self) -> dict:
        """The outputs' form: poses as :func:`~poserefine.io.pose_file.pose_to_json` writes them."""
        return {"start": pose_to_json(self.start), "end": pose_to_json(self.end), "loss": self.loss,
                "status": self.status, "iterations": self.iterations, "stage": self.stage}


@dataclass
class _Hypothesis:
    """One initial pose's state through the loop (the optimised parameters themselves are batched tensors)."""

    label: str  # names the initial pose in errors
    init_pose: Pose
    target_mask: np.ndarray
    mask_source: str
    notes: list[str]
    message: str
    pose: Pose  # the pose of the current iteration
    status: Status = "completed"
    running: bool = True
    best_loss: float = math.inf
    best_iter: int = 0
    best_pose: Pose | None = None
    log: list[dict] = field(default_factory=list)
    step_scale: float = 1.0  # on top of the optimiser's learning rates (StepSchedule)
    window_mean: float = math.inf  # mean loss of the last full schedule window
    stage: str = "fine"  # which comparison window: "coarse" first when the config has one
    plateaus: int = 0  # schedule windows that ended without progress

    def __post_init__(self) -> None:
        if self.best_pose is None:
            self.best_pose = self.init_pose  # returned when no evaluated pose beats infinity (all losses NaN)

    def stop(self, why: Status, message: str) -> None:
        self.status, self.message, self.running = why, message, False

    def record(self, entry: dict) -> None:
        """Log one evaluated pose and keep it when its loss is the best so far."""
        self.log.append(entry)
        if entry["total"] < self.best_loss:
            self.best_loss, self.best_iter, self.best_pose = entry["total"], entry["iter"], self.pose

    def follow_schedule(self, schedule: StepSchedule, it: int) -> None:
        """At the end of each window: shrink the step after a plateau; stop (or keep the smallest step) once
        converged."""
        n = schedule.patience
        if not self.running or len(self.log) % n:
            return
        mean = sum(e["total"] for e in self.log[-n:]) / n
        previous, self.window_mean = self.window_mean, mean
        if not math.isfinite(previous) or mean < previous - schedule.min_improvement * abs(previous):
            return
        self.step_scale *= schedule.decay
        self.plateaus += 1
        if self.stage == "coarse" and self.plateaus >= schedule.coarse_plateaus:
            self.move_to_full_size()
            return
        if self.step_scale >= schedule.min_scale:
            return
        if schedule.stop:
            self.stop("converged", f"at iteration {it} the mean loss stopped falling at the smallest step")
        else:
            self.step_scale = schedule.min_scale

    def move_to_full_size(self) -> None:
        """Leave the coarse window; the full-size window's loss is another function, so the schedule's window mean
        and the best pose start afresh there."""
        self.stage, self.window_mean, self.best_loss = "fine", math.inf, math.inf

    def result(self, box: Box, active_terms: tuple[str, ...], seconds: float, timings: dict[str, float],
               confidence: Confidence | None) -> RefineResult:
        if not self.log:
            raise InputError(self.label, self.message)
        return RefineResult(
            pose=self.best_pose, init_pose=self.init_pose, status=self.status, message=self.message,
            best_iter=self.best_iter, best_loss=self.best_loss, iterations=self.log, mask_source=self.mask_source,
            active_terms=active_terms, notes=self.notes, seconds=seconds, crop_box=box, target_mask=self.target_mask,
            timings=timings, confidence=confidence,
        )

    def recent_loss(self, n: int = 4) -> float:
        """Mean loss of the last ``n`` evaluated poses in the current window (fewer just after a move)."""
        recent = [e["total"] for e in self.log[-n:] if e["stage"] == self.stage]
        return sum(recent) / len(recent) if recent else math.inf


def _target_mask(mask: np.ndarray | None, init_mask: np.ndarray, init_depth: np.ndarray, frame: Frame,
                 mesh: Mesh) -> tuple[np.ndarray, str]:
    """M^P and where it came from: the given mask, or the fallback from the initial render and the depth."""
    if mask is not None:
        return mask.astype(bool), "given"
    return fallback_mask(init_mask, init_depth, frame.depth, mesh.diameter, frame.K)


def _prune(hyps: list[_Hypothesis], it: int) -> None:
    """Stop the worse half of the running hypotheses by their recent loss, within each window (losses of different
    windows do not compare)."""
    for stage in ("coarse", "fine"):
        group = sorted((h for h in hyps if h.running and h.stage == stage), key=lambda h: h.recent_loss())
        for h in group[(len(group) + 1) // 2:]:
            h.stop("pruned", f"iteration {it}: pruned, its loss {h.recent_loss():.4f} was in the worse half of "
                             f"{len(group)} starts")


def _running(hyps: list[_Hypothesis], device: torch.device) -> Tensor:
    return torch.tensor([h.running for h in hyps], dtype=torch.bool, device=device)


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


def _pose_errors(gt: GroundTruth, mesh: Mesh) -> Callable[[Pose], dict[str, float]]:
    """The logged errors of a pose against ground truth (rotation degrees, translation and ADD(-S) millimetres)."""
    points = mesh.vertices.astype(np.float64)

    def errors(pose: Pose) -> dict[str, float]:
        return {
            "rot_err_deg": rotation_error_deg(pose.R, gt.pose.R),
            "trans_err_mm": 1e3 * translation_error(pose.t, gt.pose.t),
            "add_mm": 1e3 * add_or_adds_error(pose.R, pose.t, gt.pose.R, gt.pose.t, points, gt.symmetric),
        }

    return errors


class _RunningComparison:
    """Renders and compares each hypothesis still running in the window of its stage with that stage's loss (stopped
    ones would be wasted work), and returns the loss of every hypothesis in the batch order (0 for stopped ones)."""

    def __init__(self, hyps: list[_Hypothesis], stages: dict[str, ComparisonWindow], rmesh: RenderMesh,
                 losses: dict[str, SelfLoss], cfg: RefineConfig):
        self.hyps, self.stages, self.rmesh, self.losses, self.cfg = hyps, stages, rmesh, losses, cfg
        self._selected: dict[str, tuple[list[int], ComparisonWindow, Tensor]] = {}

    def _window(self, stage: str, rows: list[int]) -> tuple[ComparisonWindow, Tensor]:
        """The stage's windows of ``rows`` and their index (kept while the rows stay the same)."""
        kept = self._selected.get(stage)
        if kept is None or kept[0] != rows:
            window = self.stages[stage]
            sub = window if len(rows) == len(self.hyps) else window.select(rows)
            kept = rows, sub, torch.as_tensor(rows, dtype=torch.long, device=window.K.device)
            self._selected[stage] = kept
        return kept[1], kept[2]

    def compare(self, R: Tensor, t: Tensor, timings: dict[str, float]) -> tuple[Tensor, dict[str, Tensor], list[bool]]:
        """Total ``(B,)``, each term ``(B,)`` (NaN in the rows of a stage without it) and whether each hypothesis's
        render covers a pixel (True if stopped)."""
        B = len(self.hyps)
        total, terms, covered = R.new_zeros(B), {}, [True] * B
        for name in self.stages:
            rows = [k for k, h in enumerate(self.hyps) if h.running and h.stage == name]
            if not rows:
                continue
            window, idx = self._window(name, rows)
            full = len(rows) == B
            # the same point subsample at every iteration: a new one per step made the loss noisy, and Adam's
            # normalised steps followed the noise near the optimum
            part, part_terms, out = compare(window, self.rmesh, R if full else R[idx], t if full else t[idx],
                                            self.losses[name], self.cfg.seed,
                                            aggregate=self.cfg.silhouette_aggregate,
                                            timings=timings)
            for k, c in zip(rows, out.hard_mask.flatten(1).any(1).tolist()):
                covered[k] = c
            if full:
                return part, part_terms, covered
            total = total.index_copy(0, idx, part)
            for term, v in part_terms.items():  # NaN: a term the row's stage does not have (not logged)
                terms[term] = (terms[term] if term in terms else v.new_full((B,), math.nan)).index_copy(0, idx, v)
        return total, terms, covered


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
        ``result.hypotheses``.

        All starts share M^P (given, or the fallback of the initial pose) and one comparison window (the initial
        pose's), so their losses compare. Arguments as in :meth:`refine_hypotheses`.
        """
        cfg = self.config
        k = cfg.hypotheses if hypotheses is None else hypotheses
        init_pose.check("initial pose")
        rmesh = cached_render_mesh(mesh, torch.device(cfg.device))
        first = self._initial_render(rmesh, [init_pose], frame, ["initial pose"])
        _check_mask(mask, frame)
        init_mask, init_depth = first.hard_mask[0].cpu().numpy(), first.depth[0].cpu().numpy()
        target, source = _target_mask(mask, init_mask, init_depth, frame, mesh)
        starts = spread_hypotheses(init_pose, k, mesh, init_mask, init_depth, target, frame.depth, frame.K)
        results = self._refine_starts(frame, mesh, starts, target, gt, on_iteration, window_masks=[init_mask] * k,
                                      mask_source=source, prune=k > 1)
        ranked = [r for r in results if r.status != "pruned" and math.isfinite(r.best_loss)] or results
        best = min(ranked, key=lambda r: r.best_loss)
        winner = next(i for i, r in enumerate(results) if r is best)
        best.hypotheses = [StartOutcome.of(r, start) for r, start in zip(results, starts)]
        best.init_pose = init_pose
        if gt is not None:
            best.init_errors = _pose_errors(gt, mesh)(init_pose)
        best.seconds = sum(r.seconds for r in results)
        if k > 1:
            best.notes.append(f"{k} starts refined together (pruned every {cfg.prune_every} iterations); start "
                              f"{winner} ended with the lowest loss")
        return best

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
        return self._refine_starts(frame, mesh, init_poses, mask, gt, on_iteration)

    def _refine_starts(self, frame: Frame, mesh: Mesh, init_poses: list[Pose], mask: np.ndarray | None,
                       gt: GroundTruth | None, on_iteration: Callable[[int], None] | None,
                       window_masks: list[np.ndarray] | None = None, mask_source: str = "given",
                       prune: bool = False) -> list[RefineResult]:
        """:meth:`refine_hypotheses`, with the windows' boxes from ``window_masks`` instead of each start's initial
        silhouette, ``mask_source`` naming where a given mask came from, and pruning (:meth:`refine_multistart`)."""
        cfg = self.config
        if not init_poses:
            raise ValueError("no initial pose given")
        labels = [f"initial pose {k}" if len(init_poses) > 1 else "initial pose" for k in range(len(init_poses))]
        for pose, label in zip(init_poses, labels):
            pose.check(label)
        rmesh = cached_render_mesh(mesh, torch.device(cfg.device))
        init_render = self._initial_render(rmesh, init_poses, frame, labels)
        _check_mask(mask, frame)
        init_masks = init_render.hard_mask.cpu().numpy()
        hyps = self._hypotheses(frame, mesh, init_poses, labels, mask, init_masks, init_render.depth.cpu().numpy(),
                                mask_source)
        extent = None if cfg.geom_extent is None else cfg.geom_extent * mesh.diameter  # diameters -> metres
        loss, notes = self._loss_for(mesh)
        tolerance = resolve_objective(cfg.objective).occlusion_tolerance(mesh.diameter)
        stages, losses = self._stages(frame, hyps, init_masks if window_masks is None else window_masks, loss,
                                      extent, tolerance)
        window = stages["fine"]
        active_terms = loss.active_terms(window.sensor_depth is not None)
        if cfg.weights.perceptual > 0 and "perceptual" not in active_terms and loss is self.loss:
            notes.append("perceptual term off: no ImageNet AlexNet weights")
        if tolerance is not None and window.sensor_depth is None:
            notes.append("no depth: occlusion cannot be told (rendered pixels outside M^P count against the pose)")
        for h in hyps:
            h.notes.extend(notes)
        pose_errors = None if gt is None else _pose_errors(gt, mesh)
        start = time.perf_counter()
        timings = self._optimise(hyps, stages, rmesh, frame, losses, pose_errors, on_iteration, prune)
        seconds = (time.perf_counter() - start) / len(hyps)
        confidences = self._confidences(hyps, stages["fine"], rmesh, mesh, tolerance)
        results = [h.result(box, active_terms, seconds, timings, c)
                   for h, box, c in zip(hyps, window.boxes, confidences)]
        for r in results if pose_errors is not None else ():
            r.init_errors = pose_errors(r.init_pose)
        return results

    def _confidences(self, hyps: list[_Hypothesis], window: ComparisonWindow, rmesh: RenderMesh, mesh: Mesh,
                     tolerance: float | None) -> list[Confidence | None]:
        """Each hypothesis's :class:`Confidence` at its returned pose, rendered in the full-size window."""
        if not any(h.log for h in hyps):
            return [None] * len(hyps)
        R, t = _pose_tensors([h.best_pose for h in hyps], rmesh.device)
        with torch.no_grad():
            out = render_window(window, rmesh, R, t, self.config.silhouette_aggregate)
        geom = [h.log[h.best_iter].get("geom") if h.log else None for h in hyps]
        return assess(out, window.target_mask, window.sensor_depth, geom, mesh.diameter, tolerance)

    def _stages(self, frame: Frame, hyps: list[_Hypothesis], init_masks: np.ndarray, loss: SelfLoss,
                extent: float | None, tolerance: float | None
                ) -> tuple[dict[str, ComparisonWindow], dict[str, SelfLoss]]:
        """The full-size comparison window (``"fine"``, compared with ``loss``) and, with a coarse size and a
        schedule, the same boxes at the coarse size (``"coarse"``, with :meth:`_coarse_loss`), where every
        hypothesis then starts; the coarse blur is the full-size one scaled to the coarse pixels, so the silhouette
        is the same in the image. Returns the windows and each one's loss."""
        cfg = self.config

        def stage(size: int, sigma: float | None, points: int | None = None,
                  stage_loss: SelfLoss = loss) -> ComparisonWindow:
            return ComparisonWindow.from_frame(
                frame, [h.target_mask for h in hyps], init_masks, size, cfg.crop_scale, stage_loss, cfg.seed,
                geom_max_extent=extent, device=cfg.device, occlusion_tolerance=tolerance, silhouette_sigma=sigma,
                geom_max_points=points)

        stages, losses = {"fine": stage(cfg.crop_size, cfg.sigma)}, {"fine": loss}
        coarse = cfg.coarse_size_used
        if coarse is not None:
            base = DIBR_SIGMA_PX2 if cfg.sigma is None else cfg.sigma
            losses["coarse"] = self._coarse_loss(loss)
            stages["coarse"] = stage(coarse, base * (coarse / cfg.crop_size) ** 2, cfg.coarse_geom_max_points,
                                     losses["coarse"])
            for h in hyps:
                h.stage = "coarse"
        return stages, losses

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

    def _hypotheses(self, frame: Frame, mesh: Mesh, init_poses: list[Pose], labels: list[str],
                    mask: np.ndarray | None, init_masks: np.ndarray, init_depths: np.ndarray,
                    mask_source: str = "given") -> list[_Hypothesis]:
        """Per initial pose: the target mask M^P (given, or the fallback from the initial render) and the notes."""
        hyps = []
        for k, pose in enumerate(init_poses):
            notes: list[str] = []
            target, source = _target_mask(mask, init_masks[k], init_depths[k], frame, mesh)
            source = mask_source if mask is not None else source
            if source != "given":
                notes.append(f"no mask given: using the {source} estimate of M^P")
            if frame.depth is None and self.config.weights.geom > 0:
                notes.append("no depth: the geometric term is off (RGB-only refinement)")
            hyps.append(_Hypothesis(labels[k], pose, target, source, notes, f"completed {self.config.iters} iterations", pose))
        return hyps

    def _optimise(self, hyps: list[_Hypothesis], stages: dict[str, ComparisonWindow], rmesh: RenderMesh, frame: Frame,
                  losses: dict[str, SelfLoss], pose_errors: Callable[[Pose], dict] | None, on_iteration: Callable[[int], None] | None,
                  prune: bool = False) -> dict[str, float]:
        """The loop: check / stop, render and compare, record, update; returns the seconds per stage."""
        cfg = self.config
        R0, t_init = _pose_tensors([h.init_pose for h in hyps], rmesh.device)
        torch.manual_seed(cfg.seed)
        w = torch.zeros(len(hyps), 3, dtype=torch.float32, device=rmesh.device, requires_grad=True)
        t = t_init.clone().requires_grad_(True)
        opt = make_optimizer([{"params": [w], "lr": cfg.lr_rot}, {"params": [t], "lr": cfg.lr_trans}], cfg.optimizer)
        timings: dict[str, float] = {}
        running = _RunningComparison(hyps, stages, rmesh, losses, cfg)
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
                    if h.stage == "coarse":
                        h.move_to_full_size()
            if prune and it and it % cfg.prune_every == 0:
                _prune(hyps, it)
            if on_iteration is not None:
                on_iteration(it)
            if it == cfg.iters or not any(h.running for h in hyps):
                break  # the last pose is evaluated, not stepped from
            self._update(hyps, opt, w, t, total, it, timings)
        return timings

    def _check_poses(self, hyps: list[_Hypothesis], R: Tensor, t: Tensor, frame: Frame, it: int) -> None:
        """Read the current poses; stop the hypotheses whose object left the frame."""
        Rs, ts = R.detach().cpu().double().numpy(), t.detach().cpu().double().numpy()
        for h, Rk, tk in zip(hyps, Rs, ts):
            h.pose = Pose(Rk, tk)
            reason = self._out_of_frame(h.pose, frame) if h.running else None
            if reason:
                h.stop("out-of-frame", f"iteration {it}: {reason}")

    @staticmethod
    def _record(hyps: list[_Hypothesis], total: Tensor, terms: dict[str, Tensor], it: int,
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
            entry = {"iter": it, "stage": h.stage, "total": float(values[k]),
                     **{name: float(v[k]) for name, v in term_values.items() if not math.isnan(v[k])}}
            if pose_errors is not None:
                entry.update(pose_errors(h.pose))
            h.record(entry)
            if schedule is not None:
                h.follow_schedule(schedule, it)

    def _update(self, hyps: list[_Hypothesis], opt: torch.optim.Optimizer, w: Tensor, t: Tensor, total: Tensor,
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
