"""L_self = L_mask + alpha L_ab + beta L_ms-ssim + gamma L_perceptual + eta L_geom (Self6D, supplement Table 6).

The colour terms compare the sensor crop, masked by M^P, with the rendered crop; the mask term compares the rendered
soft silhouette with M^P; the geometric term compares back-projected sensor depth inside M^P with back-projected
rendered depth inside the rendered mask. Every term can be switched off; the geometric one is off without depth and
the perceptual one without AlexNet weights.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, fields, replace

import torch
from torch import Tensor, nn

from .color import ab_loss, rgb_to_ab
from .geometric import SensorCloud, geom_loss, sensor_clouds
from .mask import mask_loss, soft_target_mask
from .occlusion import occluded_pixels
from .msssim import ReferencePyramid, levels_that_fit, ms_ssim_loss, reference_pyramid
from ..render.silhouette import DEFAULT_BAND, DIBR_SIGMA_PX2
from .perceptual import MIN_INPUT_SIZE, PerceptualLoss, sensor_features

__all__ = ["LOSS_TERMS", "LossInputs", "LossWeights", "SelfLoss", "SensorCache"]

LOSS_TERMS = ("mask", "ab", "ms_ssim", "perceptual", "geom")


@dataclass
class LossWeights:
    """Balance factors (the paper's alpha = 0.2, beta = 1.0, gamma = 0.15, eta = 100); 0 switches a term off."""

    mask: float = 1.0
    ab: float = 0.2
    ms_ssim: float = 1.0
    perceptual: float = 0.15
    geom: float = 100.0

    def without(self, *terms: str) -> "LossWeights":
        """A copy with the named terms switched off."""
        unknown = set(terms) - set(LOSS_TERMS)
        if unknown:
            raise ValueError(f"unknown loss terms {sorted(unknown)}; terms are {LOSS_TERMS}")
        return LossWeights(**{f.name: 0.0 if f.name in terms else getattr(self, f.name) for f in fields(self)})

    def only(self, *terms: str) -> "LossWeights":
        """A copy with every term but the named ones switched off."""
        return self.without(*[t for t in LOSS_TERMS if t not in terms])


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
    """Sensor-side quantities that stay fixed while a pose is optimised: computed once by :meth:`SelfLoss.prepare`."""

    ab: Tensor | None = None
    pyramid: ReferencePyramid | None = None
    clouds: list[SensorCloud] | None = None
    features: list[Tensor] | None = None
    soft_target: Tensor | None = None
    occlusion_tolerance: float | None = None
    geom_max_points: int | None = None

    def select(self, rows: list[int]) -> "SensorCache":
        """The cache of the images ``rows`` of the batch (each image's entries are its own)."""
        idx = torch.as_tensor(rows, dtype=torch.long)

        def pick(x: Tensor | None) -> Tensor | None:
            return None if x is None else x[idx.to(x.device)]

        return SensorCache(
            ab=pick(self.ab),
            pyramid=None if self.pyramid is None else self.pyramid.select(idx.to(self.pyramid.images[0].device)),
            clouds=None if self.clouds is None else [self.clouds[k] for k in rows],
            features=None if self.features is None else [pick(f) for f in self.features],
            soft_target=pick(self.soft_target),
            occlusion_tolerance=self.occlusion_tolerance,
            geom_max_points=self.geom_max_points,
        )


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
    """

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
        if self.weights.perceptual > 0 and self.perceptual is None:
            self.perceptual = PerceptualLoss()
        self.geom_max_points = geom_max_points
        self.geom_max_distance = geom_max_distance
        self.geom_max_extent = geom_max_extent
        self.soft_mask_target = soft_mask_target
        self.silhouette_sigma = silhouette_sigma
        self.silhouette_band = silhouette_band
        self.occlusion_tolerance = occlusion_tolerance
        self.perceptual_size = perceptual_size

    def active_terms(self, has_depth: bool) -> tuple[str, ...]:
        """The terms that contribute, given whether sensor depth is available."""
        out = []
        for term in LOSS_TERMS:
            if getattr(self.weights, term) <= 0:
                continue
            if term == "geom" and not has_depth:
                continue
            if term == "perceptual" and (self.perceptual is None or not self.perceptual.available):
                continue
            out.append(term)
        return tuple(out)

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
        active = self.active_terms(sensor_depth is not None)
        masked = sensor_rgb * target_mask.to(sensor_rgb.dtype)[:, None]
        return SensorCache(
            ab=rgb_to_ab(sensor_rgb) if "ab" in active else None,
            pyramid=(reference_pyramid(masked, levels_that_fit(min(masked.shape[-2:])))
                     if "ms_ssim" in active else None),
            clouds=sensor_clouds(sensor_depth, target_mask, K, cap, seed, extent) if "geom" in active else None,
            features=(sensor_features(self.perceptual.net, sensor_rgb, target_mask, self.perceptual_size)
                      if "perceptual" in active else None),
            soft_target=soft_target_mask(target_mask, sigma, self.silhouette_band)
            if "mask" in active and self.soft_mask_target else None,
            occlusion_tolerance=tolerance if sensor_depth is not None else None,
            geom_max_points=cap,
        )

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
        terms: dict[str, Tensor] = {}
        for term in self.active_terms(has_depth):
            start = time.perf_counter()
            if term == "mask":
                terms[term] = mask_loss(x.rendered_soft_mask, x.target_mask, soft_target=cache.soft_target, ignore=occluded)
            elif term == "ab":
                terms[term] = ab_loss(x.sensor_rgb, x.rendered_rgb, x.target_mask, cache.ab,
                                      None if x.rendered_hard_mask is None else x.rendered_hard_mask.bool())
            elif term == "ms_ssim":
                terms[term] = ms_ssim_loss(x.sensor_rgb, x.rendered_rgb, x.target_mask, cache.pyramid,
                                           len(cache.pyramid.images),
                                           None if x.rendered_hard_mask is None else x.rendered_hard_mask.bool())
            elif term == "perceptual":
                terms[term] = self.perceptual(x.sensor_rgb, x.rendered_rgb, x.target_mask, cache.features,
                                              self.perceptual_size)
            elif term == "geom":
                if cache.clouds is None:  # geom_loss would cut its own clouds, without the cache's extent
                    raise ValueError("the cache was prepared without sensor depth: the geometric term needs its clouds")
                terms[term] = geom_loss(
                    x.sensor_depth, x.target_mask, x.rendered_depth, x.rendered_hard_mask, x.K,
                    cache.geom_max_points or self.geom_max_points, self.geom_max_distance, seed, cache.clouds,
                )
            if timings is not None:
                timings[f"loss_{term}"] = timings.get(f"loss_{term}", 0.0) + time.perf_counter() - start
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
