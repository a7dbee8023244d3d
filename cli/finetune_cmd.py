"""``poserefine finetune``: self-supervised fine-tuning of a stage-1 network on unlabeled RGB-D frames (stage 2),
learning from L_self directly (the paper) or from the refiner's pseudo-labels (``--teacher refine``)."""

from __future__ import annotations

from pathlib import Path

import click
from click.core import ParameterSource

from poserefine.io.files import check_output_dir
from poserefine.io.bop import BopDataset
from poserefine.errors import InputError
from poserefine.model import read_checkpoint
from poserefine.data.datasets import PoseDataset, UnlabeledFrames
from poserefine.runs.batch import DatasetSpec
from poserefine.runs.parallel import WorkerSettings
from poserefine.train.finetune import FinetuneConfig, finetune
from poserefine.train.pseudo_labels import PseudoLabelConfig, build_pseudo_labels

from .common import DEVICE, handle_errors, parse_ids
from .options import (alexnet_option, config_from_options, field_option, field_options, loss_term_options,
                      prefixed_refine_options, prefixed_values, settings_values, weights_from_options)

REFINE_PREFIX = "refine-"
# only --teacher refine reads these (the refiner's options are --refine-*)
TEACHER_ONLY = ("pseudo_labels", "refine_workers", "loss_quantile", "keep_flagged", "self_weight", "overwrite_labels",
                "labels_only")
TEACHER_REFINE = "--teacher refine: "  # the help of the options only --teacher refine reads begins so


@click.command("finetune")
@click.argument("dataset", type=click.Path(path_type=Path))
@click.option("--model", "stage1", type=click.Path(path_type=Path), required=True, help="Stage-1 checkpoint (poserefine train).")
@click.option("--out", "out_dir", type=click.Path(path_type=Path), required=True, help="Output folder.")
@field_option(DatasetSpec, "split", note="Its frames are the unlabeled ones (labels never read).")
@click.option("--scenes", help="Only these scenes of --split (comma-separated).")
@click.option("--eval-dataset", type=click.Path(path_type=Path), help="BOP root with ground truth for the curves (default: DATASET).")
@click.option("--eval-split", help="Split with ground truth evaluated before training and after every epoch.")
@field_options(FinetuneConfig, "max_eval_images", "epochs", "batch_size", "lr", "score_threshold", "crop_size",
                  "geom_extent", "trainable", "objective")
@loss_term_options
@alexnet_option()
@field_options(FinetuneConfig, "workers", "device", "seed", "resume", device=DEVICE)
@field_options(FinetuneConfig, "teacher")
@click.option("--pseudo-labels", type=click.Path(path_type=Path),
              help=TEACHER_REFINE + "the pseudo-label cache (default OUT/pseudo_labels); reused when its settings "
                   "match, resumed when a pass was cut short.")
@field_option(WorkerSettings, "workers", prefix="refine-", help_prefix=TEACHER_REFINE,
              note="Those of the pseudo-label pass (per process under torchrun).")
@field_option(PseudoLabelConfig, "loss_quantile", help_prefix=TEACHER_REFINE)
@field_option(PseudoLabelConfig, "keep_flagged", help_prefix=TEACHER_REFINE)
@field_options(FinetuneConfig, "self_weight")
@click.option("--overwrite-labels", is_flag=True,
              help=TEACHER_REFINE + "recompute a pseudo-label cache made with other settings instead of refusing it.")
@click.option("--labels-only", is_flag=True,
              help=TEACHER_REFINE + "make (or complete) the pseudo-labels and their quality table, then stop.")
@prefixed_refine_options(REFINE_PREFIX, exclude=("alexnet_weights", "device"),
                         help_prefix="Pseudo-label refiner: ")
@handle_errors
def finetune_cmd(dataset, stage1, out_dir, split, scenes, eval_dataset, eval_split, disable, only, alexnet_weights,
                 pseudo_labels, refine_workers, loss_quantile, keep_flagged, overwrite_labels, labels_only,
                 **options) -> None:
    """Fine-tune the network of --model on the unlabeled RGB-D frames of DATASET/SPLIT (Self6D stage 2).

    --teacher direct (the paper): a frozen copy of the stage-1 network gives the boxes and visible masks M^P; the
    network's poses are rendered and compared with the frames (L_self). --teacher refine: first (or from its cache)
    the refiner refines every teacher detection with its M^P, and the confident results are pseudo-labels the
    network learns with stage 1's losses (OUT/pseudo_labels: the labels, pseudo_labels.csv and, with ground truth in
    --split, quality.md). Writes OUT/last.pt (every epoch, --resume continues), model.pt, iterations.csv, epochs.csv
    (loss terms and, with --eval-split, ADD(-S) recall, errors and mask IoU per epoch; epoch 0 = stage 1) and
    curves.png. Several GPUs or machines: torchrun --nproc_per_node N -m poserefine.cli.main finetune ...
    """
    ctx = click.get_current_context()
    teacher = options["teacher"]
    if teacher == "direct":
        for param in ctx.command.params:
            if (param.name in TEACHER_ONLY or param.name.startswith("refine_")) \
                    and ctx.get_parameter_source(param.name) != ParameterSource.DEFAULT:
                raise InputError(param.opts[0], "only with --teacher refine")
    check_output_dir(out_dir)
    pseudo_labels = check_output_dir(pseudo_labels or Path(out_dir) / "pseudo_labels", "pseudo_labels")
    doc = read_checkpoint(stage1)
    size = doc["config"].get("input_size")
    size = tuple(size) if size else None
    obj_ids = list(doc["objects"]["obj_ids"])
    frames = UnlabeledFrames(dataset, split, scene_ids=parse_ids(scenes, "--scenes"), size=size)
    if len(frames) == 0:
        raise InputError(Path(dataset) / split, "no frames")
    models = BopDataset(dataset, split=split)
    meshes = {o: models.mesh(o) for o in obj_ids}
    eval_set = None
    if eval_split:
        eval_set = PoseDataset(eval_dataset or dataset, split=eval_split, obj_ids=obj_ids, size=size)
    cfg = FinetuneConfig(out_dir=str(out_dir), weights=weights_from_options(disable, only),
                         alexnet_weights=str(alexnet_weights) if alexnet_weights else None,
                         **settings_values(FinetuneConfig, options))
    device = cfg.device
    log = lambda s: click.echo(s, err=True)  # noqa: E731
    train_set = frames
    if teacher == "refine":
        symmetric = tuple(o for o, sym in zip(obj_ids, doc["objects"]["symmetric"]) if sym)
        labels = build_pseudo_labels(
            PseudoLabelConfig(str(stage1), DatasetSpec(str(dataset), split, symmetric),
                              config_from_options({**prefixed_values(REFINE_PREFIX, options), "device": device}),
                              cfg.score_threshold, None if scenes is None else tuple(parse_ids(scenes, "--scenes")),
                              alexnet_weights=cfg.alexnet_weights, loss_quantile=loss_quantile,
                              keep_flagged=keep_flagged),
            pseudo_labels, workers=refine_workers, overwrite=overwrite_labels, log=log)
        if labels_only:
            return
        train_set = PoseDataset(dataset, split=split, obj_ids=obj_ids, size=size, labels=labels.frame_labels(),
                                scene_ids=parse_ids(scenes, "--scenes"))
        if len(train_set) == 0:
            raise InputError(pseudo_labels, "no pseudo-label passed the confidence rule "
                                            f"({labels.counts['detections']} detections refined; see pseudo_labels.csv)")
        cfg.pseudo_labels, cfg.pseudo_label_settings = str(pseudo_labels), labels.fingerprint
    log(f"{len(frames)} unlabeled frames of {dataset}/{split}; objects {obj_ids}; teacher: {teacher}"
        + (f" ({len(train_set)} frames with {len(labels.labels)} pseudo-labels)" if teacher == "refine" else "")
        + f"; evaluation: {eval_split or 'none'}")
    finetune(cfg, stage1, train_set, meshes, eval_set, log=log)
