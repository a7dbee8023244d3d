"""Objectives: names resolve to one definition, and both the refiner and fine-tuning build their loss from it."""

from __future__ import annotations

import pytest

from poserefine.errors import InputError
from poserefine.losses import OBJECTIVES, LossWeights, Objective, make_self_loss, resolve_objective
from poserefine.losses.occlusion import occlusion_tolerance
from poserefine.refine import RefineConfig, Refiner
from poserefine.render import DIBR_SIGMA_PX2


def test_the_paper_objective_is_self6d_and_the_unbiased_one_changes_three_things():
    paper, unbiased = OBJECTIVES["paper"], OBJECTIVES["unbiased"]
    assert (paper.soft_mask_target, paper.occlusion_aware, paper.nearest_silhouette) == (False, False, False)
    assert (unbiased.soft_mask_target, unbiased.occlusion_aware, unbiased.nearest_silhouette) == (True, True, True)
    assert paper.silhouette_aggregate("product") == "product" and unbiased.silhouette_aggregate("product") == "nearest"
    assert paper.occlusion_tolerance(0.2) is None
    assert unbiased.occlusion_tolerance(0.2) == pytest.approx(0.02) == occlusion_tolerance(0.2)
    assert unbiased.occlusion_tolerance(0.05) == pytest.approx(0.01)  # at least 1 cm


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
