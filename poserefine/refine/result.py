"""What a refinement returns (:class:`RefineResult`) and the ground truth it may log errors against
(:class:`GroundTruth`). Poses are model-to-camera, metres, OpenCV camera."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Callable, Literal

import numpy as np

from ..eval.metrics import add_or_adds_error, rotation_error_deg, translation_error
from ..geometry.pose import Pose
from ..io.mesh import Mesh
from .confidence import Confidence

if TYPE_CHECKING:
    from .multistart import StartOutcome

__all__ = ["ERROR_COLUMNS", "GroundTruth", "IterationRecord", "RefineResult", "Status", "ground_truth_errors"]

Status = Literal["completed", "converged", "pruned", "diverged", "empty-render", "out-of-frame"]


@dataclass
class GroundTruth:
    """Optional ground truth, used only to log pose errors (never by the loss)."""

    pose: Pose
    symmetric: bool = False


ERROR_COLUMNS = ("rot_err_deg", "trans_err_mm", "add_mm")
"""The logged errors against ground truth: rotation degrees, translation and ADD(-S) millimetres."""


@dataclass(frozen=True)
class IterationRecord:
    """One evaluated pose of a refinement, as ``iterations.csv`` writes it (:meth:`row`).

    Attributes:
        iter: the iteration (0: the start).
        stage: the comparison stage it was evaluated in (``coarse`` or ``fine``, :mod:`.stages`).
        total: L_self, weighted, in that stage's window.
        terms: each term computed there, unweighted, by name (``mask``, ``ab``, ``ms_ssim``, ``perceptual``,
            ``geom``; a term the stage does not have is absent).
        rot_err_deg, trans_err_mm, add_mm: with ground truth, the pose's errors (None without).
    """

    iter: int
    stage: str
    total: float
    terms: dict[str, float] = field(default_factory=dict)
    rot_err_deg: float | None = None
    trans_err_mm: float | None = None
    add_mm: float | None = None

    @property
    def has_errors(self) -> bool:
        return self.rot_err_deg is not None

    def error(self, name: str) -> float:
        """One of :data:`ERROR_COLUMNS` (the record must have errors)."""
        value = getattr(self, name) if name in ERROR_COLUMNS else None
        if value is None:
            raise KeyError(f"iteration {self.iter} has no {name!r}")
        return value

    def row(self) -> dict[str, float | int | str]:
        """The ``iterations.csv`` columns: ``iter, stage, total, <terms>[, rot_err_deg, trans_err_mm, add_mm]``."""
        row: dict[str, float | int | str] = {"iter": self.iter, "stage": self.stage, "total": self.total, **self.terms}
        if self.has_errors:
            row.update({name: getattr(self, name) for name in ERROR_COLUMNS})
        return row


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
        iterations: one :class:`IterationRecord` per evaluated pose.
        mask_source: ``given``, ``depth-fallback`` or ``init-render``.
        active_terms: the loss terms that contributed.
        notes: warnings for the user (terms switched off and why).
        seconds: wall time of the optimisation (shared equally among hypotheses refined together).
        crop_box: the crop window ``(x0, y0, w, h)`` in image coordinates.
        timings: seconds spent per stage over the run (render, loss_<term>, backward, optimizer); for hypotheses
            refined together, of the whole run (the same dict in every result).
        phases: the call's wall seconds in order, adding up to it: ``setup`` (checks, first renders, windows),
            ``first_iteration`` (in a new process it loads the compiled loops), ``iterations`` (the rest of the loop),
            ``finish`` (confidence, results); of the whole run, like ``timings``.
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
    iterations: list[IterationRecord]
    mask_source: str
    active_terms: tuple[str, ...]
    notes: list[str]
    seconds: float
    crop_box: tuple[float, float, float, float]
    target_mask: np.ndarray | None = None
    timings: dict[str, float] = field(default_factory=dict)
    phases: dict[str, float] = field(default_factory=dict)
    confidence: Confidence | None = None
    init_errors: dict[str, float] = field(default_factory=dict)
    hypotheses: list["StartOutcome"] = field(default_factory=list)


def ground_truth_errors(gt: GroundTruth, mesh: Mesh) -> Callable[[Pose], dict[str, float]]:
    """The logged errors of a pose against ground truth (rotation degrees, translation and ADD(-S) millimetres)."""
    points = mesh.vertices.astype(np.float64)

    def errors(pose: Pose) -> dict[str, float]:
        return {
            "rot_err_deg": rotation_error_deg(pose.R, gt.pose.R),
            "trans_err_mm": 1e3 * translation_error(pose.t, gt.pose.t),
            "add_mm": 1e3 * add_or_adds_error(pose.R, pose.t, gt.pose.R, gt.pose.t, points, gt.symmetric),
        }

    return errors
