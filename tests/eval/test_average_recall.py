"""The BOP19 average recall of a results file: targets, greedy matching by score, recalls, per object and pooled,
checked on small BOP datasets built here (RGB-only, so MSSD and MSPD are exact by hand) and on the bundled sample."""

import json
import math
from pathlib import Path

import cv2
import numpy as np
import pytest

from poserefine.errors import InputError
from poserefine.eval.average_recall import evaluate_bop19, match_count
from poserefine.geometry.pose import Pose
from poserefine.io.bop import BopDataset
from poserefine.io.bop_files import PoseEstimate

FX = 1000.0
Z = 1.0  # metres: the square faces the camera at this depth
# a 60 mm square in the model's xy plane: every vertex at the same depth, so a shift dx parallel to the image moves
# every projection by exactly FX dx / Z pixels (MSPD) and every vertex by dx (MSSD); diameter 100 mm in models_info
SQUARE_MM = np.array([[-30, -30, 0], [30, -30, 0], [30, 30, 0], [-30, 30, 0]], float)


def _dataset(root: Path, gts: dict[int, list[tuple[int, float, float]]], width: int = 640,
             targets: list[dict] | None = None) -> BopDataset:
    """An RGB-only BOP dataset of the square as object 1 (diameter 100 mm, no symmetry) and 2; ``gts`` maps image
    ids to instances ``(obj_id, x in metres, visib_fract)``, each facing the camera at ``Z``."""
    import trimesh

    models = root / "models"
    models.mkdir(parents=True)
    for obj_id in (1, 2):
        trimesh.Trimesh(SQUARE_MM, [[0, 1, 2], [0, 2, 3]], process=False).export(models / f"obj_{obj_id:06d}.ply")
    (models / "models_info.json").write_text(json.dumps({"1": {"diameter": 100.0}, "2": {"diameter": 100.0}}))
    scene = root / "test" / "000001"
    (scene / "rgb").mkdir(parents=True)
    K = [FX, 0, width / 2, 0, FX, 240, 0, 0, 1]
    (scene / "scene_camera.json").write_text(json.dumps({str(i): {"cam_K": K} for i in gts}))
    (scene / "scene_gt.json").write_text(json.dumps({str(i): [
        {"cam_R_m2c": np.eye(3).reshape(-1).tolist(), "cam_t_m2c": [1e3 * x, 0, 1e3 * Z], "obj_id": o}
        for o, x, _ in insts] for i, insts in gts.items()}))
    (scene / "scene_gt_info.json").write_text(json.dumps({str(i): [{"visib_fract": v} for _, _, v in insts]
                                                          for i, insts in gts.items()}))
    for i in gts:
        cv2.imwrite(str(scene / "rgb" / f"{i:06d}.png"), np.zeros((480, width, 3), np.uint8))
    if targets is not None:
        (root / "test_targets_bop19.json").write_text(json.dumps(targets))
    return BopDataset(root)


def _est(obj_id: int, x: float, score: float = 1.0, im_id: int = 1) -> PoseEstimate:
    return PoseEstimate(1, im_id, obj_id, Pose(np.eye(3), np.array([x, 0.0, Z])), score)


def test_match_count_is_greedy_by_score():
    errors = np.array([[0.1, 0.2], [0.15, 0.5]])  # rows: estimates by decreasing score; columns: instances
    assert match_count(errors, 0.3) == 1  # the first takes instance 0, the second has nothing below 0.3 left
    assert match_count(errors[::-1], 0.3) == 2  # in the other order each finds one
    assert match_count(errors, 0.1) == 0 and match_count(errors, 0.6) == 2  # strictly below
    assert match_count(np.zeros((0, 2)), 1.0) == 0


def test_two_instances_two_estimates_matched_greedily_by_score(tmp_path):
    """Instances A at x = 0 and B at x = 20 mm; MSSD of a shift = its length. The first estimate (8 mm from A,
    12 mm from B) takes A below every threshold from 10 mm on, the second (4 mm from A, 24 mm from B) is left B:
    matched at 25 mm and up. Thresholds 5..50 mm (0.05..0.5 x 100 mm): recalls 1/2 x 4, then 1 x 6."""
    ds = _dataset(tmp_path, {1: [(1, 0.0, 1.0), (1, 0.02, 1.0)]})
    first, second = _est(1, 0.008, 0.9), _est(1, -0.004, 0.8)
    ar = evaluate_bop19(ds, [second, first]).summary()  # file order does not matter, the score does
    assert ar["obj_1"]["ar_mssd"] == pytest.approx(100 * (4 * 0.5 + 6 * 1.0) / 10)
    assert ar["obj_1"]["targets"] == 2
    # scores swapped: the estimate 4 mm from A goes first, the other takes B (12 mm) from 15 mm on: 1/2 x 2, 1 x 8
    first.score, second.score = 0.8, 0.9
    assert evaluate_bop19(ds, [first, second]).summary()["obj_1"]["ar_mssd"] == pytest.approx(90.0)


def test_only_the_top_scored_estimates_of_a_target_count(tmp_path):
    ds = _dataset(tmp_path, {1: [(1, 0.0, 1.0)]})
    right, wrong = _est(1, 0.0, 0.5), _est(1, 0.3, 0.9)
    assert evaluate_bop19(ds, [right, wrong]).summary()["all"]["ar"] == 0.0  # one instance: the top one only
    wrong.score = 0.1
    assert evaluate_bop19(ds, [right, wrong]).summary()["all"]["ar"] == 100.0


def test_mspd_rescaled_to_640_px_and_rgb_only_frames(tmp_path):
    """A 16 mm shift at 1 m is 16 px: below 20..50 px in a 640 px image (70 %), 8 px scaled in a 1280 px one
    (90 %); MSSD 0.16 d is below 0.2..0.5 d (70 %); without depth there is no VSD and AR = mean(MSSD, MSPD)."""
    for width, mspd in ((640, 70.0), (1280, 90.0)):
        ds = _dataset(tmp_path / str(width), {1: [(1, 0.0, 1.0)]}, width=width)
        res = evaluate_bop19(ds, [_est(1, 0.016)])
        row = res.summary()["obj_1"]
        assert row["ar_mspd"] == pytest.approx(mspd) and row["ar_mssd"] == pytest.approx(70.0)
        assert math.isnan(row["ar_vsd"]) and row["ar"] == pytest.approx((70.0 + mspd) / 2)
        assert any("without depth: VSD is not defined" in n and "AR = mean(AR_MSSD, AR_MSPD)" in n
                   for n in res.notes)


def test_targets_from_visibility_and_from_test_targets_bop19(tmp_path):
    """Image 1 holds object 1 twice (visible 90 % and 5 %) and object 2 once; image 2 object 1 once. Without a
    targets file an instance under 10 % visible is no target; the file's inst_count decides otherwise."""
    gts = {1: [(1, 0.0, 0.9), (1, 0.2, 0.05), (2, -0.2, 0.5)], 2: [(1, 0.0, 1.0)]}
    ests = [_est(1, 0.2, 0.9), _est(1, 0.0, 0.8), _est(2, -0.2), _est(1, 0.0, im_id=2)]
    res = evaluate_bop19(_dataset(tmp_path / "a", gts), ests).summary()
    # object 1: one target per image; in image 1 the top estimate is at the 5 % instance, which does not count
    assert res["obj_1"]["targets"] == 2 and res["obj_1"]["ar"] == pytest.approx(50.0)
    assert res["all"]["targets"] == 3 and res["all"]["ar"] == pytest.approx(100 * 2 / 3)
    listed = [{"scene_id": 1, "im_id": 1, "obj_id": 1, "inst_count": 2},
              {"scene_id": 1, "im_id": 7, "obj_id": 1, "inst_count": 1}]  # image 7 is not in the split
    full = evaluate_bop19(_dataset(tmp_path / "b", gts, targets=listed), ests)
    s = full.summary()
    assert list(s) == ["obj_1", "mean", "all"] and s["obj_1"]["targets"] == 2 and s["obj_1"]["ar"] == 100.0
    assert any("1 of them name images the split does not have" in n for n in full.notes)
    # filters: scenes, objects and frames
    assert evaluate_bop19(_dataset(tmp_path / "c", gts), ests, obj_ids=[2]).summary()["all"]["targets"] == 1
    assert evaluate_bop19(_dataset(tmp_path / "d", gts), ests, frames={(1, 2)}).summary()["all"]["targets"] == 1


def test_an_estimate_of_an_unknown_object_names_the_results_file(tmp_path):
    ds = _dataset(tmp_path, {1: [(1, 0.0, 1.0)]})
    with pytest.raises(InputError) as err:
        evaluate_bop19(ds, [_est(9, 0.0)], source="res.csv")
    assert err.value.source == "res.csv" and "object(s) [9]" in err.value.problem
    assert evaluate_bop19(ds, [_est(9, 0.0)]).summary()["all"]["ar"] == 0.0  # no source: no target's, ignored


def test_ground_truth_of_the_sample_scores_one_and_an_offset_less(ycbv):
    exact = [PoseEstimate(1, 1, g.obj_id, g.pose) for g in ycbv.instances(1, 1)]
    res = evaluate_bop19(ycbv, exact)
    assert res.summary()["all"] == {"ar": 100.0, "ar_vsd": 100.0, "ar_mssd": 100.0, "ar_mspd": 100.0, "targets": 3}
    assert "VSD delta 15 mm" in res.notes and any("symmetries" in n and "none" in n for n in res.notes)
    # 1 cm along x: MSSD 10 mm = 0.088 / 0.080 / 0.097 d (objects 8 / 14 / 21), below 0.1..0.5 (90 %)
    moved = [PoseEstimate(1, 1, g.obj_id, Pose(g.pose.R, g.pose.t + [0.01, 0, 0])) for g in ycbv.instances(1, 1)]
    s = evaluate_bop19(ycbv, moved).summary()
    assert s["all"]["ar_mssd"] == pytest.approx(90.0) and s["mean"]["ar_mssd"] == pytest.approx(90.0)
    assert 0.0 < s["all"]["ar_vsd"] < 100.0 and s["all"]["ar"] < 100.0
