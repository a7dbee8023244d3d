"""The loss terms are registered once (poserefine.losses.terms.TERMS) and everything that enumerates them follows the
registry: a term registered here, in the test, is prepared, computed, weighted and summed by SelfLoss."""

from dataclasses import asdict, fields

import pytest
import torch

from poserefine.losses import (APPEARANCE_TERMS, LOSS_TERMS, TERMS, LossInputs, LossTerm, LossWeights, SelfLoss,
                               weights_class)

SIZE = 64
K = torch.tensor([[200.0, 0.0, SIZE / 2], [0.0, 200.0, SIZE / 2], [0.0, 0.0, 1.0]])


def _inputs(with_depth: bool = True) -> LossInputs:
    """Two images: a square M^P, a shifted render with a soft band, depth on both sides."""
    g = torch.Generator().manual_seed(5)
    B = 2
    target = torch.zeros(B, SIZE, SIZE)
    target[:, 16:46, 14:44] = 1.0
    target[1, 16:22] = 0.0  # the images differ
    hard = torch.zeros(B, SIZE, SIZE, dtype=torch.bool)
    hard[:, 18:48, 12:42] = True
    soft = torch.where(hard, torch.ones(()), 0.3 * torch.rand(B, SIZE, SIZE, generator=g)).requires_grad_(True)
    sensor_rgb = torch.rand(B, 3, SIZE, SIZE, generator=g)
    rendered_rgb = torch.rand(B, 3, SIZE, SIZE, generator=g) * hard[:, None]
    sensor_depth = rendered_depth = None
    if with_depth:
        sensor_depth = 0.6 + 0.01 * torch.rand(B, SIZE, SIZE, generator=g)
        rendered_depth = (0.61 + 0.01 * torch.rand(B, SIZE, SIZE, generator=g)) * hard
    return LossInputs(sensor_rgb, target, rendered_rgb, soft, hard, K, sensor_depth, rendered_depth)


def _toy(**kw) -> LossTerm:
    """The mean rendered silhouette times M^P's share of the window (its prepared sensor side)."""
    return LossTerm("toy", 0.5, compute=lambda c: c.x.rendered_soft_mask.mean((1, 2)) * c.prepared,
                    prepare=lambda s: s.target_mask.mean((1, 2)), **kw)


def test_everything_that_lists_the_terms_comes_from_the_registry():
    names = tuple(t.name for t in TERMS)
    assert names == LOSS_TERMS == ("mask", "ab", "ms_ssim", "perceptual", "geom")  # the paper's order
    assert tuple(f.name for f in fields(LossWeights)) == names
    assert asdict(LossWeights()) == {"mask": 1.0, "ab": 0.2, "ms_ssim": 1.0, "perceptual": 0.15, "geom": 100.0}
    assert {t.name: t.weight for t in TERMS} == asdict(LossWeights())
    assert APPEARANCE_TERMS == ("ab", "ms_ssim", "perceptual")
    assert [t.name for t in TERMS if t.needs_depth] == ["geom"]
    # LossWeights keeps its API: keywords, attributes, equality, without / only, unknown names refused
    w = LossWeights(perceptual=0.0, geom=50.0)
    assert (w.perceptual, w.geom, w.ab) == (0.0, 50.0, 0.2) and w == LossWeights(geom=50.0, perceptual=0.0)
    assert w.only("mask") == LossWeights(1.0, 0.0, 0.0, 0.0, 0.0)
    assert LossWeights().without("ab", "geom") == LossWeights(ab=0.0, geom=0.0)
    with pytest.raises(ValueError, match="unknown loss terms"):
        LossWeights().without("edges")
    assert LossWeights.__module__ == "poserefine.losses.weights" and repr(w).startswith("LossWeights(mask=1.0")


def test_a_term_registered_in_the_test_is_prepared_computed_weighted_and_summed_last():
    toy = _toy()
    Weights = weights_class(TERMS + (toy,), "ToyWeights")
    assert tuple(f.name for f in fields(Weights)) == LOSS_TERMS + ("toy",) and Weights().toy == 0.5
    loss = SelfLoss(Weights(perceptual=0.0), None, 300)
    plain = SelfLoss(LossWeights(perceptual=0.0), None, 300)
    x = _inputs()
    timings: dict[str, float] = {}
    total, terms = loss(x, seed=3, timings=timings)
    ref_total, ref_terms = plain(x, seed=3)
    assert list(terms) == list(ref_terms) + ["toy"] == list(loss.active_terms(True))
    for name, value in ref_terms.items():
        assert torch.equal(terms[name], value), name
    expected = x.rendered_soft_mask.mean((1, 2)) * x.target_mask.mean((1, 2))
    assert torch.equal(terms["toy"], expected) and "loss_toy" in timings
    # its weight, added after the registry's terms in their order: the sum of the five, plus 0.5 x toy, bit for bit
    assert torch.equal(total, ref_total + 0.5 * terms["toy"])
    (grad,) = torch.autograd.grad(total.sum() - ref_total.sum(), x.rendered_soft_mask)
    assert torch.allclose(grad, 0.5 * x.target_mask.mean((1, 2))[:, None, None] / SIZE**2 * torch.ones_like(grad))
    # its sensor side is cached once per window, and selected with the window's rows
    cache = loss.prepare(x.sensor_rgb, x.target_mask, x.sensor_depth, x.K, 3)
    assert torch.equal(cache["toy"], x.target_mask.mean((1, 2)))
    assert torch.equal(cache.select([1])["toy"], cache["toy"][[1]])
    assert torch.equal(loss(x, seed=3, cache=cache)[0], total)


def test_the_registry_decides_which_terms_are_on():
    def refuse(c):
        raise AssertionError("a term switched off is not computed")

    x, flat = _inputs(), _inputs(with_depth=False)
    off = SelfLoss(weights_class(TERMS + (LossTerm("toy", 0.0, refuse),))(perceptual=0.0), None, 300)
    assert "toy" not in off(x)[1]
    only = weights_class(TERMS + (_toy(),))().only("toy")
    assert list(SelfLoss(only, None, 300)(x)[1]) == ["toy"]
    deep = SelfLoss(weights_class(TERMS + (_toy(needs_depth=True),))().only("toy", "mask"), None, 300)
    assert deep.active_terms(True) == ("mask", "toy") and deep.active_terms(False) == ("mask",)
    assert list(deep(flat)[1]) == ["mask"] and "toy" not in deep.prepare(flat.sensor_rgb, flat.target_mask, None, K).prepared
    missing = SelfLoss(weights_class(TERMS + (_toy(available=lambda loss: False),))().only("toy", "mask"), None, 300)
    assert missing.active_terms(True) == ("mask",)


def test_a_term_added_since_version_1_leaves_older_fingerprints_matching_while_it_is_off():
    """A run recorded before a term existed resumes while the term is off (weight 0, what it was then), and is
    refused once it is on; the terms of version 1 are always in the fingerprint."""
    from poserefine.settings import fingerprint

    before = fingerprint(LossWeights())
    Newer = weights_class(TERMS + (_toy(in_v1=False),), "NewerWeights")
    assert fingerprint(Newer(toy=0.0)) == before
    assert fingerprint(Newer()) == {**before, "toy": 0.5}  # its default is on: older runs are refused
    assert fingerprint(Newer(toy=0.0, geom=0.0)) == {**before, "geom": 0.0}
    assert "toy" in fingerprint(weights_class(TERMS + (_toy(),), "V1Weights")(toy=0.0))  # a term of version 1
