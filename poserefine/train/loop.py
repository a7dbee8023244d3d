"""Stage-1 training of the Self6D network on synthetic RGB (paper, Sec. 3 and supplement).

RAdam + Lookahead, lr 1e-4 constant for the first 72 % of the steps and cosine-decayed to 0 afterwards. Pose/mask
branches are trained on the ground-truth boxes, jittered, so they do not depend on the detector during training.
Runs on one process, or on several (CPU: gloo, CUDA: nccl) when started by ``torchrun``: each process takes its
share of every epoch (``DistributedSampler``), gradients are averaged by DDP, rank 0 evaluates and writes (the run
itself: :class:`poserefine.train.runtime.TrainingRun`, shared with stage 2).

Writes to ``out_dir``: ``last.pt`` (after every epoch, resumable), ``model.pt`` (the final network),
``iterations.csv`` (per-step losses and lr), ``epochs.csv`` (mean losses and held-out metrics per epoch; epoch 0 is
the network before training) and ``curves.png``. Poses are model-to-camera, metres, OpenCV camera.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import torch
from torch import nn
from torch.utils.data import Dataset

from ..eval.network_eval import evaluate_network
from ..model.checkpoint import ObjectSet
from ..model.loss import Stage1Loss, Stage1Weights, jitter_boxes
from ..model.network import NetworkConfig, Self6DNet
from ..settings import override, setting
from .runtime import RunConfig, TrainingRun, curves_figure, label_loss_axis, plot_evaluation_panels, save_curves

__all__ = ["TrainConfig", "train", "plot_stage1_curves", "supervised_forward", "STAGE1_TERMS"]

STAGE1_TERMS = ("total", "cls", "box", "centerness", "mask", "pose")


@dataclass
class TrainConfig(RunConfig):
    """Stage-1 training settings (the paper's: batch 12, 8 epochs, lr 1e-4, cosine decay after 72 %); the shared ones
    are :class:`poserefine.train.runtime.RunConfig`'s.

    Attributes:
        jitter_shift, jitter_scale: training ROI noise (fractions of the box size).
        n_points: model points per object for the pose loss.
        max_val_images: images of the held-out split evaluated per epoch (None: all).
        backbone_weights: ImageNet ResNet file (else torch hub / ``$POSEREFINE_RESNET_WEIGHTS`` / random init).
    """

    out_dir: str = "train_out"
    epochs: int = override(RunConfig, "epochs", 8)
    batch_size: int = override(RunConfig, "batch_size", 12)
    jitter_shift: float = 0.1
    jitter_scale: float = 0.1
    n_points: int = 500
    max_val_images: int | None = setting(200, help="Held-out images per evaluation.")
    backbone_weights: str | None = setting(None, help="ImageNet ResNet state dict (torchvision's); default torch hub or "
                                                      "$POSEREFINE_RESNET_WEIGHTS, else random.")
    weights: Stage1Weights = field(default_factory=Stage1Weights)


def plot_stage1_curves(path: Path, iterations: list[dict], epochs: list[dict]) -> Path:
    """``curves.png``: the loss terms per step (log scale), and per epoch the held-out recalls / mask IoU and the median
    rotation and translation errors."""
    fig, axes = curves_figure()
    steps = [r["step"] for r in iterations]
    for k in STAGE1_TERMS:
        axes[0].plot(steps, [max(r[k], 1e-6) for r in iterations], label=k, lw=1 if k != "total" else 2)
    label_loss_axis(axes[0], "stage-1 loss", 8)
    plot_evaluation_panels(axes[1], axes[2], epochs, "val", "held-out split", "ADD(-S) < 0.1 d", "detected")
    return save_curves(fig, axes, path)


def _ground_truth(batch: dict, net: Self6DNet, device) -> dict:
    """Per-image boxes, class labels and masks of the known objects, and concatenated R, t (dropping unknown ids)."""
    boxes, labels, masks, R, t = [], [], [], [], []
    for b in range(len(batch["boxes"])):
        lab = net.label_of(batch["obj_ids"][b].long())
        keep = (lab >= 0) & (batch["masks"][b].flatten(1).any(1))
        boxes.append(batch["boxes"][b][keep].to(device))
        labels.append(lab[keep].to(device))
        masks.append(batch["masks"][b][keep].to(device))
        R.append(batch["R"][b][keep])
        t.append(batch["t"][b][keep])
    return {"boxes": boxes, "labels": labels, "masks": masks, "R": torch.cat(R).to(device), "t": torch.cat(t).to(device)}


def _build_network(cfg: TrainConfig, net_cfg: NetworkConfig, objects: ObjectSet, run: TrainingRun
                   ) -> tuple[Self6DNet, Stage1Loss]:
    """The network (the resumed one's config and weights, else ``net_cfg`` with the backbone weights) in train mode
    on the run's device, and the stage-1 loss for ``objects``."""
    doc = run.resume_doc
    if doc is not None:
        net_cfg = NetworkConfig.from_dict(doc["config"])
        net_cfg.pretrained = False
    net = Self6DNet(net_cfg, backbone_weights=None if doc else cfg.backbone_weights)
    if doc is not None:
        net.load_state_dict(doc["state_dict"])
    net.objects = objects
    net.to(run.device).train()
    crit = Stage1Loss.for_objects(objects, cfg.weights, net_cfg.fcos_sizes, net_cfg.center_radius).to(run.device)
    return net, crit


def supervised_forward(model: nn.Module, net: Self6DNet, batch: dict, device: torch.device,
                       generator: torch.Generator | None, jitter_shift: float, jitter_scale: float
                       ) -> tuple[dict, dict]:
    """The output of ``model`` (``net``, possibly DDP-wrapped) on ``batch``'s labelled instances, their boxes jittered
    with ``generator``, and the labels (``_ground_truth``): what the stage-1 loss compares. Stage 1 and fine-tuning on
    pseudo-labels both step with it."""
    gt = _ground_truth(batch, net, device)
    rois = [jitter_boxes(b, generator, jitter_shift, jitter_scale) for b in gt["boxes"]]
    out = model(batch["image"].to(device), batch["K"].to(device), rois=rois, labels=gt["labels"])
    return out, gt


def _train_step(cfg: TrainConfig, run: TrainingRun, model: nn.Module, net: Self6DNet, crit: Stage1Loss,
                batch: dict) -> dict[str, float]:
    """One optimiser step on ``batch`` (jittered ground-truth ROIs); the loss terms averaged over the processes."""
    out, gt = supervised_forward(model, net, batch, run.device, run.step_generator(), cfg.jitter_shift,
                                 cfg.jitter_scale)
    terms = crit(out, gt, net.strides)
    run.optimizer_step(terms["total"])
    return run.mean_over_processes({k: float(terms[k].detach()) for k in STAGE1_TERMS})


def train(
    cfg: TrainConfig, net_cfg: NetworkConfig, objects: ObjectSet, train_set: Dataset, val_set: Dataset | None = None,
    log: Callable[[str], None] | None = print,
) -> dict:
    """Train (or resume) and return ``{"epochs": [...], "iterations": [...]}`` (rank 0's curves)."""
    run = TrainingRun(cfg, log)
    run.require_one_batch(len(train_set), "training images")
    net, crit = _build_network(cfg, net_cfg, objects, run)
    model = run.wrap(net)
    run.prepare(net, train_set, "training images")
    if not net.pretrained_loaded and run.resume_doc is None:
        run.say("note: backbone randomly initialised")

    def validate(label: str) -> dict:
        metrics = evaluate_network(net, val_set, objects, run.device, cfg.max_val_images)
        return run.report_metrics(metrics, "val", label)

    if run.resume_doc is None and val_set is not None:
        # epoch 0: the network before training, the baseline every later epoch is read against
        if run.is_main:
            run.history["epochs"].append({"epoch": 0, "step": 0, **validate("epoch 0 (before training)")})
        run.barrier()
    for epoch in run.epochs():
        if hasattr(train_set, "set_epoch"):  # new augmentation draws; workers are re-created each epoch and see it
            train_set.set_epoch(epoch)
        sums = {k: 0.0 for k in STAGE1_TERMS}
        t0 = time.perf_counter()
        for it, batch in enumerate(run.loader):
            lr = run.schedule_lr()
            vals = _train_step(cfg, run, model, net, crit, batch)
            for k in STAGE1_TERMS:
                sums[k] += vals[k]
            run.history["iterations"].append({"step": run.step, "epoch": epoch + 1, "lr": lr, **vals})
            run.progress(epoch, it, lr, " ".join(f"{k} {vals[k]:.4f}" for k in STAGE1_TERMS))
        row = run.epoch_row(epoch, t0, {k: sums[k] / run.steps_per_epoch for k in STAGE1_TERMS})
        if run.is_main:
            if val_set is not None:
                row.update(validate(f"epoch {epoch + 1}"))
            run.history["epochs"].append(row)
            run.save_epoch(epoch, net, objects, {"train_config": cfg.to_dict()}, plot_stage1_curves)
        run.barrier()
    return run.finish(net, objects)
