"""Stage-2 fine-tuning: L_self gradients reach the network and a step lowers L_self on its batch; the loop writes
curves, evaluates before and after, and resumes."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from poserefine.losses import LossWeights, SelfLoss, make_self_loss, resolve_objective
from poserefine.model import NetworkConfig, ObjectSet, Self6DNet
from poserefine.model.checkpoint import save_checkpoint
from poserefine.model.predict import Detection
from poserefine.refine.optim import make_optimizer
from poserefine.data.datasets import collate_pose_batch
from poserefine.train.finetune import FinetuneConfig, finetune, self_supervised_loss
from tests.toy import ToyPoseDataset

WEIGHTS = LossWeights().without("perceptual")


def tiny(ds: ToyPoseDataset) -> tuple[Self6DNet, ObjectSet]:
    torch.manual_seed(0)
    cfg = NetworkConfig(obj_ids=[1], diameters=[ds.mesh.diameter], backbone=18, base_width=8, fpn_channels=16,
                        fused_channels=8, num_levels=3, head_convs=1, roi_size=8, branch_channels=16, pretrained=False,
                        fcos_sizes=(32.0, 64.0), input_size=ds.size)
    objs = ObjectSet([1], [float(ds.mesh.diameter)], ds.mesh.sample_points(60)[None], [np.eye(4, dtype=np.float32)[None]], [False])
    net = Self6DNet(cfg)
    net.objects = objs
    return net, objs


def gt_teacher(ds: ToyPoseDataset, indices):
    """Boxes and masks from the toy ground truth, standing in for a trained stage-1 network."""
    def teach(images, K):
        out = []
        for i in indices:
            it = ds[i]
            out.append([Detection(1, 1.0, it["boxes"][0].numpy(), None, it["masks"][0].numpy())])
        return out
    return teach


def test_one_step_lowers_self_loss_on_its_batch():
    ds = ToyPoseDataset(3, size=(96, 64), seed=4)
    net, _ = tiny(ds)
    net.train()
    batch = collate_pose_batch([ds[i] for i in range(3)])
    cfg = FinetuneConfig(crop_size=176)
    loss = SelfLoss(WEIGHTS, None, 300)
    teach = gt_teacher(ds, range(3))
    before, terms, used = self_supervised_loss(net, teach, batch, {1: ds.mesh}, loss, cfg)
    assert used == 3 and set(terms) == {"mask", "ab", "ms_ssim", "geom"}
    # the paper's optimiser and learning rate: RAdam's first steps are plain (momentum) gradient steps
    opt = make_optimizer([{"params": [p for p in net.parameters() if p.requires_grad], "lr": 1e-4}], "radam_lookahead")
    opt.zero_grad()
    before.backward()
    # the loss reaches the pose branches through the renderer (their output layers start at zero, so the features
    # below get gradients from the second step on), not the detector head
    for fc in (net.branches.rot_fc, net.branches.ctr_fc, net.branches.z_fc):
        assert fc.weight.grad is not None and fc.weight.grad.abs().sum() > 0
    assert all(p.grad is None or p.grad.abs().sum() == 0 for p in net.head.parameters())
    torch.nn.utils.clip_grad_norm_(net.parameters(), cfg.max_grad_norm)  # as the fine-tuning loop does
    opt.step()
    with torch.no_grad():
        after, _, _ = self_supervised_loss(net, teach, batch, {1: ds.mesh}, loss, cfg)
    assert float(after) < float(before.detach()), (float(before.detach()), float(after))


def test_finetune_loop_writes_curves_and_resumes(tmp_path):
    ds = ToyPoseDataset(3, size=(96, 64), seed=5)
    net, objs = tiny(ds)
    stage1 = save_checkpoint(tmp_path / "stage1.pt", net, objs)
    cfg = FinetuneConfig(out_dir=str(tmp_path / "ft"), epochs=2, stop_after=1, batch_size=3, weights=WEIGHTS,
                         crop_size=176, score_threshold=0.0, geom_max_points=200, max_eval_images=2)
    hist = finetune(cfg, stage1, ds, {1: ds.mesh}, eval_set=ds, log=None)
    assert [r["epoch"] for r in hist["epochs"]] == [0, 1]  # epoch 0: the stage-1 network itself
    assert "eval_add_recall" in hist["epochs"][0] and "eval_mask_iou" in hist["epochs"][1]
    for name in ("last.pt", "iterations.csv", "epochs.csv", "curves.png"):
        assert (tmp_path / "ft" / name).exists(), name
    cfg.resume, cfg.stop_after = True, None
    hist2 = finetune(cfg, stage1, ds, {1: ds.mesh}, eval_set=ds, log=None)
    assert [r["epoch"] for r in hist2["epochs"]] == [0, 1, 2] and len(hist2["iterations"]) == 2
    assert (tmp_path / "ft" / "model.pt").exists()


def test_two_process_cpu_ddp_finetune(tmp_path):
    """torchrun with 2 CPU processes (gloo), in both teacher modes: both ranks step, gradients are averaged, rank 0
    writes; with the refiner as teacher, the pseudo-label pass refines each frame of the split on exactly one rank
    and both ranks train on the merged labels."""
    import json
    import os
    import subprocess
    import sys
    import textwrap
    from pathlib import Path

    from tests.toy import synth_brick_split, tiny_brick_checkpoint

    repo = Path(__file__).resolve().parents[2]
    ds = ToyPoseDataset(4, size=(96, 64), seed=6)
    net, objs = tiny(ds)
    stage1 = save_checkpoint(tmp_path / "stage1.pt", net, objs)
    data = synth_brick_split(tmp_path / "data")
    brick = tiny_brick_checkpoint(data, tmp_path / "brick.pt")
    script = tmp_path / "ddp_ft.py"
    script.write_text(textwrap.dedent(f"""
        import torch, torch.distributed as dist
        import poserefine.runs.batch as batch
        import poserefine.train.pseudo_labels as pl
        from poserefine.data.datasets import PoseDataset
        from poserefine.io.bop import BopDataset
        from poserefine.losses import LossWeights
        from poserefine.refine import RefineConfig
        from poserefine.train.finetune import FinetuneConfig, finetune
        from tests.toy import GroundTruthTeacher, ToyPoseDataset
        torch.set_num_threads(1)
        ds = ToyPoseDataset(4, size=(96, 64), seed=6)
        cfg = FinetuneConfig(out_dir={str(tmp_path / 'ft')!r}, epochs=1, batch_size=2, crop_size=176, score_threshold=0.0,
                             weights=LossWeights().without("perceptual"), geom_max_points=100)
        h = finetune(cfg, {str(stage1)!r}, ds, {{1: ds.mesh}}, None, log=None)
        rank = dist.get_rank()
        # the refiner as teacher: which rank refines which frame
        refine_item = batch.refine_item
        def logged(job):
            open({str(tmp_path)!r} + f"/refined{{rank}}.txt", "a").write(job[1].key + "\\n")
            return refine_item(job)
        batch.refine_item = logged
        offsets = {{0: (0.01, 0, 0.015), 1: (-0.01, 0.005, 0.01), 2: (0.005, -0.01, 0)}}
        pl.predict_initial_poses = GroundTruthTeacher(offsets)
        fast = RefineConfig(iters=10, hypotheses=1, coarse_crop_size=None, schedule=None, crop_size=96,
                            weights=LossWeights().only("mask", "geom"))
        spec = batch.DatasetSpec({str(data)!r}, "train_synth")
        labels = pl.build_pseudo_labels(pl.PseudoLabelConfig({str(brick)!r}, spec, fast, 0.5),
                                        {str(tmp_path / 'labels')!r}, progress=False, log=None)
        train = PoseDataset({str(data)!r}, "train_synth", size=(160, 120), labels=labels.frame_labels())
        cfg = FinetuneConfig(out_dir={str(tmp_path / 'ft_refine')!r}, epochs=1, batch_size=2, teacher="refine")
        meshes = {{21: BopDataset({str(data)!r}, "train_synth").mesh(21)}}
        h2 = finetune(cfg, {str(brick)!r}, train, meshes, None, log=None)
        open({str(tmp_path)!r} + f"/rank{{rank}}.txt", "w").write(
            f"STEPS {{len(h['iterations'])}} LABELS {{len(labels.labels)}} REFINE_STEPS {{len(h2['iterations'])}}")
        dist.destroy_process_group()
    """))
    env = dict(os.environ, OMP_NUM_THREADS="1", PYTHONPATH=str(repo))
    res = subprocess.run([sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", "2", str(script)],
                         capture_output=True, text=True, env=env, timeout=240)
    assert res.returncode == 0, res.stdout[-2000:] + res.stderr[-3000:]
    # direct: 4 frames, 2 ranks x 1 per batch: 2 steps per epoch on each rank; refine: however many frames got a label
    # (the same on both ranks, read from the merged manifest), 1 per rank per step
    labelled = len(json.loads((tmp_path / "labels" / "pseudo_labels.json").read_text())["labels"])
    assert labelled >= 2
    for rank in (0, 1):
        assert (tmp_path / f"rank{rank}.txt").read_text() == f"STEPS 2 LABELS {labelled} REFINE_STEPS {labelled // 2}"
    assert (tmp_path / "ft" / "model.pt").exists() and (tmp_path / "ft_refine" / "model.pt").exists()
    # whole images dealt round-robin: each of the 4 frames refined once, on one rank, every rank a share
    shards = [(tmp_path / f"refined{rank}.txt").read_text().split() for rank in (0, 1)]
    assert sorted(shards[0] + shards[1]) == [f"{j // 2:06d}_{j % 2:06d}_000021_00" for j in range(4)]
    assert len(shards[0]) == len(shards[1]) == 2
    assert len(list((tmp_path / "labels" / "instances").glob("*.json"))) == 4


class _FixedPose(torch.nn.Module):
    """A student that returns given poses: isolates the loss from the network."""

    def __init__(self, R: torch.Tensor, t: torch.Tensor):
        super().__init__()
        self.R, self.t, self.branches = R, t, torch.nn.Linear(1, 1)

    def label_of(self, ids: torch.Tensor) -> torch.Tensor:
        return ids * 0

    def forward(self, images, K, rois, labels):
        return {"R": self.R, "t": self.t}


def test_geom_extent_ignores_teacher_mask_pixels_on_the_background():
    import cv2

    ds = ToyPoseDataset(1, size=(96, 64), seed=6)
    it = ds[0]
    batch = collate_pose_batch([it])
    batch["depth"] = torch.where(batch["depth"] > 0, batch["depth"], torch.tensor(1.2))  # a wall behind the object
    spilled = cv2.dilate(it["masks"][0].numpy().astype(np.uint8), np.ones((7, 7), np.uint8)).astype(bool)

    def teach(images, K):
        return [[Detection(1, 1.0, it["boxes"][0].numpy(), None, spilled)]]

    at_gt = _FixedPose(it["R"][:1].float(), it["t"][:1].float())
    loss = SelfLoss(LossWeights().only("geom"), None, 2000)
    geom = {}
    for extent in (None, 1.0):
        cfg = FinetuneConfig(crop_size=176, geom_extent=extent, geom_max_points=2000)
        _, terms, used = self_supervised_loss(at_gt, teach, batch, {1: ds.mesh}, loss, cfg)
        geom[extent] = terms["geom"]
    # the wall points, ~0.8 m behind the object, dominate the chamfer distance of the true pose unless dropped
    assert geom[None] > 0.05 and geom[1.0] < 0.005, geom


def test_train_branches_only_keeps_the_stage1_features(tmp_path):
    from poserefine.model.checkpoint import load_model

    ds = ToyPoseDataset(3, size=(96, 64), seed=5)
    net, objs = tiny(ds)
    stage1 = save_checkpoint(tmp_path / "stage1.pt", net, objs)
    before = {k: v.clone() for k, v in net.state_dict().items()}
    changed = {}
    for trainable in ("all", "branches"):
        # two steps: the pose outputs start at zero weights, so the layers below them get gradients from the second on
        cfg = FinetuneConfig(out_dir=str(tmp_path / trainable), epochs=2, batch_size=3, weights=WEIGHTS, crop_size=176,
                             score_threshold=0.0, geom_max_points=200, trainable=trainable)
        finetune(cfg, stage1, ds, {1: ds.mesh}, log=None)
        after = load_model(tmp_path / trainable / "model.pt").state_dict()
        changed[trainable] = {k.split(".")[0] for k, v in after.items()
                              if v.is_floating_point() and not torch.equal(v, before[k])}
    assert {"backbone", "branches"} <= changed["all"]
    assert changed["branches"] == {"branches"}
    with pytest.raises(ValueError, match="trainable"):
        finetune(FinetuneConfig(out_dir=str(tmp_path / "bad"), trainable="everything"), stage1, ds, {1: ds.mesh}, log=None)


def test_running_mean_of_the_loss_curve_skips_steps_without_detections():
    from poserefine.train.finetune import _running_mean

    got = _running_mean(np.array([1.0, np.nan, 3.0, 5.0]), 2)
    assert np.allclose(got, [1.0, 1.0, 3.0, 4.0])
    assert np.isnan(_running_mean(np.array([np.nan, np.nan]), 2)).all()


@pytest.mark.parametrize("objective", ["paper", "unbiased"])
def test_self_supervised_loss_equals_the_refiners_window_on_the_same_frames(objective):
    """Fine-tuning crops on the device (torch), the refiner crops numpy frames (cv2): the same windows, M^P and depth,
    and L_self within the RGB's uint8 rounding, which only the cv2 path has; under either objective."""
    from poserefine.io.frame import Frame
    from poserefine.refine import ComparisonWindow, compare
    from poserefine.render.mesh_data import cached_render_mesh

    ds = ToyPoseDataset(3, size=(96, 64), seed=4)
    batch = collate_pose_batch([ds[i] for i in range(3)])
    R = torch.stack([ds[i]["R"][0] for i in range(3)]).float()
    t = torch.stack([ds[i]["t"][0] for i in range(3)]).float() + torch.tensor([0.004, -0.003, 0.01])  # off the truth
    loss = make_self_loss(objective, WEIGHTS, None, 300)
    obj = resolve_objective(objective)
    cfg = FinetuneConfig(crop_size=176, geom_extent=1.0, objective=objective)
    total, terms, used = self_supervised_loss(_FixedPose(R, t), gt_teacher(ds, range(3)), batch, {1: ds.mesh}, loss, cfg,
                                              seed=7)
    assert used == 3
    rmesh = cached_render_mesh(ds.mesh, torch.device("cpu"))
    ref_totals, ref_terms = [], []
    for i in range(3):
        it = ds[i]
        rgb = (it["image"].permute(1, 2, 0).numpy() * 255).round().astype(np.uint8)
        frame = Frame(rgb, it["K"].double().numpy(), it["depth"].numpy())
        window = ComparisonWindow.from_frame(frame, [it["masks"][0].numpy()], None, cfg.crop_size, cfg.crop_scale, loss,
                                             seed=7, geom_max_extent=cfg.geom_extent * ds.mesh.diameter,
                                             occlusion_tolerance=obj.occlusion_tolerance(ds.mesh.diameter))
        tot, trm, _ = compare(window, rmesh, R[i : i + 1], t[i : i + 1], loss, seed=7,
                              aggregate=obj.silhouette_aggregate(cfg.aggregate))
        ref_totals.append(float(tot[0]))
        ref_terms.append({k: float(v[0]) for k, v in trm.items()})
    assert float(total.detach()) == pytest.approx(np.mean(ref_totals), rel=1e-3)
    for k, v in terms.items():
        assert v == pytest.approx(np.mean([r[k] for r in ref_terms]), rel=1e-3, abs=1e-6), k
