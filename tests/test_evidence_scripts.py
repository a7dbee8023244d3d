"""The network evidence scripts (``scripts/evidence/``) still run: each parses its arguments and measures one frame of
the bundled YCB-V sample with a tiny untrained network, so a rename in the library cannot leave them broken.

The detector is replaced by one that returns the sample's ground-truth box and visible mask (an untrained network's
boxes and masks are noise), with a pose that is the truth or the truth moved by 5 cm, so the scripts' bookkeeping
can be checked against known answers.
"""

from __future__ import annotations

import importlib
import json
import subprocess
import sys

import numpy as np
import pytest
import torch

from poserefine.data.loading import open_pose_dataset
from poserefine.geometry.pose import Pose
from poserefine.model import NetworkConfig, ObjectSet, Self6DNet
from poserefine.model.checkpoint import save_checkpoint
from poserefine.model.predict import Detection
from tests.conftest import FOAM_BRICK, REPO, YCBV

EVIDENCE = REPO / "scripts" / "evidence"
SCRIPTS = ("compare_checkpoints", "descent_directions", "eval_stage1", "loss_at_gt")
SIZE = (128, 96)
SHIFT = np.array([0.0, 0.0, 0.05])  # metres along the viewing ray: 5 cm, far above 0.1 x the brick's diameter


@pytest.fixture(scope="module")
def scripts():
    sys.path.insert(0, str(EVIDENCE))
    try:
        yield {name: importlib.import_module(name) for name in (*SCRIPTS, "evidence_common")}
    finally:
        sys.path.remove(str(EVIDENCE))


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory) -> str:
    """A tiny untrained stage-1 network for the foam brick, at the sample's frame scaled to 128 x 96 (seed 1)."""
    torch.manual_seed(1)
    objects = ObjectSet.from_bop(YCBV, [FOAM_BRICK], n_points=100)
    cfg = NetworkConfig(obj_ids=[FOAM_BRICK], diameters=objects.diameters, backbone=18, base_width=8, fpn_channels=16,
                        fused_channels=8, num_levels=3, head_convs=1, roi_size=8, branch_channels=16,
                        pretrained=False, fcos_sizes=(32.0, 64.0), input_size=SIZE)
    net = Self6DNet(cfg)
    net.objects = objects
    return str(save_checkpoint(tmp_path_factory.mktemp("ck") / "stage1.pt", net, objects))


@pytest.fixture()
def ground_truth_detector(monkeypatch, scripts):
    """Replace the detector of the scripts by the sample's ground truth; ``poses`` lists, call by call, whether the
    pose is the true one (True) or the truth shifted by 5 cm (False)."""
    item = open_pose_dataset(YCBV, "test", [FOAM_BRICK], SIZE)[0]
    R, t = item["R"][0].double().numpy(), item["t"][0].double().numpy()
    poses: list[bool] = []

    def detect(net, images, K, score_threshold, max_per_object):
        assert images.shape[-2:] == (SIZE[1], SIZE[0])
        exact = poses.pop(0) if poses else True
        pose = Pose(R, t if exact else t + SHIFT)
        return [[Detection(FOAM_BRICK, 1.0, item["boxes"][0].numpy(), pose, item["masks"][0].numpy())]]

    monkeypatch.setattr(scripts["evidence_common"], "predict_images", detect)
    return poses


def test_every_script_has_a_command_line(scripts, capsys):
    for name in SCRIPTS:
        with pytest.raises(SystemExit) as exit_info:
            scripts[name].main(["--help"])
        text = capsys.readouterr().out
        assert exit_info.value.code == 0 and "usage:" in text, name
        assert ("--score-threshold" in text) == (name != "eval_stage1"), name  # eval_stage1 uses the default
        assert f"python scripts/evidence/{name}.py" in (EVIDENCE / "run.sh").read_text(), name
    # run as a script, it finds its shared module beside it without any path set up
    res = subprocess.run([sys.executable, str(EVIDENCE / "compare_checkpoints.py"), "--help"], capture_output=True,
                         text=True, cwd=REPO, timeout=120)
    assert res.returncode == 0 and "usage:" in res.stdout, res.stderr


def test_compare_checkpoints_counts_the_discordant_frame(scripts, checkpoint, ground_truth_detector, tmp_path):
    ground_truth_detector += [True, False]  # "before" finds the true pose, "after" one 5 cm off
    out = tmp_path / "cmp.json"
    summary = scripts["compare_checkpoints"].main([str(YCBV), "test", "1", checkpoint, checkpoint, str(out)])
    assert summary == json.loads(out.read_text())
    assert summary["frames"] == 1
    assert summary["before"]["add_recall"] == 1.0 and summary["after"]["add_recall"] == 0.0
    assert summary["correct_only_before"] == 1 and summary["correct_only_after"] == 0
    assert summary["after"]["trans_err_cm_median"] == pytest.approx(5.0, abs=1e-6)
    assert summary["sign_test_p"] == 1.0  # one discordant pair cannot be significant


def test_sign_test(scripts):
    p = scripts["compare_checkpoints"].sign_test_p
    assert p(130, 192) == pytest.approx(1.0e-6, rel=0.5)  # the held-out result of docs/network.md
    assert p(3, 6) == 1.0 and p(0, 0) == 1.0 and p(0, 5) == pytest.approx(2 / 32)


def test_loss_at_gt_and_descent_directions_on_one_frame(scripts, checkpoint, ground_truth_detector, tmp_path):
    ground_truth_detector += [False]  # the "stage-1 pose" is the truth moved 5 cm away from the camera
    doc = scripts["loss_at_gt"].main([str(YCBV), "test", checkpoint, "1", "1.0", str(tmp_path / "loss.json")])
    assert doc["frames"] == 1 and doc["geom_extent"] == "1.0"
    row = doc["rows"][0]
    assert row["trans_err_cm"] == pytest.approx(5.0, abs=1e-6) and row["teacher_mask_iou"] == 1.0
    # with the true mask and depth, L_geom is lower at the true pose than 5 cm behind it
    assert doc["summary"]["gt_mask/geom"]["fraction_lower_at_gt"] == 1.0

    ground_truth_detector += [False]
    doc = scripts["descent_directions"].main([str(YCBV), "test", checkpoint, "1", str(tmp_path / "dirs.json")])
    assert doc["frames"] == 1
    geom = doc["summary"]["gt_mask/geom"]
    assert geom["translation_mean_cos"] > 0.5  # L_geom pulls the shifted pose back towards the truth
    assert all(-1.0 <= v["translation_mean_cos"] <= 1.0 for v in doc["summary"].values())


def test_eval_stage1_writes_its_json(scripts, checkpoint):
    out = scripts["eval_stage1"].main([str(YCBV), str(FOAM_BRICK), checkpoint, "test"])
    assert set(out) == {"trained/test", "untrained/test"}
    assert json.dumps(json.loads(open(checkpoint + ".eval.json").read())) == json.dumps(out)
    assert 0.0 <= out["trained/test"]["add_recall"] <= 1.0 and out["trained/test"]["det_recall"] == 1.0
    # the untrained network is a fresh one of the same config (seed 0), not the checkpoint's (seed 1)
    assert out["trained/test"]["rot_err_deg"] != out["untrained/test"]["rot_err_deg"]


def test_the_teacher_script_parses_and_passes_only_options_that_exist():
    """``teacher.sh`` (issue 18's evidence) is not run here: it is valid bash, and every option it passes is one of
    ``poserefine finetune`` or of the two scripts it calls (comparison, label-rule hold-out)."""
    import re

    from poserefine.cli.main import cli

    script = EVIDENCE / "teacher.sh"
    assert subprocess.run(["bash", "-n", str(script)], capture_output=True).returncode == 0
    command = cli.commands["finetune"]
    known = {opt for p in command.params for opt in p.opts if opt.startswith("--")}
    for helper in ("compare_checkpoints.py", "label_rule_holdout.py"):
        usage = subprocess.run([sys.executable, str(EVIDENCE / helper), "--help"], capture_output=True, text=True)
        known |= set(re.findall(r"(?<![\w-])--[a-z][a-z-]*", usage.stdout))
    used = set(re.findall(r"(?<![\w-])--[a-z][a-z-]*", script.read_text()))
    assert used and used <= known, used - known
