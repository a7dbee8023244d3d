"""Single-frame test-time pose refinement with the Self6D loss."""

from .masks import fallback_mask
from .optim import Lookahead, make_optimizer
from .refiner import GroundTruth, RefineConfig, Refiner, RefineResult

__all__ = ["fallback_mask", "Lookahead", "make_optimizer", "GroundTruth", "RefineConfig", "Refiner", "RefineResult"]
