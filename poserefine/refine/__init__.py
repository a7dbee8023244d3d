"""Single-frame test-time pose refinement with the Self6D loss, and the render-and-compare window it shares with
stage-2 fine-tuning.

Modules: :mod:`.config` (the settings), :mod:`.schedule` (the step schedule), :mod:`.refiner` (the loop),
:mod:`.setup` (what a call sets up once before it),
:mod:`.stages` (the coarse and full-size comparison stages), :mod:`.start_state` (one start through the loop),
:mod:`.multistart` (several starts: pruning, the winner), :mod:`.hypotheses` (deriving the starts), :mod:`.result`
(what a refinement returns), :mod:`.window` (the comparison window), :mod:`.masks`, :mod:`.optim`,
:mod:`.confidence`, :mod:`.icp` (the reference).
"""

from .config import RefineConfig
from .masks import fallback_mask
from .multistart import StartOutcome
from .optim import Lookahead, make_optimizer
from .refiner import Refiner
from .result import GroundTruth, RefineResult
from .schedule import StepSchedule
from .window import ComparisonWindow, compare, crop_windows, window_box

__all__ = [
    "fallback_mask", "Lookahead", "make_optimizer", "GroundTruth", "RefineConfig", "Refiner", "RefineResult", "StepSchedule",
    "StartOutcome", "ComparisonWindow", "compare", "crop_windows", "window_box",
]
