"""How far to trust a refined pose: agreement of its render with M^P and with the depth, and a flag for failures.

A refinement always returns the pose of its lowest loss, also when that is a wrong local minimum. Three numbers at
the returned pose, in its full-size comparison window, tell most failures apart (docs/results.md measures the flag's
precision and recall against ADD(-S) >= 0.1 d):

* ``iou``: intersection over union of the rendered silhouette (without the pixels the sensor shows occluded) and M^P;
* ``explained``: the fraction of M^P the render covers;
* ``geom_mm``: the L_geom chamfer distance between the observed and the rendered surface, millimetres (with depth).

A result is ``flagged`` when ``iou < MIN_IOU`` or, with depth, ``geom_mm > MAX_GEOM_DIAMETERS x`` the object's
diameter.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

from torch import Tensor

from ..losses.occlusion import occluded_pixels
from ..render import RenderOutput

__all__ = ["Confidence", "assess", "MIN_IOU", "MAX_GEOM_DIAMETERS"]

MIN_IOU = 0.75
"""A result whose visible silhouette overlaps M^P less than this is flagged."""
MAX_GEOM_DIAMETERS = 0.04
"""A result whose observed and rendered surfaces lie farther apart than this many object diameters is flagged."""


@dataclass(frozen=True)
class Confidence:
    """Agreement of a refined pose with the frame (module doc).

    Attributes:
        iou: silhouette IoU with M^P in [0, 1].
        explained: fraction of M^P covered by the render, in [0, 1].
        geom_mm: chamfer distance of observed and rendered surface, mm (None without depth).
        flagged: the result is probably wrong.
        reason: why it is flagged ("" when not).
    """

    iou: float
    explained: float
    geom_mm: float | None
    flagged: bool
    reason: str

    def as_dict(self) -> dict:
        return asdict(self)


def assess(render: RenderOutput, target_mask: Tensor, sensor_depth: Tensor | None, geom_m: list[float | None],
           diameter: float, occlusion_tolerance: float | None) -> list[Confidence]:
    """The confidence of each of ``B`` poses from their render in the comparison window.

    Args:
        render: the ``B`` renders at the returned poses (window size ``S``).
        target_mask: ``(B, S, S)`` M^P in the window.
        sensor_depth: ``(B, S, S)`` metres (0: no measurement), or None.
        geom_m: each pose's L_geom value in metres (None: not computed, no depth).
        diameter: the object's diameter, metres.
        occlusion_tolerance: metres; with depth, rendered pixels the sensor shows occluded by more than this leave
            the silhouette (None: keep them).
    """
    visible = render.hard_mask.bool()
    target = target_mask > 0.5
    if sensor_depth is not None and occlusion_tolerance is not None:
        visible = visible & ~occluded_pixels(sensor_depth, target_mask, render.depth, render.hard_mask,
                                             occlusion_tolerance)
    inter = (visible & target).flatten(1).sum(1).double()
    union = (visible | target).flatten(1).sum(1).double().clamp(min=1)
    area = target.flatten(1).sum(1).double().clamp(min=1)
    out = []
    for iou, explained, geom in zip((inter / union).tolist(), (inter / area).tolist(), geom_m):
        geom_mm = None if geom is None else 1e3 * geom
        reasons = []
        if iou < MIN_IOU:
            reasons.append(f"silhouette IoU {iou:.2f} < {MIN_IOU}")
        if geom_mm is not None and geom_mm > 1e3 * MAX_GEOM_DIAMETERS * diameter:
            reasons.append(f"surface distance {geom_mm:.1f} mm > {MAX_GEOM_DIAMETERS} diameters")
        out.append(Confidence(iou, explained, geom_mm, bool(reasons), "; ".join(reasons)))
    return out
