"""refine and batch with --init-model: the pose network gives the initial pose (and the mask) itself."""

import json

import numpy as np
import pytest
import torch
from click.testing import CliRunner

from poserefine.io.bop_files import read_results_csv
from poserefine.cli.main import cli
from poserefine.model import NetworkConfig, ObjectSet, Self6DNet, load_model
from poserefine.model.checkpoint import save_checkpoint
from poserefine.model.predict import predict_frame
from tests.conftest import FOAM_BRICK, YCBV

SCENE = YCBV / "test" / "000001"
FAST = ["--iters", "1", "--disable", "perceptual"]


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory):
    """A tiny untrained network whose detector fires everywhere (so that it has detections to hand on)."""
    torch.manual_seed(0)
    objs = ObjectSet.from_bop(YCBV, [FOAM_BRICK], n_points=50)
    cfg = NetworkConfig(obj_ids=[FOAM_BRICK], diameters=objs.diameters, backbone=18, base_width=8, fpn_channels=16,
                        fused_channels=8, num_levels=3, head_convs=1, roi_size=8, branch_channels=16, pretrained=False,
                        fcos_sizes=(32.0, 64.0), input_size=(128, 96))
    net = Self6DNet(cfg)
    with torch.no_grad():
        net.head.cls_logits.bias.fill_(4.0)
    return save_checkpoint(tmp_path_factory.mktemp("net") / "tiny.pt", net, objs)


def test_refine_starts_from_the_network(tmp_path, checkpoint, ycbv):
    args = ["refine", "--rgb", str(SCENE / "rgb" / "000001.png"), "--depth", str(SCENE / "depth" / "000001.png"),
            "--camera", str(SCENE / "scene_camera.json"), "--im-id", "1", "--model", str(YCBV / "models" / "obj_000021.ply"),
            "--model-units", "mm", "--init-model", str(checkpoint), "--obj-id", str(FOAM_BRICK),
            "--mask", str(SCENE / "mask_visib" / "000001_000002.png"), "--out", str(tmp_path / "o")] + FAST
    res = CliRunner().invoke(cli, args)
    expected = predict_frame(load_model(checkpoint), ycbv.load_frame(1, 1))[0].pose
    assert res.exit_code == 0, res.output
    doc = json.loads((tmp_path / "o" / "refined.json").read_text())
    np.testing.assert_allclose(np.asarray(doc["init_pose"]["t_m"]), expected.t, atol=1e-6)
    both = CliRunner().invoke(cli, args + ["--init", str(tmp_path / "o" / "refined.csv")])
    assert both.exit_code == 2 and "exactly one of --init or --init-model" in both.output


def test_batch_runs_the_network_and_uses_its_masks(tmp_path, checkpoint):
    res = CliRunner().invoke(cli, ["batch", str(YCBV), "--init-model", str(checkpoint), "--out", str(tmp_path / "b")] + FAST)
    assert res.exit_code == 0, res.output
    rows = read_results_csv(tmp_path / "b" / "network" / "results.csv")
    assert [r.obj_id for r in rows] == [FOAM_BRICK]
    assert (tmp_path / "b" / "network" / "mask_pred" / "000001" / "mask_pred_info.json").exists()
    log = (tmp_path / "b" / "instances.csv").read_text()
    assert "000001_000001_000021_00" in log
    assert "network/mask_pred/000001/mask_pred/000001_000000.png" in log  # the network's own mask is M^P
