"""Stage-1 training of the Self6D network on synthetic RGB (paper, Sec. 3 and supplement).

RAdam + Lookahead, lr 1e-4 constant for the first 72 % of the steps and cosine-decayed to 0 afterwards. Pose/mask
branches are trained on the ground-truth boxes, jittered, so they do not depend on the detector during training.
Runs on one process, or on several (CPU: gloo, CUDA: nccl) when started by ``torchrun``: each process takes its
share of every epoch (``DistributedSampler``), gradients are averaged by DDP, rank 0 evaluates and writes.

Writes to ``out_dir``: ``last.pt`` (after every epoch, resumable), ``model.pt`` (the final network),
``iterations.csv`` (per-step losses and lr), ``epochs.csv`` (mean losses and held-out metrics per epoch; epoch 0 is
the network before training) and
``curves.png``.
"""

from __future__ import annotations

import dataclasses
import math
import os
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import torch
import torch.distributed as dist
from torch.utils.data import DataLoader, Dataset
from torch.utils.data.distributed import DistributedSampler

from ..io.files import atomic_write, atomic_write_text
from ..model.checkpoint import ObjectSet, read_checkpoint, save_checkpoint
from ..model.loss import LossWeights, Stage1Loss, jitter_boxes
from ..model.network import NetworkConfig, Self6DNet
from ..refine.optim import make_optimizer
from ..data.loading import collate_pose_batch
from ..eval.network_eval import evaluate

__all__ = ["TrainConfig", "train", "lr_at", "TERMS"]

TERMS = ("total", "cls", "box", "centerness", "mask", "pose")


@dataclass
class TrainConfig:
    """Stage-1 training settings (the paper's: batch 12, 8 epochs, lr 1e-4, cosine decay after 72 %).

    Attributes:
        out_dir: output folder (checkpoints, curves).
        resume: continue from ``out_dir/last.pt`` when it exists (same ``epochs`` keeps the same lr schedule).
        stop_after: stop after this epoch (the schedule still spans ``epochs``), e.g. to train in chunks.
        jitter_shift, jitter_scale: training ROI noise (fractions of the box size).
        n_points: model points per object for the pose loss.
        max_val_images: images of the held-out split evaluated per epoch (None: all).
        backbone_weights: ImageNet ResNet file (else torch hub / ``$POSEREFINE_RESNET_WEIGHTS`` / random init).
    """

    out_dir: str = "train_out"
    epochs: int = 8
    batch_size: int = 12
    lr: float = 1e-4
    decay_start: float = 0.72
    optimizer: str = "radam_lookahead"
    workers: int = 0
    device: str = "cpu"
    seed: int = 0
    resume: bool = False
    stop_after: int | None = None
    jitter_shift: float = 0.1
    jitter_scale: float = 0.1
    n_points: int = 500
    max_val_images: int | None = 200
    backbone_weights: str | None = None
    weights: LossWeights = field(default_factory=LossWeights)
    # total gradient norm cap: RAdam's first steps are un-normalised momentum SGD, and the pose term's gradient
    # through the flattened-ROI fully connected layers reaches norms of several hundred (measured), which
    # otherwise throws the pose branches far off in the first few steps
    max_grad_norm: float | None = 5.0

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)


def lr_at(step: int, total: int, base: float, decay_start: float = 0.72) -> float:
    """Learning rate at ``step`` of ``total``: ``base`` until ``decay_start * total``, then a cosine to 0."""
    s0 = int(decay_start * total)
    if step < s0 or total <= s0:
        return base
    return base * 0.5 * (1 + math.cos(math.pi * (step - s0) / (total - s0)))


def _dist_env() -> tuple[int, int, int]:
    """(world size, rank, local rank) from torchrun's environment; (1, 0, 0) otherwise."""
    ws = int(os.environ.get("WORLD_SIZE", "1"))
    return ws, int(os.environ.get("RANK", "0")), int(os.environ.get("LOCAL_RANK", "0"))


FC_REFERENCE_FAN_IN = 1024


def parameter_groups(net: Self6DNet, lr: float) -> list[dict]:
    """Optimiser groups: the pose branches' fully connected layers (on flattened ROI maps, fan-in C x S x S) get
    ``lr * min(1, 1024 / fan_in)``. Adam-type steps move every weight by about ``lr``, so a layer's output moves by up
    to ``lr * fan_in`` per step; scaling keeps that at the level of a 1024-input layer."""
    scale_of: dict[int, float] = {}
    for m in net.branches.modules():
        if isinstance(m, torch.nn.Linear):
            for p in m.parameters():
                scale_of[id(p)] = min(1.0, FC_REFERENCE_FAN_IN / m.in_features)
    groups: dict[float, list] = {}
    for p in net.parameters():
        if p.requires_grad:
            groups.setdefault(scale_of.get(id(p), 1.0), []).append(p)
    return [{"params": ps, "lr": lr * scale, "lr_scale": scale} for scale, ps in sorted(groups.items())]


def setup_distributed(device_name: str) -> tuple[int, int, torch.device]:
    """``(world size, rank, device)``; under torchrun, joins the process group (nccl on CUDA, gloo on CPU) and
    gives each process its local GPU."""
    world, rank, local_rank = _dist_env()
    device = torch.device(device_name)
    if world > 1:
        if device.type == "cuda":
            device = torch.device("cuda", local_rank)
            torch.cuda.set_device(device)
        if not dist.is_initialized():
            dist.init_process_group("nccl" if device.type == "cuda" else "gloo")
    return world, rank, device


def epoch_loader(dataset: Dataset, batch_size: int, world: int, rank: int, seed: int, workers: int
                 ) -> tuple[DistributedSampler, DataLoader]:
    """This process's share of every epoch (shuffled with ``seed``; ``batch_size`` is over all processes)."""
    sampler = DistributedSampler(dataset, num_replicas=world, rank=rank, shuffle=True, seed=seed, drop_last=True)
    loader = DataLoader(dataset, batch_size=max(1, batch_size // world), sampler=sampler, num_workers=workers,
                        collate_fn=collate_pose_batch, drop_last=True)
    return sampler, loader


def write_rows_csv(path: Path, rows: list[dict]) -> None:
    """CSV of dict rows whose keys may differ (the union of keys in first-seen order, blank where a row has none),
    written atomically."""
    if not rows:
        return
    keys: list[str] = []
    for r in rows:
        keys += [k for k in r if k not in keys]
    lines = [",".join(keys)] + [",".join(f"{r[k]}" if k in r else "" for k in keys) for r in rows]
    atomic_write_text(path, "\n".join(lines) + "\n")


def plot_curves(path: Path, iterations: list[dict], epochs: list[dict]) -> None:
    """``curves.png``: the loss terms per step (log scale), and per epoch the held-out recalls / mask IoU and the median
    rotation and translation errors."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 3, figsize=(15, 4))
    steps = [r["step"] for r in iterations]
    for k in TERMS:
        axes[0].plot(steps, [max(r[k], 1e-6) for r in iterations], label=k, lw=1 if k != "total" else 2)
    axes[0].set_yscale("log")
    axes[0].set_xlabel("step")
    axes[0].set_title("stage-1 loss")
    axes[0].legend(fontsize=8)
    ep = [r["epoch"] for r in epochs]
    for k, lab in (("val_add_recall", "ADD(-S) < 0.1 d"), ("val_mask_iou", "mask IoU"), ("val_det_recall", "detected")):
        if epochs and k in epochs[0]:
            axes[1].plot(ep, [r[k] for r in epochs], marker="o", label=lab)
    axes[1].set_ylim(0, 1)
    axes[1].set_xlabel("epoch")
    axes[1].set_title("held-out split")
    if epochs and "val_mask_iou" in epochs[0]:
        axes[1].legend(fontsize=8)
    for k, lab in (("val_rot_err_deg", "median rotation error [deg]"), ("val_trans_err_cm", "median translation error [cm]")):
        if epochs and k in epochs[0]:
            axes[2].plot(ep, [r[k] for r in epochs], marker="o", label=lab)
    axes[2].set_xlabel("epoch")
    axes[2].set_title("held-out split: errors")
    if epochs and "val_rot_err_deg" in epochs[0]:
        axes[2].legend(fontsize=8)
    for ax in axes:
        ax.grid(alpha=0.3)
    fig.tight_layout()
    atomic_write(path, lambda p: fig.savefig(p, dpi=90))
    plt.close(fig)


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


def train(
    cfg: TrainConfig, net_cfg: NetworkConfig, objects: ObjectSet, train_set: Dataset, val_set: Dataset | None = None,
    log: Callable[[str], None] | None = print,
) -> dict:
    """Train (or resume) and return ``{"epochs": [...], "iterations": [...]}`` (rank 0's curves)."""
    world, rank, device = setup_distributed(cfg.device)
    distributed = world > 1
    out_dir = Path(cfg.out_dir)
    say = log if (log is not None and rank == 0) else (lambda s: None)
    ckpt_path = out_dir / "last.pt"

    torch.manual_seed(cfg.seed)
    resume_doc = read_checkpoint(ckpt_path) if cfg.resume and ckpt_path.exists() else None
    if resume_doc is not None:
        net_cfg = NetworkConfig.from_dict(resume_doc["config"])
        net_cfg.pretrained = False
    net = Self6DNet(net_cfg, backbone_weights=None if resume_doc else cfg.backbone_weights)
    if resume_doc is not None:
        net.load_state_dict(resume_doc["state_dict"])
    net.objects = objects
    net.to(device).train()
    crit = Stage1Loss([torch.from_numpy(p) for p in objects.points], [torch.from_numpy(s) for s in objects.symmetries],
                      cfg.weights, net_cfg.fcos_sizes, net_cfg.center_radius).to(device)
    model = net
    if distributed:
        model = torch.nn.parallel.DistributedDataParallel(net, device_ids=[device.index] if device.type == "cuda" else None)
    params = [p for p in net.parameters() if p.requires_grad]
    opt = make_optimizer(parameter_groups(net, cfg.lr), cfg.optimizer)

    sampler, loader = epoch_loader(train_set, cfg.batch_size, world, rank, cfg.seed, cfg.workers)
    steps_per_epoch = len(loader)
    if steps_per_epoch == 0:
        raise ValueError(f"{len(train_set)} training images are fewer than one batch of {cfg.batch_size}")
    total = steps_per_epoch * cfg.epochs
    history: dict = {"epochs": [], "iterations": []}
    start_epoch, step = 0, 0
    if resume_doc is not None:
        st = resume_doc["train"]
        opt.load_state_dict(_to_device(st["optimizer"], device))
        start_epoch, step, history = st["epoch"], st["step"], st["history"]
        say(f"resumed from {ckpt_path} after epoch {start_epoch} (step {step})")
    if not net.pretrained_loaded and resume_doc is None:
        say("note: backbone randomly initialised")
    if resume_doc is None and val_set is not None:
        # epoch 0: the network before training, the baseline every later epoch is read against
        if rank == 0:
            metrics = evaluate(net, val_set, objects, device, cfg.max_val_images)
            history["epochs"].append({"epoch": 0, "step": 0, **{f"val_{k}": v for k, v in metrics.items()}})
            say("epoch 0 (before training): " + " ".join(f"{k} {v:.4f}" for k, v in metrics.items()))
        if distributed:
            dist.barrier()

    for epoch in range(start_epoch, min(cfg.epochs, cfg.stop_after or cfg.epochs)):
        sampler.set_epoch(epoch)
        if hasattr(train_set, "set_epoch"):  # new augmentation draws; workers are re-created each epoch and see it
            train_set.set_epoch(epoch)
        sums = {k: 0.0 for k in TERMS}
        t0 = time.perf_counter()
        for it, batch in enumerate(loader):
            lr = lr_at(step, total, cfg.lr, cfg.decay_start)
            for g in opt.param_groups:
                g["lr"] = lr * g.get("lr_scale", 1.0)
            gt = _ground_truth(batch, net, device)
            # ROI noise from a generator of (seed, step, rank): a resumed run draws exactly what a continuous one would
            gen = torch.Generator().manual_seed(cfg.seed * 1_000_003 + step * 131 + rank)
            rois = [jitter_boxes(b, gen, cfg.jitter_shift, cfg.jitter_scale) for b in gt["boxes"]]
            out = model(batch["image"].to(device), batch["K"].to(device), rois=rois, labels=gt["labels"])
            terms = crit(out, gt, net.strides)
            opt.zero_grad(set_to_none=True)
            terms["total"].backward()
            if cfg.max_grad_norm is not None:
                torch.nn.utils.clip_grad_norm_(params, cfg.max_grad_norm)
            opt.step()
            vals = {k: float(terms[k].detach()) for k in TERMS}
            if distributed:
                v = torch.tensor([vals[k] for k in TERMS], dtype=torch.float64)
                dist.all_reduce(v)
                vals = dict(zip(TERMS, (v / world).tolist()))
            for k in TERMS:
                sums[k] += vals[k]
            step += 1
            history["iterations"].append({"step": step, "epoch": epoch + 1, "lr": lr, **vals})
            if rank == 0 and (it % 10 == 0 or it == steps_per_epoch - 1):
                say(f"epoch {epoch + 1}/{cfg.epochs} step {it + 1}/{steps_per_epoch} lr {lr:.2e} "
                    + " ".join(f"{k} {vals[k]:.4f}" for k in TERMS))
        row = {"epoch": epoch + 1, "step": step, "lr": history["iterations"][-1]["lr"],
               "seconds": round(time.perf_counter() - t0, 2),
               **{f"train_{k}": sums[k] / steps_per_epoch for k in TERMS}}
        if rank == 0:
            if val_set is not None:
                metrics = evaluate(net, val_set, objects, device, cfg.max_val_images)
                row.update({f"val_{k}": v for k, v in metrics.items()})
                say(f"epoch {epoch + 1}: " + " ".join(f"{k} {v:.4f}" for k, v in metrics.items()))
            history["epochs"].append(row)
            state = {"epoch": epoch + 1, "step": step, "optimizer": opt.state_dict(), "history": history,
                     "train_config": cfg.to_dict()}
            save_checkpoint(ckpt_path, net, objects, state)
            write_rows_csv(out_dir / "iterations.csv", history["iterations"])
            write_rows_csv(out_dir / "epochs.csv", history["epochs"])
            plot_curves(out_dir / "curves.png", history["iterations"], history["epochs"])
        if distributed:
            dist.barrier()
    if rank == 0:
        save_checkpoint(out_dir / "model.pt", net, objects)
        say(f"wrote {out_dir / 'model.pt'}")
    if distributed:
        dist.barrier()
    return history


def _to_device(obj, device):
    if torch.is_tensor(obj):
        return obj.to(device)
    if isinstance(obj, dict):
        return {k: _to_device(v, device) for k, v in obj.items()}
    if isinstance(obj, list):
        return [_to_device(v, device) for v in obj]
    return obj
