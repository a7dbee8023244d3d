"""Batch refinement: planning, shards, records, resume, failures, outputs and merging, on the bundled sample."""

from __future__ import annotations

import json

import numpy as np
import pytest

from tests.conftest import LMO, YCBV
from poserefine.runs.batch import (
    BatchSettings, DatasetSpec, merge_results, parse_shard, plan_batch, run_batch, shard_items,
)
from poserefine.io.bop import BopDataset
from poserefine.io.bop_files import PoseEstimate, read_results_csv, write_results_csv
from poserefine.errors import InputError
from poserefine.losses import LossWeights
from poserefine.geometry.pose import Pose
from poserefine.refine import RefineConfig, StepSchedule
from poserefine.runs.study import perturbed_estimates

FAST = RefineConfig(iters=3, weights=LossWeights().without("perceptual"), geom_max_points=300)


@pytest.fixture(scope="module")
def sample():
    spec = DatasetSpec(str(YCBV), "test", (14, 21))
    ds = spec.open()
    return spec, ds, perturbed_estimates(ds, 3, 10.0, 10.0, seed=0)


def test_plan_matches_ground_truth_and_masks(sample):
    spec, ds, ests = sample
    items = plan_batch(ds, ests, "mask_visib")
    assert [it.obj_id for it in items] == [8, 14, 21]
    for it, gt in zip(items, ds.instances(1, 1)):
        assert it.gt_idx == gt.gt_idx and it.mask == ("given", str(gt.mask_visib_path))
        np.testing.assert_allclose(it.gt_t, gt.pose.t)
    assert [it.symmetric for it in items] == [False, True, True]
    # an estimate of an object that is not in the image has no visible mask: the item carries the reason
    stray = PoseEstimate(1, 1, 5, ests[0].pose, 1.0)
    bad = plan_batch(ds, [stray], "mask_visib")[0]
    assert bad.mask[0] == "error" and "object 5" in bad.mask[1]
    assert plan_batch(ds, ests, "fallback")[0].mask == ("fallback", "")
    assert plan_batch(ds, ests, "mask_visib", obj_ids=[21])[0].obj_id == 21
    assert plan_batch(ds, ests + ests, "mask_visib", max_per_object=1) == items


def test_plan_reads_predicted_masks():
    ds = BopDataset(LMO)
    ests = read_results_csv(LMO / "init_poses.csv")
    item = plan_batch(ds, ests, "mask_pred")[0]
    assert item.mask[0] == "candidates" and item.mask[1][0].endswith("mask_pred/000000_000000.png")
    assert item.gt_R is None


def test_shards_are_disjoint_whole_images_and_cover_the_plan():
    ests = []
    for im in range(7):
        for obj in (1, 2):
            ests.append(PoseEstimate(0, im, obj, Pose(np.eye(3), np.array([0, 0, 1.0]))))
    from poserefine.runs.batch import BatchItem

    items = [BatchItem(f"{e.im_id}_{e.obj_id}", e.scene_id, e.im_id, e.obj_id, 0, 1.0, (), (), ("fallback", ""))
             for e in ests]
    shards = [shard_items(items, i, 3) for i in (1, 2, 3)]
    keys = [{it.key for it in s} for s in shards]
    assert set().union(*keys) == {it.key for it in items} and sum(map(len, keys)) == len(items)
    for s in shards:  # both objects of an image in the same shard
        assert all(sum(o.im_id == it.im_id for o in s) == 2 for it in s)
    assert [len(s) for s in shards] == [6, 4, 4]
    assert parse_shard("2/3") == (2, 3) and parse_shard(None) == (1, 1)
    for text in ("0/3", "4/3", "x"):
        with pytest.raises(InputError) as err:
            parse_shard(text)
        assert err.value.source == "shard"  # the input, not a command-line flag


def test_run_resume_failures_and_outputs(sample, tmp_path):
    spec, ds, ests = sample
    stray = PoseEstimate(1, 1, 5, ests[0].pose, 0.5)  # no mask: fails, the batch goes on
    items = plan_batch(ds, ests + [stray], "mask_visib")
    settings = BatchSettings(spec, FAST)
    out = tmp_path / "run"
    s1 = run_batch(ds, items, settings, out, progress=False)
    assert s1.statuses == {"completed": 3, "failed": 1} and s1.refined == 4
    assert "object 5" in dict(s1.failures)["000001_000001_000005_00"]
    rows = read_results_csv(out / "results.csv")  # BOP time check: one time per image
    assert sorted(r.obj_id for r in rows) == [8, 14, 21]
    recs = [json.loads(p.read_text()) for p in (out / "instances").glob("*.json")]
    assert rows[0].time == pytest.approx(sum(r["seconds"] for r in recs))
    for r in recs:
        if r["status"] == "completed":
            assert r["errors"]["init"]["rot_err_deg"] == pytest.approx(10.0, abs=1e-6)
            assert r["iterations_run"] == 3
    assert len(s1.tables) == 2 and "refined poses" in s1.tables[1]
    assert all("AR [%]" in t and "BOP19 average recall" in t for t in s1.tables)  # initial and refined
    rows = {r.split(",")[0]: r.split(",")[1:] for r in (out / "init_eval.csv").read_text().splitlines()}
    assert rows["metric"][-2:] == ["mean", "all"] and rows["targets"][-1] == "3.0"
    assert 0.0 < float(rows["ar"][-1]) < 100.0  # 10 deg, 10 mm starts: some thresholds met, not all
    for name in ("init.csv", "instances.csv", "summary.json", "summary.md", "results_eval.md", "init_eval.md"):
        assert (out / name).exists(), name
    summary = json.loads((out / "summary.json").read_text())
    assert summary["statuses"] == {"completed": 3, "failed": 1}
    # every refined instance carries its confidence, in its record and in instances.csv
    import csv

    logged = {row["key"]: row for row in csv.DictReader((out / "instances.csv").open())}
    for r in recs:
        if r["status"] == "completed":
            assert 0.0 <= r["confidence"]["iou"] <= 1.0 and r["confidence"]["geom_mm"] > 0
            assert float(logged[r["key"]]["iou"]) == pytest.approx(r["confidence"]["iou"])
            assert logged[r["key"]]["flagged"] == str(r["confidence"]["flagged"])
    assert len(summary["usage"]["flagged"]) == sum(r.get("confidence", {}).get("flagged", False) for r in recs)

    # a rerun does nothing new and writes the same results
    before = (out / "results.csv").read_text()
    s2 = run_batch(ds, items, settings, out, progress=False)
    assert s2.skipped == 4 and s2.refined == 0
    assert (out / "results.csv").read_text() == before
    # a killed run: the record of the instance in flight is missing; the rerun refines only that one
    (out / "instances" / "000001_000001_000014_00.json").unlink()
    s3 = run_batch(ds, items, settings, out, progress=False)
    assert s3.skipped == 3 and s3.refined == 1
    new = {r.obj_id: r.pose for r in read_results_csv(out / "results.csv")}
    old = {r.obj_id: r.pose for r in read_results_csv(tmp_path / "run" / "results.csv")}
    np.testing.assert_allclose(new[14].t, old[14].t, atol=1e-7)
    # other settings in the same folder are refused
    with pytest.raises(InputError, match="config.iters: 3 -> 4"):
        run_batch(ds, items, BatchSettings(spec, RefineConfig(iters=4)), out, progress=False)


def test_two_workers_give_the_same_poses_and_shards_merge(sample, tmp_path):
    spec, ds, ests = sample
    items = plan_batch(ds, ests, "mask_visib")
    settings = BatchSettings(spec, RefineConfig(iters=2, weights=FAST.weights, geom_max_points=300))
    one = run_batch(ds, items, settings, tmp_path / "one", progress=False, evaluate=False)
    two = run_batch(ds, items, settings, tmp_path / "two", workers=2, progress=False, evaluate=False)
    assert one.statuses == two.statuses == {"completed": 3}
    a = {r.obj_id: r.pose for r in read_results_csv(one.paths["results"])}
    b = {r.obj_id: r.pose for r in read_results_csv(two.paths["results"])}
    for k in a:
        np.testing.assert_allclose(a[k].R, b[k].R, atol=1e-6)
        np.testing.assert_allclose(a[k].t, b[k].t, atol=1e-7)
    # merging: two one-image CSVs merge; the same image twice is an overlap
    p1, p2 = tmp_path / "s1.csv", tmp_path / "s2.csv"
    rows = read_results_csv(one.paths["results"])
    write_results_csv(p1, rows)
    write_results_csv(p2, [PoseEstimate(2, 5, 1, rows[0].pose, 1.0, 3.0)])
    assert merge_results([p1, p2], tmp_path / "merged.csv") == (4, 2)
    assert len(read_results_csv(tmp_path / "merged.csv")) == 4
    with pytest.raises(InputError, match="overlapping"):
        merge_results([one.out_dir, p1], tmp_path / "bad.csv")


def test_fingerprint_has_the_geometric_extent_only_when_it_is_on(sample):
    import dataclasses

    spec = sample[0]
    off = BatchSettings(spec, FAST).fingerprint()
    assert "geom_extent" not in off["config"]  # runs from before the option resume unchanged
    on = BatchSettings(spec, dataclasses.replace(FAST, geom_extent=1.0)).fingerprint()
    assert on["config"]["geom_extent"] == 1.0 and on != off


def test_fingerprint_has_the_perceptual_settings_only_with_the_term(sample):
    import dataclasses

    spec = sample[0]
    off = BatchSettings(spec, FAST).fingerprint()["config"]
    assert "perceptual_size" not in off and "coarse_perceptual" not in off  # runs without the term resume as before
    with_term = dataclasses.replace(FAST, weights=LossWeights(), iters=200)  # long enough for a coarse stage
    on = BatchSettings(spec, with_term).fingerprint()["config"]
    assert on["perceptual_size"] == 64 and on["coarse_perceptual"] is False
    before = BatchSettings(spec, dataclasses.replace(with_term, perceptual_size=None, coarse_perceptual=True))
    assert "perceptual_size" not in before.fingerprint()["config"]  # what every run did before the two options


# RefineConfig's fields when batch.json fingerprints began (version 1, before geom_extent; git 86af1aa)
V1_CONFIG_FIELDS = ("iters", "optimizer", "lr_rot", "lr_trans", "weights", "crop_size", "crop_scale", "geom_max_points",
                    "geom_max_distance", "seed", "sigma", "aggregate", "max_grad_norm")


def _rewrite_as_version_1(out, spec, config):
    """Make a run folder look as a version-1 run left it: that fingerprint, and records without a version, with R as
    9 numbers and t in mm only."""
    import dataclasses

    cfg = {k: v for k, v in dataclasses.asdict(config).items() if k in V1_CONFIG_FIELDS}
    fingerprint = {"dataset": dataclasses.asdict(spec), "config": cfg, "decimate": None, "log_iterations": False}
    doc = json.loads((out / "batch.json").read_text())
    doc["fingerprint"] = json.loads(json.dumps(fingerprint, default=str))
    (out / "batch.json").write_text(json.dumps(doc))
    for p in (out / "instances").glob("*.json"):
        rec = json.loads(p.read_text())
        del rec["version"]
        for k in ("init", "refined"):
            if rec.get(k) is not None:
                rec[k] = {"R": [v for row in rec[k]["R"] for v in row], "t_mm": rec[k]["t_mm"]}
        rec.setdefault("refined", None)
        p.write_text(json.dumps(rec))


def test_a_run_started_by_version_1_resumes(sample, tmp_path):
    import dataclasses

    spec, ds, ests = sample
    stray = PoseEstimate(1, 1, 5, ests[0].pose, 0.5)  # a failed record too
    items = plan_batch(ds, [ests[2], stray], "mask_visib")
    # a version-1 run had the paper's objective, compared appearance on every mesh and ran constant steps of RAdam +
    # Lookahead (before those options and defaults)
    config = dataclasses.replace(FAST, iters=1, objective="paper", appearance="on", schedule=None,
                                 optimizer="radam_lookahead", hypotheses=1)
    out = tmp_path / "old"
    run_batch(ds, items, BatchSettings(spec, config), out, progress=False, evaluate=False)
    before = {name: (out / name).read_text() for name in ("results.csv", "init.csv", "instances.csv")}
    _rewrite_as_version_1(out, spec, config)
    again = run_batch(ds, items, BatchSettings(spec, config), out, progress=False, evaluate=False)
    assert again.skipped == 2 and again.refined == 0
    assert {name: (out / name).read_text() for name in before} == before
    # an option added since (here the geometric extent) that is on is a different setting
    with pytest.raises(InputError, match=r"config.geom_extent: None -> 1.0"):
        run_batch(ds, items, BatchSettings(spec, dataclasses.replace(config, geom_extent=1.0)), out, progress=False)
    # so is today's default objective, whose default differs from the behaviour before it existed
    with pytest.raises(InputError, match=r"config.objective"):
        run_batch(ds, items, BatchSettings(spec, dataclasses.replace(config, objective="unbiased")), out, progress=False)
    with pytest.raises(InputError, match=r"config.schedule"):
        run_batch(ds, items, BatchSettings(spec, dataclasses.replace(config, schedule=StepSchedule())), out, progress=False)
    with pytest.raises(InputError, match=r"config.hypotheses"):
        run_batch(ds, items, BatchSettings(spec, dataclasses.replace(config, hypotheses=4)), out, progress=False)
    # the coarse window (on by default) is used only with a schedule: without one the run resumes whatever its size
    assert config.coarse_crop_size == 128
    assert run_batch(ds, items, BatchSettings(spec, dataclasses.replace(config, coarse_crop_size=64)), out,
                     progress=False, evaluate=False).skipped == 2


def test_records_read_back_as_written_and_refuse_newer_versions(sample, tmp_path):
    from poserefine.runs.records import RECORD_VERSION, InstanceRecord

    pose = sample[2][0].pose
    rec = InstanceRecord("k", 1, 1, 8, 0, 0.5, "completed", "", init=pose, refined=pose, seconds=1.5, best_iter=2,
                         errors={"init": {"add_mm": 3.0}, "refined": {"add_mm": 1.0}})
    back = rec.write(tmp_path / "k.json")
    assert InstanceRecord.read(tmp_path / "k.json").to_json() == back.to_json()
    assert back.version == RECORD_VERSION and back.errors == rec.errors and back.best_iter == 2
    np.testing.assert_allclose(back.refined.t, pose.t, atol=1e-12)
    assert back.log_row()["init_add_mm"] == 3.0 and back.log_row()["add_mm"] == 1.0 and back.log_row()["init_loss"] is None
    doc = json.loads((tmp_path / "k.json").read_text())
    assert "iterations" not in doc and "gt_idx" not in doc  # None fields are left out
    doc["version"] = RECORD_VERSION + 1
    with pytest.raises(InputError, match="version"):
        InstanceRecord.from_json(doc, "k.json")
    with pytest.raises(InputError, match="not an instance record"):
        InstanceRecord.from_json({"key": "k", "init": doc["init"]}, "k.json")
