"""SelfLoss without a cache computes what it computes with ``prepare``'s cache of the same sensor inputs."""

import pytest
import torch

from poserefine.losses import LOSS_TERMS, AlexNetFeatures, LossInputs, LossWeights, PerceptualLoss, SelfLoss

SIZE = 176  # MS-SSIM's five levels need at least 161 px
K = torch.tensor([[300.0, 0.0, SIZE / 2], [0.0, 300.0, SIZE / 2], [0.0, 0.0, 1.0]])
EXTENT = 0.05  # metres: drops the far part of the sensor cloud below


@pytest.fixture(scope="module")
def perceptual(tmp_path_factory):
    torch.manual_seed(0)
    path = tmp_path_factory.mktemp("alexnet") / "random.pth"
    torch.save(AlexNetFeatures().state_dict(), path)  # random weights: enough to compare two code paths
    return PerceptualLoss(path, allow_download=False)


def _inputs(with_depth: bool) -> LossInputs:
    """Two images: a square M^P whose right part spills onto a wall 1 m behind the object, a shifted render."""
    g = torch.Generator().manual_seed(2)
    B = 2
    target = torch.zeros(B, SIZE, SIZE)
    target[:, 40:130, 40:140] = 1.0
    hard = torch.zeros(B, SIZE, SIZE, dtype=torch.bool)
    hard[:, 45:135, 35:125] = True
    soft = torch.where(hard, torch.ones(()), 0.3 * torch.rand(B, SIZE, SIZE, generator=g))
    sensor_rgb = torch.rand(B, 3, SIZE, SIZE, generator=g)
    rendered_rgb = torch.rand(B, 3, SIZE, SIZE, generator=g) * hard[:, None]
    sensor_depth = rendered_depth = None
    if with_depth:
        sensor_depth = 0.6 + 0.01 * torch.rand(B, SIZE, SIZE, generator=g)
        sensor_depth[:, :, 120:] = 1.6
        rendered_depth = (0.61 + 0.01 * torch.rand(B, SIZE, SIZE, generator=g)) * hard
    return LossInputs(sensor_rgb, target, rendered_rgb, soft, hard, K, sensor_depth, rendered_depth)


def _both_ways(loss: SelfLoss, x: LossInputs, seed: int, per_call_extent: float | None = None):
    direct = loss(x, seed=seed, geom_max_extent=per_call_extent)
    cache = loss.prepare(x.sensor_rgb, x.target_mask, x.sensor_depth, x.K, seed, geom_max_extent=per_call_extent)
    return direct, loss(x, seed=seed, cache=cache)


def _assert_same(direct, cached):
    (total_a, terms_a), (total_b, terms_b) = direct, cached
    assert terms_a.keys() == terms_b.keys()
    for k in terms_a:
        assert torch.equal(terms_a[k], terms_b[k]), k
    assert torch.equal(total_a, total_b)


@pytest.mark.parametrize("terms", [(t,) for t in LOSS_TERMS] + [LOSS_TERMS])
@pytest.mark.parametrize("with_depth", [True, False])
@pytest.mark.parametrize("seed", [0, 7])
def test_loss_without_cache_equals_loss_with_prepared_cache(perceptual, terms, with_depth, seed):
    loss = SelfLoss(LossWeights().only(*terms), perceptual, geom_max_points=300)
    x = _inputs(with_depth)
    if not loss.active_terms(with_depth):  # the geometric term alone needs depth: both ways refuse
        with pytest.raises(ValueError, match="switched off"):
            loss(x, seed=seed)
        return
    direct, cached = _both_ways(loss, x, seed)
    assert set(direct[1]) == set(loss.active_terms(with_depth))
    _assert_same(direct, cached)


@pytest.mark.parametrize("terms", [("geom",), LOSS_TERMS])
@pytest.mark.parametrize("extent", ["none", "constructor", "per_call", "per_call_over_constructor"])
@pytest.mark.parametrize("max_distance", [None, 0.02])
@pytest.mark.parametrize("seed", [0, 7])
def test_geometric_options_agree_with_and_without_cache(perceptual, terms, extent, max_distance, seed):
    constructor_extent = {"constructor": EXTENT, "per_call_over_constructor": 10.0}.get(extent)
    per_call = EXTENT if extent.startswith("per_call") else None
    loss = SelfLoss(LossWeights().only(*terms), perceptual, geom_max_points=300, geom_max_distance=max_distance,
                    geom_max_extent=constructor_extent)
    x = _inputs(True)
    direct, cached = _both_ways(loss, x, seed, per_call)
    _assert_same(direct, cached)
    if extent != "none":  # the extent must have had an effect, else the comparison above proves nothing about it
        plain = SelfLoss(LossWeights().only(*terms), perceptual, 300, max_distance)(x, seed=seed)
        assert not torch.equal(direct[1]["geom"], plain[1]["geom"])


def test_a_per_call_extent_with_a_cache_is_refused(perceptual):
    loss = SelfLoss(LossWeights().only("geom"), perceptual, 300)
    x = _inputs(True)
    cache = loss.prepare(x.sensor_rgb, x.target_mask, x.sensor_depth, x.K)
    with pytest.raises(ValueError, match="geom_max_extent"):
        loss(x, cache=cache, geom_max_extent=EXTENT)


def test_a_per_window_point_cap_equals_a_module_with_that_cap(perceptual):
    """``prepare(geom_max_points=N)`` caps both clouds of that window at N: the same loss as a module built with N."""
    x = _inputs(True)
    loss = SelfLoss(LossWeights().only("geom"), perceptual, geom_max_points=300)
    small = SelfLoss(LossWeights().only("geom"), perceptual, geom_max_points=60)
    cache = loss.prepare(x.sensor_rgb, x.target_mask, x.sensor_depth, x.K, 3, geom_max_points=60)
    assert all(len(c.points) <= 60 for c in cache.clouds)
    capped = loss(x, seed=3, cache=cache)
    _assert_same(capped, small(x, seed=3))
    assert not torch.equal(capped[1]["geom"], loss(x, seed=3)[1]["geom"])  # the cap had an effect
    assert cache.select([0]).geom_max_points == 60
