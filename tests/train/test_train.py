"""Stage-1 training loop: lr schedule, curves and checkpoints, resume = continuing, 2-process CPU DDP."""

from __future__ import annotations

import math
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest
import torch

from poserefine.model import NetworkConfig, ObjectSet, load_model, read_checkpoint
from poserefine.train import TrainConfig, lr_at, train
from tests.toy import ToyPoseDataset

REPO = Path(__file__).resolve().parents[2]

SETUP = """
import numpy as np, torch
from poserefine.model import NetworkConfig, ObjectSet
from tests.toy import ToyPoseDataset

def setup(n=8):
    ds = ToyPoseDataset(n, size=(96, 64))
    objs = ObjectSet([1], [float(ds.mesh.diameter)], ds.mesh.sample_points(60)[None], [np.eye(4, dtype=np.float32)[None]], [False])
    ncfg = NetworkConfig(obj_ids=[1], diameters=[ds.mesh.diameter], backbone=18, base_width=8, fpn_channels=16,
                         fused_channels=8, num_levels=3, head_convs=1, roi_size=8, branch_channels=16, pretrained=False,
                         fcos_sizes=(32.0, 64.0))
    return ds, objs, ncfg
"""
ns: dict = {}
exec(SETUP, ns)
setup = ns["setup"]


def test_lr_schedule_constant_then_cosine():
    assert lr_at(0, 100, 1e-4) == 1e-4 and lr_at(71, 100, 1e-4) == 1e-4
    assert lr_at(72, 100, 1e-4) == pytest.approx(1e-4)
    assert lr_at(86, 100, 1e-4) == pytest.approx(0.5e-4)
    assert lr_at(93, 100, 1e-4) == pytest.approx(1e-4 * 0.5 * (1 + math.cos(math.pi * 21 / 28)))


def test_train_writes_curves_and_resume_equals_continuing(tmp_path):
    ds, objs, ncfg = setup(8)
    val = ToyPoseDataset(2, size=(96, 64), seed=5)
    base = dict(epochs=2, batch_size=4, lr=1e-3, max_val_images=2)
    train(TrainConfig(out_dir=str(tmp_path / "a"), **base), ncfg, objs, ds, val, log=None)
    train(TrainConfig(out_dir=str(tmp_path / "b"), stop_after=1, **base), ncfg, objs, ds, val, log=None)
    assert read_checkpoint(tmp_path / "b" / "last.pt")["train"]["epoch"] == 1
    h = train(TrainConfig(out_dir=str(tmp_path / "b"), resume=True, **base), ncfg, objs, ds, val, log=None)
    # epoch 0 is the network before training, evaluated once (not again on resume)
    assert [r["epoch"] for r in h["epochs"]] == [0, 1, 2] and len(h["iterations"]) == 4
    a, b = load_model(tmp_path / "a" / "model.pt").state_dict(), load_model(tmp_path / "b" / "model.pt").state_dict()
    assert all(torch.allclose(a[k].float(), b[k].float(), atol=1e-6) for k in a)
    for name in ("last.pt", "iterations.csv", "epochs.csv", "curves.png"):
        assert (tmp_path / "a" / name).stat().st_size > 0
    header = (tmp_path / "a" / "epochs.csv").read_text().splitlines()[0].split(",")
    assert {"train_total", "train_pose", "val_add_recall", "val_mask_iou", "val_rot_err_deg"} <= set(header)
    net = load_model(tmp_path / "a" / "model.pt")
    assert net.config.obj_ids == [1] and net.objects.points.shape == (1, 60, 3)


def test_two_process_cpu_ddp_run(tmp_path):
    script = tmp_path / "ddp.py"
    script.write_text(SETUP + textwrap.dedent(f"""
        from pathlib import Path
        import torch.distributed as dist
        from poserefine.train import TrainConfig, train
        torch.set_num_threads(1)
        ds, objs, ncfg = setup(8)
        h = train(TrainConfig(out_dir={str(tmp_path / 'out')!r}, epochs=1, batch_size=4, lr=1e-3), ncfg, objs, ds, None, log=None)
        # one file per rank: two processes printing to one pipe can interleave their lines
        Path({str(tmp_path)!r}, f"rank{{dist.get_rank()}}.txt").write_text(
            f"RANK {{dist.get_rank()}} WORLD {{dist.get_world_size()}} STEPS {{len(h['iterations'])}}")
        dist.destroy_process_group()
    """))
    env = dict(os.environ, OMP_NUM_THREADS="1", PYTHONPATH=str(REPO))
    res = subprocess.run([sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", "2", str(script)],
                         capture_output=True, text=True, env=env, timeout=120)
    assert res.returncode == 0, res.stderr[-3000:]
    # 8 images, 2 ranks x 2 per batch: 2 steps per epoch on each rank
    assert [(tmp_path / f"rank{r}.txt").read_text() for r in (0, 1)] == ["RANK 0 WORLD 2 STEPS 2", "RANK 1 WORLD 2 STEPS 2"]
    assert load_model(tmp_path / "out" / "model.pt").config.backbone == 18


def test_fully_connected_pose_layers_get_a_fan_in_scaled_learning_rate():
    from poserefine.model import Self6DNet
    from poserefine.train.runtime import parameter_groups

    _, _, ncfg = setup(2)
    ncfg.roi_size, ncfg.branch_channels = 16, 16  # fan-in 16 * 16 * 16 = 4096
    net = Self6DNet(ncfg)
    groups = parameter_groups(net, 1e-3)
    fc = {id(p) for m in (net.branches.rot_fc, net.branches.ctr_fc, net.branches.z_fc) for p in m.parameters()}
    by_scale = {g["lr_scale"]: {id(p) for p in g["params"]} for g in groups}
    assert by_scale[0.25] == fc and abs(groups[0]["lr"] - 2.5e-4) < 1e-12
    assert sum(len(g["params"]) for g in groups) == sum(p.requires_grad for p in net.parameters())
    assert all(float(m.weight.abs().sum()) == 0 for m in (net.branches.rot_fc, net.branches.z_fc))  # start at the prior


def test_network_evaluation_takes_the_best_detection_and_counts_misses(monkeypatch):
    """Three images: the true pose (and a worse, lower-scored second detection), the pose shifted by 0.2 diameters
    with half the mask, and nothing detected."""
    import poserefine.eval.network_eval as network_eval
    from poserefine.eval.network_eval import evaluate_network
    from poserefine.geometry.pose import Pose
    from poserefine.model.predict import Detection

    ds, objs, _ = setup(3)
    d = objs.diameters[0]
    answers = []
    for i in range(3):
        it = ds[i]
        R, t, mask = it["R"][0].double().numpy(), it["t"][0].double().numpy(), it["masks"][0].numpy()
        if i == 0:
            answers.append([Detection(1, 0.9, it["boxes"][0].numpy(), Pose(R, t), mask),
                            Detection(1, 0.4, it["boxes"][0].numpy(), Pose(R, t + 0.5), mask)])
        elif i == 1:
            half = mask.copy()
            half[:, int(it["boxes"][0, 0] + it["boxes"][0, 2]) // 2:] = False
            answers.append([Detection(1, 0.9, it["boxes"][0].numpy(), Pose(R, t + [0.2 * d, 0, 0]), half)])
            half_iou = half.sum() / mask.sum()
        else:
            answers.append([])
    calls = iter(answers)
    monkeypatch.setattr(network_eval, "predict_images", lambda *a, **k: [next(calls)])
    m = evaluate_network(None, ds, objs)
    assert m["det_recall"] == pytest.approx(2 / 3) and m["add_recall"] == pytest.approx(1 / 3)
    assert m["rot_err_deg"] == pytest.approx(0.0, abs=0.05)  # float32 rotations: arccos near 1 magnifies rounding
    assert m["trans_err_cm"] == pytest.approx(100 * 0.2 * d / 2)  # the median of 0 and 0.2 d
    assert m["mask_iou"] == pytest.approx((1.0 + half_iou + 0.0) / 3)
