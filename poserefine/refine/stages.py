"""The comparison stages of a refinement: each start is compared in the window of its current stage (the coarse one
first, when the settings have one, then the full-size one) with that stage's L_self.

A :class:`Stage` holds a stage's windows (one per start) and its loss; :class:`StagedComparison` renders and compares
the starts still running, each in its own stage, and returns the losses in the starts' order. Poses are
model-to-camera, metres, OpenCV camera.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING

import torch
from torch import Tensor

from ..losses import SelfLoss
from ..render import RenderMesh
from ..render.renderer import RenderOutput
from .window import ComparisonWindow, compare

if TYPE_CHECKING:  # a start records the name of its stage: start_state imports this module
    from .start_state import StartState

__all__ = ["COARSE", "FINE", "Stage", "StagedComparison"]

COARSE, FINE = "coarse", "fine"
"""The stages' names, as the iteration log records them."""


@dataclass(frozen=True)
class Stage:
    """One comparison stage.

    Attributes:
        name: :data:`COARSE` or :data:`FINE` (logged with each evaluated pose).
        window: the ``B`` starts' windows at this stage's size.
        loss: the L_self compared there (it prepared ``window``'s sensor side).
    """

    name: str
    window: ComparisonWindow
    loss: SelfLoss


class StagedComparison:
    """Renders and compares each start still running in the window of its stage with that stage's loss (stopped
    ones would be wasted work), and returns the loss of every start in the batch order (0 for stopped ones).

    Args:
        starts: the ``B`` starts (their ``running`` and ``stage`` are read at each call).
        stages: the full-size stage first, then the coarse one if any.
        rmesh: the object.
        seed: L_geom's point subsample seed, the same at every iteration.

    Each stage renders with its window's aggregation (its loss's objective's).
    """

    def __init__(self, starts: list[StartState], stages: list[Stage], rmesh: RenderMesh, seed: int):
        self.starts, self.stages, self.rmesh, self.seed = starts, stages, rmesh, seed
        self._selected: dict[str, tuple[list[int], ComparisonWindow, Tensor]] = {}
        # per stage, the rows, windows and render of the last comparison (a second-order step reads the render)
        self.last: dict[str, tuple[list[int], ComparisonWindow, RenderOutput]] = {}

    def _window(self, stage: Stage, rows: list[int]) -> tuple[ComparisonWindow, Tensor]:
        """The stage's windows of ``rows`` and their index (kept while the rows stay the same)."""
        kept = self._selected.get(stage.name)
        if kept is None or kept[0] != rows:
            sub = stage.window if len(rows) == len(self.starts) else stage.window.select(rows)
            kept = rows, sub, torch.as_tensor(rows, dtype=torch.long, device=stage.window.K.device)
            self._selected[stage.name] = kept
        return kept[1], kept[2]

    def compare(self, R: Tensor, t: Tensor, timings: dict[str, float]) -> tuple[Tensor, dict[str, Tensor], list[bool]]:
        """Total ``(B,)``, each term ``(B,)`` (NaN in the rows of a stage without it) and whether each start's
        render covers a pixel (True if stopped)."""
        B = len(self.starts)
        total, terms, covered = R.new_zeros(B), {}, [True] * B
        for stage in self.stages:
            rows = [k for k, s in enumerate(self.starts) if s.running and s.stage == stage.name]
            if not rows:
                continue
            window, idx = self._window(stage, rows)
            full = len(rows) == B
            # the same point subsample at every iteration: a new one per step made the loss noisy, and Adam's
            # normalised steps followed the noise near the optimum
            part, part_terms, out = compare(window, self.rmesh, R if full else R[idx], t if full else t[idx],
                                            stage.loss, self.seed, timings=timings)
            self.last[stage.name] = rows, window, out
            for k, c in zip(rows, out.hard_mask.flatten(1).any(1).tolist()):
                covered[k] = c
            if full:
                return part, part_terms, covered
            total = total.index_copy(0, idx, part)
            for term, v in part_terms.items():  # NaN: a term the row's stage does not have (not logged)
                terms[term] = (terms[term] if term in terms else v.new_full((B,), math.nan)).index_copy(0, idx, v)
        return total, terms, covered
