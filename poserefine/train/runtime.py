"""What stage-1 training (:mod:`.loop`) and stage-2 fine-tuning (:mod:`.finetune`) share at run time.

A :class:`TrainingRun` is one process's side of a run: torchrun's process group (CPU: gloo, CUDA: nccl) and device,
the seed, ``out_dir/last.pt`` to resume from, this process's share of every epoch (``DistributedSampler``), the
optimiser (RAdam + Lookahead by default) with the paper's lr schedule (constant, then a cosine to 0 after
``decay_start``) and gradient clipping, the history, and rank 0's outputs per epoch (``last.pt``, ``iterations.csv``,
``epochs.csv``, ``curves.png``) and at the end (``model.pt``). The loops add their network, loss and evaluation.
"""

from __future__ import annotations

import dataclasses
import math
import os
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Iterator, Sequence

import torch
import torch.distributed as dist
from torch import Tensor, nn
from torch.utils.data import DataLoader, Dataset
from torch.utils.data.distributed import DistributedSampler

from ..data.loading import collate_pose_batch
from ..errors import InputError
from ..io.files import atomic_write_text
from ..model.checkpoint import ObjectSet, read_checkpoint, save_checkpoint
from ..refine.optim import make_optimizer
from ..settings import setting
from ..viz.curves import pyplot, save_figure

__all__ = ["RunConfig", "TrainingRun", "lr_at", "parameter_groups", "setup_distributed", "torchrun_env", "epoch_loader",
           "to_device", "write_rows_csv", "curves_figure", "label_loss_axis", "plot_evaluation_panels", "save_curves"]

FC_REFERENCE_FAN_IN = 1024


@dataclass
class RunConfig:
    """The settings of both training stages (:class:`.loop.TrainConfig` and :class:`.finetune.FinetuneConfig` give
    the defaults of ``out_dir``, ``epochs`` and ``batch_size`` and add their own).

    Attributes:
        out_dir: output folder (checkpoints, CSVs, curves).
        epochs: the run's length; batch_size: images per step over all processes.
        lr, decay_start: ``lr`` until ``decay_start`` of the steps, then a cosine to 0 (:func:`lr_at`).
        optimizer: a :func:`poserefine.refine.optim.make_optimizer` name; workers: DataLoader worker processes.
        seed: the torch seed, the epochs' shuffling and the per-step draws.
        resume: continue from ``out_dir/last.pt`` when it exists (same ``epochs`` keeps the same lr schedule).
        stop_after: stop after this epoch (the schedule still spans ``epochs``), e.g. to train in chunks.
        max_grad_norm: total gradient norm cap (None: no cap).
    """

    out_dir: str
    epochs: int = setting(min=1, help="Passes over the training images.")
    batch_size: int = setting(min=1, help="Images per step, over all processes.")
    lr: float = setting(1e-4, help="Initial learning rate (cosine decay after {decay_start} of the steps).")
    decay_start: float = 0.72
    optimizer: str = "radam_lookahead"
    workers: int = setting(0, min=0, help="DataLoader worker processes.")
    device: str = setting("cpu", help="Torch device (cpu, cuda).")
    seed: int = setting(0, help="Seed (the torch seed, the epochs' shuffling, the per-step draws).")
    resume: bool = setting(False, help="Continue from last.pt in --out.")
    stop_after: int | None = None
    # RAdam's first steps are un-normalised momentum SGD: the stage-1 pose term's gradient through the flattened-ROI
    # fully connected layers reaches norms of several hundred (measured), and stage 2's 100 L_geom is steep; uncapped,
    # they throw the pose branches far off in the first few steps
    max_grad_norm: float | None = 5.0

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)


def lr_at(step: int, total: int, base: float, decay_start: float = 0.72) -> float:
    """Learning rate at ``step`` of ``total``: ``base`` until ``decay_start * total``, then a cosine to 0."""
    s0 = int(decay_start * total)
    if step < s0 or total <= s0:
        return base
    return base * 0.5 * (1 + math.cos(math.pi * (step - s0) / (total - s0)))


def parameter_groups(net: nn.Module, lr: float) -> list[dict]:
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


def torchrun_env() -> tuple[int, int, int]:
    """(world size, rank, local rank) from torchrun's environment; (1, 0, 0) otherwise."""
    ws = int(os.environ.get("WORLD_SIZE", "1"))
    return ws, int(os.environ.get("RANK", "0")), int(os.environ.get("LOCAL_RANK", "0"))


def setup_distributed(device_name: str) -> tuple[int, int, torch.device]:
    """``(world size, rank, device)``; under torchrun, joins the process group (nccl on CUDA, gloo on CPU) and
    gives each process its local GPU."""
    world, rank, local_rank = torchrun_env()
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


def to_device(obj, device):
    """``obj`` with every tensor in it (nested dicts and lists) moved to ``device`` (e.g. an optimiser state)."""
    if torch.is_tensor(obj):
        return obj.to(device)
    if isinstance(obj, dict):
        return {k: to_device(v, device) for k, v in obj.items()}
    if isinstance(obj, list):
        return [to_device(v, device) for v in obj]
    return obj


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


class TrainingRun:
    """One process's side of a training run (see the module docstring).

    Attributes:
        world, rank, device: from :func:`setup_distributed`; ``say`` logs on rank 0 only.
        resume_doc: ``out_dir/last.pt`` when ``cfg.resume`` and it exists, else None.
        history: ``{"epochs": [...], "iterations": [...]}``; ``step``: optimiser steps so far.
        opt, params, sampler, loader, steps_per_epoch, total_steps: set by :meth:`prepare`.
    """

    def __init__(self, cfg: RunConfig, log: Callable[[str], None] | None):
        self.cfg = cfg
        self.world, self.rank, self.device = setup_distributed(cfg.device)
        self.out_dir = Path(cfg.out_dir)
        self.say = log if (log is not None and self.rank == 0) else (lambda s: None)
        self.ckpt_path = self.out_dir / "last.pt"
        torch.manual_seed(cfg.seed)
        self.resume_doc = read_checkpoint(self.ckpt_path) if cfg.resume and self.ckpt_path.exists() else None
        self.history: dict = {"epochs": [], "iterations": []}
        self.start_epoch, self.step = 0, 0

    @property
    def distributed(self) -> bool:
        return self.world > 1

    @property
    def is_main(self) -> bool:
        return self.rank == 0

    def wrap(self, net: nn.Module, **ddp_options) -> nn.Module:
        """``net`` itself on one process, else its DDP wrapper (gradients averaged over the processes)."""
        if not self.distributed:
            return net
        ids = [self.device.index] if self.device.type == "cuda" else None
        return torch.nn.parallel.DistributedDataParallel(net, device_ids=ids, **ddp_options)

    def require_one_batch(self, n_items: int, what: str) -> None:
        """Raise :class:`InputError` (``batch_size``) when ``n_items`` ``what`` give this process no full batch
        (each epoch drops the incomplete last one); called before the network is built, so it fails at once."""
        per_process = max(1, self.cfg.batch_size // self.world)
        if (n_items // self.world) // per_process == 0:
            raise InputError("batch_size", f"{n_items} {what} are fewer than one batch of {self.cfg.batch_size}")

    def prepare(self, net: nn.Module, train_set: Dataset, what: str) -> None:
        """The optimiser over ``net``'s trainable parameters and the epoch loader of ``train_set`` (whose items are
        ``what``, for the error when there are fewer than one batch); the resumed state when there is one."""
        cfg = self.cfg
        self.params = [p for p in net.parameters() if p.requires_grad]
        self.opt = make_optimizer(parameter_groups(net, cfg.lr), cfg.optimizer)
        self.require_one_batch(len(train_set), what)
        self.sampler, self.loader = epoch_loader(train_set, cfg.batch_size, self.world, self.rank, cfg.seed, cfg.workers)
        self.steps_per_epoch = len(self.loader)
        self.total_steps = self.steps_per_epoch * cfg.epochs
        if self.resume_doc is not None and "train" in self.resume_doc:
            st = self.resume_doc["train"]
            self.opt.load_state_dict(to_device(st["optimizer"], self.device))
            self.start_epoch, self.step, self.history = st["epoch"], st["step"], st["history"]
            self.say(f"resumed from {self.ckpt_path} after epoch {self.start_epoch} (step {self.step})")

    def epochs(self) -> Iterator[int]:
        """The epochs (0-based) this call runs: from the resumed one to ``epochs`` or ``stop_after``; each one's
        shuffle is set first."""
        cfg = self.cfg
        for epoch in range(self.start_epoch, min(cfg.epochs, cfg.stop_after or cfg.epochs)):
            self.sampler.set_epoch(epoch)
            yield epoch

    def schedule_lr(self) -> float:
        """Set and return the learning rate of the coming step (per group scaled by its ``lr_scale``)."""
        lr = lr_at(self.step, self.total_steps, self.cfg.lr, self.cfg.decay_start)
        for g in self.opt.param_groups:
            g["lr"] = lr * g.get("lr_scale", 1.0)
        return lr

    def step_generator(self) -> torch.Generator:
        """The random draws of the coming step (ROI noise), from (seed, step, rank): a resumed run draws exactly what
        a continuous one would."""
        return torch.Generator().manual_seed(self.cfg.seed * 1_000_003 + self.step * 131 + self.rank)

    def optimizer_step(self, loss: Tensor) -> None:
        """Backpropagate ``loss``, clip the total gradient norm to ``max_grad_norm``, step, count the step."""
        self.opt.zero_grad(set_to_none=True)
        loss.backward()
        if self.cfg.max_grad_norm is not None:
            torch.nn.utils.clip_grad_norm_(self.params, self.cfg.max_grad_norm)
        self.opt.step()
        self.step += 1

    def mean_over_processes(self, values: dict[str, float]) -> dict[str, float]:
        """``values`` averaged over the processes (itself on one)."""
        if not self.distributed:
            return values
        v = torch.tensor(list(values.values()), dtype=torch.float64)
        dist.all_reduce(v)
        return dict(zip(values, (v / self.world).tolist()))

    def progress(self, epoch: int, it: int, lr: float, details: str) -> None:
        """Log every 10th step of an epoch and its last one."""
        if it % 10 == 0 or it == self.steps_per_epoch - 1:
            self.say(f"epoch {epoch + 1}/{self.cfg.epochs} step {it + 1}/{self.steps_per_epoch} lr {lr:.2e} {details}")

    def report_metrics(self, metrics: dict[str, float], prefix: str, label: str) -> dict[str, float]:
        """Log ``metrics`` after ``label`` and return them as ``epochs.csv`` columns ``<prefix>_<name>``."""
        self.say(f"{label}: " + " ".join(f"{k} {v:.4f}" for k, v in metrics.items()))
        return {f"{prefix}_{k}": v for k, v in metrics.items()}

    def epoch_row(self, epoch: int, started: float, train_means: dict[str, float]) -> dict:
        """The ``epochs.csv`` row of ``epoch`` (0-based) begun at ``time.perf_counter()`` = ``started``: its last
        step and lr, its seconds and the mean loss terms (``train_<term>``)."""
        return {"epoch": epoch + 1, "step": self.step, "lr": self.history["iterations"][-1]["lr"],
                "seconds": round(time.perf_counter() - started, 2), **{f"train_{k}": v for k, v in train_means.items()}}

    def save_epoch(self, epoch: int, net: nn.Module, objects: ObjectSet, extra_state: dict,
                   plot: Callable[[Path, list[dict], list[dict]], object]) -> None:
        """Rank 0, after ``epoch`` (0-based): ``last.pt`` (network, optimiser, history, ``extra_state``), the CSVs and
        ``curves.png`` (drawn by ``plot(path, iterations, epochs)``)."""
        h = self.history
        state = {"epoch": epoch + 1, "step": self.step, "optimizer": self.opt.state_dict(), "history": h, **extra_state}
        save_checkpoint(self.ckpt_path, net, objects, state)
        write_rows_csv(self.out_dir / "iterations.csv", h["iterations"])
        write_rows_csv(self.out_dir / "epochs.csv", h["epochs"])
        plot(self.out_dir / "curves.png", h["iterations"], h["epochs"])

    def barrier(self) -> None:
        """Wait for every process (nothing on one)."""
        if self.distributed:
            dist.barrier()

    def finish(self, net: nn.Module, objects: ObjectSet) -> dict:
        """Rank 0 writes ``model.pt``; returns the history."""
        if self.is_main:
            save_checkpoint(self.out_dir / "model.pt", net, objects)
            self.say(f"wrote {self.out_dir / 'model.pt'}")
        self.barrier()
        return self.history


def curves_figure():
    """``(figure, axes)``: three panels side by side (Agg backend) for a loop's ``curves.png``."""
    return pyplot().subplots(1, 3, figsize=(15, 4))


def label_loss_axis(ax, title: str, legend_fontsize: float) -> None:
    """The loss panel's log scale, step axis, title and legend."""
    ax.set_yscale("log")
    ax.set_xlabel("step")
    ax.set_title(title)
    ax.legend(fontsize=legend_fontsize)


def plot_evaluation_panels(ax_recalls, ax_errors, epochs: list[dict], prefix: str, split: str, add_label: str,
                           det_label: str) -> None:
    """Per epoch, the :func:`poserefine.eval.network_eval.evaluate_network` metrics of the ``epochs`` rows (columns
    ``<prefix>_<metric>``): ADD(-S) recall, mask IoU and detection recall (0 to 1), and the median rotation and
    translation errors."""
    _plot_epoch_series(ax_recalls, epochs, ((f"{prefix}_add_recall", add_label), (f"{prefix}_mask_iou", "mask IoU"),
                                            (f"{prefix}_det_recall", det_label)), split)
    ax_recalls.set_ylim(0, 1)
    _plot_epoch_series(ax_errors, epochs, ((f"{prefix}_rot_err_deg", "median rotation error [deg]"),
                                           (f"{prefix}_trans_err_cm", "median translation error [cm]")), f"{split}: errors")


def _plot_epoch_series(ax, epochs: list[dict], series: Sequence[tuple[str, str]], title: str) -> None:
    """Per-epoch curves of the ``(key, label)`` ``series`` present in the ``epochs`` rows (NaN where a row lacks
    one), with a legend when any was drawn."""
    ep = [r["epoch"] for r in epochs]
    for key, label in series:
        if any(key in r for r in epochs):
            ax.plot(ep, [r.get(key, math.nan) for r in epochs], marker="o", label=label)
    ax.set_xlabel("epoch")
    ax.set_title(title)
    if ax.get_lines():
        ax.legend(fontsize=8)


def save_curves(fig, axes, path: Path) -> Path:
    """Grid every panel, write the figure atomically to ``path`` and close it."""
    for ax in axes:
        ax.grid(alpha=0.3)
    fig.tight_layout()
    return save_figure(fig, path, dpi=90)
