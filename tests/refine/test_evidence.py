"""Issue evidence: 20 seeded perturbed initial poses of the sample's foam brick, at the defaults (at most 200 steps).

Perturbations: rotation 10-20 deg about a random axis, translation 1-3 cm with z weighted x2. Criteria: at least 80%
of the refined poses have ADD(-S) < 0.1 x diameter, from at most 30% initially, and the median rotation and translation
errors at least halve. The brick is evaluated with strict ADD here (bop_toolkit would use ADD-S, which already passes
75% of these initial poses and so could not show the improvement); ADD-S is asserted too.
"""

import numpy as np

from poserefine.losses import LossWeights
from poserefine.eval.metrics import add_error, adds_error, rotation_error_deg, translation_error
from poserefine.geometry.pose import perturb_pose
from poserefine.refine import RefineConfig, Refiner
from tests.conftest import FOAM_BRICK


def test_refinement_from_20_perturbed_poses(ycbv):
    frame = ycbv.load_frame(1, 1)
    inst = next(i for i in ycbv.instances(1, 1) if i.obj_id == FOAM_BRICK)
    mesh, mask, gt = ycbv.mesh(FOAM_BRICK), ycbv.load_mask_visib(inst), inst.pose
    pts, d = mesh.vertices.astype(np.float64), mesh.diameter
    inits = [perturb_pose(gt, np.random.default_rng(1000 + s), (10, 20), (0.01, 0.03)) for s in range(20)]
    # the perceptual term needs ImageNet weights that cannot be downloaded here; every other term is on
    results = Refiner(RefineConfig(iters=200, weights=LossWeights(perceptual=0.0))).refine_hypotheses(frame, mesh, inits, mask)

    def stats(poses):
        return (
            np.mean([add_error(p.R, p.t, gt.R, gt.t, pts) < 0.1 * d for p in poses]),
            np.mean([adds_error(p.R, p.t, gt.R, gt.t, pts) < 0.1 * d for p in poses]),
            np.median([rotation_error_deg(p.R, gt.R) for p in poses]),
            np.median([translation_error(p.t, gt.t) for p in poses]),
        )

    add0, adds0, rot0, trans0 = stats(inits)
    add1, adds1, rot1, trans1 = stats([r.pose for r in results])
    print(f"ADD {add0:.2f} -> {add1:.2f}, ADD-S {adds0:.2f} -> {adds1:.2f}, rot {rot0:.1f} -> {rot1:.1f} deg, "
          f"trans {1e3 * trans0:.1f} -> {1e3 * trans1:.1f} mm")
    assert add0 <= 0.3
    assert add1 >= 0.8 and adds1 >= 0.8
    assert rot1 <= 0.5 * rot0 and trans1 <= 0.5 * trans0
    # the default schedule stops each hypothesis once converged, before the cap of 200
    assert all(r.status in ("completed", "converged") for r in results)
    assert np.mean([len(r.iterations) - 1 for r in results]) < 150
