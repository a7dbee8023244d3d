"""``poserefine finetune --teacher refine`` end to end on a tiny synthetic split: the --refine-* options reach the
refiner, the pseudo-labels and their quality table are written, the network trains on them and records where they
came from, a rerun reuses the cache and other refiner settings are refused (the teacher's options given without
``--teacher refine``, and other bad values, are cases of tests/cli/test_bad_inputs.py)."""

from __future__ import annotations

import json

import pytest
from click.testing import CliRunner

import poserefine.runs.batch as batch_module
import poserefine.train.pseudo_labels as pl
from poserefine.cli.main import cli
from poserefine.losses import LossWeights
from poserefine.refine import RefineConfig
from poserefine.runs.batch import BatchSettings, DatasetSpec
from poserefine.model.checkpoint import read_checkpoint
from tests.toy import GroundTruthTeacher, synth_brick_split, tiny_brick_checkpoint

OFFSETS = {0: (0.01, 0.0, 0.015), 1: (-0.01, 0.005, 0.01), 2: (0.005, -0.01, -0.01), 3: (-0.08, 0.0, 0.0)}


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    root = synth_brick_split(tmp_path_factory.mktemp("ftcli") / "data")
    return root, tiny_brick_checkpoint(root, root.parent / "stage1.pt")


def args(root, checkpoint, out, *extra: str) -> list[str]:
    return ["finetune", str(root), "--split", "train_synth", "--model", str(checkpoint), "--out", str(out),
            "--epochs", "1", "--batch-size", "2", "--score-threshold", "0.5", "--teacher", "refine",
            "--refine-iters", "10", "--refine-hypotheses", "1", "--refine-schedule", "constant", "--refine-coarse-size",
            "0", "--refine-only", "mask", "--refine-only", "geom", *extra]


def test_finetune_with_the_refiner_as_teacher(data, tmp_path, monkeypatch):
    root, checkpoint = data
    monkeypatch.setattr(pl, "predict_initial_poses", GroundTruthTeacher(OFFSETS))
    res = CliRunner().invoke(cli, args(root, checkpoint, tmp_path / "ft"))
    assert res.exit_code == 0, res.output
    cache = tmp_path / "ft" / "pseudo_labels"
    manifest = json.loads((cache / "pseudo_labels.json").read_text())
    objects = read_checkpoint(checkpoint)["objects"]
    symmetric = tuple(o for o, sym in zip(objects["obj_ids"], objects["symmetric"]) if sym)
    refiner = RefineConfig(iters=10, hypotheses=1, schedule=None, coarse_crop_size=None,
                           weights=LossWeights().only("mask", "geom"))
    expected = BatchSettings(DatasetSpec(str(root), "train_synth", symmetric), refiner).fingerprint()
    assert manifest["fingerprint"]["batch"] == expected
    assert (cache / "quality.md").exists() and manifest["counts"]["detections"] == 4
    state = read_checkpoint(tmp_path / "ft" / "last.pt")["train"]["finetune_config"]
    assert state["teacher"] == "refine" and state["pseudo_labels"] == str(cache)
    assert state["pseudo_label_settings"] == manifest["fingerprint"]
    assert (tmp_path / "ft" / "model.pt").exists()
    n = manifest["counts"]["accepted"]
    assert f"({n} frames with {n} pseudo-labels)" in res.stderr

    def no_refining(job):
        raise AssertionError("the cache should have been reused")

    monkeypatch.setattr(batch_module, "refine_item", no_refining)
    again = CliRunner().invoke(cli, args(root, checkpoint, tmp_path / "ft2", "--pseudo-labels", str(cache),
                                         "--labels-only"))
    assert again.exit_code == 0, again.output
    assert "4 of 4 instances cached, 0 refined now" in again.stderr and not (tmp_path / "ft2").exists()
    # other refiner settings on that cache: refused with one line naming it
    other = CliRunner().invoke(cli, args(root, checkpoint, tmp_path / "ft3", "--pseudo-labels", str(cache),
                                         "--refine-iters", "11"))
    assert other.exit_code == 2 and f"error: {cache}: holds pseudo-labels made with other settings" in other.stderr
    assert "batch.config.iters: 10 -> 11" in other.stderr
