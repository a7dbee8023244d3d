"""Single-frame test-time pose refinement with the Self6D loss, and the render-and-compare window it shares with
stage-2 fine-tuning."""

from .masks import fallback_mask
from .optim import Lookahead, make_optimizer
from .refiner import GroundTruth, RefineConfig, Refiner, RefineResult, StepSchedule
from .window import ComparisonWindow, compare, crop_windows, window_box

__all__ = [
    "fallback_mask", "Lookahead", "make_optimizer", "GroundTruth", "RefineConfig", "Refiner", "RefineResult", "StepSchedule",
    "ComparisonWindow", "compare", "crop_windows", "window_box",
]
