"""Objectives: names resolve to one definition, both the refiner and fine-tuning build their loss from it, and the loss
carries it into the windows it prepares."""

from __future__ import annotations

import pytest
import torch

from poserefine.errors import InputError
from poserefine.losses import (OBJECTIVES, OCCLUSION_TOLERANCE, LossWeights, Objective, SelfLoss, make_self_loss,
                               resolve_objective)
from poserefine.losses.occlusion import occlusion_tolerance
from poserefine.refine import RefineConfig, Refiner
from poserefine.refine.window import ComparisonWindow, compare
from poserefine.render import DIBR_SIGMA_PX2
from poserefine.render.mesh_data import cached_render_mesh
from tests.toy import cube_mesh


def test_the_paper_objective_is_self6d_and_the_unbiased_one_changes_three_things():
    paper, unbiased = OBJECTIVES["paper"], OBJECTIVES["unbiased"]
    assert (paper.soft_mask_target, paper.occlusion_aware, paper.nearest_silhouette) == (False, False, False)
    assert (unbiased.soft_mask_target, unbiased.occlusion_aware, unbiased.nearest_silhouette) == (True, True, True)
    assert paper.silhouette_aggregate("product") == "product" and unbiased.silhouette_aggregate("product") == "nearest"
    assert paper.occlusion_tolerance(0.2) is None
    # depth noise, whatever the object's size (issue 31); None: the earlier rule, a tenth of the diameter, >= 1 cm
    assert unbiased.occlusion_tolerance(0.2) == unbiased.occlusion_tolerance(0.05) == OCCLUSION_TOLERANCE == 0.005
    assert occlusion_tolerance(0.2, None) == pytest.approx(0.02)
    assert occlusion_tolerance(0.05, None) == pytest.approx(0.01)
    sized = Objective("sized", True, True, True, occlusion_margin=None)
    assert sized.occlusion_tolerance(0.2) == pytest.approx(0.02)


def test_the_config_sets_the_occlusion_tolerance_of_an_occlusion_aware_objective():
    assert RefineConfig().objective_in_effect == OBJECTIVES["unbiased"]
    before = RefineConfig(occlusion_tolerance=None).objective_in_effect
    assert before.name == "unbiased" and before.occlusion_tolerance(0.27) == pytest.approx(0.027)
    assert RefineConfig(occlusion_tolerance=0.02).objective_in_effect.occlusion_tolerance(0.1) == 0.02
    assert RefineConfig(objective="paper", occlusion_tolerance=0.02).objective_in_effect is OBJECTIVES["paper"]
    refiner = Refiner(RefineConfig(weights=LossWeights().only("mask"), occlusion_tolerance=None))
    assert refiner.loss.occlusion_tolerance_for(0.27) == pytest.approx(0.027)
    with pytest.raises(InputError, match="occlusion_tolerance"):
        RefineConfig(occlusion_tolerance=0.0)


def test_unknown_objective_names_the_input():
    with pytest.raises(InputError, match="objective.*paper, unbiased.*'icp'"):
        resolve_objective("icp")
    with pytest.raises(InputError, match="objective"):
        RefineConfig(objective="icp")


def test_make_self_loss_follows_the_objective():
    w = LossWeights().without("perceptual")
    assert make_self_loss("unbiased", w).soft_mask_target and not make_self_loss("paper", w).soft_mask_target
    assert make_self_loss("paper", w).silhouette_sigma == DIBR_SIGMA_PX2
    assert make_self_loss("paper", w, silhouette_sigma=3.0).silhouette_sigma == 3.0


def test_the_refiner_takes_an_objective_that_is_not_named():
    occlusion_only = Objective("occlusion only", soft_mask_target=False, occlusion_aware=True, nearest_silhouette=False)
    refiner = Refiner(RefineConfig(weights=LossWeights().without("perceptual"), objective=occlusion_only))
    assert not refiner.loss.soft_mask_target
    assert refiner.config.silhouette_aggregate == "product"
    assert Refiner(RefineConfig(weights=LossWeights().without("perceptual"))).config.silhouette_aggregate == "nearest"


def test_the_loss_keeps_its_objective():
    w = LossWeights().only("mask")
    unbiased, paper = make_self_loss("unbiased", w), make_self_loss("paper", w)
    assert unbiased.objective is OBJECTIVES["unbiased"] and paper.objective is OBJECTIVES["paper"]
    assert unbiased.silhouette_aggregate("product") == "nearest" and paper.silhouette_aggregate("product") == "product"
    assert unbiased.occlusion_tolerance_for(0.2) == OCCLUSION_TOLERANCE and paper.occlusion_tolerance_for(0.2) is None
    bare = SelfLoss(w, occlusion_tolerance=0.03)  # built directly: its own options are its objective
    assert bare.objective is None and bare.silhouette_aggregate("product") == "product"
    assert bare.occlusion_tolerance_for(0.2) == 0.03


def _cube_frame(size: int = 96):
    """A colour cube 0.5 m in front of a 96 px camera, its M^P a square around it, depth 0.5 m everywhere."""
    K = torch.tensor([[200.0, 0.0, size / 2], [0.0, 200.0, size / 2], [0.0, 0.0, 1.0]])
    image = torch.rand(1, 3, size, size, generator=torch.Generator().manual_seed(1))
    mask = torch.zeros(1, size, size, dtype=torch.bool)
    mask[:, 34:62, 34:62] = True
    return image, torch.full((1, size, size), 0.5), K[None], mask


def test_a_window_takes_aggregation_and_occlusion_from_the_loss_objective():
    """The objective travels with the window: the caller gives the object's diameter and the aggregation it asks for,
    the window's render and occlusion test are the objective's, and compare() renders with them."""
    image, depth, K, mask = _cube_frame()
    w = LossWeights().only("mask")
    rmesh = cached_render_mesh(cube_mesh(), torch.device("cpu"))
    R, t = torch.eye(3)[None], torch.tensor([[0.004, -0.003, 0.5]])
    by_objective = {}  # the windows' L_self, compared with their own aggregation
    for name in ("unbiased", "paper"):
        loss = make_self_loss(name, w)
        window = ComparisonWindow.from_tensors(image, depth, K, mask, 64, 1.5, loss, diameter=0.2, aggregate="product")
        obj = OBJECTIVES[name]
        assert window.aggregate == obj.silhouette_aggregate("product")
        assert window.occlusion_tolerance == window.cache.occlusion_tolerance == obj.occlusion_tolerance(0.2)
        part = window.select([0])
        assert (part.aggregate, part.occlusion_tolerance) == (window.aggregate, window.occlusion_tolerance)
        total = compare(window, rmesh, R, t, loss)[0]
        assert torch.equal(total, compare(window, rmesh, R, t, loss, aggregate=window.aggregate)[0])
        by_objective[name] = total
        explicit = ComparisonWindow.from_tensors(image, depth, K, mask, 64, 1.5, loss, diameter=0.2,
                                                 occlusion_tolerance=0.05)
        assert explicit.occlusion_tolerance == explicit.cache.occlusion_tolerance == 0.05  # an explicit one wins
    unbiased = make_self_loss("unbiased", w)
    window = ComparisonWindow.from_tensors(image, depth, K, mask, 64, 1.5, unbiased, diameter=0.2)
    assert not torch.equal(by_objective["unbiased"], compare(window, rmesh, R, t, unbiased, aggregate="product")[0])
    flat = ComparisonWindow.from_tensors(image, torch.zeros_like(depth), K, mask, 64, 1.5, make_self_loss("unbiased", w),
                                         diameter=0.2)
    assert flat.occlusion_tolerance == OCCLUSION_TOLERANCE and flat.cache.occlusion_tolerance is None  # no depth
