"""The Self6D loss terms as functions, their weighted sum L_self (:class:`SelfLoss`), and the AlexNet it needs.

Only what holds state is a module: :class:`SelfLoss` (weights, options, the perceptual network) and
:class:`PerceptualLoss` (the network); each term is a plain function of tensors, registered once in
:data:`~.terms.TERMS` (:mod:`.terms`).
"""

from .color import ab_loss, rgb_to_ab
from .geometric import SensorCloud, chamfer_distance, geom_loss, nearest_neighbors, sensor_clouds
from .mask import mask_loss
from .objective import OBJECTIVES, Objective, make_self_loss, resolve_objective
from .msssim import ms_ssim, ms_ssim_loss
from .perceptual import AlexNetFeatures, PerceptualLoss, load_alexnet, perceptual_input, perceptual_loss
from .self_loss import LOSS_TERMS, LossInputs, LossWeights, SelfLoss, SensorCache, weights_class
from .terms import APPEARANCE_TERMS, TERMS, LossTerm, SensorSide, TermInputs

__all__ = [
    "ab_loss", "rgb_to_ab", "SensorCloud", "sensor_clouds", "chamfer_distance", "geom_loss", "nearest_neighbors",
    "mask_loss", "ms_ssim", "ms_ssim_loss", "AlexNetFeatures", "PerceptualLoss",
    "load_alexnet", "perceptual_input", "perceptual_loss", "LOSS_TERMS", "LossInputs", "LossWeights", "SelfLoss",
    "SensorCache", "Objective", "OBJECTIVES", "resolve_objective", "make_self_loss", "weights_class", "TERMS",
    "LossTerm", "SensorSide", "TermInputs", "APPEARANCE_TERMS",
]
