"""The occlusion test tells an occluder standing close in front of a large object (issue 31): a synthetic frame of a
cracker-box-sized cuboid (diameter 0.27 m) whose nearer third a slab hides, 18 mm in front of it, M^P by the BOP
visibility rule (delta 15 mm: the slab's pixels are cut). The earlier tolerance, a tenth of the diameter (27 mm),
took the slab for background: the hidden rendered pixels were L_mask negatives, and the refiner started at the truth
moved the box off the slab. The depth-noise tolerance (5 mm) leaves them out and the refiner stays."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from poserefine.eval.bop19 import distance_image, visible_mask
from poserefine.eval.metrics import rotation_error_deg, translation_error
from poserefine.geometry.pose import Pose
from poserefine.geometry.rotations import rotvec_to_matrix
from poserefine.io.frame import Frame
from poserefine.io.mesh import Mesh
from poserefine.losses import OCCLUSION_TOLERANCE, LossWeights
from poserefine.losses.occlusion import occluded_pixels, occlusion_tolerance
from poserefine.refine import GroundTruth, RefineConfig, Refiner
from poserefine.render import render
from poserefine.render.mesh_data import cached_render_mesh
from tests.toy import cube_mesh

W, H = 320, 240
K = np.array([[540.0, 0.0, 160.0], [0.0, 540.0, 120.0], [0.0, 0.0, 1.0]])
TRUTH = Pose(rotvec_to_matrix(torch.tensor([0.35, -0.2, 0.05], dtype=torch.float64)).numpy(), np.array([0.0, 0.0, 0.8]))
GAP = 0.018  # metres between the slab and the nearest point it hides: more than BOP's delta, less than 27 mm


def _depth(mesh: Mesh, pose: Pose) -> np.ndarray:
    out = render(cached_render_mesh(mesh, torch.device("cpu")), torch.as_tensor(pose.R, dtype=torch.float32)[None],
                 torch.as_tensor(pose.t, dtype=torch.float32)[None], torch.as_tensor(K, dtype=torch.float32), W, H)
    return torch.where(out.hard_mask[0], out.depth[0], torch.zeros_like(out.depth[0])).numpy()


@pytest.fixture(scope="module")
def box() -> Mesh:
    """A 16 x 21 x 7 cm cuboid, a cracker box's size, without colours (L_mask and L_geom compare it)."""
    cube = cube_mesh(1.0)
    return Mesh(cube.vertices * np.array([0.16, 0.21, 0.07], np.float32), cube.faces, name="cuboid")


@pytest.fixture(scope="module")
def scene(box):
    """(frame, M^P, the box's depth at the truth, the slab's footprint): the slab over the left 40 % of the box (its
    nearer side), a wall 0.3 m behind."""
    own = _depth(box, TRUTH)
    cols = np.nonzero((own > 0).any(0))[0]
    slab = np.zeros((H, W), bool)
    slab[:, :int(np.percentile(np.nonzero(own > 0)[1], 40))] = True
    assert own[slab & (own > 0)].min() == own[own > 0].min() and cols.min() > 0  # the slab hides the nearest point
    depth = np.where(own > 0, own, TRUTH.t[2] + 0.3).astype(np.float32)
    depth[slab] = own[slab & (own > 0)].min() - GAP
    mask = visible_mask(distance_image(depth, K), distance_image(own, K)) & ~slab  # BOP's rule, front-most
    assert 0.3 < ((own > 0) & ~mask).sum() / (own > 0).sum() < 0.5
    return Frame(np.full((H, W, 3), 110, np.uint8), K, depth), mask, own, slab


def test_the_hidden_pixels_of_a_close_occluder_leave_the_negatives_at_a_depth_noise_tolerance(box, scene):
    frame, mask, own, slab = scene
    hidden = torch.from_numpy((own > 0) & ~mask)[None]
    args = (torch.from_numpy(frame.depth)[None], torch.from_numpy(mask)[None].float(), torch.from_numpy(own)[None],
            torch.from_numpy(own > 0)[None])
    before = occlusion_tolerance(box.diameter, None)
    assert before == pytest.approx(0.0273, abs=1e-4) and OCCLUSION_TOLERANCE == 0.005
    # measured: the earlier tolerance kept 407 of the 6846 hidden pixels as negatives (those within 27 mm of the slab,
    # around the nearest point), today's none
    assert int((hidden & ~occluded_pixels(*args, before)).sum()) > 300
    assert torch.equal(occluded_pixels(*args, OCCLUSION_TOLERANCE) & hidden, hidden)


def test_the_refiner_stays_at_the_truth_of_a_large_box_behind_a_close_occluder(box, scene):
    """Measured: 0.44 mm / 0.13 deg (the returned, best pose), 0.35 mm (the last) today; 1.31 mm / 0.75 deg with the
    earlier tolerance, the returned pose 1.2 mm off the slab (+x), and its last pose walked 21 mm away."""
    frame, mask, _, _ = scene
    ends = {}
    for tolerance in (OCCLUSION_TOLERANCE, None):
        cfg = RefineConfig(weights=LossWeights(perceptual=0.0), crop_size=128, coarse_crop_size=None,
                           geom_max_points=500, hypotheses=1, occlusion_tolerance=tolerance)
        result = Refiner(cfg).refine(frame, box, TRUTH, mask=mask, gt=GroundTruth(TRUTH))
        last = result.iterations[-1]
        ends[tolerance] = (1e3 * translation_error(result.pose.t, TRUTH.t), rotation_error_deg(result.pose.R, TRUTH.R),
                           last.trans_err_mm, 1e3 * (result.pose.t - TRUTH.t)[0])
    mm, deg, last_mm, _ = ends[OCCLUSION_TOLERANCE]
    assert mm < 0.7 and deg < 0.3 and last_mm < 1.0, ends
    mm, deg, last_mm, dx = ends[None]
    assert mm > 1.0 and deg > 0.5 and last_mm > 10.0 and dx > 0.8, ends
