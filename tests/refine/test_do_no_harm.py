"""A good start comes back at least as good where the truth is exact: the sample's box re-rendered at its annotated
pose (benchmarks/good_start.py ``--frame rendered``), starts within 2 deg / 5 mm, the refiner's defaults."""

from __future__ import annotations

import numpy as np
import pytest

from poserefine.eval.metrics import rotation_error_deg, translation_error
from poserefine.geometry.pose import perturb_pose
from poserefine.losses import LossWeights
from poserefine.refine import RefineConfig, Refiner
from tests.conftest import benchmark_module


@pytest.fixture(scope="module")
def good_start():
    with benchmark_module("good_start") as module:
        yield module


def test_good_starts_of_an_exactly_known_pose_are_not_made_worse(ycbv, good_start):
    inst = next(i for i in ycbv.instances(1, 1) if i.obj_id == 8)
    mesh, gt = ycbv.mesh(8), inst.pose
    frame, mask = good_start.rendered_frame(ycbv.load_frame(1, 1), mesh, gt)
    refiner = Refiner(RefineConfig(weights=LossWeights(perceptual=0.0)))
    for seed in (2000, 2003, 2005):
        start = perturb_pose(gt, np.random.default_rng(seed), (0.0, 2.0), (0.0, 0.005))
        pose = refiner.refine(frame, mesh, start, mask).pose
        before = rotation_error_deg(start.R, gt.R), translation_error(start.t, gt.t)
        after = rotation_error_deg(pose.R, gt.R), translation_error(pose.t, gt.t)
        assert after[0] <= before[0] and after[1] <= before[1], (seed, before, after)
        assert after[0] < 0.2 and after[1] < 2e-4, (seed, after)  # at the truth: a tenth of a degree, 0.2 mm
