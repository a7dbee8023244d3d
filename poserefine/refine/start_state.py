"""The state of one start (initial pose) through the refinement loop: its log, its best pose, and how it follows the
step schedule from the coarse to the full-size window. Poses are model-to-camera, metres."""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Callable

import numpy as np
from torch import Tensor

from ..errors import InputError
from ..geometry.pose import Pose
from ..io.frame import Frame
from .confidence import Confidence
from .result import IterationRecord, RefineResult, Status
from .schedule import StepSchedule
from .stages import COARSE, FINE
from .window import Box

__all__ = ["StartState", "out_of_frame", "record_losses"]


@dataclass
class StartState:
    """One start's state through the loop (the optimised parameters themselves are batched tensors): its target,
    its log, its best pose, where it is in the :class:`~.schedule.StepSchedule` and in which stage's window."""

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
    log: list[IterationRecord] = field(default_factory=list)
    step_scale: float = 1.0  # on top of the optimiser's learning rates (StepSchedule)
    window_mean: float = math.inf  # mean loss of the last full schedule window
    stage: str = FINE  # which comparison stage (.stages): COARSE first when the settings have one
    plateaus: int = 0  # schedule windows that ended without progress
    handicap: float = 1.0  # its losses count this many times when starts are compared (RefineConfig.turn_margin)
    second_order: bool = False  # steps by .gauss_newton in the full-size window, which decides when it converged

    def __post_init__(self) -> None:
        if self.best_pose is None:
            self.best_pose = self.init_pose  # returned when no evaluated pose beats infinity (all losses NaN)

    def stop(self, why: Status, message: str) -> None:
        self.status, self.message, self.running = why, message, False

    def move_to(self, pose: Pose, frame: Frame, it: int) -> None:
        """Take the pose of iteration ``it``; stop when the object left the frame."""
        self.pose = pose
        reason = out_of_frame(pose, frame) if self.running else None
        if reason:
            self.stop("out-of-frame", f"iteration {it}: {reason}")

    def record(self, entry: IterationRecord) -> None:
        """Log one evaluated pose and keep it when its loss is the best so far."""
        self.log.append(entry)
        if entry.total < self.best_loss:
            self.best_loss, self.best_iter, self.best_pose = entry.total, entry.iter, self.pose

    def follow_schedule(self, schedule: StepSchedule, it: int) -> None:
        """At the end of each window: shrink the step after a plateau; stop (or keep the smallest step) once
        converged."""
        n = schedule.patience
        if not self.running or len(self.log) % n or (self.second_order and self.stage == FINE):
            return
        mean = sum(e.total for e in self.log[-n:]) / n
        previous, self.window_mean = self.window_mean, mean
        if not math.isfinite(previous) or mean < previous - schedule.min_improvement * abs(previous):
            return
        self.step_scale *= schedule.decay
        self.plateaus += 1
        if self.stage == COARSE and self.plateaus >= schedule.coarse_plateaus:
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
        self.stage, self.window_mean, self.best_loss = FINE, math.inf, math.inf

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
        recent = [e.total for e in self.log[-n:] if e.stage == self.stage]
        return sum(recent) / len(recent) if recent else math.inf


def out_of_frame(pose: Pose, frame: Frame) -> str | None:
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


def record_losses(starts: list[StartState], total: Tensor, terms: dict[str, Tensor], it: int,
                  pose_errors: Callable[[Pose], dict] | None, schedule: StepSchedule | None) -> None:
    """Log the loss ``(B,)``, its terms and the pose errors of the running starts, then follow the step schedule;
    a non-finite loss stops a start."""
    values = total.detach().cpu().numpy()
    term_values = {name: v.detach().cpu().numpy() for name, v in terms.items()}
    for k, s in enumerate(starts):
        if not s.running:
            continue
        if not math.isfinite(float(values[k])):
            s.stop("diverged", f"iteration {it}: the loss is not finite")
            continue
        errors = {} if pose_errors is None else pose_errors(s.pose)
        s.record(IterationRecord(it, s.stage, float(values[k]),
                                 {name: float(v[k]) for name, v in term_values.items() if not math.isnan(v[k])},
                                 **errors))
        if schedule is not None:
            s.follow_schedule(schedule, it)
