"""BOP file formats: results CSV, scene files, image conventions and predicted masks, written and read back."""

import json

import cv2
import numpy as np
import pytest

from poserefine.errors import InputError
from poserefine.geometry.pose import Pose
from poserefine.io.bop_files import (
    PoseEstimate, camera_entry, decode_depth, encode_depth, gt_entry, parse_camera_entry, parse_gt_entry,
    read_mask_pred_info, read_results_csv, read_scene_entries, select_estimate, write_mask_pred_info,
    write_results_csv, write_scene_entries,
)


def test_results_csv_round_trip(tmp_path, ycbv):
    rng = np.random.default_rng(0)
    ests = []
    for inst in ycbv.instances(1, 1):
        ests.append(PoseEstimate(inst.scene_id, inst.im_id, inst.obj_id, inst.pose, score=float(rng.random()), time=1.25))
    ests.append(PoseEstimate(2, 7, 5, Pose(np.eye(3), [0.001, -0.002, 0.9]), score=0.5, time=-1))
    path = tmp_path / "res.csv"
    write_results_csv(path, ests)
    text = path.read_text().splitlines()
    assert text[0] == "scene_id,im_id,obj_id,score,R,t,time"
    fields = text[-1].split(",")
    assert fields[:4] == ["2", "7", "5", "0.5"] and fields[5].split() == ["1.0", "-2.0", "900.0"]
    assert len(fields[4].split()) == 9 and fields[6] == "-1.0"
    back = read_results_csv(path)
    assert len(back) == len(ests)
    for a, b in zip(ests, back):
        assert (a.scene_id, a.im_id, a.obj_id) == (b.scene_id, b.im_id, b.obj_id)
        assert a.score == b.score and a.time == b.time
        assert np.array_equal(a.pose.R, b.pose.R)
        assert np.allclose(a.pose.t, b.pose.t, rtol=0, atol=1e-15)


def test_results_csv_one_time_per_image(tmp_path):
    p = Pose(np.eye(3), [0, 0, 1])
    with pytest.raises(ValueError, match="different times"):
        write_results_csv(tmp_path / "r.csv", [PoseEstimate(1, 1, 1, p, time=1.0), PoseEstimate(1, 1, 2, p, time=2.0)])
    (tmp_path / "bad.csv").write_text("scene_id,im_id,obj_id,score,R,t,time\n"
                                      "1,1,1,1,1 0 0 0 1 0 0 0 1,0 0 1,1.0\n1,1,2,1,1 0 0 0 1 0 0 0 1,0 0 1,2.0\n")
    with pytest.raises(InputError, match="line 3: time 2.0 differs"):
        read_results_csv(tmp_path / "bad.csv")


@pytest.mark.parametrize(
    "body, problem",
    [
        ("scene,im\n", "header"),
        ("scene_id,im_id,obj_id,score,R,t,time\n1,1,1,1,1 0 0,0 0 1,1\n", "line 2: R needs 9 numbers"),
        ("scene_id,im_id,obj_id,score,R,t,time\n1,1,x,1,1 0 0 0 1 0 0 0 1,0 0 1,1\n", "line 2"),
        ("scene_id,im_id,obj_id,score,R,t,time\n1,1,1,1,1 0 0 0 1 0 0 0 1\n", "7 comma-separated"),
    ],
)
def test_malformed_results_csv(tmp_path, body, problem):
    (tmp_path / "r.csv").write_text(body)
    with pytest.raises(InputError, match=problem):
        read_results_csv(tmp_path / "r.csv")


def test_select_estimate():
    p = Pose(np.eye(3), [0, 0, 1])
    ests = [PoseEstimate(1, 1, 5, p, 0.2), PoseEstimate(1, 1, 5, p, 0.9), PoseEstimate(1, 2, 6, p)]
    assert select_estimate(ests, obj_id=5).score == 0.9
    with pytest.raises(InputError, match="select one"):
        select_estimate(ests)
    with pytest.raises(InputError, match="no pose"):
        select_estimate(ests, obj_id=7)
    assert select_estimate(ests[2:]).obj_id == 6


def test_scene_entries_and_poses_round_trip_in_millimetres(tmp_path):
    R = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    pose = Pose(R, [0.01, -0.02, 0.5])
    entry = gt_entry(21, pose)
    assert entry["cam_t_m2c"] == pytest.approx([10.0, -20.0, 500.0])  # the file holds mm
    path = tmp_path / "scene_gt.json"
    write_scene_entries(path, {10: [entry], 2: []})
    assert list(json.loads(path.read_text())) == ["2", "10"]  # image ids sorted as numbers
    back = read_scene_entries(path)
    obj_id, again = parse_gt_entry(back[10][0], path, "10", 0)
    assert obj_id == 21 and np.array_equal(again.R, R) and np.allclose(again.t, pose.t, rtol=0, atol=1e-15)
    assert read_scene_entries(tmp_path / "missing.json") == {}
    K = np.array([[500.0, 0, 320], [0, 501, 240], [0, 0, 1]])
    assert np.array_equal(parse_camera_entry(camera_entry(K, 0.1), path, 10)[0], K)
    assert parse_camera_entry({"cam_K": list(K.reshape(-1))}, path, 10)[1] is None
    with pytest.raises(InputError, match="image 3: missing or malformed cam_K"):
        parse_camera_entry({"cam_K": [1, 2]}, path, 3)


def test_depth_png_values_are_depth_scale_units_of_millimetres(tmp_path):
    depth = np.array([[0.0, 0.5], [1.23456, 7.0]], np.float32)  # 7 m is above 65535 x 0.1 mm: clipped
    raw = encode_depth(depth, 0.1)
    assert raw.dtype == np.uint16 and raw.tolist() == [[0, 5000], [12346, 65535]]
    cv2.imwrite(str(tmp_path / "d.png"), raw)
    back = decode_depth(cv2.imread(str(tmp_path / "d.png"), cv2.IMREAD_UNCHANGED), 0.1)
    assert back.dtype == np.float32 and back[1, 0] == pytest.approx(1.2346, abs=1e-6) and back[0, 0] == 0


def test_mask_predictions_round_trip(tmp_path):
    rng = np.random.default_rng(0)
    masks = [rng.random((6, 8)) > 0.5, rng.random((6, 8)) > 0.5]
    write_mask_pred_info(tmp_path, {4: [(21, 0, 0.75, masks[0]), (8, 1, 0.5, masks[1])]})
    info = read_mask_pred_info(tmp_path)
    assert [(e["obj_id"], e["pred_idx"], e["score"]) for e in info[4]] == [(21, 0, 0.75), (8, 1, 0.5)]
    assert info[4][1]["file"] == tmp_path / "mask_pred" / "000004_000001.png"
    png = cv2.imread(str(info[4][1]["file"]), cv2.IMREAD_UNCHANGED)
    assert set(np.unique(png)) <= {0, 255} and np.array_equal(png > 0, masks[1])
    assert read_mask_pred_info(tmp_path / "nothing") == {}


def test_models_info_symmetries_in_metres():
    from pathlib import Path

    from poserefine.io.bop_files import parse_models_info

    T = [-1, 0, 0, 10, 0, -1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1]  # 180 deg about z, 10 mm along x
    info = {"3": {"diameter": 50.0, "symmetries_discrete": [T],
                  "symmetries_continuous": [{"axis": [0, 0, 1], "offset": [0, 5, 0]}]}}
    obj = parse_models_info(info, Path("models_info.json"), Path("models"))[3]
    assert obj.diameter == pytest.approx(0.05)
    np.testing.assert_allclose(obj.symmetries_discrete[0][:3, 3], [0.01, 0, 0])
    np.testing.assert_allclose(obj.symmetries_continuous[0]["offset"], [0, 0.005, 0])


@pytest.mark.parametrize("entry,problem", [
    ({"symmetries_discrete": [[1, 0, 0]]}, "symmetries_discrete[0] must be 16 numbers"),
    ({"symmetries_discrete": [["a"] * 16]}, "symmetries_discrete[0] must be 16 numbers"),
    ({"symmetries_continuous": [{"offset": [0, 0, 0]}]}, "symmetries_continuous[0] needs a non-zero 3-number 'axis'"),
    ({"symmetries_continuous": [{"axis": [0, 0, 0]}]}, "symmetries_continuous[0] needs a non-zero"),
    ({"symmetries_continuous": [{"axis": [0, 0, 1], "offset": [1]}]}, "symmetries_continuous[0] needs"),
    ({"symmetries_continuous": ["z"]}, "symmetries_continuous[0] needs"),
])
def test_malformed_symmetry_names_the_file_and_the_object(tmp_path, entry, problem):
    from poserefine.io.bop_files import parse_models_info

    path = tmp_path / "models_info.json"
    with pytest.raises(InputError) as err:
        parse_models_info({"7": {"diameter": 10.0, **entry}}, path, tmp_path)
    assert err.value.source == str(path) and f"object 7: {problem}" in err.value.problem


def test_test_targets_round_trip_and_malformed(tmp_path):
    from poserefine.io.bop_files import EvalTarget, read_test_targets

    path = tmp_path / "test_targets_bop19.json"
    path.write_text(json.dumps([{"im_id": 3, "inst_count": 2, "obj_id": 5, "scene_id": 48}]))
    assert read_test_targets(path) == [EvalTarget(48, 3, 5, 2)]
    for doc, problem in (({"a": 1}, "must be a list"), ([{"im_id": 3}], "target 0: missing or malformed"),
                         ([{"scene_id": 1, "im_id": 1, "obj_id": 1, "inst_count": -1}], "must not be negative")):
        path.write_text(json.dumps(doc))
        with pytest.raises(InputError) as err:
            read_test_targets(path)
        assert err.value.source == str(path) and problem in err.value.problem
