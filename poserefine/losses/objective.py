"""The objectives: how L_self compares a render with the frame, and the one function that builds its loss.

Self6D's L_self (``"paper"``) compares DIB-R's one-sided soft silhouette with a hard M^P and counts every rendered
pixel outside M^P as a negative. On real frames its minimum is not at the true pose: a slightly smaller or farther
silhouette pays, and occluded object pixels pay more (docs/results.md). ``"unbiased"`` changes exactly three
things: the silhouette keeps its nearest contour edge only (``aggregate="nearest"``), M^P is passed through that
same fall-off (:func:`poserefine.losses.mask.soft_target_mask`), and with depth, rendered pixels that the sensor
shows covered by something in front (by more than :data:`OCCLUSION_TOLERANCE`) leave every term
(:mod:`poserefine.losses.occlusion`).

The refiner and stage-2 fine-tuning both build their loss with :func:`make_self_loss`, so an objective means the same
thing everywhere. The loss keeps its objective (``SelfLoss.objective``), and a comparison window prepared with it
takes the render's silhouette aggregation and the object's occlusion tolerance from it
(:class:`poserefine.refine.window.ComparisonWindow`), so a caller applies the objective once: by building the loss.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

from ..errors import InputError
from ..render.silhouette_params import DIBR_SIGMA_PX2
from .weights import LossWeights

if TYPE_CHECKING:  # the objectives are settings, read without torch; the loss they build loads it
    from .perceptual import PerceptualLoss
    from .self_loss import SelfLoss

__all__ = ["Objective", "OBJECTIVES", "OCCLUSION_TOLERANCE", "resolve_objective", "make_self_loss"]

OCCLUSION_TOLERANCE = 0.005
"""Metres by which the sensor must see a surface in front of the render for a rendered pixel outside M^P to count as
hidden: a few times Kinect-type depth noise at 0.5-1.5 m, whatever the object's size. The rule before (a tenth of the
diameter, at least 1 cm: 11 mm for the sample's box, 27 mm for a cracker box) took an occluder standing closer than
that in front of the object for background: its hidden pixels counted as L_mask negatives, and the refined pose
moved its silhouette off the occluder, 1-2 mm / 1 deg from where ICP ends (issue 31, docs/results.md)."""


@dataclass(frozen=True)
class Objective:
    """How L_self compares the render with the frame.

    Attributes:
        name: how outputs name it.
        soft_mask_target: L_mask compares the soft silhouette with M^P softened by the same fall-off (else hard M^P).
        occlusion_aware: with depth, rendered pixels the sensor shows occluded are left out of every term.
        nearest_silhouette: the renderer's soft silhouette keeps the nearest contour edge only (the fall-off the soft
            target assumes) instead of the aggregation the caller asks for.
        occlusion_margin: metres of the occlusion test (:data:`OCCLUSION_TOLERANCE`); None: a tenth of the object's
            diameter, at least 1 cm (the rule before issue 31).
    """

    name: str
    soft_mask_target: bool
    occlusion_aware: bool
    nearest_silhouette: bool
    occlusion_margin: float | None = OCCLUSION_TOLERANCE

    def silhouette_aggregate(self, requested: str) -> str:
        """The renderer's soft-silhouette aggregation under this objective, given the one asked for."""
        return "nearest" if self.nearest_silhouette else requested

    def occlusion_tolerance(self, diameter: float) -> float | None:
        """Metres in front of the render that make a sensor pixel an occluder (None: not occlusion-aware)."""
        from .occlusion import occlusion_tolerance

        return occlusion_tolerance(diameter, self.occlusion_margin) if self.occlusion_aware else None


OBJECTIVES: dict[str, Objective] = {
    "paper": Objective("paper", soft_mask_target=False, occlusion_aware=False, nearest_silhouette=False),
    "unbiased": Objective("unbiased", soft_mask_target=True, occlusion_aware=True, nearest_silhouette=True),
}


def resolve_objective(objective: str | Objective, what: str = "objective") -> Objective:
    """The :class:`Objective` of a name of :data:`OBJECTIVES` (an :class:`Objective` is returned as it is).

    Raises:
        InputError: an unknown name, naming ``what``.
    """
    if isinstance(objective, Objective):
        return objective
    if objective not in OBJECTIVES:
        raise InputError(what, f"expected one of {', '.join(OBJECTIVES)}, got {objective!r}")
    return OBJECTIVES[objective]


def make_self_loss(
    objective: str | Objective,
    weights: LossWeights,
    perceptual: PerceptualLoss | None = None,
    geom_max_points: int = 2000,
    geom_max_distance: float | None = None,
    silhouette_sigma: float | None = None,
    perceptual_size: int | None = None,
) -> SelfLoss:
    """The L_self module of ``objective`` (see :class:`poserefine.losses.SelfLoss` for the other arguments;
    ``silhouette_sigma`` None: the renderer's DIB-R default); it keeps the :class:`Objective` as
    ``loss.objective``."""
    from .self_loss import SelfLoss

    obj = resolve_objective(objective)
    loss = SelfLoss(weights, perceptual, geom_max_points, geom_max_distance, soft_mask_target=obj.soft_mask_target,
                    silhouette_sigma=DIBR_SIGMA_PX2 if silhouette_sigma is None else silhouette_sigma,
                    perceptual_size=perceptual_size)
    loss.objective = obj  # the windows it prepares take the render's aggregation and the occlusion tolerance from it
    return loss
