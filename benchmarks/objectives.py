"""The objectives the benchmarks compare: the two the tool offers, and the unbiased one's changes taken one at a time.

``occlusion_only``: Self6D's hard M^P and product silhouette, with occluded pixels left out; ``soft_target_only``:
the soft M^P target and nearest-edge silhouette, without the occlusion test. ``unbiased`` has both.
"""

from poserefine.losses import OBJECTIVES, Objective

CANDIDATES: dict[str, Objective] = {
    **OBJECTIVES,
    "occlusion_only": Objective("occlusion_only", soft_mask_target=False, occlusion_aware=True, nearest_silhouette=False),
    "soft_target_only": Objective("soft_target_only", soft_mask_target=True, occlusion_aware=False,
                                  nearest_silhouette=True),
}
