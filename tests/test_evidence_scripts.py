"""The network evidence scripts (``scripts/evidence/``) still run: each parses its arguments and measures one frame of
the bundled YCB-V sample with a tiny untrained network, so a rename in the library cannot leave them broken.

The detector is replaced by one that returns the sample's ground-truth box and visible mask (an untrained network's
boxes and masks are noise), with a pose that is the truth or the truth moved by 5 cm, so the scripts' bookkeeping
can be checked against known answers.
"""

from __future__ import annotations

import importlib
import json
import os
import re
import shlex
import subprocess
import sys
from pathlib import Path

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
        yield {name: importlib.import_module(name)
               for name in (*SCRIPTS, "evidence_common", "recorded_paths", "multiple_comparisons")}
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
    root = str(Path(checkpoint).parent)
    summary = scripts["compare_checkpoints"].main([str(YCBV), "test", "1", checkpoint, checkpoint, str(out),
                                                   "--out-root", root])
    assert summary == json.loads(out.read_text())
    assert summary["frames"] == 1
    assert summary["before"]["checkpoint"] == summary["after"]["checkpoint"] == "$OUT/stage1.pt"  # not the tmp path
    assert summary["per_frame_correct"] == {"before": "1", "after": "0"}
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


NETWORK = REPO / "docs" / "evidence" / "network"
TEACHER_600 = NETWORK / "teacher_600"


def test_multiple_comparisons_reproduces_the_committed_report(scripts, capsys):
    """``multiple_comparisons.md`` is what the script makes of the committed JSON files (but its commit line), so
    none of its figures can be edited by hand."""
    committed = (TEACHER_600 / "multiple_comparisons.md").read_text().splitlines(keepends=True)
    assert committed[0].startswith("- command: `python scripts/evidence/multiple_comparisons.py ")
    assert re.fullmatch(r"- commit: `[0-9a-f]{12}`\n", committed[1]), committed[1]
    command = committed[0].removeprefix("- command: `").rstrip().removesuffix("`")
    folder = "docs/evidence/network/teacher_600"
    assert shlex.split(command)[2:] == [folder, "--out", f"{folder}/multiple_comparisons.md"]
    mc = scripts["multiple_comparisons"]
    text = mc.report(TEACHER_600, command, "COMMIT")
    assert text.splitlines(keepends=True)[1] == "COMMIT\n"
    assert text.splitlines(keepends=True)[2:] == committed[2:], "run the command of its first line"
    # the reported comparison: 47 / 18 frames, p = 4.2e-4; six comparisons with stage 1, eleven in all
    assert mc.sign_test_p(47, 65) == pytest.approx(4.2213e-4, rel=1e-3)
    assert "0.0025 (Holm; Bonferroni 0.0025); for all 11: 0.0042 (Holm; Bonferroni 0.0046)" in " ".join(committed)


def test_holm_and_bonferroni(scripts):
    mc = scripts["multiple_comparisons"]
    p = [0.01, 0.04, 0.03, 0.005]
    assert mc.holm(p) == pytest.approx([0.03, 0.06, 0.06, 0.02])  # sorted 0.005 x4, 0.01 x3, 0.03 x2, 0.04 x1
    assert mc.bonferroni(p) == pytest.approx([0.04, 0.16, 0.12, 0.02])
    assert mc.holm([0.5, 0.9]) == [1.0, 1.0] and mc.holm([]) == []


def test_recorded_paths(scripts, tmp_path):
    rp = scripts["recorded_paths"]
    out = tmp_path / "out"
    assert rp.recorded_path(str(out / "stage1_narrow" / "model.pt"), str(out)) == "$OUT/stage1_narrow/model.pt"
    assert rp.recorded_path(str(REPO / "docs" / "x.json"), str(out)) == "docs/x.json"
    assert rp.recorded_path("/elsewhere/model.pt", str(out)) == "/elsewhere/model.pt"
    assert rp.recorded_command("scripts/evidence/x.py", [str(out / "a"), "--out-root", str(out), "--k", "1 2"],
                               str(out), {str(out / "a")}) == "python scripts/evidence/x.py \"$OUT/a\" --k '1 2'"
    # the rewrite is idempotent, and the committed files name no temporary folder any more
    assert rp.main(["--check"]) == 0
    old = 'python scripts/evidence/label_rule_holdout.py /tmp/ev18/teacher/pseudo_labels --out /tmp/ev18/holdout/a.md\n'
    new = rp.rewrite(old)
    assert new == ('python scripts/evidence/label_rule_holdout.py "$OUT/teacher_600/teacher/pseudo_labels" '
                   '--out "$OUT/teacher_600/holdout/a.md"\n') and rp.rewrite(new) == new
    for path in sorted(NETWORK.rglob("*")):
        if path.suffix in {".json", ".csv", ".md", ".txt"} and path.name != "README.md":
            text = path.read_text()
            assert not re.search(r"(?<![\w$])/(tmp|work|root|home)/", text), path.relative_to(REPO)


def dry_run(script: str, out: Path) -> list[list[str]]:
    """The commands ``script`` runs (``DRY_RUN=1``), each split into words, with OUT = ``out``."""
    res = subprocess.run(["bash", str(EVIDENCE / script)], cwd=REPO, capture_output=True, text=True, timeout=60,
                         env={"PATH": os.environ["PATH"], "DRY_RUN": "1", "OUT": str(out)})
    assert res.returncode == 0, res.stderr
    return [line.split() for line in res.stdout.splitlines()]


def test_every_recorded_path_is_one_the_scripts_write(scripts, tmp_path):
    """Each committed comparison (``*.json`` of ``compare_checkpoints.py`` under docs/evidence/network/) is the output
    of a line of ``run.sh`` (which runs ``teacher_600.sh``) that names the checkpoints the JSON records, and each of
    those checkpoints is the model of a ``train`` / ``finetune`` run of the same scripts. The same for the commands
    that ``label_rule_holdout.md`` records."""
    out = tmp_path / "evidence"
    commands = dry_run("run.sh", out)
    assert not out.exists()  # a dry run writes nothing
    runs = {c[c.index("--out") + 1] for c in commands if c[0] == "poserefine" and c[1] in ("train", "finetune")}
    compares = {c[7]: c for c in commands if c[:2] == ["python", "scripts/evidence/compare_checkpoints.py"]}
    docs = [p for p in sorted(NETWORK.rglob("*.json")) if "sign_test_p" in json.loads(p.read_text())]
    assert len(docs) == 14
    expand = lambda recorded: recorded.replace("$OUT", str(out))  # noqa: E731
    for path in docs:
        doc, name = json.loads(path.read_text()), str(path.relative_to(REPO))
        assert name in compares, f"no line of run.sh / teacher_600.sh writes {name}"
        c = compares[name]
        assert [c[5], c[6]] == [expand(doc["before"]["checkpoint"]), expand(doc["after"]["checkpoint"])], name
        assert c[-2:] == ["--out-root", str(out)], name
        for side in ("before", "after"):
            assert doc[side]["checkpoint"].startswith("$OUT/") and doc[side]["checkpoint"].endswith("/model.pt")
            assert str(Path(expand(doc[side]["checkpoint"])).parent) in runs, (name, doc[side]["checkpoint"])
    holdout = [c for c in commands if c[:2] == ["python", "scripts/evidence/label_rule_holdout.py"]]
    ran = [" ".join(c[:-2]) for c in holdout if c[-2:] == ["--out-root", str(out)]]
    recorded = re.findall(r"```bash\n(.*?)\n```", (TEACHER_600 / "label_rule_holdout.md").read_text())
    assert len(recorded) == 4 and len(ran) == 4
    for command in recorded:
        assert " ".join(shlex.split(expand(command))) in ran, command


def test_the_teacher_600_script_passes_only_options_that_exist():
    from poserefine.cli.main import cli

    known = {opt for name in ("synth", "train", "finetune", "batch") for p in cli.commands[name].params for opt in p.opts
             if opt.startswith("--")}
    for helper in ("compare_checkpoints.py", "label_rule_holdout.py", "multiple_comparisons.py"):
        usage = subprocess.run([sys.executable, str(EVIDENCE / helper), "--help"], capture_output=True, text=True)
        known |= set(re.findall(r"(?<![\w-])--[a-z][a-z-]*", usage.stdout))
    for script in ("teacher_600.sh", "run.sh"):
        text = (EVIDENCE / script).read_text()
        assert subprocess.run(["bash", "-n", str(EVIDENCE / script)], capture_output=True).returncode == 0
        used = set(re.findall(r"(?<![\w-])--[a-z][a-z-]*", text))
        assert used and used <= known, (script, used - known)


def test_the_readme_network_figures_log_is_what_the_script_prints():
    """README.md's network figures link docs/evidence/network/readme_figures.log; its body is what
    ``network_figures.py`` prints from the committed evidence files today (so neither can be edited by hand)."""
    log = (NETWORK / "readme_figures.log").read_text().splitlines()
    assert log[0] == "# command: .venv/bin/python scripts/evidence/network_figures.py"
    body = [line for line in log if not line.startswith("# ")]
    res = subprocess.run([sys.executable, str(EVIDENCE / "network_figures.py")], capture_output=True, text=True,
                         cwd=REPO, timeout=60)
    assert res.returncode == 0, res.stderr
    assert res.stdout.splitlines() == body
