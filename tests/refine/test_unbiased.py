"""The unbiased objective keeps its minimum at the true pose: a synthetic frame of the sample's foam brick with a
second object in front of part of it, M^P = the visible mask, depth with and without noise. The paper's objective
walks away from the same start (the bias this objective removes). Also: appearance terms only with appearance, and a
good start is not made worse."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from poserefine.eval.metrics import rotation_error_deg, translation_error
from poserefine.geometry.pose import Pose, perturb_pose
from poserefine.io.frame import Frame
from poserefine.io.mesh import Mesh, load_mesh
from poserefine.losses import LossWeights
from poserefine.refine import GroundTruth, RefineConfig, Refiner
from poserefine.render import render
from poserefine.render.mesh_data import cached_render_mesh
from tests.conftest import YCBV
from tests.toy import cube_mesh

W, H = 320, 240
K = np.array([[540.0, 0.0, 160.0], [0.0, 540.0, 120.0], [0.0, 0.0, 1.0]])
TRUTH = Pose(np.array([[0.8660254, 0.0, 0.5], [0.25, 0.8660254, -0.4330127], [-0.4330127, 0.5, 0.75]]),
             np.array([0.0, 0.0, 0.55]))
# one start: these tests are about where the objective's minimum lies, not which of several minima is chosen
FAST = dict(crop_size=176, geom_max_points=500, hypotheses=1)


def _draw(mesh: Mesh, pose: Pose) -> tuple[np.ndarray, np.ndarray]:
    out = render(cached_render_mesh(mesh, torch.device("cpu")), torch.as_tensor(pose.R, dtype=torch.float32)[None],
                 torch.as_tensor(pose.t, dtype=torch.float32)[None], torch.as_tensor(K, dtype=torch.float32), W, H)
    depth = torch.where(out.hard_mask[0], out.depth[0], torch.full_like(out.depth[0], np.inf))
    return out.rgb[0].permute(1, 2, 0).numpy(), depth.numpy()


@pytest.fixture(scope="module")
def brick() -> Mesh:
    return load_mesh(YCBV / "models" / "obj_000021.ply", units="mm", decimate=1500)


@pytest.fixture(scope="module")
def scene(brick):
    return occluded_scene(brick)


def occluded_scene(brick: Mesh):
    """The brick at TRUTH behind a cube covering about a fifth of it, on a wall 0.3 m behind: (rgb, depth, M^P)."""
    rgb_b, z_b = _draw(brick, TRUTH)
    rgb_c, z_c = _draw(cube_mesh(0.05), Pose(np.eye(3), np.array([0.03, 0.02, 0.45])))
    wall = np.full((H, W), TRUTH.t[2] + 0.3, np.float32)
    depth = np.minimum(np.minimum(z_b, z_c), wall)
    rgb = np.where((z_b <= z_c)[..., None] & np.isfinite(z_b)[..., None], rgb_b, np.where(np.isfinite(z_c)[..., None], rgb_c, 0.45))
    visible = np.isfinite(z_b) & (z_b <= z_c)
    occluded = np.isfinite(z_b).sum() - visible.sum()
    assert 0.1 < occluded / np.isfinite(z_b).sum() < 0.4  # the cube really hides part of the brick
    return (rgb * 255).round().astype(np.uint8), depth.astype(np.float32), visible


def _refine(scene, terms, objective, iters=200, noise=0.0, start=TRUTH, mesh=None, **extra):
    rgb, depth, visible = scene
    if noise:
        depth = depth + np.random.default_rng(0).normal(0.0, noise, depth.shape).astype(np.float32)
    cfg = RefineConfig(iters=iters, weights=LossWeights().only(*terms), objective=objective, **FAST, **extra)
    return Refiner(cfg).refine(Frame(rgb, K, depth), mesh, start, mask=visible, gt=GroundTruth(TRUTH))


def _drift(pose: Pose) -> tuple[float, float]:
    return 1e3 * translation_error(pose.t, TRUTH.t), rotation_error_deg(pose.R, TRUTH.R)


# Tolerances: 1 mm / 0.5 deg (the issue's) where met. Image terms alone hardly see depth: 2 mm at 0.55 m scale the
# brick by 0.4 %, 0.4 px of its 100 px, so the silhouette alone keeps a sub-pixel mismatch between the rasterised
# M^P's distance transform and the render's fall-off (measured 1.6 mm along z) and colour alone 2.7 mm along z. With
# 2 mm depth noise the geometric term alone leaves the rotation in a flat valley whose end point is rounding: from
# the truth and starts 1e-6..1e-4 rad off it the last pose ends 0.42-0.90 deg away (0.45-1.10 before the compiled
# vertex projection, whose rounding differs in the last bit), so it gets 0.5 deg more with noise (0.25 for the
# others). All terms: 0.6 deg, because where the loss is this flat the end point depends on rounding: the compiled
# MS-SSIM loops agree with the matrix form to 6 digits in the loss and its gradient here, yet from starts 1e-6..1e-4
# rad off the truth the runs end 0.15-0.50 deg away with them and 0.11-0.25 deg with the matrix form (the paper's
# objective turns it 3.5 deg). Colour alone: 3.5 mm, for the same reason along z: from the truth and starts
# 1e-6..1e-4 rad off it, the last pose ends 2.56-3.30 mm away with kornia's conversion and 2.60-3.22 mm with the
# compiled L_ab (the same loss to 6e-8).
@pytest.mark.parametrize("terms, max_mm, max_deg, noise_deg", [
    (("mask",), 2.0, 0.5, 0.25), (("geom",), 1.0, 0.5, 0.5), (("ab",), 3.5, 0.5, 0.25),
    (("mask", "ab", "ms_ssim", "geom"), 1.0, 0.6, 0.25)])
def test_unbiased_objective_stays_at_the_truth_of_an_occluded_object(scene, brick, terms, max_mm, max_deg, noise_deg):
    for noise in (0.0, 0.002):
        result = _refine(scene, terms, "unbiased", noise=noise, mesh=brick)
        last = result.iterations[-1]  # the last pose, not only the best one, stays
        for mm, deg in (_drift(result.pose), (last.trans_err_mm, last.rot_err_deg)):
            assert mm < max_mm and deg < max_deg + (noise_deg if noise else 0.0), (terms, noise, mm, deg)


def test_paper_objective_walks_away_from_the_same_start(scene, brick):
    mm, deg = _drift(_refine(scene, ("mask",), "paper", mesh=brick).pose)
    assert mm > 3.0, (mm, deg)  # the hard target and the occluder make a smaller, farther silhouette pay


def test_loss_at_the_truth_is_lower_than_two_pixels_one_degree_or_two_millimetres_away(scene, brick):
    rgb, depth, visible = scene
    # every rendered and observed point in L_geom (no subsampling), so the loss is a deterministic function of the pose
    refiner = Refiner(RefineConfig(iters=0, objective="unbiased", weights=LossWeights(perceptual=0.0),
                                   crop_size=FAST["crop_size"], geom_max_points=100_000))
    frame = Frame(rgb, K, depth)
    px = 2.0 * TRUTH.t[2] / K[0, 0]  # metres that move the centre by 2 px
    starts = [TRUTH]
    for axis in np.eye(3):
        starts += [Pose(TRUTH.R, TRUTH.t + s * d * axis) for d in (px, 0.002) for s in (-1, 1) if not (axis[2] and d == px)]
        starts += [Pose(_turn(axis, s) @ TRUTH.R, TRUTH.t) for s in (-1, 1)]
    losses = [r.best_loss for r in refiner.refine_hypotheses(frame, brick, starts, mask=visible)]
    assert losses[0] < min(losses[1:]), losses


def _turn(axis: np.ndarray, sign: int, deg: float = 1.0) -> np.ndarray:
    from poserefine.geometry.rotations import rotvec_to_matrix

    return rotvec_to_matrix(torch.from_numpy(sign * np.radians(deg) * axis)).numpy()


def test_appearance_terms_only_with_appearance(scene, brick):
    flat = Mesh(brick.vertices, brick.faces, name="flat-brick")
    result = _refine(scene, ("mask", "ab", "ms_ssim", "geom"), "paper", iters=1, mesh=flat)
    assert result.active_terms == ("mask", "geom")
    assert any("neither vertex colours nor a texture" in n for n in result.notes)
    forced = _refine(scene, ("mask", "ab", "ms_ssim", "geom"), "paper", iters=1, mesh=flat, appearance="on")
    assert forced.active_terms == ("mask", "ab", "ms_ssim", "geom")
    coloured = _refine(scene, ("mask", "ab", "ms_ssim", "geom"), "paper", iters=1, mesh=brick)
    assert coloured.active_terms == ("mask", "ab", "ms_ssim", "geom") and not coloured.notes


def test_a_good_start_is_not_made_worse(scene, brick):
    rgb, depth, visible = scene
    starts = [perturb_pose(TRUTH, np.random.default_rng(seed), (0.5, 2.0), (0.001, 0.005)) for seed in range(5)]
    # the default cap: the default refiner stops once converged (55-90 steps here)
    refiner = Refiner(RefineConfig(iters=200, objective="unbiased", weights=LossWeights(perceptual=0.0), **FAST))
    results = refiner.refine_hypotheses(Frame(rgb, K, depth), brick, starts, mask=visible)
    for start, result in zip(starts, results):
        assert _drift(result.pose)[0] <= _drift(start)[0] and _drift(result.pose)[1] <= _drift(start)[1], (
            _drift(start), _drift(result.pose))
