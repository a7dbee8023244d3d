"""Options shared by the commands that run the refiner (refine, batch, study), and their translation to a config."""

from __future__ import annotations

import functools
import re
from pathlib import Path

import click

from poserefine.losses import LOSS_TERMS, LossWeights
from poserefine.refine import RefineConfig
from poserefine.losses.objective import OBJECTIVES
from poserefine.refine.hypotheses import MAX_HYPOTHESES
from poserefine.refine.optim import OPTIMIZERS
from poserefine.refine.config import APPEARANCE_MODES
from poserefine.refine.schedule import StepSchedule

from .common import DEVICE


class GeomExtentType(click.ParamType):
    """``--geom-extent``: a positive multiple of the object diameter, or ``none``."""

    name = "diameters|none"

    def convert(self, value, param, ctx):
        if value is None or isinstance(value, float):
            return value
        if str(value).strip().lower() == "none":
            return None
        try:
            extent = float(value)
        except ValueError:
            self.fail(f"expected a number of diameters or 'none', got {value!r}", param, ctx)
        if not extent > 0:
            self.fail(f"must be positive or 'none', got {value!r}", param, ctx)
        return extent


GEOM_EXTENT = GeomExtentType()
GEOM_EXTENT_HELP = ("L_geom uses the observed points within this many object diameters of their median (drops M^P "
                    "pixels on a background behind the object); 'none': all of them, as in the paper.")


def _refine_option_list(prefix: str = "", exclude: tuple[str, ...] = (), help_prefix: str = "") -> list:
    """The refinement loop's options (``--<prefix><name>``, parameters ``<prefix>_<name>``), but the ``exclude``d
    names; ``help_prefix`` starts every help text."""
    specs = [
        ("iters", dict(type=click.IntRange(min=1), default=200, show_default=True,
                       help="Most optimisation steps (with --schedule converge a refinement stops once converged).")),
        ("schedule", dict(type=click.Choice(["converge", "constant"]), default="converge", show_default=True,
                          help="converge: a hypothesis's step shrinks when its mean loss stops falling, and it stops "
                               "once the step is small; constant: constant steps for exactly --iters steps.")),
        ("coarse-size", dict(type=click.IntRange(min=0), default=RefineConfig.coarse_crop_size, show_default=True,
                             help="With --schedule converge, each start first compares in the same window at this many "
                                  "pixels a side and moves to the 256 px window at its first plateau (1.1-1.9x faster "
                                  "at the same recall); 0: the 256 px window throughout.")),
        ("hypotheses", dict(type=click.IntRange(1, MAX_HYPOTHESES), default=RefineConfig.hypotheses, show_default=True,
                            help="Starts derived from the initial pose (re-centred on M^P, turned 45 deg about the "
                                 "camera axes, flipped about the object's axes), refined together, the worse half "
                                 "pruned every 16 iterations; the lowest loss wins. 1: the initial pose alone "
                                 "(1.3-1.9x faster; fails more often from starts 30-60 deg off; study always uses "
                                 "1).")),
        ("seed", dict(type=int, default=0, show_default=True, help="Seed (point subsampling).")),
        ("optimizer", dict(type=click.Choice(list(OPTIMIZERS)), default="adam", show_default=True,
                           help="adam: about half the steps of radam_lookahead (Self6D's) with the converge "
                                "schedule.")),
        ("disable", dict(multiple=True, type=click.Choice(LOSS_TERMS), help="Switch a loss term off (repeatable).")),
        ("only", dict(multiple=True, type=click.Choice(LOSS_TERMS), help="Use only these loss terms (repeatable).")),
        ("aggregate", dict(type=click.Choice(["product", "nearest"]), default="product", show_default=True,
                           help="Soft silhouette: DIB-R's product over contour edges, or the nearest edge only (keeps "
                                "RGB-only refinement from drifting away along z).")),
        ("objective", dict(type=click.Choice(list(OBJECTIVES)), default="unbiased", show_default=True,
                           help="paper: Self6D's L_self exactly; unbiased: M^P softened like the render and, with "
                                "depth, occluded rendered pixels left out (its minimum stays at the true pose on real "
                                "frames).")),
        ("appearance", dict(type=click.Choice(list(APPEARANCE_MODES)), default="auto", show_default=True,
                            help="auto: a mesh without colours or texture switches L_ab, L_ms-ssim and L_perceptual "
                                 "off; on: compare its flat render all the same.")),
        ("geom-extent", dict(type=GEOM_EXTENT, default="none", show_default=True, help=GEOM_EXTENT_HELP)),
        ("alexnet-weights", dict(type=click.Path(path_type=Path),
                                 help="ImageNet AlexNet state dict for the perceptual term.")),
        ("perceptual-size", dict(type=click.IntRange(min=0), default=RefineConfig.perceptual_size, show_default=True,
                                 help="L_perceptual compares both images averaged down to this many pixels a side, "
                                      "in the full-size window only (AlexNet costs a tenth of its time at 256 px); "
                                      "0: at the window's resolution.")),
        ("device", dict(type=DEVICE, default="cpu", show_default=True, help="Torch device (cpu, cuda).")),
    ]
    names = "|".join(name for name, _ in specs)
    # the help texts name the options by their flags: the prefixed ones where prefixed
    texts = {name: help_prefix + re.sub(rf"--({names})\b", rf"--{prefix}\1", kw["help"]) for name, kw in specs}
    return [click.option(f"--{prefix}{name}", **{**kw, "help": texts[name]}) for name, kw in specs if name not in exclude]


def _apply(options: list, fn):
    for option in reversed(options):
        fn = option(fn)
    return fn


def refine_options(fn):
    """The refinement loop's options: iterations, seed, optimiser, loss terms, silhouette, geometric extent, weights,
    device."""
    return _apply(_refine_option_list(), fn)


def prefixed_refine_options(prefix: str, exclude: tuple[str, ...], help_prefix: str):
    """A decorator adding the refinement loop's options as ``--<prefix><name>`` (e.g. ``--refine-iters`` for a command
    whose own ``--iters`` means something else), but the ``exclude``d ones; read them back with
    :func:`prefixed_values`."""
    return functools.partial(_apply, _refine_option_list(prefix, exclude, help_prefix))


def prefixed_values(prefix: str, params: dict) -> dict:
    """The values of the :func:`prefixed_refine_options` among a command's ``params``, by their unprefixed names."""
    key = prefix.replace("-", "_")
    return {k[len(key):]: v for k, v in params.items() if k.startswith(key)}


def weights_from_options(disable: tuple[str, ...], only: tuple[str, ...]) -> LossWeights:
    w = LossWeights()
    if only:
        w = w.only(*only)
    return w.without(*disable) if disable else w


def config_from_options(iters: int, seed: int, optimizer: str, disable, only, aggregate: str, device: str,
                        geom_extent: float | None = None, objective: str = "unbiased", appearance: str = "auto",
                        schedule: str = "converge", coarse_size: int = RefineConfig.coarse_crop_size,
                        hypotheses: int = RefineConfig.hypotheses,
                        perceptual_size: int | None = RefineConfig.perceptual_size) -> RefineConfig:
    return RefineConfig(iters=iters, seed=seed, optimizer=optimizer, weights=weights_from_options(disable, only),
                        device=device, aggregate=aggregate, geom_extent=geom_extent, objective=objective,
                        appearance=appearance, schedule=StepSchedule() if schedule == "converge" else None,
                        coarse_crop_size=coarse_size or None, hypotheses=hypotheses,
                        perceptual_size=perceptual_size or None)
