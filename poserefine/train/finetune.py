"""Self-supervised fine-tuning of the pose network on unlabeled RGB-D frames (Self6D stage 2).

Data path per step (batch of 3 frames, no label read): a frozen copy of the stage-1 network (the *teacher*) detects
the objects and predicts their visible masks M^P -> the trained network (the *student*) predicts (R, t) on the
teacher's boxes (its ROI branches, differentiable) -> for each detection the CAD model is rendered at the student's
pose into a crop window around M^P (1.5 x the mask box, resampled to ``crop_size``; the crop is a change of K) ->
L_self = L_mask + 0.2 L_ab + L_ms-ssim + 0.15 L_perceptual + 100 L_geom (the refinement's terms and weights,
:class:`poserefine.losses.SelfLoss`) against the frame's RGB, depth and M^P -> mean over detections -> backward into
the network -> RAdam + Lookahead, lr 1e-4 with cosine decay after 72 % of the steps (paper, supplement).

BatchNorm layers stay in eval mode: three frames are too few for batch statistics. Several processes (torchrun, gloo
on CPU, nccl on CUDA) split every epoch; gradients are averaged by DDP, rank 0 evaluates and writes. After every epoch
(and before the first) the student is evaluated on a split with ground truth when one is given: ADD(-S) recall,
median rotation / translation error and mask IoU, written with the mean loss terms to ``epochs.csv`` and
``curves.png`` (and TensorBoard when it is installed). Poses are model-to-camera, OpenCV camera, metres.
"""

from __future__ import annotations

import dataclasses
import math
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np
import torch
import torch.distributed as dist
from torch import Tensor, nn
from torch.utils.data import Dataset

from ..geometry import crop_camera, square_crop_box
from ..geometry.image import crop_image, mask_bbox
from ..io.files import atomic_write
from ..io.mesh import Mesh
from ..losses import LossInputs, LossWeights, PerceptualLoss, SelfLoss
from ..model.checkpoint import network_from_checkpoint, read_checkpoint, save_checkpoint
from ..model.network import Self6DNet
from ..model.predict import predict_images
from ..refine.optim import make_optimizer
from ..render import render
from ..render.mesh_data import cached_render_mesh
from ..eval.network_eval import evaluate
from .loop import _to_device, epoch_loader, lr_at, parameter_groups, setup_distributed, write_rows_csv

__all__ = ["FinetuneConfig", "finetune", "self_supervised_loss", "SELF_TERMS"]

SELF_TERMS = ("total", "mask", "ab", "ms_ssim", "perceptual", "geom")
TRAINABLE = ("all", "branches")


@dataclass
class FinetuneConfig:
    """Stage-2 settings (the paper's: batch 3, RAdam + Lookahead, lr 1e-4, cosine decay after 72 %).

    Attributes:
        score_threshold: teacher detections below this score are not used.
        crop_size, crop_scale: render/compare window (pixels) and its size relative to the M^P box.
        weights: the L_self weights (the refinement's defaults).
        geom_extent: L_geom keeps the observed points within this many object diameters of their median
            (:func:`poserefine.losses.geometric.within_extent`): teacher-mask pixels on the background behind the
            object would otherwise pull it backwards. None: every M^P point counts, as in the paper.
        max_eval_images: images of the evaluation split per evaluation (None: all).
        trainable: ``"all"`` (the paper) or ``"branches"``: only the ROI pose branches learn, the backbone, FPN and
            detector stay as in stage 1, so the rotation branch moves only by its own gradient and not with features
            shared with the translation (which L_geom drives far harder).
        stop_after: stop after this epoch (the lr schedule still spans ``epochs``).
    """

    out_dir: str = "finetune_out"
    epochs: int = 10
    batch_size: int = 3
    lr: float = 1e-4
    decay_start: float = 0.72
    optimizer: str = "radam_lookahead"
    device: str = "cpu"
    seed: int = 0
    resume: bool = False
    stop_after: int | None = None
    score_threshold: float = 0.3
    crop_size: int = 256
    crop_scale: float = 1.5
    weights: LossWeights = field(default_factory=LossWeights)
    geom_max_points: int = 1000
    geom_extent: float | None = 1.0
    aggregate: str = "product"
    alexnet_weights: str | None = None
    max_eval_images: int | None = 100
    trainable: str = "all"
    workers: int = 0
    # total gradient norm cap (as in stage 1: RAdam's first steps are un-normalised, and 100 L_geom is steep)
    max_grad_norm: float | None = 5.0

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)


Teacher = Callable[[Tensor, Tensor], list]


def _freeze_batchnorm(net: nn.Module) -> None:
    for m in net.modules():
        if isinstance(m, nn.modules.batchnorm._BatchNorm):
            m.eval()


def self_supervised_loss(
    student: nn.Module,
    teacher: Self6DNet | Teacher,
    batch: dict,
    meshes: dict[int, Mesh],
    loss: SelfLoss,
    cfg: FinetuneConfig,
    seed: int = 0,
) -> tuple[Tensor, dict[str, float], int]:
    """L_self of the student's poses on one batch of unlabeled frames.

    Args:
        student: the network being trained (possibly DDP-wrapped).
        teacher: the frozen stage-1 network giving boxes and M^P, or any callable ``(images, K) -> per-image lists of
            detections`` with ``obj_id``, ``box`` (xyxy px) and ``mask`` (``(H, W)`` bool).
        batch: ``image`` ``(B, 3, H, W)`` [0, 1], ``K`` ``(B, 3, 3)``, ``depth`` ``(B, H, W)`` metres (zeros: none).
        meshes: object id -> mesh (metres).
        loss: the L_self module.

    Returns:
        The mean loss over the used detections (a differentiable scalar, 0 connected to the graph when there is
        none), the mean of each term, and the number of detections used.
    """
    net = getattr(student, "module", student)
    device = batch["image"].device
    images, K, depth = batch["image"], batch["K"], batch["depth"]
    B, _, H, W = images.shape
    if isinstance(teacher, nn.Module):
        dets = predict_images(teacher, images, K, score_threshold=cfg.score_threshold, max_per_object=1)
    else:
        dets = teacher(images, K)
    rois, labels, keep = [], [], []
    for b in range(B):
        use = [d for d in dets[b] if d.obj_id in meshes and d.mask.any()]
        keep += [(b, d) for d in use]
        rois.append(torch.as_tensor(np.stack([d.box for d in use]) if use else np.zeros((0, 4)), dtype=torch.float32, device=device))
        labels.append(net.label_of(torch.tensor([d.obj_id for d in use], dtype=torch.long, device=device)))
    out = student(images, K, rois=rois, labels=labels)
    zero = out["t"].sum() * 0.0 + sum(p.sum() * 0.0 for p in net.branches.parameters())  # keeps DDP's graph whole
    if not keep:
        return zero, {}, 0
    S = cfg.crop_size
    totals, term_sums, used = [], {}, 0
    for obj_id in sorted({d.obj_id for _, d in keep}):
        idx = [i for i, (_, d) in enumerate(keep) if d.obj_id == obj_id]
        R, t = out["R"][idx], out["t"][idx]
        ok = torch.isfinite(R).flatten(1).all(1) & torch.isfinite(t).all(1) & (t[:, 2] > 0.05)
        sensor, target, sdepth, Kw = [], [], [], []
        for i in idx:
            b, d = keep[i]
            box = square_crop_box(mask_bbox(d.mask), cfg.crop_scale)
            rgb = (images[b].permute(1, 2, 0).detach().cpu().numpy() * 255).round().astype(np.uint8)
            sensor.append(torch.from_numpy(crop_image(rgb, box, S)).float() / 255.0)
            target.append(torch.from_numpy(crop_image(d.mask, box, S, nearest=True)).float())
            sdepth.append(torch.from_numpy(crop_image(depth[b].detach().cpu().numpy(), box, S, nearest=True)).float())
            Kw.append(crop_camera(K[b].float().cpu(), box, S))
        sensor_rgb = torch.stack(sensor).permute(0, 3, 1, 2).to(device)
        target_t = torch.stack(target).to(device)
        sensor_depth = torch.stack(sdepth).to(device)
        K_win = torch.stack(Kw).to(device)
        has_depth = bool((sensor_depth > 0).any())
        rmesh = cached_render_mesh(meshes[obj_id], device)
        R_safe = torch.where(ok[:, None, None], R, torch.eye(3, device=device).expand_as(R))
        t_safe = torch.where(ok[:, None], t, torch.tensor([0.0, 0.0, 1.0], device=device).expand_as(t))
        rend = render(rmesh, R_safe, t_safe, K_win, S, S, aggregate=cfg.aggregate)
        ok = ok & rend.hard_mask.flatten(1).any(1)
        inputs = LossInputs(sensor_rgb, target_t, rend.rgb, rend.soft_mask, rend.hard_mask, K_win,
                            sensor_depth if has_depth else None, rend.depth if has_depth else None)
        extent = None if cfg.geom_extent is None else cfg.geom_extent * meshes[obj_id].diameter
        cache = loss.prepare(sensor_rgb, target_t, sensor_depth if has_depth else None, K_win, seed, geom_max_extent=extent)
        total, terms = loss(inputs, seed=seed, cache=cache)
        ok = ok & torch.isfinite(total)
        if ok.any():
            totals.append(total[ok])
            for k, v in terms.items():
                term_sums[k] = term_sums.get(k, 0.0) + float(v.detach()[ok].sum())
            used += int(ok.sum())
    if not used:
        return zero, {}, 0
    mean = torch.cat(totals).mean() + zero
    return mean, {k: v / used for k, v in term_sums.items()}, used


def _running_mean(values: np.ndarray, window: int) -> np.ndarray:
    """Trailing mean over up to ``window`` finite values (NaN where a step used no detection is skipped)."""
    finite = np.isfinite(values)
    csum = np.concatenate([[0.0], np.cumsum(np.where(finite, values, 0.0))])
    count = np.concatenate([[0], np.cumsum(finite)])
    lo = np.maximum(np.arange(len(values)) + 1 - window, 0)
    n = count[1:] - count[lo]
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(n > 0, (csum[1:] - csum[lo]) / n, np.nan)


def plot_finetune_curves(path: Path, iterations: list[dict], epochs: list[dict]) -> Path:
    """Loss terms against the step, and the evaluation metrics against the epoch (epoch 0 = the stage-1 model)."""
    import matplotlib
    import matplotlib.ticker

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 3, figsize=(15, 4))
    steps = np.array([r["step"] for r in iterations], dtype=float)
    window = max(1, len(steps) // 25)  # batches of 3 frames are noisy: the trend is the running mean
    for k in SELF_TERMS:
        vals = np.array([r.get(k, math.nan) for r in iterations], dtype=float)
        if np.isfinite(vals).any():
            line, = axes[0].plot(steps, vals, lw=0.5, alpha=0.3)
            axes[0].plot(steps, _running_mean(vals, window), color=line.get_color(), lw=2 if k == "total" else 1.2,
                         label=f"L_{k}" if k != "total" else "L_self")
    axes[0].set_yscale("log")
    axes[0].set_xlabel("step")
    axes[0].set_title(f"self-supervised loss (training batches; lines: mean of {window})")
    axes[0].legend(fontsize=7)
    ep = [r["epoch"] for r in epochs]
    for k, label in (("eval_add_recall", "ADD(-S) recall"), ("eval_mask_iou", "mask IoU"), ("eval_det_recall", "detection recall")):
        if any(k in r for r in epochs):
            axes[1].plot(ep, [r.get(k, math.nan) for r in epochs], marker="o", label=label)
    axes[1].set_ylim(0, 1)
    axes[1].set_xlabel("epoch")
    for ax in axes[1:]:
        ax.xaxis.set_major_locator(matplotlib.ticker.MaxNLocator(integer=True))
    axes[1].set_title("evaluation split")
    for k, label in (("eval_rot_err_deg", "median rotation error [deg]"), ("eval_trans_err_cm", "median translation error [cm]")):
        if any(k in r for r in epochs):
            axes[2].plot(ep, [r.get(k, math.nan) for r in epochs], marker="o", label=label)
    axes[2].set_xlabel("epoch")
    axes[2].set_title("evaluation split: errors")
    for ax in axes:
        ax.grid(alpha=0.3)
    for ax in axes[1:]:
        if ax.get_lines():  # no evaluation split: no legend to draw
            ax.legend(fontsize=8)
    fig.tight_layout()
    atomic_write(path, lambda p: fig.savefig(p, dpi=90))
    plt.close(fig)
    return path


class _Board:
    """TensorBoard scalars when ``tensorboard`` is installed; nothing otherwise."""

    def __init__(self, log_dir: Path, enabled: bool):
        self.writer = None
        if enabled:
            try:
                from torch.utils.tensorboard import SummaryWriter

                self.writer = SummaryWriter(str(log_dir))
            except ImportError:
                self.writer = None

    def scalars(self, prefix: str, values: dict, step: int) -> None:
        if self.writer is not None:
            for k, v in values.items():
                if isinstance(v, (int, float)) and math.isfinite(v):
                    self.writer.add_scalar(f"{prefix}/{k}", v, step)

    def close(self) -> None:
        if self.writer is not None:
            self.writer.close()


def finetune(
    cfg: FinetuneConfig,
    stage1: str | Path,
    train_set: Dataset,
    meshes: dict[int, Mesh],
    eval_set: Dataset | None = None,
    log: Callable[[str], None] | None = print,
) -> dict:
    """Fine-tune the network of the checkpoint ``stage1`` on ``train_set`` (unlabeled frames) and return the curves.

    Writes ``last.pt`` (every epoch; ``resume`` continues from it), ``model.pt``, ``iterations.csv``, ``epochs.csv``
    and ``curves.png`` into ``cfg.out_dir``. ``eval_set`` items are :class:`poserefine.data.datasets.PoseDataset`
    items (with ground truth, used only for the curves).
    """
    world, rank, device = setup_distributed(cfg.device)
    distributed = world > 1
    out_dir = Path(cfg.out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    say = log if (log is not None and rank == 0) else (lambda s: None)
    ckpt_path = out_dir / "last.pt"
    torch.manual_seed(cfg.seed)

    stage1_doc = read_checkpoint(stage1)
    teacher = network_from_checkpoint(stage1_doc, device).eval()
    for p in teacher.parameters():
        p.requires_grad_(False)
    resume_doc = read_checkpoint(ckpt_path) if cfg.resume and ckpt_path.exists() else None
    net = network_from_checkpoint(resume_doc or stage1_doc, device)
    objects = net.objects
    missing = [o for o in objects.obj_ids if o not in meshes]
    if missing:
        raise ValueError(f"no mesh for objects {missing}")
    if cfg.trainable not in TRAINABLE:
        raise ValueError(f"trainable must be one of {TRAINABLE}, got {cfg.trainable!r}")
    if cfg.trainable == "branches":
        for name, p in net.named_parameters():
            p.requires_grad_(name.startswith("branches."))
    net.train()
    _freeze_batchnorm(net)
    model = net
    if distributed:
        # the detector head gets no gradient from L_self
        model = torch.nn.parallel.DistributedDataParallel(
            net, device_ids=[device.index] if device.type == "cuda" else None, find_unused_parameters=True)
    perceptual = PerceptualLoss(cfg.alexnet_weights) if cfg.weights.perceptual > 0 else None
    loss = SelfLoss(cfg.weights, perceptual, cfg.geom_max_points).to(device)
    params = [p for p in net.parameters() if p.requires_grad]
    opt = make_optimizer(parameter_groups(net, cfg.lr), cfg.optimizer)

    sampler, loader = epoch_loader(train_set, cfg.batch_size, world, rank, cfg.seed, cfg.workers)
    steps_per_epoch = len(loader)
    if steps_per_epoch == 0:
        raise ValueError(f"{len(train_set)} frames are fewer than one batch of {cfg.batch_size}")
    total_steps = steps_per_epoch * cfg.epochs
    history: dict = {"epochs": [], "iterations": []}
    start_epoch, step = 0, 0
    if resume_doc is not None and "train" in resume_doc:
        st = resume_doc["train"]
        opt.load_state_dict(_to_device(st["optimizer"], device))
        start_epoch, step, history = st["epoch"], st["step"], st["history"]
        say(f"resumed from {ckpt_path} after epoch {start_epoch} (step {step})")
    board = _Board(out_dir / "tensorboard", rank == 0)

    def evaluate_now(epoch: int, row: dict) -> dict:
        if eval_set is not None:
            metrics = evaluate(net, eval_set, objects, device, cfg.max_eval_images)
            _freeze_batchnorm(net)  # evaluate() restores train mode
            row.update({f"eval_{k}": v for k, v in metrics.items()})
            say(f"epoch {epoch}: " + " ".join(f"{k} {v:.4f}" for k, v in metrics.items()))
            board.scalars("eval", metrics, epoch)
        return row

    if rank == 0 and not history["epochs"]:
        history["epochs"].append(evaluate_now(0, {"epoch": 0, "step": 0}))
    for epoch in range(start_epoch, min(cfg.epochs, cfg.stop_after or cfg.epochs)):
        sampler.set_epoch(epoch)
        sums: dict[str, float] = {}
        counted = 0
        t0 = time.perf_counter()
        for it, batch in enumerate(loader):
            lr = lr_at(step, total_steps, cfg.lr, cfg.decay_start)
            for g in opt.param_groups:
                g["lr"] = lr * g.get("lr_scale", 1.0)
            batch = {k: v.to(device) if torch.is_tensor(v) else v for k, v in batch.items()}
            total, terms, used = self_supervised_loss(model, teacher, batch, meshes, loss, cfg, seed=cfg.seed + step)
            opt.zero_grad(set_to_none=True)
            total.backward()
            if cfg.max_grad_norm is not None:
                torch.nn.utils.clip_grad_norm_(params, cfg.max_grad_norm)
            opt.step()
            step += 1
            rec = {"step": step, "epoch": epoch + 1, "lr": lr, "detections": used,
                   "total": float(total.detach()) if used else math.nan, **terms}
            history["iterations"].append(rec)
            if used:
                counted += 1
                for k in ("total",) + tuple(terms):
                    sums[k] = sums.get(k, 0.0) + rec[k]
            board.scalars("train", {k: v for k, v in rec.items() if k not in ("step", "epoch")}, step)
            if it % 10 == 0 or it == steps_per_epoch - 1:
                say(f"epoch {epoch + 1}/{cfg.epochs} step {it + 1}/{steps_per_epoch} lr {lr:.2e} detections {used} "
                    + " ".join(f"{k} {v:.4f}" for k, v in rec.items() if k in SELF_TERMS and isinstance(v, float)))
        row = {"epoch": epoch + 1, "step": step, "lr": lr, "seconds": round(time.perf_counter() - t0, 2),
               **{f"train_{k}": v / max(counted, 1) for k, v in sums.items()}}
        if rank == 0:
            history["epochs"].append(evaluate_now(epoch + 1, row))
            state = {"epoch": epoch + 1, "step": step, "optimizer": opt.state_dict(), "history": history,
                     "finetune_config": cfg.to_dict(), "stage1": str(stage1)}
            save_checkpoint(ckpt_path, net, objects, state)
            write_rows_csv(out_dir / "iterations.csv", history["iterations"])
            write_rows_csv(out_dir / "epochs.csv", history["epochs"])
            plot_finetune_curves(out_dir / "curves.png", history["iterations"], history["epochs"])
        if distributed:
            dist.barrier()
    if rank == 0:
        save_checkpoint(out_dir / "model.pt", net, objects)
        say(f"wrote {out_dir / 'model.pt'}")
    board.close()
    if distributed:
        dist.barrier()
    return history
