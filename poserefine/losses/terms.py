"""The terms of L_self, each registered once: name, default weight, what it needs, its sensor side, its function.

:data:`TERMS` lists them in the paper's order (Self6D, supplement Table 6): L_mask, L_ab (alpha = 0.2), L_ms-ssim
(beta = 1.0), L_perceptual (gamma = 0.15), L_geom (eta = 100). Everything that enumerates the terms derives from it:
the fields of :class:`~poserefine.losses.LossWeights` and :data:`~poserefine.losses.LOSS_TERMS` (so the CLI's
``--only`` / ``--disable`` choices, the iteration-log and curve columns), which terms
:meth:`~poserefine.losses.SelfLoss.active_terms` counts, what :meth:`~poserefine.losses.SelfLoss.prepare` caches per
window and what :meth:`~poserefine.losses.SelfLoss.forward` computes and sums, in this order. Adding a term is one
more :class:`LossTerm` here (its function may live in its own module, as the five below do).

A term's ``prepare`` sees the window's fixed sensor side (:class:`SensorSide`) once; its ``compute`` sees each
comparison (:class:`TermInputs`: the images with occluded rendered pixels already blacked out, its prepared entry)
and returns the unweighted ``(B,)`` loss. The functions import the modules they call when first called, so the
registry, and the settings built on it (:mod:`.weights`), load without torch.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Callable

from .input_sizes import levels_that_fit

if TYPE_CHECKING:  # self_loss builds on this module; the terms' functions load torch when first called
    from torch import Tensor

    from .self_loss import LossInputs, SelfLoss

__all__ = ["LossTerm", "SensorSide", "TermInputs", "TERMS", "APPEARANCE_TERMS", "select_rows"]


@dataclass(frozen=True)
class SensorSide:
    """What a term's ``prepare`` sees: one window's sensor side (fixed while the poses change) and its settings.

    Attributes:
        loss: the :class:`~poserefine.losses.SelfLoss` preparing it (its options, its networks).
        rgb: ``(B, 3, H, W)`` I^S in [0, 1]; target_mask: ``(B, H, W)`` M^P; depth: ``(B, H, W)`` metres or None.
        K: ``(3, 3)`` or ``(B, 3, 3)``.
        seed: the point subsample seed.
        silhouette_sigma: the render blur of this window, squared window pixels.
        geom_max_points, geom_max_extent: L_geom's cap on each cloud and the observed points' extent (metres, None:
            all) in this window.
    """

    loss: SelfLoss
    rgb: Tensor
    target_mask: Tensor
    depth: Tensor | None
    K: Tensor
    seed: int
    silhouette_sigma: float
    geom_max_points: int
    geom_max_extent: float | None


@dataclass(frozen=True)
class TermInputs:
    """What a term's ``compute`` sees at one comparison.

    Attributes:
        loss: the :class:`~poserefine.losses.SelfLoss` computing it.
        x: the images, rendered pixels the sensor shows occluded blacked out and dropped from the hard mask.
        prepared: this term's entry of the window's cache (its ``prepare`` of the sensor side; None without one).
        occluded: ``(B, H, W)`` bool those occluded pixels, or None (no occlusion test).
        seed: the rendered-point subsample seed.
        geom_max_points: the window's cap on L_geom's clouds.
    """

    loss: SelfLoss
    x: LossInputs
    prepared: Any
    occluded: Tensor | None
    seed: int
    geom_max_points: int

    @property
    def rendered_mask(self) -> Tensor | None:
        """The render's hard mask as bool (None without one): where the render may be non-black."""
        return None if self.x.rendered_hard_mask is None else self.x.rendered_hard_mask.bool()


def select_rows(value: Tensor, rows: list[int]) -> Tensor:
    """The images ``rows`` of a ``(B, ...)`` tensor: the default ``select`` of a term's prepared entry."""
    import torch

    return value[torch.as_tensor(rows, dtype=torch.long).to(value.device)]


def _always(loss: SelfLoss) -> bool:
    return True


@dataclass(frozen=True)
class LossTerm:
    """One term of L_self.

    Attributes:
        name: the weight's field in :class:`~poserefine.losses.LossWeights`, the key of the term in every output.
        weight: its default weight (the paper's balance factor); 0 switches it off.
        compute: :class:`TermInputs` -> unweighted ``(B,)`` loss, differentiable in the rendered images.
        prepare: :class:`SensorSide` -> the term's part of the window's cache (computed once per window), or None
            when the term has nothing to prepare.
        select: (prepared entry, rows) -> the entry of those images of the batch (default: :func:`select_rows`).
        needs_depth: the term is off without sensor and rendered depth.
        appearance: the term compares the render's colours (off for a mesh with neither vertex colours nor texture,
            unless the refiner's ``appearance`` is ``"on"``).
        available: the term can be computed by this loss (the perceptual term: its AlexNet weights were found).
        in_v1: the term was there when fingerprints began (version 1). A term added since is left out of a run's
            fingerprint while its weight is 0, which is how runs from before it compared, so they still resume.
    """

    name: str
    weight: float
    compute: Callable[[TermInputs], Tensor]
    prepare: Callable[[SensorSide], Any] | None = None
    select: Callable[[Any, list[int]], Any] = select_rows
    needs_depth: bool = False
    appearance: bool = False
    available: Callable[[SelfLoss], bool] = _always
    in_v1: bool = True


# ---- L_mask ----------------------------------------------------------------------------------------------------------
def _prepare_mask(s: SensorSide) -> Tensor | None:
    from .mask import soft_target_mask

    loss = s.loss
    return soft_target_mask(s.target_mask, s.silhouette_sigma, loss.silhouette_band) if loss.soft_mask_target else None


def _mask(c: TermInputs) -> Tensor:
    from .mask import mask_loss

    return mask_loss(c.x.rendered_soft_mask, c.x.target_mask, soft_target=c.prepared, ignore=c.occluded)


# ---- L_ab ------------------------------------------------------------------------------------------------------------
def _prepare_ab(s: SensorSide) -> Tensor:
    from .color import rgb_to_ab

    return rgb_to_ab(s.rgb)


def _ab(c: TermInputs) -> Tensor:
    from .color import ab_loss

    return ab_loss(c.x.sensor_rgb, c.x.rendered_rgb, c.x.target_mask, c.prepared, c.rendered_mask)


# ---- L_ms-ssim -------------------------------------------------------------------------------------------------------
def _prepare_ms_ssim(s: SensorSide):
    from .msssim import reference_pyramid

    masked = s.rgb * s.target_mask.to(s.rgb.dtype)[:, None]
    return reference_pyramid(masked, levels_that_fit(min(masked.shape[-2:])))


def _ms_ssim(c: TermInputs) -> Tensor:
    from .msssim import ms_ssim_loss

    return ms_ssim_loss(c.x.sensor_rgb, c.x.rendered_rgb, c.x.target_mask, c.prepared, len(c.prepared.images),
                        c.rendered_mask)


def _select_pyramid(pyramid, rows: list[int]):
    import torch

    return pyramid.select(torch.as_tensor(rows, dtype=torch.long).to(pyramid.images[0].device))


# ---- L_perceptual ----------------------------------------------------------------------------------------------------
def _perceptual_available(loss: SelfLoss) -> bool:
    return loss.perceptual is not None and loss.perceptual.available


def _prepare_perceptual(s: SensorSide) -> list[Tensor]:
    from .perceptual import sensor_features

    return sensor_features(s.loss.perceptual.net, s.rgb, s.target_mask, s.loss.perceptual_size)


def _perceptual(c: TermInputs) -> Tensor:
    return c.loss.perceptual(c.x.sensor_rgb, c.x.rendered_rgb, c.x.target_mask, c.prepared, c.loss.perceptual_size)


def _select_layers(features: list[Tensor], rows: list[int]) -> list[Tensor]:
    return [select_rows(f, rows) for f in features]


# ---- L_geom ----------------------------------------------------------------------------------------------------------
def _prepare_geom(s: SensorSide):
    from .geometric import sensor_clouds

    return sensor_clouds(s.depth, s.target_mask, s.K, s.geom_max_points, s.seed, s.geom_max_extent)


def _geom(c: TermInputs) -> Tensor:
    from .geometric import geom_loss

    if c.prepared is None:  # geom_loss would cut its own clouds, without the cache's extent
        raise ValueError("the cache was prepared without sensor depth: the geometric term needs its clouds")
    x = c.x
    return geom_loss(x.sensor_depth, x.target_mask, x.rendered_depth, x.rendered_hard_mask, x.K, c.geom_max_points,
                     c.loss.geom_max_distance, c.seed, c.prepared)


def _select_images(clouds: list, rows: list[int]) -> list:
    return [clouds[k] for k in rows]


TERMS: tuple[LossTerm, ...] = (
    LossTerm("mask", 1.0, _mask, _prepare_mask),
    LossTerm("ab", 0.2, _ab, _prepare_ab, appearance=True),
    LossTerm("ms_ssim", 1.0, _ms_ssim, _prepare_ms_ssim, _select_pyramid, appearance=True),
    LossTerm("perceptual", 0.15, _perceptual, _prepare_perceptual, _select_layers, appearance=True,
             available=_perceptual_available),
    LossTerm("geom", 100.0, _geom, _prepare_geom, _select_images, needs_depth=True),
)
"""The terms of L_self in the paper's order: the order they are computed, logged and summed in."""

APPEARANCE_TERMS: tuple[str, ...] = tuple(t.name for t in TERMS if t.appearance)
"""The terms that compare the render's colours (ab, ms_ssim, perceptual)."""
