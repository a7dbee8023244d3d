"""Several starts per initial pose, refined together: pruning the worse half as they go (:func:`prune_starts`),
choosing the winner (:func:`best_of`), and what each start did (:class:`StartOutcome`). The starts themselves are
derived by :func:`.hypotheses.spread_hypotheses`. Poses are model-to-camera, metres."""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

from ..geometry.pose import Pose
from ..io.pose_file import pose_to_json
from .result import RefineResult, Status
from .stages import COARSE, FINE
from .start_state import StartState

__all__ = ["StartOutcome", "prune_starts", "best_of"]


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
                   result.iterations[-1].stage)

    def as_json(self) -> dict:
        """The outputs' form: poses as :func:`~poserefine.io.pose_file.pose_to_json` writes them."""
        return {"start": pose_to_json(self.start), "end": pose_to_json(self.end), "loss": self.loss,
                "status": self.status, "iterations": self.iterations, "stage": self.stage}


def prune_starts(starts: list[StartState], it: int) -> None:
    """Stop the worse half of the running hypotheses by their recent loss times their handicap, within each window
    (losses of different windows do not compare)."""
    for stage in (COARSE, FINE):
        group = sorted((h for h in starts if h.running and h.stage == stage), key=lambda h: h.recent_loss() * h.handicap)
        for h in group[(len(group) + 1) // 2:]:
            h.stop("pruned", f"iteration {it}: pruned, its loss {h.recent_loss():.4f} was in the worse half of "
                             f"{len(group)} starts")


def best_of(results: list[RefineResult], starts: list[Pose], init_pose: Pose, init_errors: dict[str, float],
            prune_every: int, handicaps: list[float] | None = None) -> RefineResult:
    """The result of the lowest loss times its start's handicap (default 1) among the starts that were not pruned
    (all when every one was), as the result of ``init_pose``: with every start's :class:`StartOutcome`, the starts'
    seconds summed, and a note saying which start won."""
    weighted = list(zip(results, handicaps or [1.0] * len(results)))
    ranked = [(r, h) for r, h in weighted if r.status != "pruned" and math.isfinite(r.best_loss)] or weighted
    best = min(ranked, key=lambda rh: rh[0].best_loss * rh[1])[0]
    winner = next(i for i, r in enumerate(results) if r is best)
    notes = list(best.notes)
    if len(starts) > 1:
        notes.append(f"{len(starts)} starts refined together (pruned every {prune_every} iterations); start "
                     f"{winner} ended with the lowest loss")
    return replace(best, init_pose=init_pose, init_errors=init_errors, seconds=sum(r.seconds for r in results),
                   notes=notes, hypotheses=[StartOutcome.of(r, s) for r, s in zip(results, starts)])
