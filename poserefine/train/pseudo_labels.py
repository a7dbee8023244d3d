"""Pseudo-labels from the refiner for stage-2 fine-tuning (``poserefine finetune --teacher refine``).

The pass, over the frames of a BOP split (their labels are never read for it):

1. the frozen stage-1 network (the *teacher*) detects the objects: its best detection per object and image, with its
   pose and visible mask M^P, exactly as ``batch --init-model`` (:func:`poserefine.runs.initial.predict_initial_poses`);
   detections scoring below ``score_threshold`` are left out;
2. the refiner refines each detection from the network's pose with the teacher's mask as M^P, through the batch
   machinery (:func:`poserefine.runs.batch.run_batch`: worker processes, one record per instance written as soon as
   it is done, a rerun resumes, the settings fingerprinted), with ``refine``'s objective and settings
   (:class:`poserefine.refine.RefineConfig`, recorded);
3. the confidence rule below decides which refined poses become pseudo-labels.

**Confidence rule** (:func:`accept`). A refined pose is a pseudo-label when

a. it was refined (the record is not ``failed``) and the refinement ended ``completed`` or ``converged`` (not
   ``diverged``, ``empty-render`` or ``out-of-frame``);
b. its confidence (:mod:`poserefine.refine.confidence`) is not flagged: silhouette IoU with M^P >= 0.75 and, where
   the frame has depth, surface distance <= 0.04 object diameters;
   ``keep_flagged`` leaves this rule out. Its thresholds were set on ground-truth visible masks; with the
   teacher's own masks (which spill onto the background: mask IoU 0.68 on the narrow target frames) the surface
   distance is large at correct poses too: on the target frames of docs/results.md rule b accepted few of the
   correct refined poses, while the loss rule c alone kept a set more often correct than all refined poses (the
   figures, and the quantile chosen on held-out halves, are there).
c. with ``loss_quantile = q`` (off by default): its final L_self is at most the q-quantile of the final losses of
   the instances of the same object that pass a and b.

**Cache** (``cache_dir``; the CLI's default is ``OUT/pseudo_labels``):

- ``pseudo_labels_settings.json``: the fingerprint (teacher checkpoint's SHA-256, score threshold, scenes and the
  batch fingerprint: dataset, refiner settings). A rerun with other ones is refused (:class:`InputError` naming the
  folder and what differs), as ``batch`` does; ``overwrite`` recomputes everything. The rule (c) is not part of it:
  a rerun with another rule re-decides from the cached refinements without refining.
- ``network/``: the teacher's detections (``results.csv``, ``mask_pred/<scene>/``), written whole or not at all.
- ``batch.json``, ``instances/<key>.json``, ``results.csv``, ``init.csv``, ``instances.csv``, ``summary.json/.md``:
  the batch run (its layout, :mod:`poserefine.runs.batch`); a killed pass loses only the instances in flight.
- ``pseudo_labels.json``: the manifest: settings, rule, counts and the accepted labels (refined pose, M^P file
  relative to the cache, confidence, final loss); ``pseudo_labels.csv``: every instance, accepted or not and why.
- ``quality.csv``, ``quality.md``: with ground truth in the split (read for these two files only, never for training),
  per instance the ADD(-S), rotation and translation errors of the teacher's and of the refined pose, and the summary
  (:func:`quality_table`).

Under torchrun the frames are sharded over the ranks (whole images round-robin,
:func:`poserefine.runs.batch.shard_items`), every rank refines its shard into the same ``instances/``, and rank 0
predicts first and merges last; the ranks wait for each other on a gloo group with a week-long timeout (a shard may
take hours). Poses are model-to-camera, OpenCV
camera, metres inside (millimetres in the CSV files).
"""

from __future__ import annotations

import csv
import dataclasses
import hashlib
import io
import json
import math
import os
import shutil
import time
from dataclasses import dataclass, field
from datetime import timedelta
from pathlib import Path
from typing import Callable, Sequence

import numpy as np

from ..errors import InputError
from ..geometry.pose import Pose
from ..io.bop import BopDataset, FrameRef, GtInstance
from ..io.bop_files import read_results_csv
from ..io.files import atomic_write_text, check_output_dir
from ..io.pose_file import pose_from_json, pose_to_json
from ..refine import RefineConfig
from ..refine.confidence import MAX_GEOM_DIAMETERS, MIN_IOU
from ..runs.batch import BatchItem, BatchSettings, DatasetSpec, plan_batch, run_batch, shard_items, write_outputs
from ..runs.initial import predict_initial_poses
from ..runs.parallel import WorkerSettings
from ..runs.records import InstanceRecord
from ..settings import compare_fingerprints, setting, settings_differences
from .runtime import setup_distributed, torchrun_env

__all__ = ["PseudoLabelConfig", "PseudoLabel", "PseudoLabelSet", "ACCEPTED_STATUSES", "accept", "build_pseudo_labels",
           "read_pseudo_labels", "quality_table", "MANIFEST", "SETTINGS"]

MANIFEST = "pseudo_labels.json"
SETTINGS = "pseudo_labels_settings.json"
ACCEPTED_STATUSES = ("completed", "converged")
"""Refinement statuses a pseudo-label may have (the others stopped early)."""
_CACHE_FILES = (SETTINGS, MANIFEST, "pseudo_labels.csv", "quality.csv", "quality.md", "batch.json")


@dataclass(frozen=True)
class PseudoLabelConfig:
    """What the pass runs on and how (plain data).

    Attributes:
        checkpoint: the stage-1 network (teacher).
        dataset: the split with the unlabeled frames (``symmetric_obj_ids``: the objects scored with ADD-S in the
            quality table).
        refine: the refiner's settings (``refine``'s defaults).
        score_threshold: teacher detections below this score are not refined.
        scene_ids: only these scenes (None: all).
        decimate: simplify meshes to about this many faces first.
        alexnet_weights: the perceptual term's weights (not fingerprinted, as in ``batch``).
        loss_quantile: rule (c) of the module doc (None: off); not fingerprinted.
        keep_flagged: leave rule (b) out (with the teacher's masks its absolute thresholds reject most correct
            poses: module doc); not fingerprinted.
    """

    checkpoint: str
    dataset: DatasetSpec
    refine: RefineConfig = field(default_factory=RefineConfig)
    score_threshold: float = 0.3
    scene_ids: tuple[int, ...] | None = None
    decimate: int | None = None
    alexnet_weights: str | None = None
    loss_quantile: float | None = setting(
        None, min=0, max=1, min_open=True, option="label-loss-quantile",
        help="Also reject refined poses whose final loss is above this quantile of the confident ones of their object "
             "(default: no loss rule).")
    keep_flagged: bool = setting(
        False, option="label-keep-flagged",
        help="Do not reject refined poses the confidence flags (its thresholds assume good masks; with the teacher's, "
             "use --label-loss-quantile instead: docs/network.md).")

    def __post_init__(self) -> None:
        q = self.loss_quantile
        if q is not None and not 0 < q <= 1:
            raise InputError("loss_quantile", f"must be in (0, 1], got {q}")

    @property
    def batch_settings(self) -> BatchSettings:
        return BatchSettings(self.dataset, self.refine, self.decimate, self.alexnet_weights)

    def fingerprint(self) -> dict:
        """The settings that change the refined poses (a rerun must match them to reuse the cache)."""
        return {"teacher": {"checkpoint_sha256": _sha256(self.checkpoint), "score_threshold": self.score_threshold,
                            "scene_ids": None if self.scene_ids is None else list(self.scene_ids)},
                "batch": self.batch_settings.fingerprint()}

    @property
    def rule(self) -> dict:
        return {"statuses": list(ACCEPTED_STATUSES),
                "not_flagged": {"min_iou": MIN_IOU, "max_geom_diameters": MAX_GEOM_DIAMETERS},
                "loss_quantile": self.loss_quantile, "keep_flagged": self.keep_flagged}


@dataclass(frozen=True)
class PseudoLabel:
    """One accepted pseudo-label: the refined ``pose`` (model-to-camera, metres) of a teacher detection, its M^P file
    ``mask`` (full frame), the detection's ``score``, and the confidence and final loss that accepted it."""

    key: str
    scene_id: int
    im_id: int
    obj_id: int
    score: float
    pose: Pose
    mask: Path
    iou: float
    geom_mm: float | None
    loss: float


@dataclass
class PseudoLabelSet:
    """The pass's outcome, as read back from the cache's manifest.

    Attributes:
        cache_dir: the cache folder; labels: the accepted pseudo-labels in key order.
        fingerprint, rule: the settings they were made with; counts: ``frames``, ``detections``, ``refined``,
            ``failed``, ``missing`` (lost to a crashed worker: a rerun retries them), ``accepted``.
        refined_now: instances refined by this call (0 when the cache had them all).
        quality: the summary of :func:`quality_table` (None without ground truth).
    """

    cache_dir: Path
    labels: list[PseudoLabel]
    fingerprint: dict
    rule: dict
    counts: dict
    refined_now: int = 0
    quality: dict | None = None

    def frame_labels(self) -> dict[FrameRef, list[GtInstance]]:
        """The labels per frame, as the instances :class:`poserefine.data.datasets.PoseDataset` takes (``labels=``)."""
        out: dict[FrameRef, list[GtInstance]] = {}
        for lab in self.labels:
            frame = out.setdefault(FrameRef(lab.scene_id, lab.im_id), [])
            frame.append(GtInstance(lab.scene_id, lab.im_id, len(frame), lab.obj_id, lab.pose,
                                    mask_visib_path=lab.mask))
        return out


def _sha256(path: str | Path) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            digest.update(chunk)
    return digest.hexdigest()


# ---------------------------------------------------------------------------------------------------------------
# The confidence rule
# ---------------------------------------------------------------------------------------------------------------
def accept(records: Sequence[InstanceRecord], loss_quantile: float | None = None,
           keep_flagged: bool = False) -> dict[str, str]:
    """Key -> ``""`` for each record that becomes a pseudo-label, else why it does not (the module doc's rule;
    ``keep_flagged`` leaves rule b out)."""
    reasons: dict[str, str] = {}
    for r in records:
        conf = r.confidence or {}
        if r.failed:
            reasons[r.key] = f"not refined: {r.message}"
        elif r.status not in ACCEPTED_STATUSES:
            reasons[r.key] = f"refinement stopped early ({r.status})"
        elif not conf:
            reasons[r.key] = "no confidence recorded"
        elif conf.get("flagged") and not keep_flagged:
            reasons[r.key] = f"flagged: {conf.get('reason', '')}"
        elif r.best_loss is None or not math.isfinite(r.best_loss):
            reasons[r.key] = "no final loss"
        else:
            reasons[r.key] = ""
    if loss_quantile is not None:
        passing = [r for r in records if reasons[r.key] == ""]
        for obj_id in sorted({r.obj_id for r in passing}):
            mine = [r for r in passing if r.obj_id == obj_id]
            cut = float(np.quantile([r.best_loss for r in mine], loss_quantile))
            for r in mine:
                if r.best_loss > cut:
                    reasons[r.key] = (f"final loss {r.best_loss:.4g} above the {loss_quantile:g} quantile ({cut:.4g}) "
                                      f"of object {obj_id}")
    return reasons


# ---------------------------------------------------------------------------------------------------------------
# The pass
# ---------------------------------------------------------------------------------------------------------------
def _wait_for_all(world: int, device: str) -> Callable[[], None]:
    """A barrier over the torchrun ranks that does not time out while another rank refines for hours (the default
    process group's collectives give up after 30 minutes); nothing on one process."""
    if world == 1:
        return lambda: None
    import torch.distributed as dist

    setup_distributed(device)
    group = dist.new_group(backend="gloo", timeout=timedelta(days=7))
    return lambda: dist.barrier(group=group)


def _check_settings(cache: Path, fingerprint: dict, overwrite: bool) -> None:
    """Refuse a cache made with other settings (``overwrite``: clear it instead, rank 0 only)."""
    path = cache / SETTINGS
    if not path.exists():
        return
    if not overwrite:
        compare_fingerprints(json.loads(path.read_text()).get("fingerprint", {}), fingerprint, cache,
                             "holds pseudo-labels made", "use another folder, or overwrite it to recompute them",
                             max_shown=4)


def _clear(cache: Path) -> None:
    """Remove what a pass wrote into ``cache`` (the teacher's detections, the records, the manifest and tables)."""
    shutil.rmtree(cache / "network", ignore_errors=True)
    for p in (cache / "instances").glob("*.json"):
        p.unlink()
    for name in _CACHE_FILES:
        (cache / name).unlink(missing_ok=True)


def _teacher_detections(cfg: PseudoLabelConfig, ds: BopDataset, cache: Path, progress: bool) -> Path:
    """``cache/network/`` with the teacher's detections (computed once; a killed prediction leaves no folder)."""
    final = cache / "network"
    if not (final / "results.csv").exists():
        partial = cache / ".network-partial"
        shutil.rmtree(partial, ignore_errors=True)
        predict_initial_poses(cfg.checkpoint, ds, partial, cfg.scene_ids, None, cfg.refine.device, progress)
        shutil.rmtree(final, ignore_errors=True)
        os.replace(partial, final)
    return final


def _plan(cfg: PseudoLabelConfig, ds: BopDataset, network: Path) -> list[BatchItem]:
    """One item per teacher detection at or above the score threshold, M^P its own predicted mask."""
    estimates = [e for e in read_results_csv(network / "results.csv", check_times=False)
                 if e.score >= cfg.score_threshold]
    scenes = None if cfg.scene_ids is None else list(cfg.scene_ids)
    items = plan_batch(ds, estimates, str(network / "mask_pred"), scenes, max_per_object=1) if estimates else []
    if not items:
        raise InputError(cfg.checkpoint, f"the network detects no object with a score >= {cfg.score_threshold} in "
                                         f"{cfg.dataset.root}/{cfg.dataset.split}")
    return items


def build_pseudo_labels(cfg: PseudoLabelConfig, cache_dir: str | Path,
                        workers: int = WorkerSettings.workers, threads: int = WorkerSettings.threads,
                        overwrite: bool = False, progress: bool = True,
                        log: Callable[[str], None] | None = print) -> PseudoLabelSet:
    """Run the pass (or reuse its cache) and return the pseudo-labels (module doc).

    Args:
        cfg: the teacher, the split, the refiner's settings and the rule.
        cache_dir: the cache folder (created).
        workers, threads: refinement worker processes (per rank under torchrun) and torch threads each.
        overwrite: recompute a cache made with other settings instead of refusing it.

    Raises:
        InputError: (naming ``cache_dir``) a cache made with other settings; (naming the checkpoint) no detection.
    """
    say = log or (lambda s: None)
    cache = check_output_dir(cache_dir, "pseudo_labels")
    world, rank, local_rank = torchrun_env()
    say = say if rank == 0 else (lambda s: None)
    wait = _wait_for_all(world, cfg.refine.device)
    if world > 1 and cfg.refine.device == "cuda":
        # each rank refines on its own GPU, as it trains on it (the device is not part of the fingerprint)
        cfg = dataclasses.replace(cfg, refine=dataclasses.replace(cfg.refine, device=f"cuda:{local_rank}"))
    fingerprint = cfg.fingerprint()
    _check_settings(cache, fingerprint, overwrite)  # every rank, so that all of them refuse together
    ds = cfg.dataset.open()
    if rank == 0:
        cache.mkdir(parents=True, exist_ok=True)
        if overwrite:
            _clear(cache)
        atomic_write_text(cache / SETTINGS, json.dumps({"fingerprint": fingerprint, "checkpoint": str(cfg.checkpoint)},
                                                       indent=1) + "\n")
        _teacher_detections(cfg, ds, cache, progress)
    wait()
    network = cache / "network"
    items = _plan(cfg, ds, network)
    mine = shard_items(items, rank + 1, world)
    start = time.perf_counter()
    shard = run_batch(ds, mine, cfg.batch_settings, cache, workers=workers, threads=threads,
                      progress=progress and rank == 0, evaluate=False,
                      run_info={"pseudo_labels": True, "shard": f"{rank + 1}/{world}"},
                      title=f"pseudo-labels {cfg.dataset.split}" + (f" (rank {rank})" if world > 1 else ""))
    say(f"pseudo-labels: {shard.skipped} of {shard.planned} instances cached, {shard.refined} refined now"
        + (f" on rank 0 of {world}" if world > 1 else "") + f" ({shard.wall_seconds:.1f} s)")
    wait()
    if rank == 0:
        _merge(cfg, ds, items, cache, fingerprint, time.perf_counter() - start, say)
    wait()
    labels = read_pseudo_labels(cache)
    labels.refined_now = shard.refined
    return labels


def _merge(cfg: PseudoLabelConfig, ds: BopDataset, items: Sequence[BatchItem], cache: Path, fingerprint: dict,
           wall: float, say: Callable[[str], None]) -> None:
    """Rank 0, after every shard: the batch outputs of the whole plan, the rule, the manifest and the quality table."""
    records = []
    for it in items:
        p = cache / "instances" / f"{it.key}.json"
        if p.exists():
            records.append(InstanceRecord.read(p))
    title = f"pseudo-labels {Path(cfg.dataset.root).resolve().name}/{cfg.dataset.split}"
    write_outputs(cache, ds, items, records, wall, title, evaluate_gt=True)
    reasons = accept(records, cfg.loss_quantile, cfg.keep_flagged)
    by_key = {it.key: it for it in items}
    old = json.loads((cache / MANIFEST).read_text()) if (cache / MANIFEST).exists() else None
    if old is not None and old.get("rule") != cfg.rule:
        say(f"pseudo-labels: the rule changed ({', '.join(settings_differences(old.get('rule', {}), cfg.rule))}); "
            "decided again from the cached refinements")
    rows, labels = [], []
    for r in records:
        mask = _mask_file(by_key[r.key])
        why = reasons[r.key] if mask is not None else "no single teacher mask"
        conf = r.confidence or {}
        rows.append({"key": r.key, "scene_id": r.scene_id, "im_id": r.im_id, "obj_id": r.obj_id, "score": r.score,
                     "status": r.status, "accepted": not why, "reason": why, "iou": conf.get("iou"),
                     "geom_mm": conf.get("geom_mm"), "loss": r.best_loss,
                     "mask": None if mask is None else os.path.relpath(mask, cache)})
        if not why:
            labels.append({"key": r.key, "scene_id": r.scene_id, "im_id": r.im_id, "obj_id": r.obj_id, "score": r.score,
                           "pose": pose_to_json(r.refined), "mask": rows[-1]["mask"], "iou": conf.get("iou"),
                           "geom_mm": conf.get("geom_mm"), "loss": r.best_loss})
    counts = {"frames": len(list(ds.frames(cfg.scene_ids))), "detections": len(items),
              "refined": sum(not r.failed for r in records), "failed": sum(r.failed for r in records),
              "missing": len(items) - len(records), "accepted": len(labels)}
    _write_rows(cache / "pseudo_labels.csv", rows)
    quality = None
    if any(r.errors for r in records):
        quality = quality_table(records, reasons, ds, cache / "quality.csv", cache / "quality.md", title)
    doc = {"version": 1, "fingerprint": fingerprint, "rule": cfg.rule, "checkpoint": str(cfg.checkpoint),
           "counts": counts, "quality": quality, "labels": labels}
    atomic_write_text(cache / MANIFEST, json.dumps(doc, indent=1) + "\n")
    say(f"pseudo-labels: {counts['accepted']} of {counts['detections']} detections accepted in {counts['frames']} "
        f"frames ({counts['failed']} failed, {counts['missing']} lost to a crashed worker) -> {cache / MANIFEST}")


def _mask_file(item: BatchItem) -> Path | None:
    """The teacher's M^P file of an item (one predicted mask per object and image)."""
    kind, files = item.mask
    return Path(files[0]) if kind == "candidates" and len(files) == 1 else None


def _write_rows(path: Path, rows: list[dict]) -> None:
    buf = io.StringIO()
    if rows:
        w = csv.DictWriter(buf, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)
    atomic_write_text(path, buf.getvalue())


def read_pseudo_labels(cache_dir: str | Path) -> PseudoLabelSet:
    """The pseudo-labels of a cache (its manifest), without running anything.

    Raises:
        InputError: (naming the manifest) no pass finished in ``cache_dir``, or a manifest that is not one.
    """
    cache = Path(cache_dir)
    path = cache / MANIFEST
    if not path.exists():
        raise InputError(path, "no pseudo-labels here (no pass has finished in this folder)")
    try:
        doc = json.loads(path.read_text())
        labels = [PseudoLabel(d["key"], int(d["scene_id"]), int(d["im_id"]), int(d["obj_id"]), float(d["score"]),
                              pose_from_json(d["pose"], path), cache / d["mask"], float(d["iou"]),
                              None if d.get("geom_mm") is None else float(d["geom_mm"]), float(d["loss"]))
                  for d in doc["labels"]]
        return PseudoLabelSet(cache, labels, doc["fingerprint"], doc["rule"], doc["counts"], quality=doc.get("quality"))
    except (ValueError, KeyError, TypeError) as exc:
        raise InputError(path, f"not a pseudo-label manifest ({exc!r})") from exc


# ---------------------------------------------------------------------------------------------------------------
# Their quality against ground truth
# ---------------------------------------------------------------------------------------------------------------
_QUALITY_GROUPS = (("teacher", "all", "teacher (stage 1), every detection"),
                   ("refined", "all", "refined, every detection"),
                   ("teacher", "accepted", "teacher, the accepted detections"),
                   ("refined", "accepted", "pseudo-labels (refined, accepted)"))


def quality_table(records: Sequence[InstanceRecord], reasons: dict[str, str], ds: BopDataset, csv_path: Path,
                  md_path: Path, title: str) -> dict:
    """Write the pseudo-labels' quality (``csv_path``: one row per refined instance with ground truth; ``md_path``:
    the summary) and return the summary.

    The errors are the batch records' (against the ground-truth instance of the object nearest in translation, as
    ``batch`` matches them): ADD(-S) in mm (ADD-S for the dataset's symmetric objects), rotation error in degrees,
    translation error in mm, for the teacher's pose (``teacher_``) and the refined one (``refined_``); ``correct``:
    ADD(-S) < 0.1 object diameter. The summary has, for the teacher's and the refined poses of every detection and
    of the accepted ones, the count, the ADD(-S) recall and the median errors, and how many correct refined poses
    the rule rejected and how many wrong ones it accepted. Failed instances (not refined) are counted, not scored.
    """
    rows = []
    for r in records:
        if not r.errors or "refined" not in r.errors:
            continue
        d_mm = 1e3 * ds.object_info(r.obj_id).diameter
        row = {"key": r.key, "scene_id": r.scene_id, "im_id": r.im_id, "obj_id": r.obj_id,
               "accepted": not reasons[r.key], "reason": reasons[r.key], "diameter_mm": d_mm}
        for stage, prefix in (("init", "teacher"), ("refined", "refined")):
            e = r.errors[stage]
            row.update({f"{prefix}_add_mm": e["add_mm"], f"{prefix}_rot_err_deg": e["rot_err_deg"],
                        f"{prefix}_trans_err_mm": e["trans_err_mm"], f"{prefix}_correct": e["add_mm"] < 0.1 * d_mm})
        rows.append(row)
    _write_rows(csv_path, rows)
    summary: dict = {"instances": len(rows), "accepted": sum(r["accepted"] for r in rows),
                     "failed": sum(r.failed for r in records)}
    for prefix, subset, _ in _QUALITY_GROUPS:
        sel = [r for r in rows if subset == "all" or r["accepted"]]
        summary[f"{prefix}_{subset}"] = {
            "n": len(sel), "add_recall": _mean([r[f"{prefix}_correct"] for r in sel]),
            "rot_err_deg_median": _median([r[f"{prefix}_rot_err_deg"] for r in sel]),
            "trans_err_mm_median": _median([r[f"{prefix}_trans_err_mm"] for r in sel])}
    summary["correct_rejected"] = sum(r["refined_correct"] and not r["accepted"] for r in rows)
    summary["wrong_accepted"] = sum(not r["refined_correct"] and r["accepted"] for r in rows)
    atomic_write_text(md_path, _quality_markdown(summary, title))
    return summary


def _mean(values: list) -> float:
    return float(np.mean(values)) if values else math.nan


def _median(values: list) -> float:
    return float(np.median(values)) if values else math.nan


def _quality_markdown(s: dict, title: str) -> str:
    lines = [f"# Pseudo-label quality: {title}", "",
             "Against the split's ground truth (read for this table only, never for training). ADD(-S) recall: "
             "fraction with ADD(-S) < 0.1 object diameter.", "",
             f"- detections with ground truth: {s['instances']} (not refined: {s['failed']}); accepted as "
             f"pseudo-labels: {s['accepted']}",
             f"- correct refined poses the rule rejected: {s['correct_rejected']}; wrong ones it accepted: "
             f"{s['wrong_accepted']}", "",
             "| poses | instances | ADD(-S) recall | median rotation error [deg] | median translation error [mm] |",
             "|---|---|---|---|---|"]
    for prefix, subset, label in _QUALITY_GROUPS:
        g = s[f"{prefix}_{subset}"]
        lines.append(f"| {label} | {g['n']} | {100 * g['add_recall']:.1f} % | {g['rot_err_deg_median']:.2f} | "
                     f"{g['trans_err_mm_median']:.1f} |")
    return "\n".join(lines) + "\n"
