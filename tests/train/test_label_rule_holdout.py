"""``scripts/evidence/label_rule_holdout.py``: the cross-validated choice of the pseudo-label rule, on a fake cache of
40 records of the bundled sample's foam brick (its diameter from the sample): the losses rank the correct refined
poses first, the confidence flags every result (as the teacher's masks make it), so the held-out choice must keep
flagged results and cut by loss, and each frame is held out exactly once.
"""

from __future__ import annotations

import csv
import json
import sys

import numpy as np
import pytest

from poserefine.geometry.pose import Pose
from poserefine.runs.records import InstanceRecord
from tests.conftest import FOAM_BRICK, REPO, YCBV

EVIDENCE = REPO / "scripts" / "evidence"
N = 40


@pytest.fixture(scope="module")
def holdout():
    sys.path.insert(0, str(EVIDENCE))
    try:
        import label_rule_holdout
        yield label_rule_holdout
    finally:
        sys.path.remove(str(EVIDENCE))


def fake_records() -> list[InstanceRecord]:
    """Frame ``i``: loss ``i``; correct (ADD 1 mm) for the 30 lowest losses but frame 25, else 500 mm off;
    every result flagged; surface distance 2 mm when correct, 50 mm when not."""
    pose = Pose(np.eye(3), np.array([0.0, 0.0, 0.5]))
    out = []
    for i in range(N):
        good = i < 30 and i != 25
        add = 1.0 if good else 500.0
        conf = {"iou": 0.6, "explained": 0.9, "geom_mm": 2.0 if good else 50.0, "flagged": True,
                "reason": "silhouette IoU 0.60 < 0.75"}
        out.append(InstanceRecord(f"000001_{i:06d}_000021_00", 1, i, FOAM_BRICK, 0, 0.9, "converged", "", pose, pose,
                                  best_loss=float(i), confidence=conf,
                                  errors={s: {"add_mm": add, "rot_err_deg": 1.0, "trans_err_mm": 1.0}
                                          for s in ("init", "refined")}))
    return out


def fake_cache(tmp_path) -> tuple:
    cache = tmp_path / "pseudo_labels"
    (cache / "instances").mkdir(parents=True)
    records = [r.write(cache / "instances" / f"{r.key}.json") for r in fake_records()]
    settings = {"teacher": {"checkpoint_sha256": "0", "score_threshold": 0.05, "scene_ids": None},
                "batch": {"dataset": {"root": str(YCBV), "split": "test", "symmetric_obj_ids": [], "K": None,
                                      "depth_scale": None, "model_paths": []}}}
    (cache / "pseudo_labels_settings.json").write_text(json.dumps({"fingerprint": settings}))
    with open(cache / "pseudo_labels.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["key", "accepted"])
        w.writerows([r.key, False] for r in records)
    return cache, records


def test_folds_hold_each_frame_out_once(holdout):
    records = fake_records()
    parts = holdout.folds_of(records, 3, seed=7)
    keys = [r.key for p in parts for r in p]
    assert sorted(keys) == sorted(r.key for r in records) and len(set(keys)) == N
    assert [len(p) for p in parts] == [14, 13, 13]
    assert [[r.key for r in p] for p in holdout.folds_of(records, 3, seed=7)] == [[r.key for r in p] for p in parts]


def test_the_choice_keeps_flagged_results_and_cuts_by_loss(holdout, tmp_path):
    cache, records = fake_cache(tmp_path)
    loaded, ds, pass_score = holdout.load_cache(cache)
    assert [r.key for r in loaded] == [r.key for r in records] and pass_score == 0.05
    result = holdout.cross_validate(loaded, ds, pass_score, folds=2, repeats=2, seed=0, min_precision=0.9)
    assert len(result["rows"]) == 4 and result["all"].correct_total == 29
    for row in result["rows"]:
        assert row["rule"].keep_flagged and row["rule"].loss_quantile is not None
        assert row["train"].precision >= 0.9
        assert row["held_out"].kept + row["train"].kept <= N
        assert row["fixed"]["not flagged, q off (the default rule b)"].kept == 0
    # each frame held out once per repeat: the held-out parts of a repeat add up to every instance
    for rep in (0, 1):
        assert sum(r["held_out"].instances for r in result["rows"] if r["repeat"] == rep) == N
    # the relative surface-distance prototype drops the 50 mm results (above 1.5 x the median, 2 mm)
    rule = holdout.Rule(relative_geom=1.5, score_threshold=0.05)
    reasons = holdout.decide(loaded, rule, pass_score)
    assert sorted(k for k, why in reasons.items() if not why) == sorted(r.key for r in loaded
                                                                         if r.confidence["geom_mm"] == 2.0)
    # a score threshold above the pass's leaves the detections below it out
    assert all(why.startswith("score") for why in holdout.decide(loaded, holdout.Rule(True, None, 0.95), 0.05).values())


def test_the_report_starts_with_the_command(holdout, tmp_path, capsys):
    cache, _ = fake_cache(tmp_path)
    out = tmp_path / "report.md"
    assert holdout.main([str(cache), "--out", str(out)]) == 0
    text = out.read_text()
    assert text == capsys.readouterr().out
    assert f"python scripts/evidence/label_rule_holdout.py {cache} --out {out}" in text.splitlines()[3]
    assert "| chosen on the training part (cross-validated) |" in text and "40 detections, 29 of" in text


def test_the_report_names_paths_under_out_root_as_run_sh_does(holdout, tmp_path, capsys):
    cache, _ = fake_cache(tmp_path)
    out = tmp_path / "holdout" / "report.md"
    assert holdout.main([str(cache), "--out", str(out), "--out-root", str(tmp_path)]) == 0
    lines = out.read_text().splitlines()
    assert lines[0].endswith("): $OUT/pseudo_labels")
    assert lines[3] == 'python scripts/evidence/label_rule_holdout.py "$OUT/pseudo_labels" --out "$OUT/holdout/report.md"'
    assert str(tmp_path) not in out.read_text()
