"""The settings of the refinement loop (:class:`RefineConfig`) and their validation."""

from __future__ import annotations

from dataclasses import dataclass, field

from ..errors import InputError
from ..losses import LossWeights
from ..losses.objective import Objective, resolve_objective
from ..losses.perceptual import MIN_INPUT_SIZE
from .hypotheses import MAX_HYPOTHESES
from .schedule import StepSchedule

__all__ = ["RefineConfig", "APPEARANCE_MODES", "APPEARANCE_TERMS", "COARSE_MIN_GEOM_POINTS"]

APPEARANCE_MODES = ("auto", "on")
APPEARANCE_TERMS = ("ab", "ms_ssim", "perceptual")
# The coarse window samples L_geom's clouds as densely (points per window pixel) as the full-size one: its cap is
# geom_max_points scaled by the windows' pixel areas (500 for 128 against 256 px), never below this.
COARSE_MIN_GEOM_POINTS = 250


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
    # the same recall at every level and faster (docs/results.md, "Coarse to fine")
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
    # a wider basin from 30-60 deg / 4-8 cm starts, for more time per frame (docs/results.md)
    hypotheses: int = 4
    # pruning every 8 iterations lost box starts that every 16 keeps (docs/results.md, "Coarse to fine")
    prune_every: int = 16
    # AlexNet at 64 px costs about a tenth of 256 px (docs/results.md, "Reproducible refinements")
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
