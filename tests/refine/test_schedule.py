"""The converge schedule: the step shrinks when the window mean of the loss stops falling, and a hypothesis stops
once converged; a falling loss keeps full steps."""

import dataclasses
import math

import numpy as np
import pytest

from poserefine.errors import InputError
from poserefine.geometry.pose import Pose, perturb_pose
from poserefine.losses import LossWeights
from poserefine.refine import GroundTruth, RefineConfig, Refiner, StepSchedule
from poserefine.refine.config import COARSE_MIN_GEOM_POINTS
from poserefine.refine.result import IterationRecord
from poserefine.refine.setup import build_stages
from poserefine.refine.start_state import StartState


def _feed(losses, schedule, stage="fine"):
    pose = Pose(np.eye(3), np.array([0.0, 0.0, 1.0]))
    h = StartState("initial pose", pose, np.ones((2, 2), bool), "given", [], "completed", pose, stage=stage)
    scales = []
    for it, loss in enumerate(losses):
        if not h.running:
            break
        h.record(IterationRecord(it, h.stage, loss))
        h.follow_schedule(schedule, it)
        scales.append(h.step_scale)
    return h, scales


def test_a_steadily_falling_loss_keeps_full_steps():
    h, scales = _feed([1.0 / (1 + 0.1 * i) for i in range(100)], StepSchedule(patience=8))
    assert h.running and set(scales) == {1.0}


def test_a_flat_loss_halves_the_step_each_window_then_converges():
    sched = StepSchedule(patience=5, decay=0.5, min_scale=0.1)
    h, scales = _feed([2.0] * 100, sched)
    # windows end at 5, 10, ...: the first sets the reference, each later one halves the step; 1/16 < 0.1 stops
    assert scales[9] == 0.5 and scales[14] == 0.25 and scales[19] == 0.125
    assert h.status == "converged" and len(h.log) == 25 and not h.running
    assert "at iteration 24" in h.message


def test_an_early_overshoot_does_not_count_as_a_plateau():
    # the optimiser's first steps overshoot: the best loss comes early, while the window means keep falling
    losses = [3.0, 1.0] + [2.0 - 0.02 * i for i in range(60)]
    h, scales = _feed(losses, StepSchedule(patience=8))
    assert h.running and set(scales) == {1.0}


def test_without_stop_the_smallest_step_is_kept():
    h, scales = _feed([2.0] * 80, StepSchedule(patience=5, min_scale=0.1, stop=False))
    assert h.running and scales[-1] == 0.1 and math.isclose(min(scales), 0.1)


def test_the_coarse_stage_moves_to_full_size_at_its_first_plateau():
    sched = StepSchedule(patience=5, decay=0.5, min_scale=0.1)
    h, scales = _feed([2.0] * 100, sched, stage="coarse")
    # windows end at 5, 10, ...: the one ending at 10 is the first plateau: step 0.5, and on to the full-size window
    assert scales[9] == 0.5 and h.stage == "fine"
    # there the schedule starts from a fresh window mean: the window ending at 15 is its reference, 20 decays
    # to 0.25, 25 to 0.125, 30 to 0.0625 < 0.1: converged 5 poses after the single-window run of the test above
    assert scales[14] == 0.5 and scales[19] == 0.25 and scales[24] == 0.125
    assert h.status == "converged" and len(h.log) == 30
    # and the best pose is chosen among the full-size window's poses only: the first of them, iteration 10
    assert h.best_iter == 10
    later = StepSchedule(patience=5, decay=0.5, min_scale=0.1, coarse_plateaus=2)
    h, scales = _feed([2.0] * 100, later, stage="coarse")
    # the step it leaves with carries over: converged at the same 30 poses, chosen among the last 15
    assert h.best_iter == 15 and len(h.log) == 30


def test_the_last_two_schedule_windows_are_always_at_full_size(case):
    """However the loss falls, every hypothesis moves to the full-size window 2 x patience iterations before the
    cap, so the returned pose is chosen there; a run without room for that has no coarse stage."""
    frame, mesh, inst, mask = case
    init = perturb_pose(inst.pose, np.random.default_rng(1001), (10, 20), (0.01, 0.03))
    cfg = RefineConfig(iters=20, weights=LossWeights(perceptual=0.0), crop_size=176, coarse_crop_size=88,
                       schedule=StepSchedule(patience=4), hypotheses=1)
    assert cfg.last_coarse_iter == 12
    res = Refiner(cfg).refine(frame, mesh, init, mask)
    assert [e.stage for e in res.iterations] == ["coarse"] * 13 + ["fine"] * 8
    assert res.best_iter > 12
    short = dataclasses.replace(cfg, iters=8)
    assert short.coarse_size_used is None
    assert {e.stage for e in Refiner(short).refine(frame, mesh, init, mask).iterations} == {"fine"}


def test_the_coarse_window_samples_the_clouds_as_densely_as_the_full_size_one(case):
    """L_geom's cap in the coarse window is the full-size cap scaled by the pixel areas (a quarter at half the side),
    never below COARSE_MIN_GEOM_POINTS nor above the full-size cap."""
    frame, mesh, inst, mask = case
    cfg = RefineConfig(iters=40, weights=LossWeights(perceptual=0.0), crop_size=176, coarse_crop_size=88,
                       geom_max_points=1200, hypotheses=1)
    refiner = Refiner(cfg)
    loss, _ = refiner.losses.for_mesh(mesh)
    hyp = StartState("initial pose", inst.pose, mask, "given", [], "completed", inst.pose)
    def windows(r: Refiner) -> dict:
        return {stage.name: stage.window for stage in build_stages(frame, mesh, [hyp], mask[None], loss, r.losses, r.config)}

    stages = windows(refiner)
    assert cfg.coarse_geom_max_points == 300
    assert stages["fine"].cache.geom_max_points == 1200 and stages["coarse"].cache.geom_max_points == 300
    assert len(stages["fine"].cache.clouds[0].points) == 1200  # the object has more observed points than either cap
    assert len(stages["coarse"].cache.clouds[0].points) == 300
    low = Refiner(dataclasses.replace(cfg, geom_max_points=400))
    assert windows(low)["coarse"].cache.geom_max_points == COARSE_MIN_GEOM_POINTS
    tiny = Refiner(dataclasses.replace(cfg, geom_max_points=100))
    assert windows(tiny)["coarse"].cache.geom_max_points == 100


def test_the_coarse_window_leaves_the_perceptual_term_to_the_full_size_one(case, tmp_path):
    """By default L_perceptual is compared in the full-size window only (the returned pose is chosen there with every
    term); ``coarse_perceptual`` compares it in both. The log has a term only where it was computed."""
    import torch

    from poserefine.losses import AlexNetFeatures, PerceptualLoss

    frame, mesh, inst, mask = case
    path = tmp_path / "alexnet.pth"
    torch.manual_seed(0)
    torch.save(AlexNetFeatures().state_dict(), path)
    perceptual = PerceptualLoss(path, allow_download=False)
    init = perturb_pose(inst.pose, np.random.default_rng(7), (5, 10), (0.005, 0.01))
    cfg = RefineConfig(iters=20, crop_size=176, coarse_crop_size=88, schedule=StepSchedule(patience=4), hypotheses=1)
    for both in (False, True):
        res = Refiner(dataclasses.replace(cfg, coarse_perceptual=both), perceptual).refine(frame, mesh, init, mask)
        stages = {e.stage for e in res.iterations}
        assert stages == {"coarse", "fine"} and "perceptual" in res.active_terms
        for e in res.iterations:
            assert ("perceptual" in e.terms) == (both or e.stage == "fine"), e
            assert "ms_ssim" in e.terms and "geom" in e.terms
    with pytest.raises(InputError, match="perceptual_size"):
        RefineConfig(perceptual_size=20)


def test_a_coarse_window_must_be_smaller_than_the_window():
    with pytest.raises(InputError, match="coarse_crop_size"):
        RefineConfig(crop_size=128, coarse_crop_size=128)
    with pytest.raises(InputError, match="schedule"):
        StepSchedule(coarse_plateaus=0)


def test_hypotheses_in_different_stages_equal_separate_runs(case):
    """A batch whose hypotheses move to the full-size window at different iterations gives each the result of its
    own run (each stage's rows are rendered and compared in its own window)."""
    frame, mesh, inst, mask = case
    inits = [inst.pose, perturb_pose(inst.pose, np.random.default_rng(4), (5, 10), (0.005, 0.01))]
    cfg = RefineConfig(iters=24, weights=LossWeights(perceptual=0.0), crop_size=176, coarse_crop_size=88,
                       schedule=StepSchedule(patience=3, decay=0.5, coarse_plateaus=2, min_improvement=0.02),
                       hypotheses=1)
    batch = Refiner(cfg).refine_hypotheses(frame, mesh, inits, mask)
    switches = [next(e.iter for e in r.iterations if e.stage == "fine") for r in batch]
    assert len(set(switches)) == 2, switches  # the two move on at different iterations
    for init, res in zip(inits, batch):
        single = Refiner(cfg).refine(frame, mesh, init, mask)
        assert [e.stage for e in single.iterations] == [e.stage for e in res.iterations]
        assert np.allclose(single.pose.t, res.pose.t, atol=1e-6)
        assert single.iterations[-1].total == pytest.approx(res.iterations[-1].total, rel=1e-4)


def test_bad_schedule_names_the_input():
    with pytest.raises(InputError, match="schedule"):
        StepSchedule(decay=1.5)


def test_adam_with_the_schedule_converges_early_near_the_truth(case):
    """On the real frame, from 10-20 deg / 1-3 cm: Adam with the converge schedule (and its coarse stage) stops
    before the cap, and its best pose is as close to the ground truth, within 0.1 deg and 0.1 mm, as that of 200
    constant steps of RAdam + Lookahead from the same start: Self6D's optimiser, ``optim.make_optimizer``'s default
    and the refiner's loop before the schedule (``fixed`` in benchmarks/refine_accuracy.py). One start each."""
    frame, mesh, inst, mask = case
    gt = GroundTruth(inst.pose, True)
    init = perturb_pose(inst.pose, np.random.default_rng(1001), (10, 20), (0.01, 0.03))
    weights = LossWeights(perceptual=0.0)
    fast = Refiner(RefineConfig(iters=200, weights=weights, optimizer="adam", schedule=StepSchedule(), hypotheses=1))
    res = fast.refine(frame, mesh, init, mask, gt)
    assert res.status == "converged" and len(res.iterations) < 150
    fixed = Refiner(RefineConfig(iters=200, weights=weights, optimizer="radam_lookahead", schedule=None, hypotheses=1))
    ref = fixed.refine(frame, mesh, init, mask, gt)
    assert ref.status == "completed" and len(ref.iterations) == 201
    best, ref_best = res.iterations[res.best_iter], ref.iterations[ref.best_iter]
    # measured (seed 1001): scheduled 127 steps, best 1.183 deg / 0.457 mm; constant 200 steps, best 1.183 deg /
    # 0.460 mm (200 constant Adam steps: 1.168 deg / 0.487 mm). Over seeds 1002-1003 the scheduled run was at most
    # 0.033 deg and 0.038 mm further: 0.1 deg / 0.1 mm is the margin
    assert best.rot_err_deg <= ref_best.rot_err_deg + 0.1, (best, ref_best)
    assert best.trans_err_mm <= ref_best.trans_err_mm + 0.1, (best, ref_best)
    assert best.trans_err_mm < 1.5 and best.rot_err_deg < 2.0


def test_the_warmup_ramps_the_step_up_to_full_size():
    sched = StepSchedule(warmup=10)
    assert [sched.warmup_factor(it) for it in (0, 4, 9, 50)] == [0.1, 0.5, 1.0, 1.0]
    assert StepSchedule(warmup=1).warmup_factor(0) == 1.0
