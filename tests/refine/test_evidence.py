"""Issue evidence: seeded perturbed initial poses of the sample's objects, refined by ``Refiner`` at its defaults (4
starts per initial pose refined together, Adam with the converge schedule and its coarse stage, at most 200 steps)
and by point-to-plane ICP (:func:`poserefine.refine.icp.icp_refine`) from the same initial poses.

Perturbations: rotation 10-20 deg about a random axis, translation 1-3 cm with z weighted x2 (the README's "small
starts"). The foam brick runs 20 initial poses, the box (obj 8) 10. Criteria:

- recall: at least 80% of the refined poses have ADD(-S) < 0.1 x diameter, from at most 30% initially, and the
  median rotation and translation errors at least halve;
- precision matches ICP: the refiner's median rotation error is at most ICP's + 0.2 deg, its median translation
  error at most ICP's + 0.1 mm, and its recall at 0.02 x diameter at least ICP's.

The brick is evaluated with strict ADD for the recall at 0.1 d (bop_toolkit would use ADD-S, which already passes 75%
of these initial poses and so could not show the improvement); ADD-S is asserted too. The perceptual term is off:
it needs ImageNet weights that cannot be downloaded here; every other term is on.
"""

from __future__ import annotations

import numpy as np
import pytest

from poserefine.eval.metrics import add_error, adds_error, rotation_error_deg, translation_error
from poserefine.geometry.pose import Pose, perturb_pose
from poserefine.losses import LossWeights
from poserefine.refine import RefineConfig, Refiner
from poserefine.refine.icp import icp_refine
from tests.conftest import FOAM_BRICK

BOX = 8


def _stats(poses: list[Pose], gt: Pose, pts: np.ndarray, d: float) -> dict[str, float]:
    """Recalls (strict ADD and ADD-S, at 0.1 and 0.02 x diameter) and median rotation (deg) / translation (mm)
    errors of ``poses`` against ``gt``."""
    add = np.array([add_error(p.R, p.t, gt.R, gt.t, pts) for p in poses])
    adds = np.array([adds_error(p.R, p.t, gt.R, gt.t, pts) for p in poses])
    return {
        "add": float(np.mean(add < 0.1 * d)), "adds": float(np.mean(adds < 0.1 * d)),
        "add_02": float(np.mean(add < 0.02 * d)), "adds_02": float(np.mean(adds < 0.02 * d)),
        "rot": float(np.median([rotation_error_deg(p.R, gt.R) for p in poses])),
        "trans": float(np.median([1e3 * translation_error(p.t, gt.t) for p in poses])),
    }


# Measured (2-core CPU, one torch thread), init -> refiner / ICP, medians; recall at 0.1 d 0 % (brick) and 10 % (box)
# -> 100 % / 100 %:
#   brick, 20 starts: rot 12.95 -> 1.16 / 1.27 deg, trans 20.6 -> 0.56 / 0.58 mm, ADD < 0.02 d 100 % / 100 %;
#   box, 10 starts:   rot 11.78 -> 0.51 / 0.54 deg, trans 18.5 -> 0.51 / 0.55 mm, ADD < 0.02 d 100 % / 100 %
#   (from 20 starts: 0.52 / 0.54 deg, 0.51 / 0.55 mm; 10 keep its run near 30 s, the brick's is 50-85 s).
# The refiner ends slightly closer than ICP on both; the margins (0.2 deg and 0.1 mm: 16 % and 17 % of ICP's brick
# medians, 37 % and 18 % of the box's) leave room for round-off between machines, not for a refiner less precise
# than ICP.
ROT_MARGIN_DEG, TRANS_MARGIN_MM = 0.2, 0.1


@pytest.mark.parametrize("obj_id,starts", [(FOAM_BRICK, 20), (BOX, 10)], ids=["brick-20", "box-10"])
def test_refinement_from_perturbed_poses_matches_icp(ycbv, obj_id: int, starts: int):
    frame = ycbv.load_frame(1, 1)
    inst = next(i for i in ycbv.instances(1, 1) if i.obj_id == obj_id)
    mesh, mask, gt = ycbv.mesh(obj_id), ycbv.load_mask_visib(inst), inst.pose
    pts, d = mesh.vertices.astype(np.float64), mesh.diameter
    inits = [perturb_pose(gt, np.random.default_rng(1000 + s), (10, 20), (0.01, 0.03)) for s in range(starts)]
    refiner = Refiner(RefineConfig(weights=LossWeights(perceptual=0.0)))
    results = [refiner.refine(frame, mesh, init, mask) for init in inits]
    icp = [icp_refine(frame, mesh, init, mask) for init in inits]

    s0, s1, si = (_stats(p, gt, pts, d) for p in (inits, [r.pose for r in results], icp))
    print(f"obj {obj_id}, {starts} starts: ADD {s0['add']:.2f} -> {s1['add']:.2f} (ICP {si['add']:.2f}), "
          f"ADD-S {s0['adds']:.2f} -> {s1['adds']:.2f}, rot {s0['rot']:.2f} -> {s1['rot']:.2f} (ICP {si['rot']:.2f}) "
          f"deg, trans {s0['trans']:.1f} -> {s1['trans']:.2f} (ICP {si['trans']:.2f}) mm, ADD < 0.02 d "
          f"{s1['add_02']:.2f} (ICP {si['add_02']:.2f}), ADD-S < 0.02 d {s1['adds_02']:.2f} (ICP {si['adds_02']:.2f})")
    # recall from the small starts
    assert s0["add"] <= 0.3
    assert s1["add"] >= 0.8 and s1["adds"] >= 0.8
    assert s1["rot"] <= 0.5 * s0["rot"] and s1["trans"] <= 0.5 * s0["trans"]
    # precision: that of point-to-plane ICP from the same starts
    assert s1["rot"] <= si["rot"] + ROT_MARGIN_DEG
    assert s1["trans"] <= si["trans"] + TRANS_MARGIN_MM
    assert s1["add_02"] >= si["add_02"] and s1["adds_02"] >= si["adds_02"]
    # the default schedule stops the returned start once converged, before the cap of 200
    assert all(r.status in ("completed", "converged") for r in results)
    assert np.mean([len(r.iterations) - 1 for r in results]) < 150
