"""The Self6D loss terms as functions, their weighted sum L_self (:class:`SelfLoss`), and the AlexNet it needs.

Only what holds state is a module: :class:`SelfLoss` (weights, options, the perceptual network) and
:class:`PerceptualLoss` (the network); each term is a plain function of tensors, registered once in
:data:`~.terms.TERMS` (:mod:`.terms`).
"""

from ..lazy import lazy_exports

_EXPORTS = {
    # name -> the module of this package that defines it (imported when the name is first read)
    "ab_loss": "color",
    "rgb_to_ab": "color",
    "SensorCloud": "geometric",
    "chamfer_distance": "geometric",
    "geom_loss": "geometric",
    "nearest_neighbors": "geometric",
    "sensor_clouds": "geometric",
    "mask_loss": "mask",
    "OBJECTIVES": "objective",
    "OCCLUSION_TOLERANCE": "objective",
    "Objective": "objective",
    "make_self_loss": "objective",
    "resolve_objective": "objective",
    "ms_ssim": "msssim",
    "ms_ssim_loss": "msssim",
    "AlexNetFeatures": "perceptual",
    "PerceptualLoss": "perceptual",
    "load_alexnet": "perceptual",
    "perceptual_input": "perceptual",
    "perceptual_loss": "perceptual",
    "LOSS_TERMS": "weights",
    "LossInputs": "self_loss",
    "LossWeights": "weights",
    "SelfLoss": "self_loss",
    "SensorCache": "self_loss",
    "weights_class": "weights",
    "APPEARANCE_TERMS": "terms",
    "TERMS": "terms",
    "LossTerm": "terms",
    "SensorSide": "terms",
    "TermInputs": "terms",
}

__all__ = [
    "ab_loss", "rgb_to_ab", "SensorCloud", "sensor_clouds", "chamfer_distance", "geom_loss", "nearest_neighbors",
    "mask_loss", "ms_ssim", "ms_ssim_loss", "AlexNetFeatures", "PerceptualLoss",
    "load_alexnet", "perceptual_input", "perceptual_loss", "LOSS_TERMS", "LossInputs", "LossWeights", "SelfLoss",
    "SensorCache", "Objective", "OBJECTIVES", "OCCLUSION_TOLERANCE", "resolve_objective", "make_self_loss",
    "weights_class", "TERMS", "LossTerm", "SensorSide", "TermInputs", "APPEARANCE_TERMS",
]

__getattr__, __dir__ = lazy_exports(__name__, _EXPORTS)
