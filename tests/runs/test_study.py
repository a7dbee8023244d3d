"""The study: exact seeded perturbations, per-iteration statistics, the ablation table, and a tiny end-to-end run."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from tests.conftest import YCBV
from poserefine.runs.batch import DatasetSpec
from poserefine.io.bop import BopDataset
from poserefine.losses import LossWeights
from poserefine.eval.metrics import rotation_error_deg
from poserefine.geometry.pose import Pose
from poserefine.refine import RefineConfig
from poserefine.runs.records import InstanceRecord
from poserefine.runs.study import StudyConfig, ablation_table, iteration_stats, loss_configs, perturbed_estimates, run_study


def test_perturbations_are_exact_seeded_and_cycle():
    ds = BopDataset(YCBV)
    gts = list(ds.all_instances())
    ests = perturbed_estimates(ds, 7, 15.0, 20.0, seed=3)
    assert [e.obj_id for e in ests] == [g.obj_id for g in gts] * 2 + [gts[0].obj_id]
    for j, e in enumerate(ests):
        g = gts[j % 3]
        assert rotation_error_deg(e.pose.R, g.pose.R) == pytest.approx(15.0, abs=1e-6)
        assert np.linalg.norm(e.pose.t - g.pose.t) == pytest.approx(0.020, abs=1e-9)
    again = perturbed_estimates(ds, 7, 15.0, 20.0, seed=3)
    assert all(np.array_equal(a.pose.R, b.pose.R) for a, b in zip(ests, again))
    # instance j depends on (seed, j) only: a longer study starts with the same instances
    longer = perturbed_estimates(ds, 9, 15.0, 20.0, seed=3)
    assert np.array_equal(longer[6].pose.t, ests[6].pose.t)
    assert not np.array_equal(perturbed_estimates(ds, 1, 15.0, 20.0, seed=4)[0].pose.t, ests[0].pose.t)


def _instance(key, status="completed", **fields):
    return InstanceRecord(key, scene_id=1, im_id=1, obj_id=1, est_idx=0, score=1.0, status=status, message="",
                          init=Pose(np.eye(3), np.array([0.0, 0.0, 0.5])), **fields)


def _record(key, adds, rots):
    return _instance(key, iterations=[{"iter": i, "total": 10.0 - i, "mask": 1.0, "rot_err_deg": r, "trans_err_mm": 2 * r,
                                       "add_mm": a} for i, (a, r) in enumerate(zip(adds, rots))])


def test_iteration_stats_mean_spread_recall_and_early_stop():
    recs = [_record("a", [30.0, 5.0, 5.0], [9.0, 3.0, 1.0]), _record("b", [30.0, 20.0], [3.0, 1.0])]  # b stopped early
    stats = iteration_stats(recs, {"a": 0.1, "b": 0.1}, iters=2)  # 0.1 m diameter: correct below 10 mm
    np.testing.assert_allclose(stats["rot_err_deg_mean"], [6.0, 2.0, 1.0])  # b keeps its last pose: 1.0
    np.testing.assert_allclose(stats["rot_err_deg_std"], [3.0, 1.0, 0.0])
    np.testing.assert_allclose(stats["trans_err_mm_median"], [12.0, 4.0, 2.0])
    np.testing.assert_allclose(stats["add_recall"], [0.0, 50.0, 50.0])
    np.testing.assert_allclose(stats["total_mean"], [10.0, 9.0, 8.5])
    assert "geom_mean" not in stats and list(stats["count"]) == [2, 2, 2]


def test_ablation_table_rows_per_object_and_mean():
    def rec(key, init, refined):
        return _instance(key, errors={"init": {"add_mm": init}, "refined": {"add_mm": refined}})

    objects = {"a": "ds 1", "b": "ds 1", "c": "ds 2"}
    diam = {"a": 0.1, "b": 0.1, "c": 0.2}  # thresholds 10 mm and 20 mm
    records = {"full": [rec("a", 30, 5), rec("b", 30, 15), rec("c", 19, 15)],
               "no_mask": [rec("a", 30, 50), rec("b", 30, 50), _instance("c", status="failed")]}
    md, rows = ablation_table(records, objects, diam)
    assert rows[0] == ["initial poses", 0.0, 100.0, 50.0]
    assert rows[1] == ["w/o L_mask", 0.0, 0.0, 0.0]  # a failed instance counts as a miss
    assert rows[2] == ["L_self (all terms)", 50.0, 100.0, 75.0]
    assert md.splitlines()[0] == "| | ds 1 | ds 2 | Mean |"


def test_loss_configs_remove_one_term_each():
    base = RefineConfig(weights=LossWeights().without("perceptual"))
    configs = loss_configs(base, ablate=True)
    assert list(configs) == ["full", "no_mask", "no_ab", "no_ms_ssim", "no_geom"]
    assert configs["no_geom"].weights.geom == 0 and configs["no_geom"].weights.mask == 1.0
    assert list(loss_configs(base, ablate=False)) == ["full"]


def test_tiny_study_end_to_end(tmp_path):
    base = RefineConfig(iters=2, weights=LossWeights().only("mask", "geom"), geom_max_points=200)
    specs = [DatasetSpec(str(YCBV), "test", (14, 21))] * 2  # two datasets (here the same one twice): one instance each
    res = run_study(specs, base, StudyConfig(n=2, ablate=True), tmp_path, progress=False)
    assert set(res["stats"]) == {"full", "no_mask", "no_geom"}
    full = res["stats"]["full"]
    assert len(full["iter"]) == 3 and full["count"][0] == 2
    assert full["rot_err_deg_mean"][0] == pytest.approx(15.0, abs=1e-4)  # the default perturbation (float32 poses)
    for name in ("study_full.csv", "study_no_mask.csv", "study.png", "ablation.md", "ablation.csv", "study.json",
                 "init_ycbv-real.csv", "init_ycbv-real_1.csv", "study_ycbv-real_1.png", "study_full_ycbv-real.csv"):
        assert (tmp_path / name).exists(), name
    doc = json.loads((tmp_path / "study.json").read_text())
    assert doc["instances"] == 2 and not math.isnan(doc["final_iteration"]["full"]["rot_err_deg_mean"])
    assert "w/o L_geom" in res["table"]
    # resumable: a rerun only reads the records back
    again = run_study(specs, base, StudyConfig(n=2, ablate=True), tmp_path, progress=False)
    np.testing.assert_array_equal(again["stats"]["full"]["rot_err_deg_mean"], full["rot_err_deg_mean"])
