"""A crop is a change of K: it must reproduce the full render's pixels (scale 1) or its resampling (scale != 1)."""

from __future__ import annotations

import torch
import torch.nn.functional as F

from poserefine.render import render_mesh


def test_integer_crop_at_scale_one_equals_full_render_region(brick, brick_gt_pose, camera_K):
    R, t = (torch.tensor(x) for x in brick_gt_pose)
    full = render_mesh(brick, R, t, camera_K, 640, 480)
    rows, cols = torch.nonzero(full.hard_mask[0], as_tuple=True)
    # a window that cuts through the object, so the window border crosses the silhouette and its soft band
    x0, y0, s = int(cols.min()) + 20, int(rows.min()) - 10, 160
    crop = render_mesh(brick, R, t, camera_K, 640, 480, crop=(x0, y0, s, s), size=s)
    region = (slice(None), slice(y0, y0 + s), slice(x0, x0 + s))
    assert crop.hard_mask.sum() > 10000 and crop.hard_mask.sum() == full.hard_mask[region].sum()
    same = crop.face_index == full.face_index[region]
    assert same.float().mean() > 0.9995
    both = same & crop.hard_mask
    assert (crop.depth - full.depth[region])[both].abs().max() < 1e-9
    assert (crop.rgb - full.rgb[:, :, y0 : y0 + s, x0 : x0 + s]).permute(0, 2, 3, 1)[both].abs().max() < 1e-6
    assert (crop.soft_mask - full.soft_mask[region]).abs().max() < 1e-6
    assert torch.allclose(crop.K[0], torch.tensor(camera_K) - torch.tensor([[0, 0, x0], [0, 0, y0], [0, 0, 0.0]]))


def test_scaled_crop_matches_resampled_full_render(brick, brick_gt_pose, camera_K):
    """Box 2S x 2S rendered at S: each crop pixel centre is the corner of a 2x2 block of full pixels."""
    R, t = (torch.tensor(x) for x in brick_gt_pose)
    full = render_mesh(brick, R, t, camera_K, 640, 480)
    rows, cols = torch.nonzero(full.hard_mask[0], as_tuple=True)
    x0, y0, S = int(cols.min()) - 12, int(rows.min()) - 12, 96
    crop = render_mesh(brick, R, t, camera_K, 640, 480, crop=(x0, y0, 2 * S, 2 * S), size=S)
    block = (slice(None), slice(y0, y0 + 2 * S), slice(x0, x0 + 2 * S))
    coverage = F.avg_pool2d(full.hard_mask[block].double()[:, None], 2)[:, 0]
    mask = crop.hard_mask
    # pixels fully inside or outside the silhouette at full resolution must agree exactly
    assert (mask[coverage == 1]).all() and not (mask[coverage == 0]).any()
    decided = (coverage == 1) | (coverage == 0)
    assert decided.float().mean() > 0.95
    # depth: a smooth surface, so the crop equals the block average up to curvature within one full pixel
    depth_avg = F.avg_pool2d(full.depth[block][:, None], 2)[:, 0]
    inner = coverage == 1
    assert (crop.depth - depth_avg)[inner].abs().median() < 1e-4
    rgb_avg = F.avg_pool2d(full.rgb[:, :, y0 : y0 + 2 * S, x0 : x0 + 2 * S], 2)
    assert (crop.rgb - rgb_avg).permute(0, 2, 3, 1)[inner].abs().mean() < 0.01
    # the soft mask's sigma is in output pixels, so the crop's blur spans twice as many full-image pixels
    out_band = (crop.soft_mask > 0.05) & ~mask
    full_band = (full.soft_mask[block] > 0.05) & ~full.hard_mask[block]
    ratio = out_band.sum().item() * 4 / full_band.sum().item()
    assert 1.6 < ratio < 2.4
