"""``poserefine train`` and ``poserefine predict`` end to end on the bundled real YCB-V frame (tiny settings)."""

from __future__ import annotations

import json

import cv2
import numpy as np
from click.testing import CliRunner

from poserefine.io.bop_files import read_results_csv
from poserefine.cli.main import cli
from poserefine.model import load_model
from poserefine.model.predict import predict_frame
from poserefine.io.bop import BopDataset


def test_train_then_predict_writes_results_and_masks(tmp_path, ycbv_root, monkeypatch):
    monkeypatch.setenv("POSEREFINE_RESNET_WEIGHTS", str(tmp_path / "none.pth"))  # no download attempt
    run = CliRunner().invoke
    res = run(cli, ["train", str(ycbv_root), "--split", "test", "--val-split", "test", "--objects", "21,14",
                    "--backbone", "resnet18", "--epochs", "1", "--batch-size", "1", "--image-size", "128x96",
                    "--roi-size", "8", "--branch-channels", "16", "--out", str(tmp_path / "tr")])
    assert res.exit_code == 0, res.output
    assert "randomly initialised" in res.output
    net = load_model(tmp_path / "tr" / "model.pt")
    assert net.config.input_size in ([128, 96], (128, 96)) and net.config.obj_ids == [21, 14]
    res = run(cli, ["predict", str(ycbv_root), "--model", str(tmp_path / "tr" / "model.pt"), "--out", str(tmp_path / "p"),
                    "--score-threshold", "0"])
    assert res.exit_code == 0, res.output
    rows = read_results_csv(tmp_path / "p" / "results.csv")
    assert {r.obj_id for r in rows} == {14, 21} and all(r.time > 0 for r in rows)
    info = json.loads((tmp_path / "p" / "mask_pred" / "000001" / "mask_pred_info.json").read_text())
    entry = info["1"][0]
    png = cv2.imread(str(tmp_path / "p" / "mask_pred" / "000001" / entry["file"]), cv2.IMREAD_UNCHANGED)
    assert png.dtype == np.uint8 and png.shape == (480, 640) and set(np.unique(png)) <= {0, 255}
    # the library API gives full-image masks and boxes for a frame of any size
    dets = predict_frame(net, BopDataset(ycbv_root).load_frame(1, 1, with_depth=False), score_threshold=0.0)
    assert dets and dets[0].mask.shape == (480, 640) and dets[0].box[2] <= 640
    res = run(cli, ["predict", str(ycbv_root), "--model", str(tmp_path / "nope.pt"), "--out", str(tmp_path / "q")])
    assert res.exit_code == 2 and "model checkpoint not found" in res.output
