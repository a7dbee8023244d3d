"""Batch refinement of a BOP dataset or a plain folder: plan -> shard -> refine in workers -> records -> outputs.

Data path: initial estimates (BOP results CSV) + dataset -> :func:`plan_batch` (one :class:`BatchItem` per estimate,
with its mask source and, when the dataset has ground truth, the matching GT instance) -> :func:`shard_items`
(whole images, round-robin, so an image's BOP time stays in one shard) -> :func:`run_batch`: each item is refined by
:func:`refine_item` in a worker process and its record is written at once to ``OUT/instances/<key>.json``
(atomically), so a rerun skips finished items and a killed run loses only the items in flight -> ``results.csv``
(refined poses, BOP format, time = seconds spent on the image), ``init.csv``, ``instances.csv`` (one line per item),
``summary.json``/``summary.md`` and, with ground truth, the evaluation before and after refinement. Records are
:class:`poserefine.runs.records.InstanceRecord`; a rerun resumes only with the same settings (:meth:`BatchSettings.fingerprint`,
:func:`poserefine.settings.compare_fingerprints`).

Poses are model-to-camera in the OpenCV camera, metres inside, millimetres in the CSV files.
"""

from __future__ import annotations

import dataclasses
import json
import math
import time
from collections import OrderedDict
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, ClassVar, Sequence

import numpy as np

from ..io.bop import BopDataset, GtInstance
from ..io.bop_files import PoseEstimate, read_mask_pred_info, read_results_csv, write_results_csv
from ..errors import InputError, warn_input
from ..eval.average_recall import evaluate_bop19
from ..eval.evaluation import evaluate, format_bop19, format_table, summarize, write_evaluation
from ..io.folder import open_dataset
from ..io.files import atomic_write_text, check_output_dir, check_output_file
from ..io.frame import Frame, load_mask
from ..io.pose_file import pose_from_json, pose_to_json
from ..eval.metrics import add_or_adds_error, rotation_error_deg, translation_error
from .parallel import WorkerCrashed, WorkerSettings, run_tasks
from .plausibility import check_inputs
from .records import (InstanceId, InstanceRecord, count_statuses, count_usage, read_records, records_to_estimates,
                      write_instance_log)
from ..geometry.pose import Pose
from ..refine import GroundTruth, RefineConfig, Refiner
from ..settings import FingerprintHistory, compare_fingerprints, fingerprint, setting, settings_differences

__all__ = [
    "DatasetSpec", "BatchItem", "BatchSettings", "BatchPlan", "plan_batch", "shard_items", "parse_shard", "default_masks",
    "refine_item", "failure_record", "run_batch", "BatchSummary", "merge_results", "MASK_MODES",
    "settings_differences",
]

MASK_MODES = ("mask_visib", "mask_pred", "fallback")


# ---------------------------------------------------------------------------------------------------------------
# What to run
# ---------------------------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class DatasetSpec:
    """How to (re)open a dataset in a worker process (plain data, picklable)."""

    root: str
    split: str = setting("test", help="Split folder of the BOP dataset.")
    symmetric_obj_ids: tuple[int, ...] = ()
    K: tuple[float, ...] | None = None
    depth_scale: float | None = setting(None, min=0, min_open=True,
                                        help="Plain folder: millimetres per depth unit (instead of camera.json).")
    model_paths: tuple[tuple[int, str], ...] = ()

    def open(self) -> BopDataset:
        return open_dataset(
            self.root, self.split, self.symmetric_obj_ids,
            K=None if self.K is None else np.asarray(self.K).reshape(3, 3), depth_scale=self.depth_scale,
            model_paths=dict(self.model_paths) or None,
        )


@dataclass(frozen=True)
class BatchItem(InstanceId):
    """One object instance to refine: an initial estimate, where its mask comes from, and its ground truth if any.

    ``mask`` is ``("given", path)``, ``("candidates", (path, ...))`` (predicted masks of that object in the image;
    the one overlapping the initial pose's silhouette most is used), ``("fallback", "")`` (estimated from depth), or
    ``("error", reason)`` (the item fails with that reason). Poses are model-to-camera, metres.
    """

    init_R: tuple[float, ...]
    init_t: tuple[float, ...]
    mask: tuple
    gt_idx: int | None = None
    gt_R: tuple[float, ...] | None = None
    gt_t: tuple[float, ...] | None = None
    symmetric: bool = False

    @property
    def init_pose(self) -> Pose:
        return Pose(np.asarray(self.init_R).reshape(3, 3), np.asarray(self.init_t))

    @property
    def gt_pose(self) -> Pose | None:
        return None if self.gt_R is None else Pose(np.asarray(self.gt_R).reshape(3, 3), np.asarray(self.gt_t))


@dataclass(frozen=True)
class BatchSettings:
    """Everything a worker needs besides the item (plain data, picklable)."""

    dataset: DatasetSpec
    config: RefineConfig = field(default_factory=RefineConfig)
    decimate: int | None = setting(None, min=1, help="Simplify meshes to about this many faces first.")
    alexnet_weights: str | None = None
    log_iterations: bool = setting(False, help="Keep every iteration's losses (and errors with GT) in the records.")

    # where the AlexNet weights' file lies does not change results
    fingerprint_history: ClassVar[FingerprintHistory] = FingerprintHistory(
        v1_fields=("dataset", "config", "decimate", "log_iterations"), ignored=("alexnet_weights",))

    def fingerprint(self) -> dict:
        """The settings that change results, as nested dicts of the settings dataclasses' fields (a rerun must
        match them to resume: :func:`poserefine.settings.compare_fingerprints`); each class's
        ``fingerprint_history`` says which fields a record from an earlier version lacks."""
        return fingerprint(self)


def item_key(scene_id: int, im_id: int, obj_id: int, est_idx: int) -> str:
    return f"{scene_id:06d}_{im_id:06d}_{obj_id:06d}_{est_idx:02d}"


def _match_gt(gts: list[GtInstance], obj_id: int, t: np.ndarray) -> GtInstance | None:
    """The GT instance of the object nearest to translation ``t`` (several hypotheses may share one; the
    evaluation pairs estimates and ground truth one to one)."""
    cands = [g for g in gts if g.obj_id == obj_id]
    if not cands:
        return None
    return min(cands, key=lambda g: float(np.linalg.norm(g.pose.t - t)))


def _mask_pred_root(ds: BopDataset, masks: str) -> Callable[[int], Path]:
    """Scene id -> folder holding that scene's ``mask_pred_info.json``."""
    if masks == "mask_pred":
        return ds.scene_dir
    root = Path(masks)
    if not root.is_dir():
        raise InputError("masks", f"expected one of {', '.join(MASK_MODES)} or a folder of predicted masks, got {masks!r}")
    if (root / "mask_pred_info.json").exists():
        return lambda scene_id: root
    return lambda scene_id: root / f"{scene_id:06d}"


def _own_mask(ds: BopDataset, masks: str, scene_id: int, obj_id: int, gt: GtInstance | None) -> tuple:
    """The mask entry of an item for the ``fallback`` and ``mask_visib`` modes (see :class:`BatchItem`)."""
    if masks == "fallback":
        return ("fallback", "")
    if gt is None:
        return ("error", f"visible masks (mask_visib): no ground-truth instance of object {obj_id} in this image")
    if gt.mask_visib_path is None:
        return ("error", f"visible masks (mask_visib): {ds.scene_dir(scene_id) / 'mask_visib'} has no mask for "
                         f"instance {gt.gt_idx}")
    return ("given", str(gt.mask_visib_path))


def default_masks(ds: BopDataset) -> str:
    """The mask mode for ``masks="auto"``: ``mask_visib`` when the split has ground-truth visible masks,
    ``mask_pred`` when it has predicted ones, else ``fallback`` (the first scene that has either decides)."""
    for scene_id in ds.scene_ids():
        d = ds.scene_dir(scene_id)
        if (d / "mask_visib").is_dir():
            return "mask_visib"
        if (d / "mask_pred_info.json").exists():
            return "mask_pred"
    return "fallback"


class BatchPlan(list):
    """The items of :func:`plan_batch` (a list), with ``notes`` on what the plan left out (init rows of no image)."""

    def __init__(self, items: Sequence[BatchItem] = (), notes: Sequence[str] = ()):
        super().__init__(items)
        self.notes = list(notes)


def plan_batch(
    ds: BopDataset,
    estimates: Sequence[PoseEstimate],
    masks: str = "mask_visib",
    scene_ids: Sequence[int] | None = None,
    obj_ids: Sequence[int] | None = None,
    max_per_object: int | None = None,
) -> list[BatchItem]:
    """One item per initial estimate of an existing frame (filters by scene and object), in (scene, image) order.

    Args:
        ds: the dataset (BOP or folder).
        estimates: initial poses (BOP results rows).
        masks: ``"mask_visib"`` (ground-truth visible masks, matched by object and nearest translation),
            ``"mask_pred"`` (the split's own ``mask_pred_info.json``), a folder of predicted masks
            (``<scene:06d>/mask_pred_info.json`` or one ``mask_pred_info.json``), or ``"fallback"`` (from depth).
        max_per_object: keep at most this many estimates per object and image, highest score first.

    Returns:
        a :class:`BatchPlan`; estimates of images the dataset does not have are counted in its ``notes`` and warned
        about.
    """
    frames = {(f.scene_id, f.im_id) for f in ds.frames(scene_ids)}
    if not frames:
        raise InputError(ds.split_dir, "no frames (with the given scene filter)")
    every_frame = frames if scene_ids is None else {(f.scene_id, f.im_id) for f in ds.frames()}
    strays = sorted({(e.scene_id, e.im_id) for e in estimates if (e.scene_id, e.im_id) not in every_frame})
    notes: list[str] = []
    if strays:
        n = sum((e.scene_id, e.im_id) not in every_frame for e in estimates)
        examples = ", ".join(f"scene {s} image {i}" for s, i in strays[:3]) + (", ..." if len(strays) > 3 else "")
        warn_input(notes, None, f"{n} initial estimates match no image of the dataset and are left out ({examples})")
    mask_root = None if masks in ("mask_visib", "fallback") else _mask_pred_root(ds, masks)
    groups: dict[tuple[int, int, int], list[PoseEstimate]] = {}
    for e in estimates:
        if (e.scene_id, e.im_id) in frames and (obj_ids is None or e.obj_id in obj_ids):
            groups.setdefault((e.scene_id, e.im_id, e.obj_id), []).append(e)
    items: list[BatchItem] = []
    pred_cache: dict[int, dict[int, list[dict]]] = {}

    def predicted(scene_id: int) -> dict[int, list[dict]]:
        if scene_id not in pred_cache:
            pred_cache[scene_id] = read_mask_pred_info(mask_root(scene_id))
        return pred_cache[scene_id]

    for scene_id, im_id in sorted({k[:2] for k in groups}):
        gts = ds.instances(scene_id, im_id)
        for (s, i, obj_id), ests in sorted(groups.items()):
            if (s, i) != (scene_id, im_id):
                continue
            ests = sorted(ests, key=lambda e: -e.score)[:max_per_object]
            for k, e in enumerate(ests):
                gt = _match_gt(gts, obj_id, e.pose.t)
                if masks in ("fallback", "mask_visib"):
                    mask = _own_mask(ds, masks, scene_id, obj_id, gt)
                else:
                    files = tuple(str(p["file"]) for p in predicted(scene_id).get(im_id, []) if p["obj_id"] == obj_id)
                    mask = ("candidates", files) if files else (
                        "error", f"no predicted mask of object {obj_id} for image {im_id} in {mask_root(scene_id)}")
                symmetric = ds.is_symmetric(obj_id) if gt is not None else False
                items.append(BatchItem(
                    key=item_key(scene_id, im_id, obj_id, k), scene_id=scene_id, im_id=im_id, obj_id=obj_id,
                    est_idx=k, score=e.score, init_R=tuple(e.pose.R.reshape(-1)), init_t=tuple(e.pose.t),
                    mask=mask, gt_idx=None if gt is None else gt.gt_idx,
                    gt_R=None if gt is None else tuple(gt.pose.R.reshape(-1)),
                    gt_t=None if gt is None else tuple(gt.pose.t), symmetric=symmetric,
                ))
    return BatchPlan(items, notes)


def parse_shard(text: str | None) -> tuple[int, int]:
    """``"i/n"`` -> ``(i, n)``; shards are numbered 1..n (None: the whole plan, ``(1, 1)``)."""
    if text is None:
        return 1, 1
    try:
        i, n = (int(v) for v in text.split("/"))
    except ValueError:
        raise InputError("shard", f"expected i/n (e.g. 2/8), got {text!r}") from None
    if n < 1 or not 1 <= i <= n:
        raise InputError("shard", f"expected 1 <= i <= n, got {text!r}")
    return i, n


def shard_items(items: Sequence[BatchItem], shard: int, num_shards: int) -> list[BatchItem]:
    """The items of shard ``shard`` (1-based) of ``num_shards``: whole images, dealt round-robin in (scene, image)
    order, so the shards are disjoint, cover everything, and depend only on the plan."""
    images = sorted({(it.scene_id, it.im_id) for it in items})
    mine = {im for j, im in enumerate(images) if j % num_shards == shard - 1}
    return [it for it in items if (it.scene_id, it.im_id) in mine]


# ---------------------------------------------------------------------------------------------------------------
# One item (runs in a worker)
# ---------------------------------------------------------------------------------------------------------------
class _WorkerState:
    """Per-process caches: datasets, refiners and the last few frames."""

    def __init__(self) -> None:
        self.datasets: dict[DatasetSpec, BopDataset] = {}
        self.refiners: dict[tuple, Refiner] = {}
        self.frames: OrderedDict[tuple, Frame] = OrderedDict()

    def dataset(self, spec: DatasetSpec) -> BopDataset:
        if spec not in self.datasets:
            self.datasets[spec] = spec.open()
        return self.datasets[spec]

    def refiner(self, config: RefineConfig, alexnet_weights: str | None) -> Refiner:
        key = (json.dumps(dataclasses.asdict(config), sort_keys=True, default=str), alexnet_weights)
        if key not in self.refiners:
            perceptual = None
            if config.weights.perceptual > 0:
                from ..losses import PerceptualLoss

                perceptual = PerceptualLoss(alexnet_weights)
            self.refiners[key] = Refiner(config, perceptual)
        return self.refiners[key]

    def frame(self, spec: DatasetSpec, scene_id: int, im_id: int) -> Frame:
        key = (spec, scene_id, im_id)
        if key not in self.frames:
            self.frames[key] = self.dataset(spec).load_frame(scene_id, im_id)
            while len(self.frames) > 4:
                self.frames.popitem(last=False)
        self.frames.move_to_end(key)
        return self.frames[key]


_STATE: _WorkerState | None = None


def _state() -> _WorkerState:
    global _STATE
    if _STATE is None:
        _STATE = _WorkerState()
    return _STATE


def _choose_mask(files: Sequence[str], mesh, pose: Pose, frame: Frame) -> tuple[np.ndarray, str]:
    """The candidate mask overlapping the initial pose's silhouette most (IoU)."""
    from ..render import render_mesh

    sil = render_mesh(mesh, pose.R, pose.t, frame.K, frame.width, frame.height).hard_mask[0].numpy()
    best, best_iou, best_file = None, -1.0, ""
    for f in files:
        m = load_mask(f, shape=(frame.height, frame.width))
        iou = float((m & sil).sum()) / max(float((m | sil).sum()), 1.0)
        if iou > best_iou:
            best, best_iou, best_file = m, iou, f
    return best, f"{best_file} (IoU {best_iou:.2f} with the initial pose)"


def _errors(pose: Pose, gt: Pose, points: np.ndarray, symmetric: bool) -> dict:
    return {
        "rot_err_deg": rotation_error_deg(pose.R, gt.R),
        "trans_err_mm": 1e3 * translation_error(pose.t, gt.t),
        "add_mm": 1e3 * add_or_adds_error(pose.R, pose.t, gt.R, gt.t, points, symmetric),
    }


def refine_item(job: tuple[BatchSettings, BatchItem]) -> InstanceRecord:
    """Refine one item; return its record. Input problems raise :class:`InputError`."""
    settings, item = job
    start = time.perf_counter()
    st = _state()
    if item.mask[0] == "error":
        raise InputError(f"scene {item.scene_id} image {item.im_id} object {item.obj_id}", item.mask[1])
    ds = st.dataset(settings.dataset)
    frame = st.frame(settings.dataset, item.scene_id, item.im_id)
    mesh = ds.mesh(item.obj_id, settings.decimate)
    init = item.init_pose.check(f"initial pose of {item.key}")
    depth_source = ds.depth_path(item.scene_id, item.im_id) or "depth"
    notes = check_inputs(mesh, init, frame.K, frame.width, frame.height, frame.depth, depth_source, list(frame.notes))
    mask, mask_note = None, ""
    if item.mask[0] == "given":
        mask = load_mask(item.mask[1], shape=(frame.height, frame.width))
        mask_note = item.mask[1]
    elif item.mask[0] == "candidates":
        mask, mask_note = _choose_mask(item.mask[1], mesh, init, frame)
    gt_pose = item.gt_pose
    gt = GroundTruth(gt_pose, item.symmetric) if (gt_pose is not None and settings.log_iterations) else None
    result = st.refiner(settings.config, settings.alexnet_weights).refine(frame, mesh, init, mask=mask, gt=gt)
    errors = None
    if gt_pose is not None:
        points = mesh.vertices.astype(np.float64)
        errors = {"init": _errors(init, gt_pose, points, item.symmetric),
                  "refined": _errors(result.pose, gt_pose, points, item.symmetric)}
    return InstanceRecord(
        **item.instance_id(), status=result.status, message=result.message, init=result.init_pose, refined=result.pose,
        best_iter=result.best_iter, best_loss=result.best_loss, init_loss=result.iterations[0].total,
        iterations_run=len(result.iterations) - 1, mask_source=result.mask_source, mask_file=mask_note,
        active_terms=list(result.active_terms), notes=[*notes, *result.notes],
        gt_idx=None if gt_pose is None else item.gt_idx, errors=errors,
        iterations=[rec.row() for rec in result.iterations] if settings.log_iterations else None,
        seconds=time.perf_counter() - start,
        confidence=None if result.confidence is None else result.confidence.as_dict(),
        hypotheses=[h.as_json() for h in result.hypotheses] or None,
    )


def failure_record(item: BatchItem, exc: BaseException) -> InstanceRecord:
    """The record of an item that could not be refined (the reason is the exception's message)."""
    reason = str(exc) if isinstance(exc, (InputError, WorkerCrashed)) else f"{type(exc).__name__}: {exc}"
    return InstanceRecord(**item.instance_id(), status="failed", message=reason, init=item.init_pose, refined=None,
                          seconds=0.0)


# ---------------------------------------------------------------------------------------------------------------
# The run
# ---------------------------------------------------------------------------------------------------------------
@dataclass
class BatchSummary:
    """What a batch run did; ``tables`` holds the printed evaluation tables (before/after) when GT exists."""

    out_dir: Path
    planned: int
    skipped: int
    refined: int
    failed: int
    crashed: int
    statuses: dict[str, int]
    wall_seconds: float
    paths: dict[str, Path]
    tables: list[str] = field(default_factory=list)
    failures: list[tuple[str, str]] = field(default_factory=list)
    usage: dict = field(default_factory=dict)
    notes: list[str] = field(default_factory=list)

    def usage_lines(self) -> list[str]:
        """Which masks and loss terms the refined instances used, and which ran RGB-only (no depth image)."""
        u = self.usage
        fmt = lambda counts: ", ".join(f"{k} {v}" for k, v in sorted(counts.items())) or "none"  # noqa: E731
        lines = [f"masks (M^P): {fmt(u.get('masks', {}))}", f"loss terms: {fmt(u.get('terms', {}))}"]
        if u.get("rgb_only"):
            keys = u["rgb_only"]
            lines.append(f"RGB-only (no depth image, geometric term off): {len(keys)} instances ("
                         + ", ".join(keys[:5]) + (", ..." if len(keys) > 5 else "") + ")")
        if u.get("flagged"):
            keys = u["flagged"]
            lines.append(f"flagged as probably wrong (confidence): {len(keys)} instances ("
                         + ", ".join(keys[:5]) + (", ..." if len(keys) > 5 else "") + ")")
        return lines + [f"note: {n}" for n in self.notes]

    @property
    def succeeded(self) -> int:
        return sum(v for k, v in self.statuses.items() if k != "failed")


def _check_run_settings(out_dir: Path, doc: dict, overwrite: bool) -> None:
    """Refuse ``out_dir`` when it holds a run with another fingerprint (unless ``overwrite``); write ``batch.json``."""
    path = out_dir / "batch.json"
    if path.exists() and not overwrite:
        compare_fingerprints(json.loads(path.read_text()).get("fingerprint", {}), doc["fingerprint"], "out_dir",
                             f"{out_dir} holds a run", "use another output folder, or overwrite it to start over")
    atomic_write_text(path, json.dumps(doc, indent=2, default=str) + "\n")


def _load_records(records_dir: Path, items: Sequence[BatchItem]) -> dict[str, InstanceRecord]:
    """Finished records of these items; one whose initial pose differs from the item's (another init file) is redone."""
    done = {}
    for it in items:
        p = records_dir / f"{it.key}.json"
        if not p.exists():
            continue
        try:
            rec = InstanceRecord.read(p)
        except InputError:
            continue  # written atomically, so only a foreign file can be broken: redo the item
        same = np.allclose(rec.init.R.reshape(-1), it.init_R, atol=1e-9) and np.allclose(rec.init.t, it.init_t, atol=1e-9)
        if same:
            done[it.key] = rec
    return done


def _resume(out: Path, items: Sequence[BatchItem], settings: BatchSettings, overwrite: bool,
            run_info: dict | None) -> dict[str, InstanceRecord]:
    """Check (or record) the run's settings in ``out`` and return the items' finished records (none with
    ``overwrite``, which deletes them)."""
    if len({it.key for it in items}) != len(items):
        raise ValueError("duplicate item keys")
    _check_run_settings(out, {"fingerprint": settings.fingerprint(), "run": run_info or {}}, overwrite)
    records_dir = out / "instances"
    if overwrite and records_dir.is_dir():
        for p in records_dir.glob("*.json"):
            p.unlink()
    return _load_records(records_dir, items)


def _init_estimates(items: Sequence[BatchItem]) -> list[PoseEstimate]:
    """BOP rows of the items' initial poses (time -1), in key order, as a pose file gives them back (t through
    millimetres, like the records)."""
    return [PoseEstimate(it.scene_id, it.im_id, it.obj_id, pose_from_json(pose_to_json(it.init_pose)), float(it.score), -1.0)
            for it in sorted(items, key=lambda it: it.key)]


def _evaluation_tables(ds: BopDataset, items: Sequence[BatchItem], paths: dict[str, Path], title: str) -> list[str]:
    """Evaluate ``init.csv`` and ``results.csv`` on the items' images and objects; write and return the tables."""
    tables: list[str] = []
    frames = {(it.scene_id, it.im_id) for it in items}
    obj_ids = sorted({it.obj_id for it in items})
    for name, stage in (("init", "initial poses"), ("results", "refined poses")):
        ests = read_results_csv(paths[name], check_times=False)
        res = [r for r in evaluate(ds, ests, obj_ids=obj_ids, scene_ids=sorted({s for s, _ in frames}))
               if (r.scene_id, r.im_id) in frames]
        bop19 = evaluate_bop19(ds, ests, obj_ids=obj_ids, frames=frames)
        t, ar_t = f"{title}: {stage}, ADD(-S) at 0.1 x diameter", f"{title}: {stage}, BOP19 average recall"
        write_evaluation(res, paths[name], title=t, bop19=bop19, bop19_title=ar_t)
        tables.append(format_table(summarize(res), title=t) + "\n" + format_bop19(bop19, ar_t))
    return tables


def _write_summary(paths: dict[str, Path], items: Sequence[BatchItem], records: Sequence[InstanceRecord],
                   wall_seconds: float, title: str, tables: list[str], notes: Sequence[str] = ()) -> None:
    """``summary.json`` (counts, masks and terms used, times, failures, runs that stopped early, notes on the plan)
    and ``summary.md`` (the same with tables)."""
    statuses = count_statuses(records)
    usage = count_usage(records)
    refine_s = [r.seconds for r in records if not r.failed]
    summary = {
        "title": title, "planned": len(items), "finished": len(records), "statuses": statuses, "usage": usage,
        "notes": list(notes),
        "seconds_per_instance_mean": float(np.mean(refine_s)) if refine_s else math.nan,
        "refine_seconds_total": float(np.sum(refine_s)) if refine_s else 0.0,
        "wall_seconds_this_run": wall_seconds,
        "failures": [{"key": r.key, "reason": r.message} for r in records if r.failed],
        "not_completed": [{"key": r.key, "status": r.status, "reason": r.message}
                          for r in records if r.status not in ("failed", "completed", "converged")],
    }
    atomic_write_text(paths["summary_json"], json.dumps(summary, indent=2) + "\n")
    md = [f"# {title}", "", f"- planned instances: {len(items)}, finished: {len(records)}",
          "- statuses: " + ", ".join(f"{k} {v}" for k, v in sorted(statuses.items())),
          "- masks (M^P): " + ", ".join(f"{k} {v}" for k, v in sorted(usage["masks"].items())),
          "- loss terms: " + ", ".join(f"{k} {v}" for k, v in sorted(usage["terms"].items())),
          f"- RGB-only (no depth image): {len(usage['rgb_only'])}",
          f"- flagged as probably wrong (confidence): {len(usage['flagged'])}",
          f"- mean seconds per instance: {summary['seconds_per_instance_mean']:.2f}", ""]
    md += [f"- note: {n}" for n in notes] + ([""] if notes else [])
    if summary["failures"]:
        md += ["## Failures", ""] + [f"- `{f['key']}`: {f['reason']}" for f in summary["failures"]] + [""]
    for t in tables:
        md += ["```", t.rstrip(), "```", ""]
    atomic_write_text(paths["summary_md"], "\n".join(md))


def write_outputs(out_dir: Path, ds: BopDataset, items: Sequence[BatchItem], records: Sequence[InstanceRecord],
                  wall_seconds: float, title: str, evaluate_gt: bool = True, notes: Sequence[str] = ()
                  ) -> tuple[dict[str, Path], list[str]]:
    """results.csv, init.csv, instances.csv, summary.json/.md and, with ground truth, the evaluation tables."""
    paths = {"results": out_dir / "results.csv", "init": out_dir / "init.csv", "log": out_dir / "instances.csv",
             "summary_json": out_dir / "summary.json", "summary_md": out_dir / "summary.md"}
    write_results_csv(paths["results"], records_to_estimates(records))
    write_results_csv(paths["init"], _init_estimates(items))
    write_instance_log(paths["log"], records)
    tables: list[str] = []
    if evaluate_gt and any(it.gt_R is not None for it in items):
        tables = _evaluation_tables(ds, items, paths, title)
    _write_summary(paths, items, records, wall_seconds, title, tables, notes)
    return paths, tables


class _RecordSink:
    """Takes each item's outcome as it finishes (``on_result`` of :func:`run_tasks`): writes its record at once,
    advances the progress bar, and rewrites results.csv / instances.csv at most every ``flush_seconds``.

    A crashed worker leaves no record (a rerun retries the item); it is listed in ``crashed``.
    """

    def __init__(self, out: Path, records: dict[str, InstanceRecord], bar, flush_seconds: float):
        self.out, self.records, self.bar, self.flush_seconds = out, records, bar, flush_seconds
        self.crashed: list[tuple[str, str]] = []
        self.last_flush = time.perf_counter()

    def __call__(self, job: tuple[BatchSettings, BatchItem], result) -> None:
        item = job[1]
        if isinstance(result, WorkerCrashed):
            self.crashed.append((item.key, str(result)))
        else:
            record = failure_record(item, result) if isinstance(result, BaseException) else result
            # kept as read back from its file, so this run's outputs equal those of a resumed one
            self.records[item.key] = record.write(self.out / "instances" / f"{item.key}.json")
        if self.bar is not None:
            self.bar.update(1)
            self.bar.set_postfix(failed=sum(r.failed for r in self.records.values()), refresh=False)
        if time.perf_counter() - self.last_flush > self.flush_seconds:
            write_results_csv(self.out / "results.csv", records_to_estimates(list(self.records.values())))
            write_instance_log(self.out / "instances.csv", list(self.records.values()))
            self.last_flush = time.perf_counter()


def run_batch(
    ds: BopDataset,
    items: Sequence[BatchItem],
    settings: BatchSettings,
    out_dir: str | Path,
    workers: int = WorkerSettings.workers,
    threads: int = WorkerSettings.threads,
    overwrite: bool = False,
    progress: bool = True,
    run_info: dict | None = None,
    flush_seconds: float = 20.0,
    evaluate: bool = True,
    title: str | None = None,
    notes: Sequence[str] | None = None,
) -> BatchSummary:
    """Refine ``items`` (resuming from ``out_dir``), writing every record as it finishes, then the outputs.

    Args:
        ds: the dataset the items were planned on (for the evaluation).
        items: what to run (usually one shard of :func:`plan_batch`).
        settings: refinement settings; a rerun in the same ``out_dir`` must use the same ones.
        workers: worker processes (1 = in this process).
        threads: torch threads per worker.
        overwrite: discard an earlier run with other settings instead of refusing.
        run_info: extra JSON-able facts stored in ``batch.json`` (command line arguments).
        flush_seconds: rewrite results.csv / instances.csv at most this often while running (and at the end).
        evaluate: with ground truth, evaluate the initial and refined poses (ADD(-S): one estimate per GT; the BOP19 AR).
        title: heading of the summary and tables (default ``<dataset>/<split>``).
        notes: what the summary should say about the plan (default: the ``notes`` of a :class:`BatchPlan`).

    Raises:
        InputError: (``out_dir``) the folder holds a run with other settings and ``overwrite`` is off.
    """
    notes = list(getattr(items, "notes", ()) if notes is None else notes)
    out = check_output_dir(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    records = _resume(out, items, settings, overwrite, run_info)
    skipped = len(records)
    todo = [it for it in items if it.key not in records]
    title = title or f"{Path(settings.dataset.root).resolve().name}/{settings.dataset.split}"
    start = time.perf_counter()
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=len(items), initial=skipped, desc=title, unit="inst", dynamic_ncols=True)
    sink = _RecordSink(out, records, bar, flush_seconds)
    try:
        run_tasks([(settings, it) for it in todo], refine_item, sink, workers=workers, threads=threads)
    finally:
        if bar is not None:
            bar.close()
    wall = time.perf_counter() - start
    recs = [records[k] for k in sorted(records)]
    paths, tables = write_outputs(out, ds, items, recs, wall, title, evaluate, notes)
    statuses = count_statuses(recs)
    return BatchSummary(
        out_dir=out, planned=len(items), skipped=skipped, refined=len(recs) - skipped, failed=statuses.get("failed", 0),
        crashed=len(sink.crashed), statuses=statuses, wall_seconds=wall, paths=paths, tables=tables,
        failures=[(r.key, r.message) for r in recs if r.failed] + sink.crashed, usage=count_usage(recs), notes=notes,
    )


# ---------------------------------------------------------------------------------------------------------------
# Shards
# ---------------------------------------------------------------------------------------------------------------
def merge_results(inputs: Sequence[str | Path], out_csv: str | Path) -> tuple[int, int]:
    """Concatenate shard outputs (batch output folders or results CSVs) into one BOP results CSV.

    Also writes ``<stem>_instances.csv`` from the folders' instance records. Returns ``(rows, images)``.

    Raises:
        InputError: a missing input, an unusable pose, an output that cannot be written, or an image present in
            two inputs (overlapping shards), whether its instances succeeded or failed.
    """
    out_csv = check_output_file(out_csv, "out_csv")
    rows: list[PoseEstimate] = []
    records: list[InstanceRecord] = []
    owner: dict[tuple[int, int], Path] = {}
    for inp in inputs:
        p = Path(inp)
        csv_path = p / "results.csv" if p.is_dir() else p
        ests = read_results_csv(csv_path, check_poses=True)
        recs = read_records(p / "instances") if p.is_dir() else []
        # an image counts whatever its instances' status: one whose instances all failed has no results row
        for key in sorted({(e.scene_id, e.im_id) for e in ests} | {(r.scene_id, r.im_id) for r in recs}):
            if key in owner:
                raise InputError(csv_path, f"scene {key[0]} image {key[1]} is also in {owner[key]} (overlapping shards?)")
            owner[key] = csv_path
        rows += ests
        records += recs
    if not inputs:
        raise InputError("inputs", "no inputs given")
    rows.sort(key=lambda e: (e.scene_id, e.im_id, e.obj_id))
    write_results_csv(out_csv, rows)
    if records:
        write_instance_log(out_csv.with_name(out_csv.stem + "_instances.csv"), records)
    return len(rows), len(owner)
