"""The settings of the refinement loop (:class:`RefineConfig`) and their validation."""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import ClassVar

from ..errors import InputError
from ..losses.input_sizes import MIN_INPUT_SIZE, MS_SSIM_WEIGHTS, levels_that_fit
from ..losses.objective import OBJECTIVES, OCCLUSION_TOLERANCE, Objective, resolve_objective
from ..losses.terms import APPEARANCE_TERMS
from ..losses.weights import LossWeights
from ..render.silhouette_params import AGGREGATES
from ..settings import FingerprintHistory, check_range, fingerprint, setting, setting_of
from .schedule import StepSchedule

__all__ = ["ComparisonSettings", "RefineConfig", "APPEARANCE_MODES", "APPEARANCE_TERMS", "COARSE_MIN_GEOM_POINTS",
           "OPTIMIZER_NAMES", "FINE_STEPS", "MAX_HYPOTHESES", "TURN_DEG",
           "REFINE_FINGERPRINT_HISTORY"]

APPEARANCE_MODES = ("auto", "on")
OPTIMIZER_NAMES = ("adam", "adam_lookahead", "radam_lookahead", "radam")  # :data:`.optim.OPTIMIZERS` builds them
FINE_STEPS = ("optimizer", "gauss_newton")  # how the full-size stage steps (:mod:`.gauss_newton`)
MAX_HYPOTHESES = 11  # the starts :func:`.hypotheses.spread_hypotheses` derives: the initial pose, re-centred, 6 turns, 3 flips
TURN_DEG = 45.0  # its turns about the camera axes
# The coarse window samples L_geom's clouds as densely (points per window pixel) as the full-size one: its cap is
# geom_max_points scaled by the windows' pixel areas (500 for 128 against 256 px), never below this.
COARSE_MIN_GEOM_POINTS = 250
# the smallest window side at which L_ms-ssim has all its levels
_MS_SSIM_FULL_SIDE = next(s for s in range(1, 4096) if levels_that_fit(s) == len(MS_SSIM_WEIGHTS))


@dataclass(kw_only=True)
class ComparisonSettings:
    """How a pose is rendered and compared with a frame: the window, the objective and the L_self weights; the
    settings refinement (:class:`RefineConfig`) and fine-tuning (:class:`poserefine.train.FinetuneConfig`) share
    (keyword-only, so that a subclass keeps its own fields' positional order).

    Attributes:
        crop_size: side of the render/compare window, pixels.
        crop_scale: window side relative to the box of M^P and the initial silhouette (:func:`.window.window_box`).
        weights: the L_self weights.
        geom_max_points: cap on each L_geom point cloud (in refinement, in the full-size window; the coarse window's:
            :attr:`RefineConfig.coarse_geom_max_points`).
        geom_extent: L_geom keeps the observed points within this many **object diameters** of their median (None:
            all, as in the paper); the loss gets it in metres as ``geom_max_extent``.
        aggregate: soft-silhouette aggregation (see :func:`poserefine.render.render`); ``objective="unbiased"``
            always uses ``"nearest"`` (the fall-off its soft target assumes).
        objective: a name of :data:`poserefine.losses.OBJECTIVES` or an :class:`~poserefine.losses.Objective`:
            ``"unbiased"`` (default): L_mask against M^P softened like the render, and with depth, rendered pixels the
            sensor shows occluded leave every term; ``"paper"``: Self6D's L_self exactly (hard M^P, no occlusion
            handling). See :mod:`poserefine.losses.objective`.
        occlusion_tolerance: with depth and an occlusion-aware objective, metres by which the sensor must be in front
            of the render for a rendered pixel outside M^P to count as hidden; None: a tenth of the object's diameter,
            at least 1 cm (before issue 31). It replaces the objective's (:attr:`objective_in_effect`).
    """

    crop_size: int = setting(256, help=f"Render/compare window, pixels (MS-SSIM needs >= {_MS_SSIM_FULL_SIDE}).")
    crop_scale: float = setting(1.5, help="Window side relative to the box of M^P and the initial silhouette.")
    weights: LossWeights = setting(factory=LossWeights, help="The L_self weights.")
    geom_max_points: int = setting(2000, help="Cap on each L_geom point cloud.")
    # predicted masks that spill onto a background behind the object otherwise pull it backwards
    geom_extent: float | None = setting(
        None, min=0, min_open=True, none_as="none", unit="diameters",
        help="L_geom uses the observed points within this many object diameters of their median (drops M^P pixels on "
             "a background behind the object); 'none': all of them, as in the paper.")
    # DIB-R's product over contour edges, or the nearest edge only
    aggregate: str = setting("product", choices=AGGREGATES,
                             help="Soft silhouette: DIB-R's product over contour edges, or the nearest edge only "
                                  "(keeps RGB-only refinement from drifting away along z).")
    # the unbiased objective by default: its minimum stays at the true pose on real frames (docs/results.md)
    objective: str | Objective = setting(
        "unbiased", choices=tuple(OBJECTIVES),
        help="paper: Self6D's L_self exactly; unbiased: M^P softened like the render and, with depth, occluded "
             "rendered pixels left out (its minimum stays at the true pose on real frames).")
    # depth noise, not the object's size: a size-scaled one missed occluders close in front (docs/results.md)
    occlusion_tolerance: float | None = setting(
        OCCLUSION_TOLERANCE, min=0, min_open=True, none_as="diameter", unit="metres",
        help="With depth, a rendered pixel outside M^P counts as hidden where the sensor is this many metres in front "
             "of the render (unbiased objective); 'diameter': a tenth of the object's diameter, at least 1 cm.")

    @property
    def objective_in_effect(self) -> Objective:
        """The objective compared with: ``objective`` with this ``occlusion_tolerance`` when it is occlusion-aware."""
        obj = resolve_objective(self.objective)
        return replace(obj, occlusion_margin=self.occlusion_tolerance) if obj.occlusion_aware else obj

    @property
    def silhouette_aggregate(self) -> str:
        """The aggregation the renderer uses under this objective."""
        return resolve_objective(self.objective).silhouette_aggregate(self.aggregate)


# How RefineConfig appears in fingerprints (poserefine.settings), so that runs started by earlier versions resume.
REFINE_FINGERPRINT_HISTORY = FingerprintHistory(
    # the fields when batch.json fingerprints began (version 1, before geom_extent; git 86af1aa)
    v1_fields=("iters", "optimizer", "lr_rot", "lr_trans", "weights", "crop_size", "crop_scale", "geom_max_points",
               "geom_max_distance", "seed", "sigma", "aggregate", "max_grad_norm"),
    # fields added since whose default is not the earlier behaviour: the value that is
    before={"objective": "paper", "appearance": "on", "schedule": None, "coarse_crop_size": None, "hypotheses": 1,
            "perceptual_size": None, "coarse_perceptual": True, "turn_margin": 0.0, "occlusion_tolerance": None,
            "fine_step": "optimizer"},
    in_effect={
        # a coarse window size without a schedule is never used, so a constant-step run resumes whatever it says
        "coarse_crop_size": lambda c: c.coarse_size_used,
        # the perceptual term's settings matter only with the term (runs with its weight at 0 resume as before)
        "perceptual_size": lambda c: c.perceptual_size if c.weights.perceptual > 0 else None,
        "coarse_perceptual": lambda c: c.coarse_perceptual if c.weights.perceptual > 0 and c.coarse_size_used else True,
        # only the third start on is turned
        "turn_margin": lambda c: c.turn_margin if c.hypotheses > 2 else 0.0,
        # the second-order step only after a coarse stage (runs without one resume as before)
        "fine_step": lambda c: c.fine_step if c.coarse_size_used else "optimizer",
        # the occlusion tolerance only where the objective tests occlusion (paper runs resume as before)
        "occlusion_tolerance": lambda c: (c.occlusion_tolerance if resolve_objective(c.objective).occlusion_aware
                                          else None),
    },
    ignored=("device",),  # the same results on any device
)


@dataclass
class RefineConfig(ComparisonSettings):
    """Settings of the refinement loop (defaults: the paper's loss weights, the unbiased objective, Adam with the
    converge schedule and a coarse first stage, 4 starts per initial pose, at most 200 iterations). The window, the
    objective and the weights are :class:`ComparisonSettings`'s (keyword-only). Each field's default, range and
    help are declared once, with :func:`poserefine.settings.setting` (the CLI's options are built from them).

    Attributes:
        iters: optimiser steps (``iters + 1`` poses are evaluated).
        optimizer: see :func:`.optim.make_optimizer`.
        lr_rot, lr_trans: learning rates of the rotation increment (radians) and the translation (metres).
        coarse_crop_size: side of the coarse window of the first stage (module doc), pixels; None: ``crop_size``
            throughout. Used only with a ``schedule`` (it decides when to move on).
        geom_max_distance: L_geom outlier threshold, metres (None: none).
        seed: seed of the point subsampling.
        device: torch device.
        sigma: silhouette blur in squared crop pixels (None: the renderer's DIB-R default).
        appearance: ``"auto"``: a mesh with neither vertex colours nor a texture renders flat, so L_ab, L_ms-ssim
            and L_perceptual are switched off for it (with a note); ``"on"``: compare its flat render all the same.
        max_grad_norm: gradient norm cap per parameter and hypothesis.
        schedule: the per-hypothesis step schedule and convergence stop (:class:`StepSchedule`; ``iters`` stays the
            cap); None: constant steps for exactly ``iters`` iterations.
        hypotheses: starts derived from each initial pose and refined together by :meth:`Refiner.refine`
            (:mod:`.hypotheses`, :meth:`Refiner.refine_multistart`); 1: the initial pose alone.
        prune_every: with several hypotheses, every this many iterations the worse half of them (by the mean loss of
            their last few poses, among those in the same window) stops (status ``pruned``).
        turn_margin: with several hypotheses, the losses of the starts turned or flipped from the initial pose count
            ``1 + turn_margin`` times in pruning and in choosing the winner, so one wins only when clearly better.
        perceptual_size: L_perceptual compares the window's two images area-averaged to at most this many pixels a
            side (:func:`poserefine.losses.perceptual_input`); None: at the window's resolution.
        fine_step: how a start steps in the full-size window after a coarse stage: ``"gauss_newton"``
            (Levenberg-Marquardt with L_geom's Gauss-Newton matrix and the whole loss's gradient,
            :mod:`.gauss_newton`; where there is depth and L_geom is on, else the optimizer's) or ``"optimizer"``
            (the ``optimizer``'s steps, shrunk by the schedule). The coarse stage, and a run without one, always
            step with the optimizer.
        coarse_perceptual: whether the coarse window's L_self includes L_perceptual; off by default, as the coarse
            window only finds the basin (it also caps L_geom's points) and AlexNet took most of its time. The
            full-size window, whose loss picks the returned pose, always has every active term.

    ``fingerprint_history`` (:data:`REFINE_FINGERPRINT_HISTORY`) says how the settings appear in a run's fingerprint
    (:meth:`fingerprint`).
    """

    fingerprint_history: ClassVar[FingerprintHistory] = REFINE_FINGERPRINT_HISTORY

    iters: int = setting(200, min=1, help="Most optimisation steps (with --schedule converge a refinement stops once "
                                          "converged).")
    # with the converge schedule, Adam reaches the optimum in fewer steps than RAdam + Lookahead (docs/results.md)
    optimizer: str = setting("adam", choices=OPTIMIZER_NAMES,
                             help="adam: fewer steps than radam_lookahead (Self6D's) with the converge schedule.")
    lr_rot: float = setting(0.03, help="Learning rate of the rotation increment, radians.")
    lr_trans: float = setting(0.002, help="Learning rate of the translation, metres.")
    # the same recall at every level and faster (docs/results.md, "Coarse to fine")
    coarse_crop_size: int | None = setting(
        128, option="coarse-size", min=11, none_as=0,
        help="With --schedule converge, each start first compares in the same window at this many pixels a side and "
             "moves to the {crop_size} px window when its loss levels off (faster at the same recall); 0: the "
             "{crop_size} px window throughout.")
    geom_max_distance: float | None = setting(None, help="L_geom outlier threshold, metres (None: none).")
    seed: int = setting(0, help="Seed (point subsampling).")
    device: str = setting("cpu", help="Torch device (cpu, cuda).")
    sigma: float | None = setting(None, help="Silhouette blur, squared crop pixels (None: the renderer's default).")
    # RAdam's first steps are plain momentum SGD, scaled by the raw gradient
    max_grad_norm: float = setting(1.0, help="Gradient norm cap per parameter and hypothesis.")
    appearance: str = setting("auto", choices=APPEARANCE_MODES,
                              help="auto: a mesh without colours or texture switches L_ab, L_ms-ssim and L_perceptual "
                                   "off; on: compare its flat render all the same.")
    # stop once converged; None: constant steps for exactly ``iters`` (the loop before the schedule existed)
    schedule: StepSchedule | None = setting(
        factory=StepSchedule, values={"converge": StepSchedule(), "constant": None},
        help="converge: a hypothesis's step shrinks when its mean loss stops falling, and it stops once the step is "
             "small; constant: constant steps for exactly --iters steps.")
    # a wider basin from starts far off, for more time per frame (docs/results.md)
    hypotheses: int = setting(
        4, min=1, max=MAX_HYPOTHESES,
        help=f"Starts derived from the initial pose (re-centred on M^P, turned {TURN_DEG:g} deg about the camera axes, "
             "flipped about the object's axes), refined together, the worse half pruned every {prune_every} "
             "iterations; the lowest loss wins. 1: the initial pose alone (faster; fails more often from starts far "
             "off; study always uses 1).")
    # a silhouette alone does not tell some turned poses from the given one (a box turned about its axis): the given
    # pose keeps its place unless a turned start is clearly better (docs/results.md, "Do no harm")
    turn_margin: float = setting(
        0.2, min=0,
        help="With several hypotheses, a start turned or flipped from the initial pose survives pruning and wins only "
             "if its loss is below that of the initial pose's start (or its re-centred one) divided by 1 + this.")
    # pruning every 8 iterations lost box starts that every 16 keeps (docs/results.md, "Coarse to fine")
    prune_every: int = setting(16, min=1, help="With several hypotheses, the worse half of them stops every this many "
                                               "iterations.")
    # AlexNet at 64 px costs far less than at the window's side (docs/results.md, "Reproducible refinements")
    perceptual_size: int | None = setting(
        64, min=MIN_INPUT_SIZE, none_as=0,
        help="L_perceptual compares both images averaged down to this many pixels a side, in the full-size window "
             "only (AlexNet's time grows with the side); 0: at the window's resolution.")
    coarse_perceptual: bool = setting(False, help="Whether the coarse window's L_self includes L_perceptual.")
    # as accurate in a quarter of the full-size steps (docs/results.md, "Second-order steps")
    fine_step: str = setting(
        "gauss_newton", choices=FINE_STEPS,
        help="With depth, how a start steps in the {crop_size} px window after its coarse stage: gauss_newton "
             "(Levenberg-Marquardt on L_geom's Gauss-Newton matrix with the whole loss's gradient; fewer steps) or "
             "optimizer (the optimizer's steps, shrunk at plateaus).")

    def __post_init__(self) -> None:
        check_range(self, "hypotheses", "prune_every", "occlusion_tolerance")
        if self.perceptual_size is not None and self.perceptual_size < MIN_INPUT_SIZE:
            raise InputError("perceptual_size", f"must be at least {MIN_INPUT_SIZE} px (AlexNet's five layers) or "
                                                f"None, got {self.perceptual_size}")
        resolve_objective(self.objective)
        coarse_min = setting_of(self, "coarse_crop_size").min
        if self.coarse_crop_size is not None and not coarse_min <= self.coarse_crop_size < self.crop_size:
            raise InputError("coarse_crop_size", f"must be at least {coarse_min} and below crop_size ({self.crop_size}) "
                                                 f"px, or None; got {self.coarse_crop_size}")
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

    def fingerprint(self) -> dict:
        """The settings that change results, as the fingerprint of a run has them (:data:`REFINE_FINGERPRINT_HISTORY`;
        :func:`poserefine.settings.fingerprint`)."""
        return fingerprint(self)
