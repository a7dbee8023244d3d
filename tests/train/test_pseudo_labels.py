"""The pseudo-label pass of ``finetune --teacher refine`` on a tiny synthetic BOP split: it refines every teacher
detection once (a second call refines nothing, a cut-short pass refines only what is missing), refuses other settings,
re-decides a changed rule from the cache, keeps only confident results, tabulates their quality against ground
truth, and training on them lowers their loss.

The teacher is the split's ground truth moved by known offsets (:class:`tests.toy.GroundTruthTeacher`): frames 0-2
start 1.5-2 cm off (the refiner brings them within a few mm), frame 3 starts 8 cm off, beyond what 30 steps recover,
so its result must be rejected.
"""

from __future__ import annotations

import dataclasses
import json
import shutil

import numpy as np
import pytest
import torch

import poserefine.runs.batch as batch_module
import poserefine.train.pseudo_labels as pl
from poserefine.data.datasets import PoseDataset, collate_pose_batch
from poserefine.errors import InputError
from poserefine.eval.metrics import add_or_adds_error, rotation_error_deg, translation_error
from poserefine.geometry.pose import Pose
from poserefine.io.bop import BopDataset
from poserefine.losses import LossWeights
from poserefine.model.checkpoint import load_model, read_checkpoint
from poserefine.model.loss import Stage1Loss
from poserefine.refine import RefineConfig
from poserefine.runs.batch import DatasetSpec
from poserefine.runs.records import InstanceRecord
from poserefine.train.finetune import FinetuneConfig, finetune, pseudo_label_loss
from tests.toy import GroundTruthTeacher, synth_brick_split, tiny_brick_checkpoint

OFFSETS = {0: (0.01, 0.0, 0.015), 1: (-0.01, 0.005, 0.01), 2: (0.005, -0.01, -0.01), 3: (-0.08, 0.0, 0.0)}
# a cheap refiner: one start, 30 constant steps in a 96 px window, mask and depth terms only
FAST = RefineConfig(iters=30, hypotheses=1, coarse_crop_size=None, schedule=None, crop_size=96,
                    weights=LossWeights().only("mask", "geom"))
SPLIT = "train_synth"


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    return synth_brick_split(tmp_path_factory.mktemp("pl") / "data")


@pytest.fixture(scope="module")
def checkpoint(data):
    return tiny_brick_checkpoint(data, data.parent / "stage1.pt")


def config(data, checkpoint, **over) -> pl.PseudoLabelConfig:
    settings = {"refine": FAST, "score_threshold": 0.5, **over}
    return pl.PseudoLabelConfig(str(checkpoint), DatasetSpec(str(data), SPLIT), **settings)


@pytest.fixture(scope="module")
def first_pass(data, checkpoint):
    """The pass run once: (labels, cache folder)."""
    cache = data.parent / "cache"
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(pl, "predict_initial_poses", GroundTruthTeacher(OFFSETS))
        labels = pl.build_pseudo_labels(config(data, checkpoint), cache, progress=False, log=None)
    return labels, cache


def key(j: int) -> str:
    """The batch key of frame ``j`` (2 images per scene)."""
    return f"{j // 2:06d}_{j % 2:06d}_000021_00"


@pytest.fixture()
def refined_keys(monkeypatch):
    """The keys the refiner is run on from now on (in this process)."""
    keys: list[str] = []
    original = batch_module.refine_item

    def counting(job):
        keys.append(job[1].key)
        return original(job)

    monkeypatch.setattr(batch_module, "refine_item", counting)
    return keys


def test_the_pass_refines_each_detection_and_keeps_the_confident_ones(first_pass, data):
    labels, cache = first_pass
    assert labels.counts == {"frames": 4, "detections": 4, "refined": 4, "failed": 0, "missing": 0, "accepted": 3}
    assert labels.refined_now == 4 and [lab.key for lab in labels.labels] == [key(0), key(1), key(2)]
    rows = {r["key"]: r for r in _csv(cache / "pseudo_labels.csv")}
    assert rows[key(3)]["accepted"] == "False" and rows[key(3)]["reason"].startswith("flagged: silhouette IoU")
    # the labels are the refined poses, and M^P is the teacher's mask file of the frame
    ds = BopDataset(data, SPLIT)
    for lab in labels.labels:
        gt = ds.instances(lab.scene_id, lab.im_id)[0]
        assert translation_error(lab.pose.t, gt.pose.t) < 0.005
        scene = cache / "network" / "mask_pred" / f"{lab.scene_id:06d}"
        assert lab.mask == scene / "mask_pred" / f"{lab.im_id:06d}_000000.png"
    frames = labels.frame_labels()
    assert sorted((r.scene_id, r.im_id) for r in frames) == [(0, 0), (0, 1), (1, 0)]
    manifest = json.loads((cache / pl.MANIFEST).read_text())
    assert manifest["fingerprint"]["batch"]["config"]["iters"] == 30 and manifest["rule"]["loss_quantile"] is None
    assert same_labels(pl.read_pseudo_labels(cache).labels, labels.labels)


def test_a_second_call_refines_nothing(first_pass, data, checkpoint, refined_keys, monkeypatch):
    labels, cache = first_pass
    teacher = GroundTruthTeacher(OFFSETS)
    monkeypatch.setattr(pl, "predict_initial_poses", teacher)
    again = pl.build_pseudo_labels(config(data, checkpoint), cache, progress=False, log=None)
    assert refined_keys == [] and teacher.calls == 0 and again.refined_now == 0
    assert same_labels(again.labels, labels.labels)


def test_a_cut_short_pass_refines_only_what_is_missing(first_pass, data, checkpoint, refined_keys, tmp_path,
                                                       monkeypatch):
    labels, cache = first_pass
    copy = tmp_path / "cache"
    shutil.copytree(cache, copy)
    # killed after two instances: no manifest yet, the records of the other two never written
    for name in (pl.MANIFEST, "pseudo_labels.csv"):
        (copy / name).unlink()
    for j in (1, 3):
        (copy / "instances" / f"{key(j)}.json").unlink()
    monkeypatch.setattr(pl, "predict_initial_poses", GroundTruthTeacher(OFFSETS))
    resumed = pl.build_pseudo_labels(config(data, checkpoint), copy, progress=False, log=None)
    assert sorted(refined_keys) == [key(1), key(3)] and resumed.refined_now == 2
    assert resumed.counts == labels.counts and same_labels(resumed.labels, labels.labels)


def test_other_settings_are_refused_a_new_rule_is_decided_from_the_cache(first_pass, data, checkpoint, refined_keys,
                                                                         tmp_path, monkeypatch):
    labels, cache = first_pass
    copy = tmp_path / "cache"
    shutil.copytree(cache, copy)
    monkeypatch.setattr(pl, "predict_initial_poses", GroundTruthTeacher(OFFSETS))
    other = config(data, checkpoint, refine=dataclasses.replace(FAST, iters=20))
    with pytest.raises(InputError, match=r"pseudo-labels made with other settings \(batch\.config\.iters: 30 -> 20"):
        pl.build_pseudo_labels(other, copy, progress=False, log=None)
    with pytest.raises(InputError, match="score_threshold: 0.5 -> 0.95"):
        pl.build_pseudo_labels(config(data, checkpoint, score_threshold=0.95), copy, progress=False, log=None)
    # the loss rule: the highest final loss of the three confident results is above their median
    said: list[str] = []
    strict = pl.build_pseudo_labels(config(data, checkpoint, loss_quantile=0.5), copy, progress=False, log=said.append)
    assert refined_keys == [] and strict.counts["accepted"] == 2 and strict.rule["loss_quantile"] == 0.5
    losses = {lab.key: lab.loss for lab in labels.labels}
    assert max(losses, key=losses.get) not in {lab.key for lab in strict.labels}
    assert any("the rule changed" in s for s in said)
    # overwrite starts over with the new settings
    redone = pl.build_pseudo_labels(other, copy, overwrite=True, progress=False, log=None)
    assert redone.refined_now == 4 and sorted(refined_keys) == [key(j) for j in range(4)]
    assert json.loads((copy / pl.SETTINGS).read_text())["fingerprint"]["batch"]["config"]["iters"] == 20


def same_labels(a: list, b: list) -> bool:
    """The same keys and mask files (inside their caches), and poses within float32 rounding (a rerun of an instance
    is deterministic)."""
    return [(x.key, x.mask.parts[-5:]) for x in a] == [(y.key, y.mask.parts[-5:]) for y in b] and all(
        np.allclose(x.pose.R, y.pose.R, atol=1e-6) and np.allclose(x.pose.t, y.pose.t, atol=1e-6) for x, y in zip(a, b))


def _record(key: str, status: str = "completed", flagged: bool = False, loss: float = 1.0, obj_id: int = 21,
            confidence: bool = True) -> InstanceRecord:
    pose = Pose(np.eye(3), np.array([0.0, 0.0, 0.5]))
    conf = {"iou": 0.5 if flagged else 0.9, "explained": 0.9, "geom_mm": 2.0, "flagged": flagged,
            "reason": "silhouette IoU 0.50 < 0.75" if flagged else ""} if confidence else None
    return InstanceRecord(key, 1, 1, obj_id, 0, 0.9, status, "why", pose, None if status == "failed" else pose,
                          best_loss=loss, confidence=conf)


def test_the_confidence_rule():
    records = [_record("ok1", loss=1.0), _record("ok2", loss=2.0), _record("ok3", loss=3.0),
               _record("other_object", loss=9.0, obj_id=5), _record("bad", flagged=True),
               _record("failed", status="failed"), _record("diverged", status="diverged"),
               _record("old", confidence=False), _record("nan", loss=float("nan"))]
    reasons = pl.accept(records)
    assert [k for k, why in reasons.items() if not why] == ["ok1", "ok2", "ok3", "other_object"]
    assert reasons["bad"] == "flagged: silhouette IoU 0.50 < 0.75"
    assert reasons["failed"].startswith("not refined") and "diverged" in reasons["diverged"]
    assert reasons["old"] == "no confidence recorded" and reasons["nan"] == "no final loss"
    # the quantile is per object: object 5's only result stays, object 21's highest loss goes
    reasons = pl.accept(records, loss_quantile=0.5)
    assert [k for k, why in reasons.items() if not why] == ["ok1", "ok2", "other_object"]
    assert "above the 0.5 quantile (2) of object 21" in reasons["ok3"]
    # without rule b the flagged result competes in its object's quantile: losses 1, 2, 3 and 1, median 1.5
    reasons = pl.accept(records, loss_quantile=0.5, keep_flagged=True)
    assert [k for k, why in reasons.items() if not why] == ["ok1", "other_object", "bad"]
    assert "above the 0.5 quantile (1.5)" in reasons["ok2"] and reasons["failed"].startswith("not refined")
    with pytest.raises(InputError, match="loss_quantile"):
        pl.PseudoLabelConfig("x.pt", DatasetSpec("d"), loss_quantile=1.5)


def test_the_quality_table_against_ground_truth(first_pass, data):
    labels, cache = first_pass
    ds = BopDataset(data, SPLIT)
    mesh, diameter = ds.mesh(21), ds.object_info(21).diameter
    rows = {r["key"]: r for r in _csv(cache / "quality.csv")}
    refined = {r["key"]: r for r in (json.loads(p.read_text()) for p in (cache / "instances").glob("*.json"))}
    expect = {"teacher": [], "refined": []}
    for j, ref in enumerate(ds.frames()):
        gt = ds.instances(ref.scene_id, ref.im_id)[0].pose
        teacher = Pose(gt.R, gt.t + np.asarray(OFFSETS[j]))
        rec = InstanceRecord.from_json(refined[key(j)])
        for stage, pose in (("teacher", teacher), ("refined", rec.refined)):
            add = add_or_adds_error(pose.R, pose.t, gt.R, gt.t, mesh.vertices.astype(np.float64), ds.is_symmetric(21))
            row = rows[key(j)]
            assert float(row[f"{stage}_add_mm"]) == pytest.approx(1e3 * add, rel=1e-6, abs=1e-6)
            assert float(row[f"{stage}_trans_err_mm"]) == pytest.approx(1e3 * translation_error(pose.t, gt.t), abs=1e-6)
            assert float(row[f"{stage}_rot_err_deg"]) == pytest.approx(rotation_error_deg(pose.R, gt.R), abs=1e-4)
            expect[stage].append((add < 0.1 * diameter, j != 3, rotation_error_deg(pose.R, gt.R),
                                  1e3 * translation_error(pose.t, gt.t)))
    q = labels.quality
    assert q["instances"] == 4 and q["accepted"] == 3
    for stage in ("teacher", "refined"):
        for subset, sel in (("all", expect[stage]), ("accepted", [e for e in expect[stage] if e[1]])):
            got = q[f"{stage}_{subset}"]
            assert got["n"] == len(sel) and got["add_recall"] == pytest.approx(np.mean([e[0] for e in sel]))
            assert got["rot_err_deg_median"] == pytest.approx(np.median([e[2] for e in sel]), abs=1e-4)
            assert got["trans_err_mm_median"] == pytest.approx(np.median([e[3] for e in sel]), abs=1e-6)
    # every teacher pose is 1.5 cm or more off (> 0.1 d = 1.0 cm); the three refined ones are within it
    assert q["teacher_all"]["add_recall"] == 0.0 and q["refined_accepted"]["add_recall"] == 1.0
    assert q["wrong_accepted"] == 0 and q["correct_rejected"] == 0
    md = (cache / "quality.md").read_text()
    assert "| pseudo-labels (refined, accepted) | 3 | 100.0 % |" in md
    assert "| teacher (stage 1), every detection | 4 | 0.0 % |" in md


def test_training_on_the_pseudo_labels_lowers_their_loss(first_pass, data, checkpoint, tmp_path):
    labels, cache = first_pass
    size = tuple(read_checkpoint(checkpoint)["config"]["input_size"])
    train_set = PoseDataset(data, SPLIT, size=size, labels=labels.frame_labels())
    assert len(train_set) == 3 and [len(train_set[i]["R"]) for i in range(3)] == [1, 1, 1]
    assert np.allclose(train_set[0]["t"][0].numpy(), labels.labels[0].pose.t, atol=1e-6)  # the label, not the truth
    meshes = {21: BopDataset(data, SPLIT).mesh(21)}
    cfg = FinetuneConfig(out_dir=str(tmp_path / "ft"), teacher="refine", epochs=8, batch_size=3, lr=3e-4,
                         optimizer="adam", max_eval_images=2, pseudo_labels=str(cache),
                         pseudo_label_settings=labels.fingerprint)
    hist = finetune(cfg, checkpoint, train_set, meshes, eval_set=PoseDataset(data, SPLIT, size=size), log=None)
    assert len(hist["iterations"]) == 8 and {"label_pose", "label_mask", "total"} <= set(hist["iterations"][0])
    assert "eval_add_recall" in hist["epochs"][-1] and (tmp_path / "ft" / "curves.png").exists()
    state = read_checkpoint(tmp_path / "ft" / "last.pt")["train"]
    assert state["finetune_config"]["teacher"] == "refine" and state["finetune_config"]["pseudo_labels"] == str(cache)
    assert state["finetune_config"]["pseudo_label_settings"]["batch"]["config"]["iters"] == 30

    batch = collate_pose_batch([train_set[i] for i in range(3)])
    still = FinetuneConfig(jitter_shift=0.0, jitter_scale=0.0)

    def loss_of(net) -> dict:
        crit = Stage1Loss.for_objects(net.objects)
        with torch.no_grad():
            return pseudo_label_loss(net, net, batch, crit, still, torch.device("cpu"), None)[1]

    before, after = loss_of(load_model(checkpoint)), loss_of(load_model(tmp_path / "ft" / "model.pt"))
    # both terms fall (measured: total 1.53 -> 1.12, pose 0.082 -> 0.055 m of mean point distance, mask 0.71 -> 0.56)
    assert after["total"] < 0.8 * before["total"] and after["label_pose"] < 0.9 * before["label_pose"], (before, after)
    assert after["label_mask"] < before["label_mask"], (before, after)
    # a run of the other teacher mode does not resume this one
    with pytest.raises(InputError, match="was trained with teacher 'refine'"):
        finetune(FinetuneConfig(out_dir=str(tmp_path / "ft"), batch_size=3, resume=True), checkpoint, train_set, meshes,
                 log=None)


def test_the_self_supervised_term_is_added_with_its_weight(first_pass, data, checkpoint):
    labels, _ = first_pass
    size = tuple(read_checkpoint(checkpoint)["config"]["input_size"])
    batch = collate_pose_batch([PoseDataset(data, SPLIT, size=size, labels=labels.frame_labels())[0]])
    net = load_model(checkpoint)
    crit, meshes = Stage1Loss.for_objects(net.objects), {21: BopDataset(data, SPLIT).mesh(21)}
    from poserefine.losses import SelfLoss

    loss = SelfLoss(LossWeights().only("mask", "geom"), None, 200)
    plain = FinetuneConfig(jitter_shift=0.0, jitter_scale=0.0, crop_size=96)
    both = FinetuneConfig(jitter_shift=0.0, jitter_scale=0.0, crop_size=96, self_weight=0.5)
    with torch.no_grad():
        t0, terms0, n0 = pseudo_label_loss(net, net, batch, crit, plain, torch.device("cpu"), None, meshes, loss)
        t1, terms1, n1 = pseudo_label_loss(net, net, batch, crit, both, torch.device("cpu"), None, meshes, loss)
    assert n0 == n1 == 1 and "self" not in terms0 and {"self", "self_mask", "self_geom"} <= set(terms1)
    assert float(t1) == pytest.approx(float(t0) + 0.5 * terms1["self"], rel=1e-5)


def _csv(path) -> list[dict]:
    import csv

    with open(path, newline="") as f:
        return list(csv.DictReader(f))
