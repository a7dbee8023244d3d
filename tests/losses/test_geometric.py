import numpy as np
import pytest
import torch

from poserefine.losses import chamfer_distance, geom_loss, nearest_neighbors


K = torch.tensor([[500.0, 0, 32], [0, 500.0, 32], [0, 0, 1]])


def _random_depths(B: int, side: int, seed: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Sensor and rendered depth ``(B, side, side)`` of 0.5-0.55 m noise, and a mask covering every pixel."""
    g = torch.Generator().manual_seed(seed)
    sensor = 0.5 + 0.05 * torch.rand(B, side, side, generator=g)
    rendered = 0.5 + 0.05 * torch.rand(B, side, side, generator=g)
    return sensor, rendered, torch.ones(B, side, side, dtype=torch.bool)


def brute_chamfer(a: np.ndarray, b: np.ndarray) -> float:
    d = np.linalg.norm(a[:, None] - b[None], axis=2)
    return d.min(1).mean() + d.min(0).mean()


def test_chamfer_matches_brute_force():
    rng = np.random.default_rng(0)
    a, b = rng.normal(size=(300, 3)), rng.normal(size=(200, 3)) + 0.1
    got = chamfer_distance(torch.from_numpy(a), torch.from_numpy(b)).item()
    assert got == pytest.approx(brute_chamfer(a, b), rel=1e-12)


def test_chamfer_of_shifted_dense_cloud_is_twice_the_shift():
    g = np.stack(np.meshgrid(np.linspace(0, 0.1, 40), np.linspace(0, 0.1, 40), indexing="ij"), -1).reshape(-1, 2)
    plane = np.c_[g, np.full(len(g), 0.5)]
    shifted = plane + [0, 0, 0.004]  # 4 mm off the plane, along its normal
    assert chamfer_distance(torch.from_numpy(plane), torch.from_numpy(shifted)).item() == pytest.approx(0.008, rel=1e-9)


def test_chamfer_gradcheck():
    rng = np.random.default_rng(1)
    a = torch.from_numpy(rng.normal(size=(30, 3))).requires_grad_(True)
    b = torch.from_numpy(rng.normal(size=(25, 3))).requires_grad_(True)
    assert torch.autograd.gradcheck(chamfer_distance, (a, b))


def test_outlier_threshold_drops_far_pairs():
    a = torch.zeros(10, 3)
    b = torch.zeros(11, 3)
    b[-1] = torch.tensor([1.0, 0, 0])  # one outlier 1 m away
    assert chamfer_distance(a, b).item() == pytest.approx(1 / 11)
    assert chamfer_distance(a, b, max_distance=0.05).item() == pytest.approx(0.0)


def test_nearest_neighbors_cpu_matches_chunked_cdist():
    rng = np.random.default_rng(2)
    q, r = torch.from_numpy(rng.normal(size=(500, 3))), torch.from_numpy(rng.normal(size=(400, 3)))
    assert torch.equal(nearest_neighbors(q, r), torch.cdist(q, r).argmin(1))


def test_geom_loss_on_depth_images():
    sensor = torch.zeros(1, 64, 64)
    sensor[0, 16:48, 16:48] = 0.6
    mask = sensor > 0
    rendered = torch.zeros(1, 64, 64, requires_grad=True)
    with torch.no_grad():
        rendered[0, 16:48, 16:48] = 0.605
    loss = geom_loss(sensor, mask, rendered, mask, K, max_points=10_000)
    # same pixels, 5 mm deeper: the points move along their rays, about 5 mm each way
    assert loss.item() == pytest.approx(0.010, rel=0.02)
    loss.sum().backward()
    assert (rendered.grad[0, 16:48, 16:48] > 0).all()  # pull the render towards the camera
    # an empty rendered mask gives 0 without error
    assert geom_loss(sensor, mask, rendered.detach(), torch.zeros_like(mask), K).item() == 0.0


def test_geom_loss_subsampling_is_seeded():
    sensor, rendered, m = _random_depths(1, 64, seed=0)
    a = geom_loss(sensor, m, rendered, m, K, max_points=500, seed=3)
    b = geom_loss(sensor, m, rendered, m, K, max_points=500, seed=3)
    c = geom_loss(sensor, m, rendered, m, K, max_points=500, seed=4)
    assert a.item() == b.item() and a.item() != c.item()


@pytest.mark.parametrize("max_points", [5000, 500])  # below and above the 48 x 48 pixels: whole and subsampled clouds
def test_prepared_sensor_clouds_give_the_direct_loss(max_points):
    from poserefine.losses import sensor_clouds

    sensor, rendered, m = _random_depths(2, 48, seed=1)
    for seed, extent in ((0, None), (3, 0.02)):
        direct = geom_loss(sensor, m, rendered, m, K, max_points, seed=seed, max_extent=extent)
        clouds = sensor_clouds(sensor, m, K, max_points, seed, extent)
        assert torch.equal(direct, geom_loss(sensor, m, rendered, m, K, max_points, seed=seed, sensor=clouds))


def test_max_extent_drops_a_mask_spill_onto_the_background():
    from poserefine.losses import sensor_clouds

    sensor = torch.full((1, 64, 64), 1.0)  # a wall 1 m away
    sensor[0, 16:48, 16:48] = 0.6  # the object: a 4 cm square at 0.6 m
    obj = torch.zeros(1, 64, 64, dtype=torch.bool)
    obj[0, 16:48, 16:48] = True
    spill = obj.clone()
    spill[0, 16:48, 48:54] = True  # M^P reaches 6 px onto the wall: 16 % of its pixels
    rendered = torch.where(obj, sensor, torch.zeros_like(sensor))  # the render at the true pose
    exact = geom_loss(sensor, spill, rendered, obj, K, max_points=10_000)
    # the wall points are ~0.4 m from the object: they dominate the chamfer distance of a perfect pose
    assert exact.item() > 0.05
    robust = geom_loss(sensor, spill, rendered, obj, K, max_points=10_000, max_extent=0.1)
    assert robust.item() == pytest.approx(0.0, abs=1e-6)
    cloud = sensor_clouds(sensor, spill, K, 10_000, max_extent=0.1)[0].points
    assert len(cloud) == 32 * 32 and torch.allclose(cloud[:, 2], torch.tensor(0.6))
    # nothing is dropped from a cloud that lies within the extent
    assert len(sensor_clouds(sensor, obj, K, 10_000, max_extent=0.1)[0].points) == 32 * 32


def test_sample_pixels_keeps_cap_pixels_and_moves_by_at_most_two_when_the_mask_gains_one():
    from poserefine.losses.geometric import sample_pixels

    valid = torch.zeros(64, 64, dtype=torch.bool)
    valid[10:50, 12:52] = True  # 1600 pixels
    sample = sample_pixels(valid, 300, seed=2)
    assert int(sample.sum()) == 300 and not bool((sample & ~valid).any())
    assert torch.equal(sample, sample_pixels(valid, 300, seed=2))  # deterministic
    assert not torch.equal(sample, sample_pixels(valid, 300, seed=3))  # the seed chooses
    assert torch.equal(sample_pixels(valid, 5000), valid)  # fewer pixels than the cap: all of them
    for r, c in ((9, 20), (30, 52), (50, 51)):  # one pixel more, anywhere on the outline
        grown = valid.clone()
        grown[r, c] = True
        changed = int((sample_pixels(grown, 300, seed=2) ^ sample).sum())
        assert changed <= 2, changed


def test_equal_surfaces_in_equal_masks_give_zero_chamfer_after_subsampling():
    """Both clouds are sampled at the same pixels: the same depth in the same mask is a chamfer distance of 0, not
    the distance between two independent samples of one surface."""
    sensor, _, mask = _random_depths(1, 64, 0)
    loss = geom_loss(sensor, mask.float(), sensor.clone(), mask, K, max_points=500)
    assert float(loss[0]) == 0.0
    # and the sample does thin the clouds: another seed is another sample, still 0
    assert float(geom_loss(sensor, mask.float(), sensor.clone(), mask, K, max_points=500, seed=9)[0]) == 0.0
