import warnings

import pytest
import torch
import torch.nn.functional as F

from poserefine.io.weights import WeightsMissingWarning
from poserefine.losses import AlexNetFeatures, PerceptualLoss, load_alexnet, perceptual_loss


def test_missing_weights_disable_the_term_with_a_warning(tmp_path):
    with pytest.warns(WeightsMissingWarning, match="perceptual loss disabled"):
        assert load_alexnet(tmp_path / "nope.pth") is None
    with pytest.warns(WeightsMissingWarning):
        loss = PerceptualLoss(tmp_path / "nope.pth")
    assert not loss.available
    x = torch.rand(2, 3, 64, 64)
    assert torch.equal(loss(x, x, torch.ones(2, 64, 64)), torch.zeros(2))


def test_loads_a_torchvision_style_state_dict(tmp_path):
    torch.manual_seed(0)
    net = AlexNetFeatures()
    # torchvision's file also holds classifier weights: they must be ignored
    state = {k: v for k, v in net.state_dict().items()}
    state["classifier.1.weight"] = torch.zeros(4096, 9216)
    path = tmp_path / "alexnet-owt-test.pth"
    torch.save(state, path)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        loaded = load_alexnet(path)
    assert all(torch.equal(a, b) for a, b in zip(loaded.state_dict().values(), net.state_dict().values()))
    assert not any(p.requires_grad for p in loaded.parameters())
    feats = loaded(torch.rand(1, 3, 128, 128))
    assert [f.shape[1] for f in feats] == [64, 192, 384, 256, 256]


def test_perceptual_value_identity_and_gradient(tmp_path):
    torch.manual_seed(0)
    path = tmp_path / "w.pth"
    torch.save(AlexNetFeatures().state_dict(), path)
    net = load_alexnet(path)
    x = torch.rand(1, 3, 128, 128)
    mask = torch.ones(1, 128, 128)
    assert perceptual_loss(net, x, x, mask).item() == pytest.approx(0.0, abs=1e-6)
    y = torch.rand(1, 3, 128, 128, requires_grad=True)
    loss = perceptual_loss(net, x, y, mask)
    # each layer's unit vectors differ by at most 2 in norm: 0 <= loss <= 4 per layer
    assert 0.0 < loss.item() <= 20.0
    loss.sum().backward()
    assert y.grad.abs().sum() > 0


def test_bad_weights_file(tmp_path):
    path = tmp_path / "bad.pth"
    torch.save({"features.0.weight": torch.zeros(1)}, path)
    with pytest.warns(WeightsMissingWarning):
        assert load_alexnet(path) is None


def test_cached_sensor_features_give_the_same_loss(tmp_path):
    from poserefine.losses.perceptual import sensor_features

    torch.manual_seed(1)
    path = tmp_path / "w.pth"
    torch.save(AlexNetFeatures().state_dict(), path)
    net = load_alexnet(path)
    x, y = torch.rand(2, 3, 96, 96), torch.rand(2, 3, 96, 96)
    mask = (torch.rand(2, 96, 96) > 0.3).float()
    direct = perceptual_loss(net, x, y, mask)
    cached = perceptual_loss(net, x, y, mask, sensor_features(net, x, mask))
    assert torch.allclose(direct, cached, rtol=1e-5)


def test_perceptual_input_averages_blocks_and_keeps_small_images():
    from poserefine.losses import perceptual_input

    x = torch.rand(2, 3, 128, 96)
    small = perceptual_input(x, 64)
    assert small.shape == (2, 3, 64, 48)
    assert torch.allclose(small, x.reshape(2, 3, 64, 2, 48, 2).mean((3, 5)), atol=1e-6)  # 2 x 2 block means
    odd = torch.rand(1, 3, 100, 75)  # no whole blocks: area interpolation
    assert torch.allclose(perceptual_input(odd, 64), F.interpolate(odd, size=(64, 48), mode="area"))
    assert perceptual_input(x, 128) is x and perceptual_input(x, None) is x


def test_a_perceptual_size_compares_the_averaged_images(tmp_path):
    from poserefine.losses import perceptual_input
    from poserefine.losses.perceptual import sensor_features

    torch.manual_seed(2)
    path = tmp_path / "w.pth"
    torch.save(AlexNetFeatures().state_dict(), path)
    net = load_alexnet(path)
    x, mask = torch.rand(1, 3, 256, 256), (torch.rand(1, 256, 256) > 0.2).float()
    y = torch.rand(1, 3, 256, 256, requires_grad=True)
    at64 = perceptual_loss(net, x, y, mask, size=64)
    by_hand = perceptual_loss(net, perceptual_input(x * mask[:, None], 64), perceptual_input(y, 64),
                              torch.ones(1, 64, 64))
    assert torch.allclose(at64, by_hand, rtol=1e-5)
    cached = perceptual_loss(net, x, y, mask, sensor_features(net, x, mask, 64), size=64)
    assert torch.allclose(at64, cached, rtol=1e-5)
    at64.sum().backward()
    assert y.grad.shape == y.shape and y.grad.abs().sum() > 0
    assert not torch.allclose(at64, perceptual_loss(net, x, y, mask))  # not the full-resolution value


def test_a_perceptual_size_below_alexnets_reach_is_refused():
    from poserefine.losses import SelfLoss

    with pytest.raises(ValueError, match="perceptual_size must be at least 32"):
        SelfLoss(perceptual_size=16)
