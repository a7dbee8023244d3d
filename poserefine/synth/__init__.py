"""Synthetic training images in BOP train format (:mod:`.generate`): what to render, the models, the run.

Poses are model-to-camera in the OpenCV camera (x right, y down, z forward); metres inside, millimetres in files.
The training datasets that read the output are in :mod:`poserefine.data`.
"""

from .generate import (
    DEPTH_NOISE_PRESETS,
    LIGHTING_PRESETS,
    DepthNoiseConfig,
    LightingConfig,
    SynthConfig,
    SynthModel,
    generate,
    models_from_paths,
    parse_preset,
    write_models,
)

__all__ = [
    "SynthConfig", "LightingConfig", "DepthNoiseConfig", "LIGHTING_PRESETS", "DEPTH_NOISE_PRESETS", "SynthModel",
    "models_from_paths", "write_models", "generate", "parse_preset",
]
