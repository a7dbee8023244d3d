"""Pose files: the JSON form reads back as written, the accepted variants, and pose files given by a user."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest

from poserefine.errors import InputError
from poserefine.geometry.pose import Pose
from poserefine.io.bop_files import PoseEstimate, write_results_csv
from poserefine.io.pose_file import pose_from_json, pose_to_json, read_pose_file

POSE = Pose(cv2.Rodrigues(np.array([0.3, -0.2, 0.1]))[0], np.array([0.012, -0.034, 0.567]))


def test_json_form_and_its_variants():
    doc = pose_to_json(POSE)
    assert np.asarray(doc["R"]).shape == (3, 3)
    np.testing.assert_allclose(doc["t_m"], POSE.t)
    np.testing.assert_allclose(doc["t_mm"], POSE.t * 1000.0)
    back = pose_from_json(json.loads(json.dumps(doc)))
    np.testing.assert_array_equal(back.R, POSE.R)
    np.testing.assert_allclose(back.t, POSE.t, rtol=0, atol=1e-15)
    # R as 9 numbers with t in metres only, or 3 rows with t in millimetres only
    flat = pose_from_json({"R": POSE.R.reshape(-1).tolist(), "t_m": [0.1, 0.2, 0.3]})
    np.testing.assert_array_equal(flat.R, POSE.R)
    np.testing.assert_array_equal(flat.t, [0.1, 0.2, 0.3])
    np.testing.assert_allclose(pose_from_json({"R": doc["R"], "t_mm": [100.0, 200.0, 300.0]}).t, [0.1, 0.2, 0.3])
    # both: the millimetres are read (files hold BOP units)
    assert pose_from_json({"R": doc["R"], "t_m": [9.0, 9.0, 9.0], "t_mm": [1.0, 2.0, 3.0]}).t[2] == pytest.approx(0.003)
    for bad in ({"t_mm": [1, 2, 3]}, {"R": doc["R"]}, {"R": [1, 2], "t_mm": [1, 2, 3]}):
        with pytest.raises(InputError, match="expected JSON with R"):
            pose_from_json(bad, "p.json")


def test_read_pose_file_json_csv_and_problems(tmp_path):
    refined = tmp_path / "refined.json"  # the pose under "pose", as refine writes it
    refined.write_text(json.dumps({"obj_id": 21, "pose": pose_to_json(POSE)}))
    pose, ids = read_pose_file(refined, obj_id=21)
    np.testing.assert_allclose(pose.t, POSE.t, atol=1e-15)
    assert ids == (0, 0, 21)
    rows = tmp_path / "rows.csv"
    write_results_csv(rows, [PoseEstimate(1, 2, 21, POSE), PoseEstimate(1, 2, 8, Pose(np.eye(3), np.array([0, 0, 1.0])))])
    pose, ids = read_pose_file(rows, obj_id=8)
    assert ids == (1, 2, 8) and pose.t[2] == pytest.approx(1.0)
    with pytest.raises(InputError, match="pose file not found"):
        read_pose_file(tmp_path / "missing.json")
    broken = tmp_path / "broken.json"
    broken.write_text("{")
    with pytest.raises(InputError, match="broken.json: expected JSON with R"):
        read_pose_file(broken)
    broken.write_text("[1, 2]")
    with pytest.raises(InputError, match="not a JSON object"):
        read_pose_file(broken)
    behind = tmp_path / "behind.json"
    behind.write_text(json.dumps({"R": np.eye(3).tolist(), "t_mm": [0, 0, -500]}))
    with pytest.raises(InputError, match="behind the camera"):
        read_pose_file(behind)
