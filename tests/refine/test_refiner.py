"""The refinement loop on the bundled real frame (short runs; the 200-iteration evidence is in test_evidence.py)."""

import numpy as np
import pytest

from poserefine.errors import InputError
from poserefine.io.frame import Frame
from poserefine.losses import LossWeights
from poserefine.geometry.pose import Pose, perturb_pose
from poserefine.refine import GroundTruth, RefineConfig, Refiner, fallback_mask

FAST = LossWeights(perceptual=0.0)
# these tests are about one refinement; several starts per pose: test_hypotheses.py


def test_short_run_lowers_loss_and_pose_error(case):
    frame, mesh, inst, mask = case
    init = perturb_pose(inst.pose, np.random.default_rng(5), (12, 12), (0.02, 0.02))
    res = Refiner(RefineConfig(hypotheses=1, iters=40, weights=FAST)).refine(frame, mesh, init, mask, GroundTruth(inst.pose, True))
    first, best = res.iterations[0], res.iterations[res.best_iter]
    # the full-size stage's Gauss-Newton steps may converge before the cap
    assert (res.status, len(res.iterations) == 41) in {("completed", True), ("converged", False)}
    assert best.total < 0.8 * first.total
    assert best.trans_err_mm < 0.6 * first.trans_err_mm
    assert set(res.active_terms) == {"mask", "ab", "ms_ssim", "geom"}
    assert res.mask_source == "given"
    assert {"render", "backward", "loss_geom"} <= set(res.timings)


def test_deterministic_for_a_seed(case):
    frame, mesh, inst, mask = case
    init = perturb_pose(inst.pose, np.random.default_rng(6))
    cfg = RefineConfig(hypotheses=1, iters=8, weights=FAST, seed=3)
    a = Refiner(cfg).refine(frame, mesh, init, mask)
    b = Refiner(cfg).refine(frame, mesh, init, mask)
    assert np.array_equal(a.pose.R, b.pose.R) and np.array_equal(a.pose.t, b.pose.t)
    assert [r.total for r in a.iterations] == [r.total for r in b.iterations]


def test_batch_equals_separate_runs(case):
    frame, mesh, inst, mask = case
    inits = [perturb_pose(inst.pose, np.random.default_rng(s)) for s in (7, 8)]
    cfg = RefineConfig(hypotheses=1, iters=6, weights=FAST)
    batch = Refiner(cfg).refine_hypotheses(frame, mesh, inits, mask)
    for init, res in zip(inits, batch):
        single = Refiner(cfg).refine(frame, mesh, init, mask)
        assert np.allclose(single.pose.t, res.pose.t, atol=1e-6)
        assert single.iterations[-1].total == pytest.approx(res.iterations[-1].total, rel=1e-4)


def test_rgb_only_turns_geometry_off_and_says_so(case):
    frame, mesh, inst, mask = case
    rgb_only = Frame(frame.rgb, frame.K, None, "rgb-only")
    res = Refiner(RefineConfig(hypotheses=1, iters=2, weights=FAST)).refine(rgb_only, mesh, inst.pose, mask)
    assert "geom" not in res.active_terms
    assert any("geometric term is off" in n for n in res.notes)


def test_fallback_mask_from_depth_covers_the_object(case):
    frame, mesh, inst, mask = case
    init = perturb_pose(inst.pose, np.random.default_rng(9), (15, 15), (0.02, 0.02))
    res = Refiner(RefineConfig(hypotheses=1, iters=1, weights=FAST)).refine(frame, mesh, init, None)
    assert res.mask_source == "depth-fallback" and any("depth-fallback" in n for n in res.notes)
    est = res.target_mask
    iou = (est & mask).sum() / (est | mask).sum()
    assert iou > 0.6, iou
    # without depth the fallback is the initial silhouette
    m, source = fallback_mask(np.zeros((4, 4), bool), np.zeros((4, 4)), None, 0.1)
    assert source == "init-render"


def test_bad_inputs_raise(case):
    frame, mesh, inst, mask = case
    ref = Refiner(RefineConfig(hypotheses=1, iters=1, weights=FAST))
    with pytest.raises(InputError, match="NaN"):
        ref.refine(frame, mesh, Pose(inst.pose.R, [np.nan, 0, 1]), mask)
    with pytest.raises(InputError, match="behind the camera"):
        ref.refine(frame, mesh, Pose(inst.pose.R, [0, 0, -1.0]), mask)
    with pytest.raises(InputError, match="mask is empty"):
        ref.refine(frame, mesh, inst.pose, np.zeros_like(mask))
    with pytest.raises(InputError, match="not visible at the initial pose"):
        ref.refine(frame, mesh, Pose(inst.pose.R, [5.0, 0, 0.5]), mask)


def test_object_leaving_the_frame_stops_with_best_pose(case):
    frame, mesh, inst, mask = case
    # an absurd translation step size throws the object away within a few iterations
    res = Refiner(RefineConfig(hypotheses=1, iters=50, weights=FAST, lr_trans=2.0, max_grad_norm=1e3)).refine(frame, mesh, inst.pose, mask)
    assert res.status in ("out-of-frame", "empty-render"), res.status
    assert len(res.iterations) < 50
    assert res.best_iter == 0 and np.allclose(res.pose.t, inst.pose.t)


def test_nearest_aggregation_is_passed_to_the_renderer(case):
    frame, mesh, inst, mask = case
    a = Refiner(RefineConfig(hypotheses=1, iters=0, weights=FAST.only("mask"), objective="paper")).refine(frame, mesh, inst.pose, mask)
    b = Refiner(RefineConfig(hypotheses=1, iters=0, weights=FAST.only("mask"), objective="paper", aggregate="nearest")).refine(
        frame, mesh, inst.pose, mask)
    # the nearest-edge band is narrower on this 16k-face mesh, so the background half of L_mask is lower
    assert b.iterations[0].terms["mask"] < a.iterations[0].terms["mask"]
    # the unbiased objective renders with the nearest edge whatever aggregate says (its soft target assumes it)
    c = Refiner(RefineConfig(hypotheses=1, iters=0, weights=FAST.only("mask"), aggregate="product")).refine(frame, mesh, inst.pose, mask)
    d = Refiner(RefineConfig(hypotheses=1, iters=0, weights=FAST.only("mask"), aggregate="nearest")).refine(frame, mesh, inst.pose, mask)
    assert c.iterations[0].terms["mask"] == d.iterations[0].terms["mask"]


def test_geom_extent_drops_mask_pixels_on_a_far_background(case):
    import cv2

    frame, mesh, inst, mask = case
    # the object in front of a wall 1 m behind it, and a target mask that spills 6 px onto the wall
    depth = np.where(mask, frame.depth, np.float32(frame.depth[mask].mean() + 1.0)).astype(np.float32)
    far = Frame(frame.rgb, frame.K, depth, "wall")
    spilled = cv2.dilate(mask.astype(np.uint8), np.ones((13, 13), np.uint8)).astype(bool)
    geom = {}
    for extent in (None, 1.0):
        res = Refiner(RefineConfig(hypotheses=1, iters=1, weights=LossWeights().only("geom"), geom_extent=extent)).refine(
            far, mesh, inst.pose, spilled)
        geom[extent] = res.iterations[0].terms["geom"]  # at the true pose
    assert geom[None] > 0.05 and geom[1.0] < 0.01, geom
