"""Single-frame test-time pose refinement with the Self6D loss, and the render-and-compare window it shares with
stage-2 fine-tuning.

Modules: :mod:`.config` (the settings), :mod:`.schedule` (the step schedule), :mod:`.refiner` (the loop),
:mod:`.setup` (what a call sets up once before it),
:mod:`.stages` (the coarse and full-size comparison stages), :mod:`.start_state` (one start through the loop),
:mod:`.multistart` (several starts: pruning, the winner), :mod:`.hypotheses` (deriving the starts), :mod:`.result`
(what a refinement returns), :mod:`.window` (the comparison window), :mod:`.masks`, :mod:`.optim`,
:mod:`.confidence`, :mod:`.icp` (the reference).
"""

from ..lazy import lazy_exports

_EXPORTS = {
    # name -> the module of this package that defines it (imported when the name is first read)
    "RefineConfig": "config",
    "fallback_mask": "masks",
    "StartOutcome": "multistart",
    "Lookahead": "optim",
    "make_optimizer": "optim",
    "Refiner": "refiner",
    "GroundTruth": "result",
    "RefineResult": "result",
    "StepSchedule": "schedule",
    "ComparisonWindow": "window",
    "compare": "window",
    "crop_windows": "window",
    "window_box": "window",
}

__all__ = [
    "fallback_mask", "Lookahead", "make_optimizer", "GroundTruth", "RefineConfig", "Refiner", "RefineResult", "StepSchedule",
    "StartOutcome", "ComparisonWindow", "compare", "crop_windows", "window_box",
]

__getattr__, __dir__ = lazy_exports(__name__, _EXPORTS)
