"""The render-and-compare window: the box rule, the torch crop against cv2's ``crop_image``, the two constructors
against each other, and ``compare``."""

import numpy as np
import pytest
import torch

from poserefine.geometry.image import crop_image, mask_bbox
from poserefine.losses import LossWeights, SelfLoss
from poserefine.refine import ComparisonWindow, RefineConfig, Refiner, compare, crop_windows, window_box
from poserefine.refine.window import _tensor_mask_boxes
from poserefine.render.mesh_data import cached_render_mesh
from poserefine.render.silhouette import DIBR_SIGMA_PX2

FAST = LossWeights(perceptual=0.0)


def _boxes(rng: np.random.Generator, n: int, dyadic: bool) -> list[tuple[int, tuple[float, ...]]]:
    """``(S, box)`` pairs; dyadic ones (quarter-pixel corners, sides a power-of-two multiple of S) put sample points
    exactly on pixel edges, as ``square_crop_box`` of integer mask boxes does."""
    out = []
    for _ in range(n):
        S = int(rng.choice([64, 100, 176, 256]))
        if dyadic:
            x0, y0 = (float(rng.integers(-60, 140)) + float(rng.choice([0, 0.25, 0.5, 0.75])) for _ in range(2))
            side = float(S * rng.choice([0.5, 1.0, 1.5, 2.0, 3.0]))
        else:
            x0, y0 = (float(v) for v in rng.uniform(-60, 140, 2))
            side = float(rng.uniform(20, 300))
        out.append((S, (x0, y0, side, side)))
    return out


def test_window_box_is_the_square_around_the_union_of_the_boxes():
    # union of (10, 20, 40, 20) and (30, 10, 40, 20): x 10..70, y 10..40, larger side 60 -> side 90 around (40, 25)
    assert window_box((10, 20, 40, 20), (30, 10, 40, 20), 1.5) == pytest.approx((-5.0, -20.0, 90.0, 90.0))
    # fine-tuning's case, no initial silhouette: the official 1.5 x crop of M^P's box
    assert window_box((10, 20, 40, 20), None, 1.5) == pytest.approx((0.0, 0.0, 60.0, 60.0))
    assert window_box(None, (10, 20, 40, 20), 2.0) == pytest.approx((-10.0, -10.0, 80.0, 80.0))
    with pytest.raises(ValueError, match="empty"):
        window_box(None, None)


def test_tensor_mask_boxes_equal_mask_bbox():
    rng = np.random.default_rng(0)
    masks = np.zeros((5, 40, 60), bool)
    for m in masks:
        x, y = rng.integers(0, 50), rng.integers(0, 30)
        m[y : y + rng.integers(1, 10), x : x + rng.integers(1, 10)] = True
        m[rng.integers(0, 40), rng.integers(0, 60)] = True  # a stray pixel widens the box
    assert _tensor_mask_boxes(torch.from_numpy(masks)) == [mask_bbox(m) for m in masks]
    with pytest.raises(ValueError, match="empty"):
        _tensor_mask_boxes(torch.zeros(1, 4, 4, dtype=torch.bool))


def test_nearest_crop_equals_crop_image():
    rng = np.random.default_rng(1)
    H, W = 120, 160
    image = rng.random((H, W)).astype(np.float32)
    t = torch.from_numpy(image)[None, None]
    for S, box in _boxes(rng, 60, dyadic=False):
        got = crop_windows(t, [box], S, nearest=True)[0, 0].numpy()
        assert np.array_equal(got, crop_image(image, box, S, nearest=True)), (S, box)
    # on pixel edges both take the right / lower pixel; only a point exactly on the far image edge may differ (cv2
    # reads it sometimes as the last pixel, here it is outside)
    for S, box in _boxes(rng, 60, dyadic=True):
        differ = crop_windows(t, [box], S, nearest=True)[0, 0].numpy() != crop_image(image, box, S, nearest=True)
        centres = np.arange(S) + 0.5
        u, v = box[0] + centres * box[2] / S, box[1] + centres * box[3] / S
        on_far_edge = (u == W)[None, :] | (v == H)[:, None]
        assert not (differ & ~on_far_edge).any(), (S, box)


def test_bilinear_crop_matches_crop_image_within_float_rounding():
    H, W = 120, 160
    yy, xx = np.mgrid[0:H, 0:W]
    image = np.stack([np.sin(xx / 7.0) * np.cos(yy / 5.0), np.cos(xx / 11.0 + yy / 13.0), (xx + yy) / (H + W)], -1)
    image = image.astype(np.float32)
    t = torch.from_numpy(image).permute(2, 0, 1)[None]
    rng = np.random.default_rng(2)
    # both sample the same points (values differ by float32 rounding, ~1e-6 here); shrinking by more than 1.5
    # box-blurs first in both, with cv2's reflect-101 border
    cases = _boxes(rng, 20, dyadic=False) + _boxes(rng, 20, dyadic=True) + [(64, (-20.0, -30.0, 200.0, 200.0))]
    assert any(box[2] / S > 1.5 for S, box in cases)
    for S, box in cases:
        got = crop_windows(t, [box], S)[0].permute(1, 2, 0).numpy()
        assert np.abs(got - crop_image(image, box, S)).max() < 1e-4, (S, box)


def test_windows_from_tensors_match_windows_from_the_frame(case):
    frame, mesh, inst, mask = case
    loss = SelfLoss(FAST, None, 500)
    masks = [mask, np.roll(mask, (30, -40), (0, 1))]
    a = ComparisonWindow.from_frame(frame, masks, None, 176, 1.5, loss, seed=3)
    image = torch.from_numpy(frame.rgb).permute(2, 0, 1).float().div(255.0)
    b = ComparisonWindow.from_tensors(
        image[None].expand(2, -1, -1, -1), torch.from_numpy(frame.depth)[None].expand(2, -1, -1),
        torch.as_tensor(frame.K, dtype=torch.float32)[None].expand(2, -1, -1), torch.from_numpy(np.stack(masks)),
        176, 1.5, loss, seed=3)
    assert a.boxes == b.boxes and torch.equal(a.K, b.K)
    assert torch.equal(a.target_mask, b.target_mask) and torch.equal(a.sensor_depth, b.sensor_depth)
    # cv2 interpolates the uint8 frame and rounds to uint8; the torch crop interpolates the float image
    assert (a.sensor_rgb - b.sensor_rgb).abs().max() <= 1.0 / 255.0 + 1e-6
    rmesh = cached_render_mesh(mesh, torch.device("cpu"))
    R = torch.as_tensor(np.stack([inst.pose.R] * 2), dtype=torch.float32)
    t = torch.as_tensor(np.stack([inst.pose.t] * 2), dtype=torch.float32)
    total_a, terms_a, _ = compare(a, rmesh, R, t, loss, seed=3)
    total_b, terms_b, _ = compare(b, rmesh, R, t, loss, seed=3)
    assert set(terms_a) == set(terms_b) == {"mask", "ab", "ms_ssim", "geom"}
    assert torch.allclose(total_a, total_b, rtol=1e-3)


@pytest.mark.parametrize("coarse", [None, 88])
def test_compare_is_the_refiners_evaluation(case, coarse):
    """The refiner's first evaluation is compare() in its window: the full-size one, or with a coarse stage the same
    box at the coarse size with the silhouette blur scaled to its pixels."""
    frame, mesh, inst, mask = case
    # a coarse stage needs room for two schedule windows at full size after it (17 > 2 x 8 steps)
    cfg = RefineConfig(iters=0 if coarse is None else 17, weights=FAST, seed=5, crop_size=176,
                       coarse_crop_size=coarse, aggregate="nearest", hypotheses=1)
    refiner = Refiner(cfg)
    res = refiner.refine(frame, mesh, inst.pose, mask)
    size = 176 if coarse is None else coarse
    sigma = None if coarse is None else DIBR_SIGMA_PX2 * (coarse / 176) ** 2
    assert res.iterations[0].stage == ("fine" if coarse is None else "coarse")
    rmesh = cached_render_mesh(mesh, torch.device("cpu"))
    R = torch.as_tensor(inst.pose.R, dtype=torch.float32)[None]
    t = torch.as_tensor(inst.pose.t, dtype=torch.float32)[None]
    # the refiner's window: M^P joined with the initial silhouette, the object's occlusion test
    window = ComparisonWindow.from_frame(frame, [mask], [_silhouette(rmesh, R, t, frame)], size, cfg.crop_scale,
                                         refiner.loss, cfg.seed, silhouette_sigma=sigma,
                                         geom_max_points=cfg.coarse_geom_max_points, diameter=mesh.diameter)
    assert window.boxes == [res.crop_box]
    timings: dict[str, float] = {}
    total, terms, out = compare(window, rmesh, R, t, refiner.loss, cfg.seed, aggregate="nearest", timings=timings)
    assert out.rgb.shape == (1, 3, size, size) and {"render", "loss_mask", "loss_geom"} <= set(timings)
    assert float(total[0]) == res.iterations[0].total
    assert {k: float(v[0]) for k, v in terms.items()} == res.iterations[0].terms


def test_a_window_without_depth_drops_the_geometric_term(case):
    frame, mesh, inst, mask = case
    loss = SelfLoss(FAST, None, 500)
    image = torch.from_numpy(frame.rgb).permute(2, 0, 1).float().div(255.0)[None]
    window = ComparisonWindow.from_tensors(image, torch.zeros(1, frame.height, frame.width),
                                           torch.as_tensor(frame.K, dtype=torch.float32)[None],
                                           torch.from_numpy(mask)[None], 176, 1.5, loss)
    assert window.sensor_depth is None
    rmesh = cached_render_mesh(mesh, torch.device("cpu"))
    _, terms, _ = compare(window, rmesh, torch.as_tensor(inst.pose.R, dtype=torch.float32)[None],
                          torch.as_tensor(inst.pose.t, dtype=torch.float32)[None], loss)
    assert set(terms) == {"mask", "ab", "ms_ssim"}


def _silhouette(rmesh, R, t, frame) -> np.ndarray:
    from poserefine.render import render

    K = torch.as_tensor(frame.K, dtype=torch.float32)
    with torch.no_grad():
        return render(rmesh, R, t, K, frame.width, frame.height).hard_mask[0].numpy()


def test_a_selected_window_compares_as_the_rows_of_the_whole(case):
    """The refiner compares only the hypotheses still running: window.select(rows) gives those rows' losses."""
    from poserefine.geometry.pose import perturb_pose

    frame, mesh, inst, mask = case
    loss = SelfLoss(FAST, None, 300, soft_mask_target=True)
    poses = [perturb_pose(inst.pose, np.random.default_rng(s), (2, 6), (0.003, 0.01)) for s in range(3)]
    R = torch.as_tensor(np.stack([p.R for p in poses]), dtype=torch.float32)
    t = torch.as_tensor(np.stack([p.t for p in poses]), dtype=torch.float32)
    window = ComparisonWindow.from_frame(frame, [mask] * 3, None, 176, 1.5, loss, seed=3, occlusion_tolerance=0.01)
    rmesh = cached_render_mesh(mesh, torch.device("cpu"))
    total, terms, _ = compare(window, rmesh, R, t, loss, 3)
    part = window.select([2, 0])
    sub_total, sub_terms, _ = compare(part, rmesh, R[[2, 0]], t[[2, 0]], loss, 3)
    assert part.boxes == [window.boxes[2], window.boxes[0]] and len(part.cache.clouds) == 2
    assert torch.allclose(sub_total, total[[2, 0]], rtol=1e-5)
    assert set(sub_terms) == set(terms) == {"mask", "ab", "ms_ssim", "geom"}
    for name in terms:
        assert torch.allclose(sub_terms[name], terms[name][[2, 0]], rtol=1e-5, atol=1e-7), name
