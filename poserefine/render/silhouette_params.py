"""The soft silhouette's parameters and their defaults: how background pixels aggregate the contour edges, the blur
sigma and the band it reaches (:mod:`.silhouette` uses them; the settings classes and the CLI read them without
loading torch)."""

from __future__ import annotations

from typing import Literal

__all__ = ["Aggregate", "AGGREGATES", "DIBR_SIGMA_PX2", "DEFAULT_BAND"]

Aggregate = Literal["product", "nearest"]
AGGREGATES: tuple[str, ...] = Aggregate.__args__  # the names, for checks and choices

# Official DIB-R: exp(-sigmainv * d_ndc^2) with sigmainv = 7000 and NDC spanning 640 px as [-1, 1] (320 px per unit),
# so sigma = 320^2 / 7000 px^2: 1 px away -> 0.934, 5 px -> 0.181.
DIBR_SIGMA_PX2 = 320.0**2 / 7000.0
# reach of the soft silhouette in units of sqrt(sigma) px: p_k fades to 0 there (module doc)
DEFAULT_BAND = 3.0
