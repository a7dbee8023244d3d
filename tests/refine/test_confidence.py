"""The confidence of a refined pose: silhouette IoU with M^P (occluded pixels left out), the share of M^P covered,
the surface distance, and the flag with its reason."""

import numpy as np
import pytest
import torch

from poserefine.refine.confidence import MAX_GEOM_DIAMETERS, MIN_IOU, assess
from poserefine.render import RenderOutput


def _render(masks: np.ndarray, depth: float = 0.5) -> RenderOutput:
    hard = torch.as_tensor(masks)
    z = torch.where(hard, torch.full(hard.shape, depth), torch.zeros(hard.shape))
    B, S, _ = hard.shape
    return RenderOutput(rgb=torch.zeros(B, 3, S, S), depth=z, soft_mask=hard.float(), hard_mask=hard,
                        face_index=torch.where(hard, 0, -1), K=torch.eye(3).expand(B, 3, 3))


def _square(x0: int, y0: int, side: int, size: int = 40) -> np.ndarray:
    m = np.zeros((size, size), bool)
    m[y0:y0 + side, x0:x0 + side] = True
    return m


def test_iou_coverage_and_flag_follow_their_definitions():
    target = _square(10, 10, 20)
    renders = np.stack([_square(10, 10, 20), _square(15, 10, 20), _square(10, 10, 10)])
    out = assess(_render(renders), torch.as_tensor(np.stack([target] * 3)).float(), None, [None] * 3, 0.1, None)
    # shifted by 5 px: 300 shared of 500 pixels; a quarter-size square inside the target: 100 / 400
    assert [c.iou for c in out] == pytest.approx([1.0, 300 / 500, 100 / 400])
    assert [c.explained for c in out] == pytest.approx([1.0, 300 / 400, 100 / 400])
    assert [c.flagged for c in out] == [False, True, True] and MIN_IOU > 0.6
    assert "IoU 0.60" in out[1].reason and out[0].reason == "" and out[0].geom_mm is None


def test_a_far_surface_is_flagged_with_depth():
    target = torch.as_tensor(_square(10, 10, 20)[None]).float()
    diameter = 0.1
    near, far = 0.5 * MAX_GEOM_DIAMETERS * diameter, 2.0 * MAX_GEOM_DIAMETERS * diameter
    out = assess(_render(np.stack([_square(10, 10, 20)] * 2)), target.expand(2, -1, -1), torch.full((2, 40, 40), 0.5),
                 [near, far], diameter, None)
    assert [c.flagged for c in out] == [False, True]
    assert out[1].geom_mm == pytest.approx(1e3 * far) and "surface distance" in out[1].reason


def test_pixels_the_sensor_shows_occluded_leave_the_silhouette():
    """M^P is the visible part; the render covers more where an occluder stands 10 cm in front: with depth and the
    occlusion tolerance those pixels do not count against the pose."""
    render = _square(10, 10, 20)
    target = render.copy()
    target[:, 20:] = False  # the right half is hidden by an occluder
    sensor = torch.full((1, 40, 40), 0.9)
    sensor[0, :, 20:] = 0.4  # in front of the object (0.5 m)
    tgt = torch.as_tensor(target[None]).float()
    plain = assess(_render(render[None]), tgt, None, [None], 0.1, None)[0]
    aware = assess(_render(render[None]), tgt, sensor, [None], 0.1, 0.01)[0]
    assert plain.iou == pytest.approx(0.5) and plain.flagged
    assert aware.iou == pytest.approx(1.0) and not aware.flagged
