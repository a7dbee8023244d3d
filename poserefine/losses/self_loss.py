"""L_self = L_mask + alpha L_ab + beta L_ms-ssim + gamma L_perceptual + eta L_geom (Self6D, supplement Table 6).

The colour terms compare the sensor crop, masked by M^P, with the rendered crop; the mask term compares the rendered
soft silhouette with M^P; the geometric term compares back-projected sensor depth inside M^P with back-projected
rendered depth inside the rendered mask. Every term can be switched off; the geometric one is off without depth and
the perceptual one without AlexNet weights.

The terms are those registered in :data:`.terms.TERMS` (name, default weight, needs, sensor-side preparation,
function): :class:`LossWeights` has a field per term, :meth:`SelfLoss.prepare` caches each active term's sensor side
and :meth:`SelfLoss.forward` computes them in the registry's order and sums them weighted in that order.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field, replace
from typing import TYPE_CHECKING, Any

import torch
from torch import Tensor, nn

from .occlusion import occluded_pixels
from ..render.silhouette import DEFAULT_BAND, DIBR_SIGMA_PX2
from .input_sizes import MIN_INPUT_SIZE
from .perceptual import PerceptualLoss
from .terms import TERMS, LossTerm, SensorSide, TermInputs
from .weights import LOSS_TERMS, LossWeights, weights_class

if TYPE_CHECKING:  # objective builds on this module
    from .objective import Objective

__all__ = ["LOSS_TERMS", "LossInputs", "LossWeights", "SelfLoss", "SensorCache", "weights_class"]



@dataclass
class LossInputs:
    """What the loss compares, all for the same window (full image or crop) and batch ``B``.

    sensor_rgb ``(B, 3, H, W)`` [0, 1]; target_mask ``(B, H, W)`` M^P; sensor_depth ``(B, H, W)`` metres or None;
    rendered rgb / depth / soft and hard masks from the renderer; K ``(3, 3)`` or ``(B, 3, 3)`` of this window.
    """

    sensor_rgb: Tensor
    target_mask: Tensor
    rendered_rgb: Tensor
    rendered_soft_mask: Tensor
    rendered_hard_mask: Tensor
    K: Tensor
    sensor_depth: Tensor | None = None
    rendered_depth: Tensor | None = None


@dataclass
class SensorCache:
    """Sensor-side quantities that stay fixed while a pose is optimised: computed once by :meth:`SelfLoss.prepare`.

    Attributes:
        prepared: each active term's ``prepare`` of the sensor side, by name (None: the term prepares nothing here).
        terms: the terms it was prepared for (their ``select``).
        occlusion_tolerance: metres of the occlusion test in this window (None: none, or no depth).
        geom_max_points: L_geom's cap on each cloud in this window.
    """

    prepared: dict[str, Any] = field(default_factory=dict)
    terms: tuple[LossTerm, ...] = TERMS
    occlusion_tolerance: float | None = None
    geom_max_points: int | None = None

    def __getitem__(self, term: str) -> Any:
        """The prepared entry of ``term`` (None when it has none: switched off, or nothing to prepare)."""
        return self.prepared.get(term)

    # the five entries under their names from before the registry (a new term's is read as cache["name"])
    ab = property(lambda self: self["ab"], doc="Lab a, b of the sensor crop (L_ab).")
    pyramid = property(lambda self: self["ms_ssim"], doc="MS-SSIM's pyramid of I^S * M^P (L_ms-ssim).")
    clouds = property(lambda self: self["geom"], doc="Each image's sensor cloud (L_geom).")
    features = property(lambda self: self["perceptual"], doc="AlexNet features of I^S * M^P (L_perceptual).")
    soft_target = property(lambda self: self["mask"], doc="The soft target of L_mask (None: hard M^P).")

    def select(self, rows: list[int]) -> "SensorCache":
        """The cache of the images ``rows`` of the batch (each image's entries are its own)."""
        select = {t.name: t.select for t in self.terms}
        return SensorCache({k: None if v is None else select[k](v, rows) for k, v in self.prepared.items()},
                           self.terms, self.occlusion_tolerance, self.geom_max_points)


class SelfLoss(nn.Module):
    """The self-supervised loss; returns the weighted total ``(B,)`` and each unweighted term ``(B,)``.

    Args:
        weights: balance factors; 0 disables a term (it is then not computed at all).
        perceptual: a :class:`PerceptualLoss` (pass one to share the network); built on demand when the weight
            is non-zero. When its weights are missing the term is reported as disabled.
        geom_max_points, geom_max_distance: see :func:`geom_loss`.
        geom_max_extent: ``max_extent`` of :func:`geom_loss` in metres (None: every M^P point counts); ``prepare``
            (or ``forward`` without a cache) can override it per call (per object).
        soft_mask_target: compare the soft silhouette with M^P passed through the same soft operator
            (:func:`soft_target_mask` with ``silhouette_sigma``, ``silhouette_band``: the renderer's settings) instead
            of the hard M^P (the paper).
        occlusion_tolerance: metres; when given (and depth is), rendered pixels outside M^P that the sensor sees in
            front of the render by more than this (:func:`occluded_pixels`) leave L_mask's negatives, are blacked out
            of the render the colour terms see, and leave L_geom's rendered cloud. None: the paper. ``prepare`` can
            override it per call (per object).
        perceptual_size: L_perceptual compares both images area-averaged to at most this many pixels a side
            (:func:`~.perceptual.perceptual_input`); None: at the window's resolution.

    Attributes:
        objective: the :class:`~.objective.Objective` :func:`~.objective.make_self_loss` built this loss for (its
            soft target is then the objective's); None for a loss built directly (its options are its objective).
            A comparison window takes the render's silhouette aggregation and, per object, the occlusion tolerance
            from it (:meth:`silhouette_aggregate`, :meth:`occlusion_tolerance_for`).
    """

    objective: Objective | None = None

    def __init__(
        self,
        weights: LossWeights | None = None,
        perceptual: PerceptualLoss | None = None,
        geom_max_points: int = 2000,
        geom_max_distance: float | None = None,
        geom_max_extent: float | None = None,
        soft_mask_target: bool = False,
        silhouette_sigma: float = DIBR_SIGMA_PX2,
        silhouette_band: float = DEFAULT_BAND,
        occlusion_tolerance: float | None = None,
        perceptual_size: int | None = None,
    ):
        super().__init__()
        if perceptual_size is not None and perceptual_size < MIN_INPUT_SIZE:
            raise ValueError(f"perceptual_size must be at least {MIN_INPUT_SIZE} px (AlexNet's five layers), got "
                             f"{perceptual_size}")
        self.weights = weights or LossWeights()
        self.perceptual = perceptual
        if getattr(self.weights, "perceptual", 0.0) > 0 and self.perceptual is None:
            self.perceptual = PerceptualLoss()
        self.geom_max_points = geom_max_points
        self.geom_max_distance = geom_max_distance
        self.geom_max_extent = geom_max_extent
        self.soft_mask_target = soft_mask_target
        self.silhouette_sigma = silhouette_sigma
        self.silhouette_band = silhouette_band
        self.occlusion_tolerance = occlusion_tolerance
        self.perceptual_size = perceptual_size

    def silhouette_aggregate(self, requested: str) -> str:
        """The renderer's soft-silhouette aggregation to compare with this loss, given the one asked for."""
        return requested if self.objective is None else self.objective.silhouette_aggregate(requested)

    def occlusion_tolerance_for(self, diameter: float) -> float | None:
        """The occlusion tolerance (metres) for an object of ``diameter`` metres: the objective's (None: not
        occlusion-aware), or without an objective the module's own."""
        return self.occlusion_tolerance if self.objective is None else self.objective.occlusion_tolerance(diameter)

    @property
    def terms(self) -> tuple[LossTerm, ...]:
        """The registered terms this loss weighs (those of its weights' class: :data:`.terms.TERMS`)."""
        return self.weights.terms

    def _active(self, has_depth: bool) -> tuple[LossTerm, ...]:
        return tuple(t for t in self.terms if getattr(self.weights, t.name) > 0 and (has_depth or not t.needs_depth)
                     and t.available(self))

    def active_terms(self, has_depth: bool) -> tuple[str, ...]:
        """The terms that contribute, given whether sensor depth is available."""
        return tuple(t.name for t in self._active(has_depth))

    @torch.no_grad()
    def prepare(self, sensor_rgb: Tensor, target_mask: Tensor, sensor_depth: Tensor | None, K: Tensor, seed: int = 0,
                geom_max_extent: float | None = None, occlusion_tolerance: float | None = None,
                silhouette_sigma: float | None = None, geom_max_points: int | None = None) -> SensorCache:
        """Precompute the sensor side (Lab a/b, MS-SSIM pyramid, point clouds with KD-trees, AlexNet features, the
        soft target mask).

        ``geom_max_extent``, ``occlusion_tolerance``: for this window instead of the module's (e.g. multiples of this
        object's diameter). ``silhouette_sigma``: the render blur of this window (squared window pixels) for the soft
        target, when it is not the module's (a coarse window). ``geom_max_points``: the cap on both L_geom clouds in
        this window instead of the module's (a coarse window, with fewer pixels, samples its surfaces as densely with
        fewer points). The MS-SSIM pyramid has as many of the five levels as the window holds
        (:func:`~.msssim.levels_that_fit`: all five from 161 px).
        """
        sigma = self.silhouette_sigma if silhouette_sigma is None else silhouette_sigma
        cap = self.geom_max_points if geom_max_points is None else geom_max_points
        extent = self.geom_max_extent if geom_max_extent is None else geom_max_extent
        tolerance = self.occlusion_tolerance if occlusion_tolerance is None else occlusion_tolerance
        side = SensorSide(self, sensor_rgb, target_mask, sensor_depth, K, seed, sigma, cap, extent)
        prepared = {t.name: t.prepare(side) for t in self._active(sensor_depth is not None) if t.prepare is not None}
        return SensorCache(prepared, self.terms, tolerance if sensor_depth is not None else None, cap)

    def forward(
        self,
        x: LossInputs,
        seed: int = 0,
        timings: dict[str, float] | None = None,
        cache: SensorCache | None = None,
        geom_max_extent: float | None = None,
        occlusion_tolerance: float | None = None,
    ) -> tuple[Tensor, dict[str, Tensor]]:
        """Weighted total and unweighted terms.

        Args:
            x: the images to compare.
            seed: seed of the point subsampling of the geometric term.
            timings: if given, accumulates forward seconds per term.
            cache: :meth:`prepare` of the same sensor inputs, seed and extent (less work per call). Without one it is
                prepared here, so ``loss(x, s)`` equals ``loss(x, s, cache=loss.prepare(..., s))`` exactly; either
                way no gradient flows into the sensor images.
            geom_max_extent, occlusion_tolerance: as in :meth:`prepare`, only without a cache (a cache holds them).
        """
        if cache is None:
            cache = self.prepare(x.sensor_rgb, x.target_mask, x.sensor_depth, x.K, seed, geom_max_extent,
                                 occlusion_tolerance)
        elif geom_max_extent is not None or occlusion_tolerance is not None:
            raise ValueError("geom_max_extent and occlusion_tolerance are fixed by the cache: pass them to prepare")
        has_depth = x.sensor_depth is not None and x.rendered_depth is not None
        x, occluded = self._without_occluded(x, cache.occlusion_tolerance)
        cap = cache.geom_max_points or self.geom_max_points
        terms: dict[str, Tensor] = {}
        for term in self._active(has_depth):
            start = time.perf_counter()
            terms[term.name] = term.compute(TermInputs(self, x, cache[term.name], occluded, seed, cap))
            if timings is not None:
                key = f"loss_{term.name}"
                timings[key] = timings.get(key, 0.0) + time.perf_counter() - start
        if not terms:
            raise ValueError("every loss term is switched off")
        total = sum(getattr(self.weights, k) * v for k, v in terms.items())
        return total, terms

    @staticmethod
    def _without_occluded(x: LossInputs, tolerance: float | None) -> tuple[LossInputs, Tensor | None]:
        """The inputs with occluded rendered pixels blacked out of the render and dropped from its hard mask (so
        from L_geom's rendered cloud), and those pixels; unchanged without a tolerance or depth."""
        if tolerance is None or x.sensor_depth is None or x.rendered_depth is None:
            return x, None
        occluded = occluded_pixels(x.sensor_depth, x.target_mask, x.rendered_depth, x.rendered_hard_mask, tolerance)
        visible = (~occluded).to(x.rendered_rgb.dtype)
        return replace(x, rendered_rgb=x.rendered_rgb * visible[:, None],
                       rendered_hard_mask=x.rendered_hard_mask.bool() & ~occluded), occluded
