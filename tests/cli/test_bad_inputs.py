"""A corpus of hostile inputs, run through the CLI as a new user would: every one gets exit code 2 and one stderr line
naming the problem, no traceback, and leaves every earlier output (and every other file) as it was.

Each case builds its input from ``samples/`` or on the fly (module fixture ``env``). Validation happens before any
optimisation, so no case refines: the whole corpus takes seconds. A few cases run as subprocesses to prove the same
end to end (no traceback from the real entry point).
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest
from click.testing import CliRunner

from poserefine.cli.main import cli
from poserefine.geometry.pose import Pose
from poserefine.io.bop_files import PoseEstimate, write_results_csv
from poserefine.runs.demo import demo_initial_pose
from tests.conftest import FOAM_BRICK, REPO, YCBV

SCENE = YCBV / "test" / "000001"
MODEL = YCBV / "models" / "obj_000021.ply"
K_TEXT = "1066.778,1067.487,312.9869,241.3109"
# click's usage boilerplate around its own one-line "Error: ..." (exit code 2 as well)
CLICK_BOILERPLATE = ("Usage:", "Try '", "")


def _row_csv(R: str, t: str, obj_id: int = FOAM_BRICK) -> str:
    return f"scene_id,im_id,obj_id,score,R,t,time\n1,1,{obj_id},1,{R},{t},-1\n"


@pytest.fixture(scope="module")
def env(tmp_path_factory, ycbv) -> Path:
    """Every bad input of the corpus, plus earlier outputs (``prev*``) that no failing run may touch."""
    d = tmp_path_factory.mktemp("hostile")
    inst = next(i for i in ycbv.instances(1, 1) if i.obj_id == FOAM_BRICK)
    write_results_csv(d / "gt.csv", [PoseEstimate(1, 1, FOAM_BRICK, inst.pose)])
    write_results_csv(d / "init.csv", [PoseEstimate(1, 1, FOAM_BRICK, demo_initial_pose(inst.pose))])
    R = " ".join(repr(float(v)) for v in inst.pose.R.reshape(-1))
    t = " ".join(repr(float(v * 1e3)) for v in inst.pose.t)
    flipped = inst.pose.R.copy()
    flipped[:, 0] *= -1
    csvs = {
        "nan.csv": _row_csv(R, "nan 33.5 540.3"),
        "inf.csv": _row_csv(R, "71.5 inf 540.3"),
        "behind.csv": _row_csv(R, "71.5 33.5 -540.3"),
        "det.csv": _row_csv(" ".join(repr(float(v)) for v in flipped.reshape(-1)), t),
        "skew.csv": _row_csv("1 0 0 0 2 0 0 0 1", t),
        "short_r.csv": _row_csv("1 0 0 0 1 0 0 0", t),
        "six_fields.csv": "scene_id,im_id,obj_id,score,R,t,time\n1,1,21,1,1 0 0 0 1 0 0 0 1,0 0 500\n",
        "no_header.csv": _row_csv(R, t).split("\n", 1)[1],
        "empty.csv": "",
        "two_rows.csv": _row_csv(R, t) + _row_csv(R, t, obj_id=8).split("\n", 1)[1],
        "nan_json.json": json.dumps({"R": inst.pose.R.tolist(), "t_mm": [float("nan"), 0, 500]}),
        "no_r.json": json.dumps({"t_mm": [0, 0, 500]}),
        "broken.json": "{\"R\": [1, 0",
        "broken_camera.json": "{\"1\": {\"cam_K\": [1, 2",
        "camera_no_k.json": json.dumps({"depth_scale": 0.1}),
        "bad_mesh.ply": "ply\nformat ascii 1.0\nelement vertex 3\nend_header\n0 0\n",
        "empty.ply": "",
        "text.png": "this is not an image\n",
    }
    for name, text in csvs.items():
        (d / name).write_text(text)
    (d / "binary.csv").write_bytes(bytes(range(256)) * 4)
    (d / "random.png").write_bytes(np.random.default_rng(0).integers(0, 256, 4096, dtype=np.uint8).tobytes())
    (d / "points.ply").write_bytes(b"ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nproperty float y\n"
                                   b"property float z\nend_header\n0 0 0\n1 0 0\n0 1 0\n")
    depth = cv2.imread(str(SCENE / "depth" / "000001.png"), cv2.IMREAD_UNCHANGED)
    cv2.imwrite(str(d / "depth_zero.png"), np.zeros_like(depth))
    cv2.imwrite(str(d / "depth_65535.png"), np.full_like(depth, 65535))
    cv2.imwrite(str(d / "depth_small.png"), depth[::2, ::2])
    cv2.imwrite(str(d / "depth_rgb.png"), np.stack([depth // 64] * 3, -1).astype(np.uint8))
    cv2.imwrite(str(d / "depth_8bit.png"), (depth // 30).astype(np.uint8))  # 0.02 m with depth scale 0.1
    cv2.imwrite(str(d / "depth_nan.tif"), np.full(depth.shape, np.nan, np.float32))
    cv2.imwrite(str(d / "mask_empty.png"), np.zeros((480, 640), np.uint8))
    cv2.imwrite(str(d / "mask_small.png"), np.full((240, 320), 255, np.uint8))
    cv2.imwrite(str(d / "rgb_small.png"), np.zeros((240, 320, 3), np.uint8))
    (d / "a_file").write_text("not a folder\n")
    # a dataset whose models_info.json has a malformed symmetry (the split is the sample's)
    info = json.loads((YCBV / "models" / "models_info.json").read_text())
    info["21"]["symmetries_discrete"] = [[1, 0, 0]]
    (d / "bad_sym" / "models").mkdir(parents=True)
    (d / "bad_sym" / "models" / "models_info.json").write_text(json.dumps(info))
    (d / "bad_sym" / "test").symlink_to(YCBV / "test")
    (d / "a_folder.png").mkdir()
    shutil.copy(d / "gt.csv", d / "clash.csv")
    (d / "clash_eval.csv").mkdir()  # where eval would write its table
    # earlier outputs: a refine folder, a render and a batch folder
    (d / "prev").mkdir()
    for name in ("refined.csv", "refined.json", "iterations.csv", "curves.png", "overlay.png"):
        (d / "prev" / name).write_text(f"earlier {name}\n")
    (d / "prev.png").write_text("earlier overlay\n")
    (d / "prev_batch").mkdir()
    (d / "prev_batch" / "results.csv").write_text("earlier results\n")
    # a batch shard whose only image failed: no results row, one failed record
    (d / "failed_init.csv").write_text(_row_csv(R, t, obj_id=5))
    res = CliRunner().invoke(cli, ["batch", str(YCBV), "--init", str(d / "failed_init.csv"), "--masks", "mask_visib",
                                   "--out", str(d / "failed_shard"), "--iters", "1"])
    assert res.exit_code == 1, res.output
    # a stage-1 network, and a pseudo-label cache made with another one
    from poserefine.model import NetworkConfig, ObjectSet, Self6DNet
    from poserefine.model.checkpoint import save_checkpoint

    objects = ObjectSet.from_bop(YCBV, [FOAM_BRICK], n_points=20)
    net = Self6DNet(NetworkConfig(obj_ids=[FOAM_BRICK], diameters=objects.diameters, backbone=18, base_width=8,
                                  fpn_channels=16, fused_channels=8, num_levels=3, head_convs=1, roi_size=8,
                                  branch_channels=16, pretrained=False, fcos_sizes=(32.0, 64.0), input_size=(128, 96)))
    save_checkpoint(d / "tiny.pt", net, objects)
    (d / "prev_labels").mkdir()
    (d / "prev_labels" / "pseudo_labels_settings.json").write_text(json.dumps({"fingerprint": {"teacher": {}}}))
    return d


def refine_args(**over: str) -> list[str]:
    """A cheap, valid refine command line (no case gets as far as refining); ``over`` replaces or adds options."""
    opts = {"--rgb": str(SCENE / "rgb" / "000001.png"), "--depth": str(SCENE / "depth" / "000001.png"),
            "--camera": str(SCENE / "scene_camera.json"), "--im-id": "1", "--model": str(MODEL),
            "--model-units": "mm", "--init": "{d}/init.csv", "--mask": str(SCENE / "mask_visib" / "000001_000002.png"),
            "--disable": "perceptual", "--iters": "1", "--decimate": "300", "--out": "{d}/prev"}
    opts.update({f"--{k.replace('_', '-')}": v for k, v in over.items()})
    args = ["refine"]
    for k, v in opts.items():
        if v is not None:
            args += [k, v]
    return args


def render_args(**over: str) -> list[str]:
    opts = {"--model": str(MODEL), "--model-units": "mm", "--K": K_TEXT, "--width": "640", "--height": "480",
            "--pose": "{d}/gt.csv", "--out": "{d}/prev.png"}
    opts.update({f"--{k.replace('_', '-')}": v for k, v in over.items()})
    return ["render"] + [x for k, v in opts.items() if v is not None for x in (k, v)]


def finetune_args(*extra: str) -> list[str]:
    return ["finetune", str(YCBV), "--model", "{d}/tiny.pt", "--out", "{d}/ft", *extra]


def batch_args(*extra: str, init: str = "{d}/init.csv") -> list[str]:
    return ["batch", str(YCBV), "--init", init, "--objects", "21", "--iters", "1", "--out", "{d}/prev_batch", *extra]


# (case id, command line with {d} = the env folder, text the one error line must contain)
CASES = [
    # refine: images
    ("rgb-missing", refine_args(rgb="{d}/nope.png"), "nope.png: RGB image not found"),
    ("rgb-random-bytes", refine_args(rgb="{d}/random.png"), "cannot decode RGB image"),
    ("rgb-text-file", refine_args(rgb="{d}/text.png"), "cannot decode RGB image"),
    ("rgb-folder", refine_args(rgb="{d}/a_folder.png"), "is not a regular file"),
    ("depth-missing", refine_args(depth="{d}/nope.png"), "depth image not found"),
    ("depth-size-mismatch", refine_args(depth="{d}/depth_small.png"), "depth image is 320x240"),
    ("depth-three-channels", refine_args(depth="{d}/depth_rgb.png"), "depth image must have one channel"),
    ("depth-all-zero", refine_args(depth="{d}/depth_zero.png"), "depth image is all zeros"),
    ("depth-all-nan-tiff", refine_args(depth="{d}/depth_nan.tif"), "no finite value (all NaN or infinite)"),
    ("depth-all-65535", refine_args(depth="{d}/depth_65535.png"), "no depth value within 10x"),
    ("depth-scale-5km", refine_args(depth_scale="1000"), "no depth value within 10x"),
    ("depth-8bit-implausible", refine_args(depth="{d}/depth_8bit.png"), "no depth value within 10x"),
    ("depth-scale-zero", refine_args(depth_scale="0"), "Invalid value for '--depth-scale'"),
    ("depth-scale-negative", refine_args(depth_scale="-0.1"), "Invalid value for '--depth-scale'"),
    ("mask-empty", refine_args(mask="{d}/mask_empty.png"), "mask is empty"),
    ("mask-size-mismatch", refine_args(mask="{d}/mask_small.png"), "mask is 320x240, expected 640x480"),
    ("mask-corrupt", refine_args(mask="{d}/random.png"), "cannot decode mask"),
    # refine: cameras
    ("camera-and-K", refine_args(K=K_TEXT), "give exactly one of --K or --camera"),
    ("no-camera", refine_args(camera=None, im_id=None), "give exactly one of --K or --camera"),
    ("K-three-numbers", refine_args(camera=None, K="1,2,3"), "expected fx,fy,cx,cy or 9 numbers"),
    ("K-not-numbers", refine_args(camera=None, K="a,b,c,d"), "not a list of numbers"),
    ("K-zero-focal", refine_args(camera=None, K="0,1067,313,241"), "not a valid pinhole camera matrix"),
    ("K-nan", refine_args(camera=None, K="nan,1067,313,241"), "not a valid pinhole camera matrix"),
    ("camera-malformed", refine_args(camera="{d}/broken_camera.json"), "not valid JSON"),
    ("camera-no-intrinsics", refine_args(camera="{d}/camera_no_k.json", im_id=None), "camera_no_k.json: no intrinsics found"),
    ("camera-wrong-image", refine_args(im_id="7"), "has no entry for image 7"),
    # refine: meshes
    ("mesh-missing", refine_args(model="{d}/nope.ply"), "mesh file not found"),
    ("mesh-corrupt", refine_args(model="{d}/bad_mesh.ply"), "bad_mesh.ply: "),
    ("mesh-empty-file", refine_args(model="{d}/empty.ply"), "empty.ply: "),
    ("mesh-point-cloud", refine_args(model="{d}/points.ply"), "points.ply: "),
    ("mesh-units-unknown", refine_args(model_units="cm"), "Invalid value for '--model-units'"),
    # refine: poses
    ("init-missing", refine_args(init="{d}/nope.csv"), "pose file not found"),
    ("init-nan", refine_args(init="{d}/nan.csv"), "pose contains NaN or infinite values"),
    ("init-inf", refine_args(init="{d}/inf.csv"), "pose contains NaN or infinite values"),
    ("init-behind-camera", refine_args(init="{d}/behind.csv"), "behind the camera"),
    ("init-det-minus-one", refine_args(init="{d}/det.csv"), "R is not a rotation matrix"),
    ("init-not-orthonormal", refine_args(init="{d}/skew.csv"), "R is not a rotation matrix"),
    ("init-r-eight-numbers", refine_args(init="{d}/short_r.csv"), "R needs 9 numbers"),
    ("init-six-fields", refine_args(init="{d}/six_fields.csv"), "expected 7 comma-separated fields"),
    ("init-no-header", refine_args(init="{d}/no_header.csv"), "first line must be the header"),
    ("init-empty", refine_args(init="{d}/empty.csv"), "got an empty file"),
    ("init-binary", refine_args(init="{d}/binary.csv"), "not a text file"),
    ("init-json-nan", refine_args(init="{d}/nan_json.json"), "pose contains NaN"),
    ("init-json-no-R", refine_args(init="{d}/no_r.json"), "expected JSON with R"),
    ("init-json-broken", refine_args(init="{d}/broken.json"), "expected JSON with R"),
    ("init-no-matching-row", refine_args(obj_id="5"), "image 1, object 5"),
    ("init-two-rows", refine_args(init="{d}/two_rows.csv"), "2 poses match"),
    ("init-and-init-model", refine_args(init_model="{d}/nope.pt"), "give exactly one of --init or --init-model"),
    ("gt-nan", refine_args(gt="{d}/nan.csv"), "pose contains NaN"),
    # refine: options
    ("iters-zero", refine_args(iters="0"), "Invalid value for '--iters'"),
    ("iters-negative", refine_args(iters="-1"), "Invalid value for '--iters'"),
    ("decimate-zero", refine_args(decimate="0"), "Invalid value for '--decimate'"),
    ("decimate-negative", refine_args(decimate="-5"), "Invalid value for '--decimate'"),
    ("geom-extent-negative", refine_args(geom_extent="-1"), "Invalid value for '--geom-extent'"),
    ("perceptual-size-below-alexnet", refine_args(perceptual_size="20"), "perceptual_size: must be at least 32 px"),
    ("device-cuda-without-gpu", refine_args(device="cuda:7"), "Invalid value for '--device'"),
    ("device-invalid", refine_args(device="bogus"), "not a torch device: 'bogus'"),
    ("device-unsupported", refine_args(device="mps"), "device type 'mps' is not supported"),
    # refine: output paths
    ("out-is-a-file", refine_args(out="{d}/a_file"), "--out: {d}/a_file is a file, not a folder"),
    ("out-parent-is-a-file", refine_args(out="{d}/a_file/sub"), "is a file, not a folder"),
    ("out-cannot-be-created", refine_args(out="/proc/poserefine/out"), "--out: cannot write in /proc"),
    # render
    ("render-width-zero", render_args(width="0"), "Invalid value for '--width'"),
    ("render-width-negative", render_args(width="-640"), "Invalid value for '--width'"),
    ("render-height-zero", render_args(height="0"), "Invalid value for '--height'"),
    ("render-pose-nan", render_args(pose="{d}/nan.csv"), "pose contains NaN"),
    ("render-pose-det-minus-one", render_args(pose="{d}/det.csv"), "R is not a rotation matrix"),
    ("render-rgb-size-mismatch", render_args(rgb="{d}/rgb_small.png"), "image is 320x240"),
    ("render-out-is-a-folder", render_args(out="{d}/a_folder.png"), "--out: {d}/a_folder.png is a folder"),
    ("render-out-parent-is-a-file", render_args(out="{d}/a_file/o.png"), "--out: {d}/a_file is a file"),
    ("render-save-depth-unwritable", render_args(save_depth="/proc/poserefine/d.npy"), "--save-depth: cannot write"),
    ("render-device-cuda", render_args(device="cuda:7"), "Invalid value for '--device'"),
    ("render-K-bad", render_args(K="1,2"), "expected fx,fy,cx,cy"),
    # eval
    ("eval-nan-pose", ["eval", str(YCBV), "{d}/nan.csv"], "nan.csv: line 2: pose contains NaN"),
    ("eval-det-minus-one", ["eval", str(YCBV), "{d}/det.csv"], "det.csv: line 2: R is not a rotation matrix"),
    ("eval-not-orthonormal", ["eval", str(YCBV), "{d}/skew.csv"], "R is not a rotation matrix"),
    ("eval-k-negative", ["eval", str(YCBV), "{d}/gt.csv", "--k", "-1"], "Invalid value for '--k'"),
    ("eval-k-zero", ["eval", str(YCBV), "{d}/gt.csv", "--k", "0"], "Invalid value for '--k'"),
    ("eval-results-missing", ["eval", str(YCBV), "{d}/nope.csv"], "results CSV not found"),
    ("eval-results-no-header", ["eval", str(YCBV), "{d}/no_header.csv"], "first line must be the header"),
    ("eval-dataset-missing", ["eval", "{d}/no_dataset", "{d}/gt.csv"], "dataset root not found"),
    ("eval-split-missing", ["eval", str(YCBV), "{d}/gt.csv", "--split", "train"], "split 'train' not found"),
    ("eval-output-is-a-folder", ["eval", str(YCBV), "{d}/clash.csv"], "clash.csv: {d}/clash_eval.csv is a folder"),
    ("eval-metrics-unknown", ["eval", str(YCBV), "{d}/gt.csv", "--metrics", "add,vsd"],
     "--metrics: unknown metric 'vsd'; choose from add, bop19"),
    ("eval-bop19-unknown-object", ["eval", str(YCBV), "{d}/failed_init.csv", "--metrics", "bop19"],
     "failed_init.csv: names object(s) [5], which"),
    ("eval-models-info-bad-symmetry", ["eval", "{d}/bad_sym", "{d}/gt.csv"],
     "models_info.json: object 21: symmetries_discrete[0] must be 16 numbers"),
    ("eval-models-dir-missing", ["eval", str(YCBV), "{d}/gt.csv", "--models-dir", "models_eval"],
     "models_eval/models_info.json: models_info.json not found"),
    # batch
    ("batch-workers-zero", batch_args("--workers", "0"), "Invalid value for '--workers'"),
    ("batch-threads-zero", batch_args("--threads", "0"), "Invalid value for '--threads'"),
    ("batch-limit-negative", batch_args("--limit", "-1"), "Invalid value for '--limit'"),
    ("batch-limit-zero", batch_args("--limit", "0"), "Invalid value for '--limit'"),
    ("batch-max-per-object-zero", batch_args("--max-per-object", "0"), "Invalid value for '--max-per-object'"),
    ("batch-iters-negative", batch_args("--iters", "-1"), "Invalid value for '--iters'"),
    ("batch-decimate-negative", batch_args("--decimate", "-5"), "Invalid value for '--decimate'"),
    ("batch-device-cuda", batch_args("--device", "cuda:7"), "Invalid value for '--device'"),
    ("batch-shard-out-of-range", batch_args("--shard", "3/2"), "--shard: expected 1 <= i <= n"),
    ("batch-shard-garbage", batch_args("--shard", "x"), "--shard: expected i/n"),
    ("batch-masks-unknown", batch_args("--masks", "bogus"), "--masks: expected one of"),
    ("batch-init-missing", batch_args(init="{d}/nope.csv"), "results CSV not found"),
    ("batch-init-binary", batch_args(init="{d}/binary.csv"), "not a text file"),
    ("batch-out-is-a-file", batch_args("--out", "{d}/a_file"), "--out: {d}/a_file is a file, not a folder"),
    ("batch-dataset-missing", ["batch", "{d}/no_dataset", "--init", "{d}/init.csv", "--out", "{d}/prev_batch"],
     "dataset not found"),
    # merge
    ("merge-overlap-failed-image", ["merge", "{d}/failed_shard", "{d}/gt.csv", "--out", "{d}/merged.csv"],
     "scene 1 image 1 is also in"),
    ("merge-input-missing", ["merge", "{d}/nope.csv", "--out", "{d}/merged.csv"], "results CSV not found"),
    ("merge-nan-pose", ["merge", "{d}/nan.csv", "--out", "{d}/merged.csv"], "pose contains NaN"),
    ("merge-out-is-a-folder", ["merge", "{d}/gt.csv", "--out", "{d}/a_folder.png"], "--out: {d}/a_folder.png is a folder"),
    ("merge-out-parent-is-a-file", ["merge", "{d}/gt.csv", "--out", "{d}/a_file/m.csv"], "--out: {d}/a_file is a file"),
    # train and the other commands taking --device / --out
    ("train-batch-size-zero", ["train", str(YCBV), "--out", "{d}/t", "--batch-size", "0"], "Invalid value for '--batch-size'"),
    ("train-epochs-zero", ["train", str(YCBV), "--out", "{d}/t", "--epochs", "0"], "Invalid value for '--epochs'"),
    ("train-fewer-images-than-a-batch", ["train", str(YCBV), "--split", "test", "--objects", "21", "--backbone",
                                         "resnet18", "--out", "{d}/t"], "--batch-size: 1 training images are fewer than one batch of 12"),
    ("train-out-is-a-file", ["train", str(YCBV), "--out", "{d}/a_file"], "--out: {d}/a_file is a file"),
    ("train-device-cuda", ["train", str(YCBV), "--out", "{d}/t", "--device", "cuda:7"], "Invalid value for '--device'"),
    # finetune: the teacher's options
    ("finetune-self-weight-without-teacher", finetune_args("--self-weight", "0.5"),
     "--self-weight: only with --teacher refine"),
    ("finetune-refine-iters-without-teacher", finetune_args("--refine-iters", "5"),
     "--refine-iters: only with --teacher refine"),
    ("finetune-label-loss-quantile-above-one", finetune_args("--teacher", "refine", "--label-loss-quantile", "1.5"),
     "Invalid value for '--label-loss-quantile'"),
    ("finetune-self-weight-negative", finetune_args("--teacher", "refine", "--self-weight", "-1"),
     "Invalid value for '--self-weight'"),
    ("finetune-pseudo-labels-is-a-file", finetune_args("--teacher", "refine", "--pseudo-labels", "{d}/a_file"),
     "--pseudo-labels: {d}/a_file is a file, not a folder"),
    ("finetune-pseudo-labels-of-other-settings",
     finetune_args("--teacher", "refine", "--pseudo-labels", "{d}/prev_labels"),
     "{d}/prev_labels: holds pseudo-labels made with other settings"),
    ("study-n-zero", ["study", str(YCBV), "--n", "0", "--out", "{d}/s"], "Invalid value for '--n'"),
    ("study-out-is-a-file", ["study", str(YCBV), "--out", "{d}/a_file"], "--out: {d}/a_file is a file"),
    ("predict-device-cuda", ["predict", str(YCBV), "--model", "{d}/nope.pt", "--out", "{d}/p", "--device", "cuda:7"],
     "Invalid value for '--device'"),
    ("demo-iters-zero", ["demo", "--out", "{d}/demo", "--iters", "0"], "Invalid value for '--iters'"),
    ("demo-out-is-a-file", ["demo", "--out", "{d}/a_file"], "--out: {d}/a_file is a file"),
]


def snapshot(root: Path) -> dict[str, str]:
    """Every file and folder under ``root`` with a digest of its bytes (folders: ``dir``)."""
    return {str(p.relative_to(root)): "dir" if p.is_dir() else hashlib.sha1(p.read_bytes()).hexdigest()
            for p in sorted(root.rglob("*"))}


def assert_one_error_line(stderr: str, expected: str) -> None:
    assert "Traceback" not in stderr, stderr
    lines = [l for l in stderr.splitlines() if not l.startswith("warning: ") and l.strip() not in CLICK_BOILERPLATE
             and not l.startswith(CLICK_BOILERPLATE[:2])]
    assert len(lines) == 1, stderr
    assert lines[0].startswith(("error: ", "Error: ")) and expected in lines[0], stderr


def test_the_corpus_is_large_enough():
    assert len(CASES) >= 60 and len({c[0] for c in CASES}) == len(CASES)


@pytest.mark.parametrize("args, expected", [c[1:] for c in CASES], ids=[c[0] for c in CASES])
def test_bad_input_exits_2_with_one_line_and_touches_nothing(env, args, expected):
    before = snapshot(env)
    res = CliRunner().invoke(cli, [a.replace("{d}", str(env)) for a in args])
    assert res.exit_code == 2, res.output
    assert isinstance(res.exception, SystemExit), res.exception
    assert_one_error_line(res.stderr, expected.replace("{d}", str(env)))
    assert snapshot(env) == before  # no earlier output changed, nothing new left behind (no staging folder)


@pytest.mark.parametrize("args, expected", [
    (refine_args(device="cuda:7"), "Invalid value for '--device'"),
    (["eval", str(YCBV), "{d}/det.csv"], "R is not a rotation matrix"),
    (render_args(width="0"), "Invalid value for '--width'"),
], ids=["refine-device", "eval-det", "render-width"])
def test_bad_input_end_to_end_has_no_traceback(env, args, expected):
    before = snapshot(env)
    res = subprocess.run([sys.executable, "-m", "poserefine.cli.main", *[a.replace("{d}", str(env)) for a in args]],
                         capture_output=True, text=True, cwd=REPO, env={**os.environ, "OMP_NUM_THREADS": "1"})
    assert res.returncode == 2, res.stderr
    assert_one_error_line(res.stderr, expected)
    assert snapshot(env) == before


# ------------------------------------------------------------------------------------------------------------------
# inputs that are usable but implausible, atomic outputs, file modes
# ------------------------------------------------------------------------------------------------------------------
def test_a_failing_rerun_leaves_the_earlier_result_complete(env, tmp_path, monkeypatch):
    out = tmp_path / "run"
    shutil.copytree(env / "prev", out)
    before = snapshot(tmp_path)
    import poserefine.runs.report as report

    def broken_overlay(*args, **kwargs):
        raise OSError("disk full while drawing the overlay")

    monkeypatch.setattr(report, "draw_pose_overlay", broken_overlay)
    res = CliRunner().invoke(cli, refine_args(out=str(out), init=str(env / "init.csv")))
    assert res.exit_code == 1 and "disk full" in str(res.exception)
    # refined.csv, refined.json, iterations.csv and curves.png were written, but only into the staging folder
    assert snapshot(tmp_path) == before


def test_outputs_follow_the_umask_and_a_wrong_unit_mesh_is_warned_about(env, tmp_path):
    from poserefine.io.files import file_mode

    old = os.umask(0o027)
    file_mode.cache_clear()
    try:
        res = CliRunner().invoke(cli, refine_args(out=str(tmp_path / "o"), init=str(env / "init.csv"), model_units="m"))
    finally:
        os.umask(old)
        file_mode.cache_clear()
    assert res.exit_code == 0, res.output
    assert "warning: " in res.stderr and "are the mesh units right" in res.stderr
    doc = json.loads((tmp_path / "o" / "refined.json").read_text())
    assert any("are the mesh units right" in n for n in doc["notes"])
    for name in ("refined.csv", "refined.json", "iterations.csv", "curves.png", "overlay.png"):
        assert (tmp_path / "o" / name).stat().st_mode & 0o777 == 0o640, name
    assert cv2.imread(str(tmp_path / "o" / "overlay.png")).shape == (480, 640, 3)  # the huge box is clipped
    assert [p.name for p in tmp_path.iterdir()] == ["o"]  # no staging folder left


def test_plausible_8bit_depth_and_a_far_depth_are_warned_and_recorded(env, tmp_path):
    from poserefine.io.frame import load_frame
    from poserefine.io.mesh import load_mesh
    from poserefine.io.pose_file import read_pose_file
    from poserefine.runs.plausibility import check_inputs

    K = np.array([[1066.778, 0, 312.9869], [0, 1067.487, 241.3109], [0, 0, 1]])
    with pytest.warns(UserWarning, match="depth image is 8-bit"):
        frame = load_frame(SCENE / "rgb" / "000001.png", K, env / "depth_8bit.png", depth_scale=3.0)  # 0.6 m: plausible
    assert any("8-bit" in n for n in frame.notes)
    mesh = load_mesh(MODEL, units="mm")
    pose, _ = read_pose_file(env / "init.csv")
    assert check_inputs(mesh, pose, K, 640, 480, frame.depth, "d8") == []
    far = Pose(pose.R, pose.t * np.array([1, 1, 2.5]))  # 1.4 m: depth and pose disagree, within 10x
    with pytest.warns(UserWarning, match="depth around the initial pose is 0.6"):
        notes = check_inputs(mesh, far, K, 640, 480, frame.depth, "d8")
    assert len(notes) == 1 and notes[0].startswith("d8: depth around the initial pose")


def test_batch_reports_rgb_only_instances_and_init_rows_of_no_image(env, tmp_path):
    root = tmp_path / "ds"
    shutil.copytree(YCBV, root)
    (root / "test" / "000001" / "depth" / "000001.png").unlink()
    init = tmp_path / "init.csv"
    init.write_text((env / "init.csv").read_text() + (env / "init.csv").read_text().splitlines()[1].replace("1,1,", "1,99,", 1) + "\n")
    res = CliRunner().invoke(cli, ["batch", str(root), "--init", str(init), "--masks", "mask_visib", "--iters", "1",
                                   "--decimate", "300", "--disable", "perceptual", "--out", str(tmp_path / "o")])
    assert res.exit_code == 0, res.output
    assert "1 initial estimates match no image of the dataset" in res.stderr and "scene 1 image 99" in res.stderr
    assert "masks (M^P): given 1" in res.output and "loss terms: mask+ab+ms_ssim 1" in res.output
    assert "RGB-only (no depth image, geometric term off): 1 instances" in res.output
    import csv

    row = next(csv.DictReader((tmp_path / "o" / "instances.csv").open()))
    assert row["mask_source"] == "given" and row["active_terms"] == "mask+ab+ms_ssim"
    assert "no depth image for 000001.png" in row["notes"]
    summary = json.loads((tmp_path / "o" / "summary.json").read_text())
    assert summary["usage"]["rgb_only"] == ["000001_000001_000021_00"]
    assert summary["notes"] and "match no image" in summary["notes"][0]


def test_a_results_csv_with_a_byte_order_mark_is_read(env, tmp_path):
    bom = tmp_path / "bom.csv"
    bom.write_bytes(b"\xef\xbb\xbf" + (env / "gt.csv").read_bytes())
    res = CliRunner().invoke(cli, ["eval", str(YCBV), str(bom)])
    assert res.exit_code == 0, res.output
    assert (tmp_path / "bom_eval.csv").stat().st_mode & 0o777 == 0o666 & ~_umask()


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask
