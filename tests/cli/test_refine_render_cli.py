"""The refine, render and demo commands on the bundled sample (few iterations: the loop itself is tested elsewhere)."""

import json
import re

import cv2
import numpy as np
import pytest
from click.testing import CliRunner

from poserefine.io.bop_files import PoseEstimate, read_results_csv, write_results_csv
from poserefine.cli.main import cli
from poserefine.runs.demo import demo_initial_pose
from tests.conftest import FOAM_BRICK, REPO, YCBV

SCENE = YCBV / "test" / "000001"
K_TEXT = "1066.778,1067.487,312.9869,241.3109"


@pytest.fixture(scope="module")
def poses(tmp_path_factory, ycbv):
    d = tmp_path_factory.mktemp("poses")
    inst = next(i for i in ycbv.instances(1, 1) if i.obj_id == FOAM_BRICK)
    write_results_csv(d / "gt.csv", [PoseEstimate(1, 1, FOAM_BRICK, inst.pose)])
    write_results_csv(d / "init.csv", [PoseEstimate(1, 1, FOAM_BRICK, demo_initial_pose(inst.pose))])
    return d


def test_refine_writes_every_output(tmp_path, poses):
    out = tmp_path / "out"
    args = ["refine", "--rgb", str(SCENE / "rgb" / "000001.png"), "--depth", str(SCENE / "depth" / "000001.png"),
            "--camera", str(SCENE / "scene_camera.json"), "--im-id", "1", "--model", str(YCBV / "models" / "obj_000021.ply"),
            "--model-units", "mm", "--init", str(poses / "init.csv"), "--gt", str(poses / "gt.csv"), "--symmetric",
            "--mask", str(SCENE / "mask_visib" / "000001_000002.png"), "--iters", "3", "--disable", "perceptual",
            "--out", str(out)]
    res = CliRunner().invoke(cli, args)
    assert res.exit_code == 0, res.output
    for name in ("refined.csv", "refined.json", "iterations.csv", "curves.png", "overlay.png"):
        assert (out / name).stat().st_size > 0, name
    row = read_results_csv(out / "refined.csv")[0]
    assert (row.scene_id, row.im_id, row.obj_id) == (1, 1, FOAM_BRICK) and row.time > 0
    doc = json.loads((out / "refined.json").read_text())
    assert doc["status"] == "completed" and doc["mask_source"] == "given" and "errors" in doc
    # the default four starts, each as JSON poses like the refined one; the first is the given start
    from poserefine.io.pose_file import pose_from_json

    assert len(doc["hypotheses"]) == 4 and set(doc["hypotheses"][0]["start"]) == set(doc["pose"])
    assert np.allclose(pose_from_json(doc["hypotheses"][0]["start"]).t, pose_from_json(doc["init_pose"]).t)
    lines = (out / "iterations.csv").read_text().splitlines()
    assert lines[0].startswith("iter,stage,total,mask,ab,ms_ssim,geom,rot_err_deg") and len(lines) == 5
    assert "status: completed" in res.output and "errors vs ground truth" in res.output
    assert cv2.imread(str(out / "overlay.png")).shape == (480, 640, 3)


def test_refined_json_says_where_the_whole_call_went(tmp_path, poses):
    """``timings_s.call``: the phases of a ``poserefine refine`` process in order (import, load, setup, first
    iteration, the other iterations, finish, outputs) adding up to ``wall``, which is the process's wall time but
    for its exit; the loop's stages are parts of its iterations."""
    import subprocess
    import sys
    import time

    out = tmp_path / "out"
    args = ["refine", "--rgb", str(SCENE / "rgb" / "000001.png"), "--depth", str(SCENE / "depth" / "000001.png"),
            "--camera", str(SCENE / "scene_camera.json"), "--im-id", "1", "--model", str(YCBV / "models" / "obj_000021.ply"),
            "--model-units", "mm", "--init", str(poses / "init.csv"), "--mask", str(SCENE / "mask_visib" / "000001_000002.png"),
            "--iters", "6", "--disable", "perceptual", "--out", str(out)]
    t0 = time.perf_counter()
    subprocess.run([sys.executable, "-m", "poserefine.cli.main", *args], check=True, capture_output=True)
    process = time.perf_counter() - t0
    timings = json.loads((out / "refined.json").read_text())["timings_s"]
    call = timings.pop("call")
    phases = ["import", "load", "setup", "first_iteration", "iterations", "finish", "outputs"]
    assert list(call) == [*phases, "wall"] and all(call[p] >= 0 for p in phases)
    assert call["wall"] == pytest.approx(sum(call[p] for p in phases))
    assert process - 0.3 - 0.05 * process <= call["wall"] <= process  # what is left: the start of python, the exit
    assert sum(timings.values()) <= call["first_iteration"] + call["iterations"]


def test_refine_reports_unusable_input_in_one_line(tmp_path, poses):
    base = ["refine", "--rgb", str(SCENE / "rgb" / "000001.png"), "--K", K_TEXT,
            "--model", str(YCBV / "models" / "obj_000021.ply"), "--model-units", "mm", "--out", str(tmp_path / "o")]
    res = CliRunner().invoke(cli, base + ["--init", str(tmp_path / "missing.csv")])
    assert res.exit_code == 2 and "missing.csv: pose file not found" in res.output
    bad = tmp_path / "nan.csv"
    bad.write_text("scene_id,im_id,obj_id,score,R,t,time\n1,1,21,1,1 0 0 0 1 0 0 0 1,nan 0 500,-1\n")
    res = CliRunner().invoke(cli, base + ["--init", str(bad)])
    assert res.exit_code == 2 and "nan.csv: pose contains NaN" in res.output
    behind = tmp_path / "behind.csv"
    behind.write_text("scene_id,im_id,obj_id,score,R,t,time\n1,1,21,1,1 0 0 0 1 0 0 0 1,0 0 -500,-1\n")
    res = CliRunner().invoke(cli, base + ["--init", str(behind)])
    assert res.exit_code == 2 and "behind the camera" in res.output
    zero = tmp_path / "zero.png"
    cv2.imwrite(str(zero), np.zeros((480, 640), np.uint16))
    res = CliRunner().invoke(cli, base + ["--init", str(poses / "init.csv"), "--depth", str(zero)])
    assert res.exit_code == 2 and "zero.png: depth image is all zeros" in res.output


def test_render_writes_overlay_depth_and_mask(tmp_path, poses):
    out = tmp_path / "overlay.png"
    args = ["render", "--model", str(YCBV / "models" / "obj_000021.ply"), "--model-units", "mm", "--K", K_TEXT,
            "--width", "640", "--height", "480", "--pose", str(poses / "gt.csv"), "--init", str(poses / "init.csv"),
            "--gt", str(poses / "gt.csv"), "--rgb", str(SCENE / "rgb" / "000001.png"), "--out", str(out),
            "--save-depth", str(tmp_path / "d.npy"), "--save-mask", str(tmp_path / "m.png")]
    res = CliRunner().invoke(cli, args)
    assert res.exit_code == 0, res.output
    depth = np.load(tmp_path / "d.npy")
    mask = cv2.imread(str(tmp_path / "m.png"), cv2.IMREAD_UNCHANGED)
    assert depth.dtype == np.float32 and depth.shape == (480, 640)
    assert set(np.unique(mask)) == {0, 255}
    assert ((depth > 0) == (mask == 255)).all()
    # the brick is about 54 cm away
    assert 0.5 < np.median(depth[depth > 0]) < 0.58
    # the GT silhouette sits on the visible mask
    visib = cv2.imread(str(SCENE / "mask_visib" / "000001_000002.png"), cv2.IMREAD_UNCHANGED) > 0
    iou = ((mask == 255) & visib).sum() / ((mask == 255) | visib).sum()
    assert iou > 0.9
    img = cv2.imread(str(out))[..., ::-1]
    # ground truth in blue is drawn: some pixels are strongly blue
    assert ((img[..., 2] > 200) & (img[..., 0] < 120)).sum() > 100


def test_render_guesses_units_with_a_warning(tmp_path, poses):
    res = CliRunner().invoke(cli, ["render", "--model", str(YCBV / "models" / "obj_000021.ply"), "--K", K_TEXT,
                                   "--width", "640", "--height", "480", "--pose", str(poses / "gt.csv"),
                                   "--out", str(tmp_path / "o.png")])
    assert res.exit_code == 0, res.output
    assert "units not given" in res.output


DEMO_LOG = REPO / "docs" / "evidence" / "readme" / "demo.log"


def demo_figures(text: str) -> dict[str, list[float]]:
    """The numbers of the demo's result lines (its stop, loss, confidence, errors; not its seconds), by line."""
    out = {}
    for line in text.splitlines():
        key = next((k for k in ("status:", "L_self:", "confidence:", "errors vs ground truth:") if line.startswith(k)),
                   None)
        if key:
            out[key] = [float(v) for v in re.findall(r"\d+(?:\.\d+)?", re.sub(r", [\d.]+ s$", "", line))]
    return out


def test_demo_reproduces_the_log_the_readme_quotes(tmp_path, hub_offline):
    """The demo as the README runs it, on a machine without the ImageNet AlexNet weights (torch hub's download fails
    without reaching the network): the perceptual term is off, with a note, every output is written, and its figures
    are those of docs/evidence/readme/demo.log (scripts/readme_evidence.sh demo), whose numbers the README quotes;
    to rounding, so that a CPU whose last bits differ still passes and a changed refinement does not."""
    res = CliRunner().invoke(cli, ["demo", "--out", str(tmp_path)])
    assert res.exit_code == 0, res.output
    assert "perceptual term off: no ImageNet AlexNet weights" in res.output
    assert "initial pose" in res.output and "refined pose" in res.output
    for name in ("init.csv", "refined.csv", "overlay.png", "curves.png", "init_eval.md", "refined_eval.md",
                 "summary.txt"):
        assert (tmp_path / name).exists(), name
    summary = (tmp_path / "summary.txt").read_text()
    assert summary.splitlines()[-1] in res.output  # the printed summary is the file's
    now, logged = demo_figures(summary), demo_figures(DEMO_LOG.read_text())
    assert now.keys() == logged.keys() == {"status:", "L_self:", "confidence:", "errors vs ground truth:"}, now
    for key, values in logged.items():
        assert len(now[key]) == len(values), (key, now[key], values)
        # the status line's iterations within 3, every other figure within 0.05 + 1 % (deg, mm, loss, IoU)
        assert all(abs(a - b) <= (3 if key == "status:" else 0.05 + 0.01 * abs(b))
                   for a, b in zip(now[key], values)), (key, now[key], values)