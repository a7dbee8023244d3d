"""Starts derived from one initial pose: rotations, principal axes, the translation re-centred on M^P (checked on
renders where the truth is known), and a multi-start refinement that recovers a start one refinement cannot."""

import numpy as np
import pytest
import torch

from poserefine.eval.metrics import add_or_adds_error, rotation_error_deg
from poserefine.geometry.pose import Pose, perturb_pose
from poserefine.io.mesh import Mesh
from poserefine.losses import LossWeights
from poserefine.refine import GroundTruth, RefineConfig, Refiner
from poserefine.refine.hypotheses import (MAX_HYPOTHESES, axis_rotation, principal_axes, recentred_translation,
                                          spread_hypotheses)
from poserefine.render import render
from poserefine.render.mesh_data import cached_render_mesh
from tests.toy import cube_mesh

K = np.array([[540.0, 0.0, 160.0], [0.0, 540.0, 120.0], [0.0, 0.0, 1.0]])
W, H = 320, 240
TRUTH = Pose(axis_rotation(np.array([1.0, 2.0, 0.5]), 35.0), np.array([0.01, -0.005, 0.6]))


def _draw(mesh: Mesh, pose: Pose) -> tuple[np.ndarray, np.ndarray]:
    out = render(cached_render_mesh(mesh, torch.device("cpu")), torch.as_tensor(pose.R, dtype=torch.float32)[None],
                 torch.as_tensor(pose.t, dtype=torch.float32)[None], torch.as_tensor(K, dtype=torch.float32), W, H)
    return out.hard_mask[0].numpy(), out.depth[0].numpy()


def test_axis_rotation_turns_by_the_angle_about_the_axis():
    R = axis_rotation(np.array([0.0, 0.0, 2.0]), 90.0)
    assert np.allclose(R @ [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]) and np.isclose(np.linalg.det(R), 1.0)
    axis = np.array([1.0, -2.0, 0.5])
    assert rotation_error_deg(axis_rotation(axis, 37.0), np.eye(3)) == pytest.approx(37.0)
    assert np.allclose(axis_rotation(axis, 37.0) @ axis, axis)


def test_principal_axes_of_a_stretched_cube_start_with_its_long_side():
    cube = cube_mesh(0.05)
    stretched = Mesh(cube.vertices * np.array([3.0, 1.0, 2.0], np.float32), cube.faces)
    axes = principal_axes(stretched)
    assert np.allclose(axes @ axes.T, np.eye(3), atol=1e-9)
    assert np.allclose(np.abs(axes), np.eye(3)[[0, 2, 1]], atol=1e-6)


@pytest.mark.parametrize("with_depth", [True, False])
def test_recentred_translation_moves_a_start_onto_the_mask(with_depth):
    """A start 3 cm off sideways and 6 cm off in depth, with the right rotation, is moved to within a few mm of the
    truth from M^P's centroid and the sensor depth (or, without depth, M^P's area)."""
    mesh = cube_mesh(0.08)
    target, sensor = _draw(mesh, TRUTH)
    start = Pose(TRUTH.R, TRUTH.t + np.array([0.03, -0.02, 0.06]))
    init_mask, init_depth = _draw(mesh, start)
    t = recentred_translation(start, init_mask, init_depth, target, sensor if with_depth else None, K)
    assert np.linalg.norm(start.t - TRUTH.t) > 0.069
    # without depth the area fixes z to about 1 % (the silhouette scales as 1 / z^2 only in the weak-perspective limit)
    assert np.linalg.norm(t - TRUTH.t) < (0.002 if with_depth else 0.008)


def test_spread_hypotheses_lists_the_documented_starts(ycbv):
    mesh = ycbv.mesh(21)
    target, sensor = _draw(mesh, TRUTH)
    init_mask, init_depth = _draw(mesh, TRUTH)
    poses = spread_hypotheses(TRUTH, MAX_HYPOTHESES, mesh, init_mask, init_depth, target, sensor, K)
    assert len(poses) == MAX_HYPOTHESES and poses[0] is TRUTH
    assert all(np.allclose(p.t, poses[1].t) for p in poses[1:])  # all re-centred alike
    assert [round(rotation_error_deg(p.R, TRUTH.R)) for p in poses] == [0, 0] + [45] * 6 + [180] * 3
    assert len(spread_hypotheses(TRUTH, 4, mesh, init_mask, init_depth, target, sensor, K)) == 4
    with pytest.raises(ValueError, match="hypotheses"):
        spread_hypotheses(TRUTH, 0, mesh, init_mask, init_depth, target, sensor, K)


def test_four_starts_recover_a_large_error_one_refinement_cannot(ycbv):
    """The box of the sample from 30-60 deg / 4-8 cm (the start one refinement leaves at 0.46 d in
    benchmarks/hypotheses.py): four starts end within 0.02 d; every start is reported, the others pruned."""
    frame = ycbv.load_frame(1, 1)
    inst = next(i for i in ycbv.instances(1, 1) if i.obj_id == 8)
    mesh, mask, gt = ycbv.mesh(8), ycbv.load_mask_visib(inst), inst.pose
    start = perturb_pose(gt, np.random.default_rng(1002), (30, 60), (0.04, 0.08))
    pts = mesh.vertices.astype(np.float64)

    def error(result) -> float:
        return add_or_adds_error(result.pose.R, result.pose.t, gt.R, gt.t, pts, False) / mesh.diameter

    weights = LossWeights(perceptual=0.0)
    one = Refiner(RefineConfig(weights=weights, hypotheses=1)).refine(frame, mesh, start, mask)
    four = Refiner(RefineConfig(weights=weights, hypotheses=4)).refine(frame, mesh, start, mask, GroundTruth(gt))
    assert error(one) > 0.1 and error(four) < 0.02
    assert len(four.hypotheses) == 4 and np.allclose(four.init_pose.t, start.t)
    # the errors of the start the user gave, whichever start won
    assert four.init_errors["trans_err_mm"] == pytest.approx(1e3 * np.linalg.norm(start.t - gt.t))
    assert four.init_errors["rot_err_deg"] == pytest.approx(rotation_error_deg(start.R, gt.R))
    assert sorted(h.status for h in four.hypotheses).count("pruned") == 3
    assert four.best_loss == min(h.loss for h in four.hypotheses if h.status != "pruned")
    assert four.hypotheses[0].start is start and any(h.end is four.pose for h in four.hypotheses)
    assert any("4 starts refined together" in n for n in four.notes)
    assert not four.confidence.flagged and four.confidence.iou > 0.9
