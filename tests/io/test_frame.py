import json

import cv2
import numpy as np
import pytest

from poserefine.errors import InputError
from poserefine.io.frame import Frame, load_camera, load_depth, load_frame, load_mask, load_rgb, parse_K
from tests.conftest import YCBV

SCENE = YCBV / "test" / "000001"


def test_sample_frame_loads_in_metres():
    cam = load_camera(SCENE / "scene_camera.json")
    assert cam.depth_scale == 0.1
    assert cam.K[0, 0] == 1066.778 and cam.K[1, 2] == 241.3109
    frame = load_frame(SCENE / "rgb" / "000001.png", cam.K, SCENE / "depth" / "000001.png", cam.depth_scale)
    raw = cv2.imread(str(SCENE / "depth" / "000001.png"), cv2.IMREAD_UNCHANGED)
    assert raw.dtype == np.uint16
    v, u = np.argwhere(raw > 0)[0]
    # PNG value x depth_scale = mm; the library is in metres
    assert frame.depth[v, u] == pytest.approx(raw[v, u] * 0.1e-3, rel=1e-6)
    assert frame.rgb.shape == (480, 640, 3) and frame.rgb.dtype == np.uint8
    assert (frame.depth[raw == 0] == 0).all()


def test_rgb_is_rgb_order(tmp_path):
    img = np.zeros((4, 4, 3), np.uint8)
    img[..., 2] = 200  # BGR red for OpenCV
    cv2.imwrite(str(tmp_path / "red.png"), img)
    assert load_rgb(tmp_path / "red.png")[0, 0].tolist() == [200, 0, 0]


def test_missing_rgb_names_the_file(tmp_path):
    with pytest.raises(InputError, match="RGB image not found") as err:
        load_rgb(tmp_path / "missing.png")
    assert "missing.png" in str(err.value)


def test_undecodable_image(tmp_path):
    p = tmp_path / "junk.png"
    p.write_bytes(b"not a png")
    with pytest.raises(InputError, match="cannot decode depth image"):
        load_depth(p)


def test_depth_of_another_size_than_rgb(tmp_path):
    cv2.imwrite(str(tmp_path / "rgb.png"), np.zeros((48, 64, 3), np.uint8))
    cv2.imwrite(str(tmp_path / "depth.png"), np.full((24, 32), 1000, np.uint16))
    with pytest.raises(InputError, match=r"depth image is 32x24 but the RGB image .* is 64x48") as err:
        load_frame(tmp_path / "rgb.png", np.diag([500.0, 500.0, 1.0]), tmp_path / "depth.png")
    assert "depth.png" in str(err.value)


def test_all_zero_depth(tmp_path):
    cv2.imwrite(str(tmp_path / "depth.png"), np.zeros((24, 32), np.uint16))
    with pytest.raises(InputError, match="all zeros") as err:
        load_depth(tmp_path / "depth.png", 1.0)
    assert "depth.png" in str(err.value)


def test_colour_image_as_depth(tmp_path):
    cv2.imwrite(str(tmp_path / "depth.png"), np.ones((24, 32, 3), np.uint8))
    with pytest.raises(InputError, match="one channel"):
        load_depth(tmp_path / "depth.png")


def test_empty_mask_and_wrong_mask_size(tmp_path):
    cv2.imwrite(str(tmp_path / "m.png"), np.zeros((24, 32), np.uint8))
    with pytest.raises(InputError, match="mask is empty"):
        load_mask(tmp_path / "m.png")
    assert not load_mask(tmp_path / "m.png", allow_empty=True).any()
    cv2.imwrite(str(tmp_path / "m2.png"), np.full((24, 32), 255, np.uint8))
    with pytest.raises(InputError, match="mask is 32x24, expected 64x48"):
        load_mask(tmp_path / "m2.png", shape=(48, 64))


def test_camera_json_forms(tmp_path):
    (tmp_path / "a.json").write_text(json.dumps({"fx": 500, "fy": 501, "cx": 320, "cy": 240, "depth_scale": 1.0}))
    (tmp_path / "b.json").write_text(json.dumps({"K": [[500, 0, 320], [0, 501, 240], [0, 0, 1]]}))
    (tmp_path / "c.json").write_text(json.dumps({"3": {"cam_K": [500, 0, 320, 0, 501, 240, 0, 0, 1]}, "4": {"cam_K": [1, 0, 0, 0, 1, 0, 0, 0, 1]}}))
    a, b = load_camera(tmp_path / "a.json"), load_camera(tmp_path / "b.json")
    assert np.array_equal(a.K, b.K) and a.depth_scale == 1.0 and b.depth_scale is None
    assert np.array_equal(load_camera(tmp_path / "c.json", im_id=3).K, a.K)
    with pytest.raises(InputError, match="lists 2 images"):
        load_camera(tmp_path / "c.json")
    with pytest.raises(InputError, match="no entry for image 9"):
        load_camera(tmp_path / "c.json", im_id=9)
    (tmp_path / "d.json").write_text("{not json")
    with pytest.raises(InputError, match="not valid JSON"):
        load_camera(tmp_path / "d.json")


def test_parse_K():
    K = parse_K("1066.778,1067.487,312.9869,241.3109")
    assert K.tolist() == [[1066.778, 0, 312.9869], [0, 1067.487, 241.3109], [0, 0, 1]]
    with pytest.raises(InputError, match="fx,fy,cx,cy"):
        parse_K("1,2,3")
    with pytest.raises(InputError, match="not a valid pinhole"):
        parse_K("-5,5,1,1")


def test_frame_rejects_bad_K():
    with pytest.raises(InputError, match="3x3"):
        Frame(np.zeros((4, 4, 3), np.uint8), np.eye(2))
