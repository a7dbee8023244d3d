"""Several starts per initial pose: a start turned or flipped from the given pose must be clearly better to survive
pruning and to win (``RefineConfig.turn_margin``), and with the mask term alone the box from a good start does not
come back turned."""

from __future__ import annotations

import numpy as np
import pytest

from poserefine.eval.metrics import rotation_error_deg
from poserefine.geometry.pose import Pose, perturb_pose
from poserefine.losses import LossWeights
from poserefine.refine import RefineConfig, Refiner
from poserefine.refine.multistart import best_of, prune_starts
from poserefine.refine.result import IterationRecord
from poserefine.refine.stages import FINE
from poserefine.refine.start_state import StartState

POSE = Pose(np.eye(3), np.array([0.0, 0.0, 0.5]))


def _start(loss: float, handicap: float = 1.0) -> StartState:
    s = StartState("start", POSE, np.ones((4, 4), bool), "given", [], "completed", POSE, handicap=handicap)
    for it in range(4):
        s.record(IterationRecord(it, FINE, loss, {"mask": loss}))
    return s


@pytest.mark.parametrize("ratio, survivor", [(0.9, "given"), (0.8, "turned")])
def test_a_turned_start_survives_pruning_only_when_clearly_better(ratio, survivor):
    """Margin 0.2: a turned start at 0.9 of the given one's loss is pruned (0.9 x 1.2 > 1), at 0.8 it is not
    (0.96 < 1)."""
    given, turned = _start(1.0), _start(ratio, handicap=1.2)
    prune_starts([given, turned], it=16)
    assert (given.running, turned.running) == ((True, False) if survivor == "given" else (False, True))


@pytest.mark.parametrize("ratio, winner", [(0.9, 0), (0.8, 1), (1.1, 0)])
def test_the_winner_is_the_lowest_loss_times_its_handicap(ratio, winner):
    given, turned = _start(1.0), _start(ratio)
    results = [s.result((0, 0, 4, 4), ("mask",), 1.0, {}, None) for s in (given, turned)]
    best = best_of(results, [POSE, POSE], POSE, {}, 16, handicaps=[1.0, 1.2])
    assert best is not results[winner] and best.best_loss == results[winner].best_loss  # a copy of the winner's
    assert f"start {winner} ended with the lowest loss" in best.notes[-1]
    assert best_of(results, [POSE, POSE], POSE, {}, 16).best_loss == min(1.0, ratio)  # without: the lowest loss


def test_the_mask_term_alone_does_not_turn_the_box_from_a_good_start(ycbv):
    """The box's silhouette alone fits it turned about its axis too; from starts within 10 deg the four starts
    (two of them turned 45 deg) return the given orientation, not a turned one."""
    frame = ycbv.load_frame(1, 1)
    inst = next(i for i in ycbv.instances(1, 1) if i.obj_id == 8)
    mesh, mask = ycbv.mesh(8), ycbv.load_mask_visib(inst)
    refiner = Refiner(RefineConfig(weights=LossWeights().only("mask"), hypotheses=4, iters=120))
    for seed in (6006, 6009):
        start = perturb_pose(inst.pose, np.random.default_rng(seed), (5, 10), (0.0, 0.02))
        result = refiner.refine(frame, mesh, start, mask)
        winner = next(k for k, h in enumerate(result.hypotheses) if h.end is result.pose)
        assert winner in (0, 1) and rotation_error_deg(result.pose.R, inst.pose.R) < 10.0, (seed, winner)
