"""The step schedule of the refinement loop: per start, the step shrinks when the loss stops falling, and the start
stops once the step is small (:class:`StepSchedule`; :class:`poserefine.refine.starts.StartState` follows it)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar

from ..errors import InputError
from ..settings import FingerprintHistory

__all__ = ["StepSchedule"]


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

    # the schedule came after fingerprint version 1: a field is in a run's fingerprint only while it is not its
    # default (poserefine.settings)
    fingerprint_history: ClassVar[FingerprintHistory] = FingerprintHistory(v1_fields=())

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
