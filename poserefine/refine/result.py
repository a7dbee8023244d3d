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

__all__ = ["GroundTruth", "RefineResult", "Status", "ground_truth_errors"]

Status = Literal["completed", "converged", "pruned", "diverged", "empty-render", "out-of-frame"]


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
