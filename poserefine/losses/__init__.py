"""The Self6D loss terms, each as a function and an ``nn.Module``, and their weighted sum L_self."""

from .color import ABLoss, ab_loss, rgb_to_ab
from .geometric import GeomLoss, SensorCloud, chamfer_distance, geom_loss, nearest_neighbors, sensor_clouds
from .mask import MaskLoss, mask_loss
from .msssim import MSSSIMLoss, ms_ssim, ms_ssim_loss
from .perceptual import AlexNetFeatures, PerceptualLoss, WeightsMissingWarning, load_alexnet, perceptual_loss
from .self_loss import TERMS, LossInputs, LossWeights, SelfLoss, SensorCache

__all__ = [
    "ABLoss", "ab_loss", "rgb_to_ab", "GeomLoss", "SensorCloud", "sensor_clouds", "chamfer_distance", "geom_loss", "nearest_neighbors",
    "MaskLoss", "mask_loss", "MSSSIMLoss", "ms_ssim", "ms_ssim_loss", "AlexNetFeatures", "PerceptualLoss",
    "WeightsMissingWarning", "load_alexnet", "perceptual_loss", "TERMS", "LossInputs", "LossWeights", "SelfLoss", "SensorCache",
]
