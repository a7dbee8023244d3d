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

``teacher="refine"`` learns from the refiner instead: the training items are the frames with pseudo-labels
(:mod:`.pseudo_labels`: the refined poses of the teacher's detections that pass the confidence rule, with the teacher's
M^P), and each step is stage 1's supervised ROI step on them (:func:`poserefine.train.loop.supervised_forward`: boxes of
M^P jittered as in stage 1) with stage 1's terms ``10 L_pose (point matching) + L_mask (BCE of the visible mask)``
(:meth:`poserefine.model.loss.Stage1Loss.roi_terms`), plus ``self_weight`` x L_self of the same poses against the
frames and M^P (0 by default). The detection head is not trained: a frame's rejected detections leave it without a
complete set of boxes.
"""

from __future__ import annotations

import functools
import math
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np
import torch
from torch import Tensor, nn
from torch.utils.data import Dataset

from ..io.mesh import Mesh
from ..losses import LOSS_TERMS, PerceptualLoss, SelfLoss, make_self_loss
from ..model.checkpoint import network_from_checkpoint, read_checkpoint
from ..model.network import Self6DNet
from ..model.predict import Detection, predict_images
from ..errors import InputError
from ..settings import override, setting
from ..model.loss import Stage1Loss, Stage1Weights
from ..refine.config import ComparisonSettings
from ..refine.window import ComparisonWindow, compare
from ..render.mesh_data import cached_render_mesh
from ..eval.network_eval import evaluate_network
from .loop import supervised_forward
from .runtime import RunConfig, TrainingRun, curves_figure, label_loss_axis, plot_evaluation_panels, save_curves

__all__ = ["FinetuneConfig", "finetune", "self_supervised_loss", "poses_self_loss", "pseudo_label_loss", "SELF_TERMS",
           "TEACHER_TERMS", "TEACHERS"]

SELF_TERMS = ("total",) + LOSS_TERMS  # L_self and its terms, as the iterations.csv columns
TEACHER_TERMS = ("total", "label_pose", "label_mask", "self")  # the iterations.csv columns of teacher="refine"
TEACHERS = ("direct", "refine")
TRAINABLE = ("all", "branches")
_STEP_COLUMNS = ("step", "epoch", "lr", "detections")  # the iterations.csv columns that are not loss terms


@dataclass
class FinetuneConfig(RunConfig, ComparisonSettings):
    """Stage-2 settings (the paper's: batch 3, RAdam + Lookahead, lr 1e-4, cosine decay after 72 %); the shared ones
    are :class:`poserefine.train.runtime.RunConfig`'s, and the window, objective and L_self weights
    :class:`poserefine.refine.config.ComparisonSettings`' (refinement's, keyword-only), with other defaults for
    three of them: ``geom_max_points`` 1000, ``geom_extent`` 1 diameter (teacher-mask pixels on the background behind
    the object would otherwise pull it backwards) and ``objective="paper"`` (Self6D's loss).

    Attributes:
        score_threshold: teacher detections below this score are not used.
        max_eval_images: images of the evaluation split per evaluation (None: all).
        trainable: ``"all"`` (the paper) or ``"branches"``: only the ROI pose branches learn, the backbone, FPN and
            detector stay as in stage 1, so the rotation branch moves only by its own gradient and not with features
            shared with the translation (which L_geom drives far harder).
        teacher: what the student learns from (:data:`TEACHERS`): ``"direct"`` (the paper: L_self of its poses) or
            ``"refine"`` (pseudo-labels of the refiner, module doc; the training set is then their
            :class:`poserefine.data.datasets.PoseDataset`).
        self_weight: ``teacher="refine"``: the weight of L_self beside the supervised terms (0: none).
        pose_weight, mask_weight: ``teacher="refine"``: the weights of the point-matching and visible-mask terms
            (stage 1's 10 and 1).
        jitter_shift, jitter_scale: ``teacher="refine"``: the ROI noise of stage 1 (fractions of the box size).
        pseudo_labels, pseudo_label_settings: ``teacher="refine"``: the pseudo-label cache folder and its fingerprint
            (the teacher checkpoint and the refiner's settings), recorded in ``last.pt``; the loop does not read them.
    """

    out_dir: str = "finetune_out"
    epochs: int = override(RunConfig, "epochs", 10)
    batch_size: int = override(RunConfig, "batch_size", 3)
    score_threshold: float = setting(0.3, help="Teacher detections used above this score.")
    geom_max_points: int = override(ComparisonSettings, "geom_max_points", 1000)
    geom_extent: float | None = override(ComparisonSettings, "geom_extent", 1.0)
    # Self6D's loss until fine-tuning with the unbiased objective has been measured
    objective: str = override(ComparisonSettings, "objective", "paper")
    alexnet_weights: str | None = None
    max_eval_images: int | None = setting(100, help="Images of the evaluation split per evaluation.")
    trainable: str = setting("all", option="train", choices=TRAINABLE,
                             help="What learns: the whole network (the paper), or only the ROI pose branches on "
                                  "stage-1 features.")
    teacher: str = setting("direct", choices=TEACHERS,
                           help="direct: L_self of the network's poses (the paper); refine: the refiner's poses of the "
                                "teacher's detections that pass the confidence rule are pseudo-labels, learnt with "
                                "stage 1's pose and mask losses (docs/network.md).")
    self_weight: float = setting(0.0, min=0, help="--teacher refine: weight of L_self added to the pseudo-label losses.")
    pose_weight: float = Stage1Weights.pose
    mask_weight: float = Stage1Weights.mask
    jitter_shift: float = 0.1
    jitter_scale: float = 0.1
    pseudo_labels: str | None = None
    pseudo_label_settings: dict | None = None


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

    Each detection is compared in its window around the teacher's M^P (:class:`poserefine.refine.window.ComparisonWindow`,
    cropped on the batch's device), one render per object (:func:`poserefine.refine.window.compare`).

    Args:
        student: the network being trained (possibly DDP-wrapped).
        teacher: the frozen stage-1 network giving boxes and M^P, or any callable ``(images, K) -> per-image lists of
            detections`` with ``obj_id``, ``box`` (xyxy px) and ``mask`` (``(H, W)`` bool).
        batch: ``image`` ``(B, 3, H, W)`` [0, 1], ``K`` ``(B, 3, 3)``, ``depth`` ``(B, H, W)`` metres (zeros: none).
        meshes: object id -> mesh (metres).
        loss: the L_self module (:func:`~poserefine.losses.make_self_loss` of ``cfg.objective``: its objective
            fixes the render's aggregation and the occlusion test).
        cfg: crop size and scale, ``geom_extent`` (object diameters), ``aggregate``, the teacher's score threshold.
        seed: seed of the L_geom point subsampling.

    Returns:
        The mean loss over the used detections (a differentiable scalar, 0 connected to the graph when there is
        none), the mean of each term, and the number of detections used.
    """
    net = getattr(student, "module", student)
    images, K = batch["image"], batch["K"]
    if isinstance(teacher, nn.Module):
        dets = predict_images(teacher, images, K, score_threshold=cfg.score_threshold, max_per_object=1)
    else:
        dets = teacher(images, K)
    rois, labels, keep = [], [], []
    for b in range(images.shape[0]):
        use = [d for d in dets[b] if d.obj_id in meshes and d.mask.any()]
        keep += [(b, d) for d in use]
        rois.append(torch.as_tensor(np.stack([d.box for d in use]) if use else np.zeros((0, 4)), dtype=torch.float32, device=images.device))
        labels.append(net.label_of(torch.tensor([d.obj_id for d in use], dtype=torch.long, device=images.device)))
    out = student(images, K, rois=rois, labels=labels)
    zero = out["t"].sum() * 0.0 + sum(p.sum() * 0.0 for p in net.branches.parameters())  # keeps DDP's graph whole
    return poses_self_loss(out["R"], out["t"], keep, batch, meshes, loss, cfg, seed, zero)


def poses_self_loss(R: Tensor, t: Tensor, dets: list[tuple[int, Detection]], batch: dict, meshes: dict[int, Mesh],
                    loss: SelfLoss, cfg: FinetuneConfig, seed: int, zero: Tensor
                    ) -> tuple[Tensor, dict[str, float], int]:
    """L_self of the poses ``R`` ``(N, 3, 3)``, ``t`` ``(N, 3)`` (metres, model-to-camera) of ``N`` detections
    ``(image index in batch, detection with obj_id and mask)``: the mean over those that count, each term's mean, and
    how many counted (``zero``, a 0 on the graph, when none does)."""
    totals, term_sums, used = [], {}, 0
    for obj_id in sorted({d.obj_id for _, d in dets}):
        idx = [i for i, (_, d) in enumerate(dets) if d.obj_id == obj_id]
        total, terms, ok = _object_self_loss(R[idx], t[idx], [dets[i] for i in idx], batch, meshes[obj_id], loss, cfg,
                                             seed)
        if ok.any():
            totals.append(total[ok])
            for k, v in terms.items():
                term_sums[k] = term_sums.get(k, 0.0) + float(v.detach()[ok].sum())
            used += int(ok.sum())
    if not used:
        return zero, {}, 0
    mean = torch.cat(totals).mean() + zero
    return mean, {k: v / used for k, v in term_sums.items()}, used


def _object_self_loss(
    R: Tensor, t: Tensor, dets: list, batch: dict, mesh: Mesh, loss: SelfLoss, cfg: FinetuneConfig, seed: int
) -> tuple[Tensor, dict[str, Tensor], Tensor]:
    """L_self ``(N,)`` and its terms for ``N`` detections ``(image index, detection)`` of one object at the student's
    poses ``R`` ``(N, 3, 3)``, ``t`` ``(N, 3)``, and which of them count (a finite pose in front of the camera, a
    non-empty render, a finite loss)."""
    device = R.device
    ok = torch.isfinite(R).flatten(1).all(1) & torch.isfinite(t).all(1) & (t[:, 2] > 0.05)
    frames = torch.tensor([b for b, _ in dets], dtype=torch.long, device=device)
    masks = torch.stack([torch.as_tensor(d.mask, dtype=torch.bool) for _, d in dets]).to(device)
    extent = None if cfg.geom_extent is None else cfg.geom_extent * mesh.diameter  # diameters -> metres
    # the loss's objective fixes the window's occlusion tolerance (for this object) and silhouette aggregation
    window = ComparisonWindow.from_tensors(batch["image"][frames], batch["depth"][frames], batch["K"][frames], masks,
                                           cfg.crop_size, cfg.crop_scale, loss, seed, geom_max_extent=extent,
                                           diameter=mesh.diameter, aggregate=cfg.aggregate)
    # a pose that cannot be rendered is replaced by one that can; its loss does not count
    R_safe = torch.where(ok[:, None, None], R, torch.eye(3, device=device).expand_as(R))
    t_safe = torch.where(ok[:, None], t, torch.tensor([0.0, 0.0, 1.0], device=device).expand_as(t))
    total, terms, rend = compare(window, cached_render_mesh(mesh, device), R_safe, t_safe, loss, seed)
    return total, terms, ok & rend.hard_mask.flatten(1).any(1) & torch.isfinite(total)


def pseudo_label_loss(model: nn.Module, net: Self6DNet, batch: dict, crit: Stage1Loss, cfg: FinetuneConfig,
                      device: torch.device, generator: torch.Generator | None, meshes: dict[int, Mesh] | None = None,
                      loss: SelfLoss | None = None, seed: int = 0) -> tuple[Tensor, dict[str, float], int]:
    """The loss of ``teacher="refine"`` on one batch of frames with pseudo-labels (``PoseDataset`` items).

    ``pose_weight L_pose + mask_weight L_mask`` of the student (``model``, possibly DDP-wrapped ``net``) on the
    labels' boxes jittered by ``cfg.jitter_shift``/``jitter_scale`` with ``generator`` (stage 1's step), plus with
    ``cfg.self_weight`` > 0 that times L_self of the same poses against the frames and the labels' M^P (``meshes``,
    ``loss`` and ``seed`` are its). Returns the loss, its ``iterations.csv`` columns (:data:`TEACHER_TERMS`, and
    L_self's terms as ``self_<term>``) and the number of labels used.
    """
    out, gt = supervised_forward(model, net, batch, device, generator, cfg.jitter_shift, cfg.jitter_scale)
    terms = crit.roi_terms(out, gt)
    total = cfg.pose_weight * terms["pose"] + cfg.mask_weight * terms["mask"]
    logged = {"label_pose": float(terms["pose"].detach()), "label_mask": float(terms["mask"].detach())}
    n = len(out["labels"])
    if cfg.self_weight > 0 and n:
        dets = [(b, Detection(net.obj_ids[int(lab)], 1.0, None, None, mask))
                for b in range(len(gt["labels"])) for lab, mask in zip(gt["labels"][b], gt["masks"][b])]
        frames = {k: batch[k].to(device) for k in ("image", "depth", "K")}
        self_total, self_terms, used = poses_self_loss(out["R"], out["t"], dets, frames, meshes, loss, cfg, seed,
                                                       out["t"].sum() * 0.0)
        total = total + cfg.self_weight * self_total
        if used:
            logged.update({"self": float(self_total.detach()), **{f"self_{k}": v for k, v in self_terms.items()}})
    return total, {"total": float(total.detach()), **logged}, n


def _running_mean(values: np.ndarray, window: int) -> np.ndarray:
    """Trailing mean over up to ``window`` finite values (NaN where a step used no detection is skipped)."""
    finite = np.isfinite(values)
    csum = np.concatenate([[0.0], np.cumsum(np.where(finite, values, 0.0))])
    count = np.concatenate([[0], np.cumsum(finite)])
    lo = np.maximum(np.arange(len(values)) + 1 - window, 0)
    n = count[1:] - count[lo]
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(n > 0, (csum[1:] - csum[lo]) / n, np.nan)


_CURVE_LABELS = {"direct": ("self-supervised loss", {"total": "L_self", **{k: f"L_{k}" for k in LOSS_TERMS}}),
                 "refine": ("loss on the pseudo-labels", {"total": "total", "label_pose": "L_pose (point matching)",
                                                          "label_mask": "L_mask (visible mask BCE)", "self": "L_self"})}


def plot_finetune_curves(path: Path, iterations: list[dict], epochs: list[dict], teacher: str = "direct") -> Path:
    """Loss terms against the step, and the evaluation metrics against the epoch (epoch 0 = the stage-1 model)."""
    fig, axes = curves_figure()
    import matplotlib.ticker

    title, labels = _CURVE_LABELS[teacher]
    steps = np.array([r["step"] for r in iterations], dtype=float)
    window = max(1, len(steps) // 25)  # batches of 3 frames are noisy: the trend is the running mean
    for k, label in labels.items():
        vals = np.array([r.get(k, math.nan) for r in iterations], dtype=float)
        if np.isfinite(vals).any():
            line, = axes[0].plot(steps, vals, lw=0.5, alpha=0.3)
            axes[0].plot(steps, _running_mean(vals, window), color=line.get_color(), lw=2 if k == "total" else 1.2,
                         label=label)
    label_loss_axis(axes[0], f"{title} (training batches; lines: mean of {window})", 7)
    plot_evaluation_panels(axes[1], axes[2], epochs, "eval", "evaluation split", "ADD(-S) recall", "detection recall")
    for ax in axes[1:]:
        ax.xaxis.set_major_locator(matplotlib.ticker.MaxNLocator(integer=True))
    return save_curves(fig, axes, path)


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


def _student_and_teacher(cfg: FinetuneConfig, stage1_doc: dict, resume_doc: dict | None, meshes: dict[int, Mesh],
                         device: torch.device) -> tuple[Self6DNet, Self6DNet]:
    """The student (the resumed network, else the stage-1 one) in train mode with frozen BatchNorm and only the
    ``cfg.trainable`` parameters learning, and the frozen stage-1 teacher (eval mode)."""
    teacher = network_from_checkpoint(stage1_doc, device).eval()
    for p in teacher.parameters():
        p.requires_grad_(False)
    net = network_from_checkpoint(resume_doc or stage1_doc, device)
    missing = [o for o in net.objects.obj_ids if o not in meshes]
    if missing:
        raise ValueError(f"no mesh for objects {missing}")
    if cfg.trainable not in TRAINABLE:
        raise ValueError(f"trainable must be one of {TRAINABLE}, got {cfg.trainable!r}")
    if cfg.trainable == "branches":
        for name, p in net.named_parameters():
            p.requires_grad_(name.startswith("branches."))
    net.train()
    _freeze_batchnorm(net)
    return net, teacher


def _finetune_step(run: TrainingRun, model: nn.Module, teacher: Self6DNet, batch: dict, meshes: dict[int, Mesh],
                   loss: SelfLoss, cfg: FinetuneConfig, epoch: int, lr: float) -> dict:
    """One optimiser step of L_self on ``batch``; its ``iterations.csv`` row (NaN total when no detection was used)."""
    batch = {k: v.to(run.device) if torch.is_tensor(v) else v for k, v in batch.items()}
    total, terms, used = self_supervised_loss(model, teacher, batch, meshes, loss, cfg, seed=cfg.seed + run.step)
    run.optimizer_step(total)
    return {"step": run.step, "epoch": epoch + 1, "lr": lr, "detections": used,
            "total": float(total.detach()) if used else math.nan, **terms}


def _pseudo_label_step(run: TrainingRun, model: nn.Module, net: Self6DNet, batch: dict, crit: Stage1Loss,
                       meshes: dict[int, Mesh], loss: SelfLoss | None, cfg: FinetuneConfig, epoch: int,
                       lr: float) -> dict:
    """One optimiser step of :func:`pseudo_label_loss` on ``batch``; its ``iterations.csv`` row (``detections``: the
    pseudo-labels used)."""
    total, terms, used = pseudo_label_loss(model, net, batch, crit, cfg, run.device, run.step_generator(), meshes, loss,
                                           seed=cfg.seed + run.step)
    run.optimizer_step(total)
    return {"step": run.step, "epoch": epoch + 1, "lr": lr, "detections": used, **terms}


def _check_resumed_teacher(run: TrainingRun, cfg: FinetuneConfig) -> None:
    """Refuse to resume a run of the other teacher mode (its optimiser state and curves are another experiment's)."""
    state = (run.resume_doc or {}).get("train")
    if state is None:
        return
    old = state.get("finetune_config", {}).get("teacher", "direct")
    if old != cfg.teacher:
        raise InputError(run.ckpt_path, f"was trained with teacher {old!r}, not {cfg.teacher!r}; resume with the same "
                                        "teacher, or use another output folder")


def _run_epoch(run: TrainingRun, epoch: int, step: Callable[[int, object, float], dict], board: "_Board",
               terms_logged: tuple[str, ...]) -> dict[str, float]:
    """One epoch of fine-tuning steps: each step's row logged (history, board, progress); returns the mean of each
    loss column over the steps that used a detection."""
    sums: dict[str, float] = {}
    counted = 0
    for it, batch in enumerate(run.loader):
        lr = run.schedule_lr()
        rec = step(epoch, batch, lr)
        run.history["iterations"].append(rec)
        if rec["detections"]:
            counted += 1
            for k, v in rec.items():
                if k not in _STEP_COLUMNS:  # "total", then the terms
                    sums[k] = sums.get(k, 0.0) + v
        board.scalars("train", {k: v for k, v in rec.items() if k not in ("step", "epoch")}, run.step)
        run.progress(epoch, it, lr, f"detections {rec['detections']} "
                     + " ".join(f"{k} {v:.4f}" for k, v in rec.items()
                                if k in terms_logged and isinstance(v, float)))
    return {k: v / max(counted, 1) for k, v in sums.items()}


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
    if cfg.teacher not in TEACHERS:
        raise ValueError(f"teacher must be one of {TEACHERS}, got {cfg.teacher!r}")
    direct = cfg.teacher == "direct"
    what = "frames" if direct else "frames with pseudo-labels"
    run = TrainingRun(cfg, log)
    run.require_one_batch(len(train_set), what)
    _check_resumed_teacher(run, cfg)
    run.out_dir.mkdir(parents=True, exist_ok=True)
    net, teacher = _student_and_teacher(cfg, read_checkpoint(stage1), run.resume_doc, meshes, run.device)
    objects = net.objects
    model = run.wrap(net, find_unused_parameters=True)  # the detector head gets no gradient from either loss
    loss = None
    if direct or cfg.self_weight > 0:
        perceptual = PerceptualLoss(cfg.alexnet_weights) if cfg.weights.perceptual > 0 else None
        loss = make_self_loss(cfg.objective_in_effect, cfg.weights, perceptual, cfg.geom_max_points).to(run.device)
    crit = None if direct else Stage1Loss.for_objects(objects).to(run.device)
    terms_logged = SELF_TERMS if direct else TEACHER_TERMS
    run.prepare(net, train_set, what)
    board = _Board(run.out_dir / "tensorboard", run.is_main)

    def evaluate_now(epoch: int, row: dict) -> dict:
        if eval_set is not None:
            metrics = evaluate_network(net, eval_set, objects, run.device, cfg.max_eval_images)
            _freeze_batchnorm(net)  # evaluate_network() restores train mode
            row.update(run.report_metrics(metrics, "eval", f"epoch {epoch}"))
            board.scalars("eval", metrics, epoch)
        return row

    if run.is_main and not run.history["epochs"]:
        run.history["epochs"].append(evaluate_now(0, {"epoch": 0, "step": 0}))
    def step(epoch: int, batch, lr: float) -> dict:
        if direct:
            return _finetune_step(run, model, teacher, batch, meshes, loss, cfg, epoch, lr)
        return _pseudo_label_step(run, model, net, batch, crit, meshes, loss, cfg, epoch, lr)

    for epoch in run.epochs():
        t0 = time.perf_counter()
        means = _run_epoch(run, epoch, step, board, terms_logged)
        row = run.epoch_row(epoch, t0, means)
        if run.is_main:
            run.history["epochs"].append(evaluate_now(epoch + 1, row))
            run.save_epoch(epoch, net, objects, {"finetune_config": cfg.to_dict(), "stage1": str(stage1)},
                           functools.partial(plot_finetune_curves, teacher=cfg.teacher))
        run.barrier()
    board.close()
    return run.finish(net, objects)
