"""overlay.png: a legend on a filled box scaled with the image, and each pose's rendered silhouette contour.

The contour is checked against a silhouette computed without the renderer: Open3D ray casting through every pixel
centre of the camera.
"""

import cv2
import numpy as np
import pytest

from poserefine.geometry.pose import Pose
from poserefine.runs.demo import demo_initial_pose
from poserefine.viz.overlay import COLORS, PoseLayer, box_edges, draw_pose_overlay, line_scale
from tests.conftest import FOAM_BRICK

MUG = 14


@pytest.fixture(scope="module")
def sample(ycbv):
    frame = ycbv.load_frame(1, 1)
    gt = {i.obj_id: i.pose for i in ycbv.instances(1, 1)}
    return frame, gt


def _scaled_K(K: np.ndarray, width: int, height: int) -> np.ndarray:
    K = np.asarray(K, np.float64).copy()
    K[0] *= width / 640
    K[1] *= height / 480
    return K


def _refined_ish(gt: Pose) -> Pose:
    """Near the truth (3 deg about the model z axis, 7 mm): a refined pose's typical residual."""
    a = np.deg2rad(3.0)
    Rz = np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]])
    return Pose(gt.R @ Rz, gt.t + np.array([0.004, -0.003, 0.005]))


def _layers(gt: Pose) -> list[PoseLayer]:
    return [PoseLayer("gt", gt), PoseLayer("init", demo_initial_pose(gt)), PoseLayer("refined", _refined_ish(gt))]


def _raycast_mask(mesh, pose: Pose, K: np.ndarray, width: int, height: int) -> np.ndarray:
    """Pixels whose centre ray hits the posed mesh (Open3D), ``(H, W)`` bool."""
    import open3d as o3d

    verts = (np.asarray(mesh.vertices, np.float64) @ pose.R.T + pose.t).astype(np.float32)
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(verts), o3d.core.Tensor(np.asarray(mesh.faces, np.uint32)))
    u, v = np.meshgrid(np.arange(width) + 0.5, np.arange(height) + 0.5)
    dirs = np.stack([u, v, np.ones_like(u)], -1).reshape(-1, 3) @ np.linalg.inv(K).T
    rays = np.concatenate([np.zeros_like(dirs), dirs], 1).astype(np.float32)
    hits = scene.cast_rays(o3d.core.Tensor(rays))["t_hit"].numpy()
    return np.isfinite(hits).reshape(height, width)


def _boundary(mask: np.ndarray) -> np.ndarray:
    """The mask's pixels with a 4-neighbour outside it."""
    m = mask.astype(np.uint8)
    return (m - cv2.erode(m, np.ones((3, 3), np.uint8), borderType=cv2.BORDER_CONSTANT, borderValue=0)) > 0


def _distance_to(pixels: np.ndarray) -> np.ndarray:
    """Euclidean distance of every pixel to the nearest of ``pixels``."""
    return cv2.distanceTransform((~pixels).astype(np.uint8), cv2.DIST_L2, cv2.DIST_MASK_PRECISE)


def _box_pixels(mesh, pose: Pose, K: np.ndarray, width: int, height: int, grow: int) -> np.ndarray:
    """Pixels within ``grow`` of the projected 3D box's edges (numpy projection, not the overlay's)."""
    cam = mesh.bbox_corners.astype(np.float64) @ pose.R.T + pose.t
    uv = cam @ np.asarray(K, np.float64).T
    uv = uv[:, :2] / uv[:, 2:] - 0.5
    img = np.zeros((height, width), np.uint8)
    for a, b in box_edges:
        cv2.line(img, tuple(int(x) for x in np.round(uv[a])), tuple(int(x) for x in np.round(uv[b])), 1, 2 * grow + 1)
    return img > 0


def _near_color(img: np.ndarray, rgb, tol: float = 60.0) -> np.ndarray:
    return np.linalg.norm(img.astype(np.float32) - np.asarray(rgb, np.float32), axis=-1) < tol


def _legend_box(white_overlay: np.ndarray) -> tuple[int, int, int, int]:
    """The legend's box on a white picture: the bounding box of the changed pixels in the top-left ninth (the
    sample's objects are in the right half)."""
    h, w = white_overlay.shape[:2]
    changed = (white_overlay[: h // 3, : w // 3] != 255).any(-1)
    ys, xs = np.nonzero(changed)
    return xs.min(), ys.min(), xs.max() + 1, ys.max() + 1


@pytest.mark.parametrize("obj_id", [FOAM_BRICK, MUG])
@pytest.mark.parametrize("which", [0, 1])
def test_the_contour_lies_on_the_silhouette_boundary(ycbv, sample, obj_id, which):
    """One pose on a black picture, no blend and no legend: every pixel drawn off the 3D box lies within 2 px of the
    boundary of the ray-cast silhouette, and the drawn contour covers that boundary."""
    frame, gt = sample
    mesh = ycbv.mesh(obj_id)
    h, w = frame.rgb.shape[:2]
    layer = _layers(gt[obj_id])[which]
    out = draw_pose_overlay(np.zeros_like(frame.rgb), mesh, frame.K, [layer], alpha=0.0, legend=False)
    boundary = _boundary(_raycast_mask(mesh, layer.pose, frame.K, w, h))
    assert boundary.sum() > 300
    drawn = out.max(-1) > 60  # leaves out the faintest anti-aliasing
    # the drawn pixels are the layer's colour, scaled by anti-aliasing on black
    hue = out[drawn].astype(np.float32) / out[drawn].max(-1, keepdims=True)
    assert np.abs(hue - np.asarray(layer.rgb, np.float32) / max(layer.rgb)).max(-1).mean() < 0.1
    box = _box_pixels(mesh, layer.pose, frame.K, w, h, grow=3)
    contour = drawn & ~box
    dist = _distance_to(boundary)[contour]
    assert contour.sum() > 0.8 * boundary.sum() and dist.max() <= 2.0, (contour.sum(), dist.max())
    covered = _distance_to(contour)[boundary & ~box] <= 1.5
    assert covered.mean() > 0.98, covered.mean()


def test_every_pose_has_its_contour_in_its_colour_on_the_photo(ycbv, sample):
    """The overlay of the sample as the refine command draws it: ground truth, initial and refined each have pixels
    of their colour along their own ray-cast silhouette boundary (later layers hide parts of earlier ones)."""
    frame, gt = sample
    mesh = ycbv.mesh(FOAM_BRICK)
    h, w = frame.rgb.shape[:2]
    layers = _layers(gt[FOAM_BRICK])
    out = draw_pose_overlay(frame.rgb, mesh, frame.K, layers, blend_label="refined")
    for layer, min_share in zip(layers, (0.6, 0.9, 0.95)):
        boundary = _boundary(_raycast_mask(mesh, layer.pose, frame.K, w, h))
        near = _distance_to(_near_color(out, layer.rgb))[boundary] <= 1.0
        assert near.mean() >= min_share, (layer.label, near.mean())
        assert layer.rgb == COLORS[layer.label]


def test_lines_are_wider_on_a_larger_picture(ycbv, sample):
    """The contour's band is about 2.25x as wide at 1920 x 1080 as at 640 x 480 (min(H, W) / 480)."""
    frame, gt = sample
    mesh = ycbv.mesh(MUG)
    bands = []
    for w, h in ((640, 480), (1920, 1080)):
        K = _scaled_K(frame.K, w, h)
        out = draw_pose_overlay(np.zeros((h, w, 3), np.uint8), mesh, K, [PoseLayer("gt", gt[MUG])], alpha=0.0,
                                legend=False)
        boundary = _boundary(_raycast_mask(mesh, gt[MUG], K, w, h))
        contour = (out.max(-1) > 60) & ~_box_pixels(mesh, gt[MUG], K, w, h, grow=int(3 * line_scale(h, w)))
        bands.append(contour.sum() / boundary.sum())
    assert 1.8 < bands[1] / bands[0] < 3.2, bands


def test_the_legend_is_a_filled_box_scaled_with_the_picture(ycbv, sample):
    """On an all-white and an all-black picture the legend's box holds dark and light pixels (dark box, white
    names, each layer's colour as a line sample), and its height grows with min(H, W) / 480."""
    frame, gt = sample
    mesh = ycbv.mesh(FOAM_BRICK)
    layers = _layers(gt[FOAM_BRICK])
    heights, text_heights = [], []
    for w, h in ((640, 480), (1920, 1080)):
        K = _scaled_K(frame.K, w, h)
        white = draw_pose_overlay(np.full((h, w, 3), 255, np.uint8), mesh, K, layers)
        black = draw_pose_overlay(np.zeros((h, w, 3), np.uint8), mesh, K, layers)
        x0, y0, x1, y1 = _legend_box(white)
        assert x0 > 0 and y0 > 0  # a margin from the border
        for img in (white, black):
            region = img[y0:y1, x0:x1]
            dark, light = (region.max(-1) < 90).mean(), (region.min(-1) > 200).mean()
            assert dark > 0.5 and light > 0.03, (w, dark, light)  # a dark box with white names on it
            for layer in layers:
                assert _near_color(region, layer.rgb, 40).sum() > 10 * line_scale(h, w) ** 2, layer.label
        rows = np.nonzero((black[y0:y1, x0:x1].min(-1) > 200).any(1))[0]  # rows of white text
        heights.append(y1 - y0)
        text_heights.append(rows.max() - rows.min() + 1)
    assert 2.0 < heights[1] / heights[0] < 2.6, heights  # 1080 / 480 = 2.25
    assert 2.0 < text_heights[1] / text_heights[0] < 2.6, text_heights
    assert text_heights[1] > 80  # three names at 1920 x 1080, each over 20 px high


def test_the_legend_moves_off_an_object_in_its_corner(ycbv, sample):
    """An object in the top-left corner: the legend takes another corner, leaving the object's contour visible."""
    frame, gt = sample
    mesh = ycbv.mesh(FOAM_BRICK)
    pose = gt[FOAM_BRICK]
    K = frame.K.astype(np.float64).copy()
    uv = K @ pose.t
    K[0, 2] -= uv[0] / uv[2] - 40  # the brick's centre at (40, 40)
    K[1, 2] -= uv[1] / uv[2] - 40
    img = np.full((480, 640, 3), 255, np.uint8)
    out = draw_pose_overlay(img, mesh, K, [PoseLayer("gt", pose)], alpha=0.0)
    assert (out[:100, 540:] != 255).any(-1).mean() > 0.3  # the legend at the top right
