"""The BOP Challenge's score of a results file: AR = mean(AR_VSD, AR_MSSD, AR_MSPD), per object and per dataset.

As bop_toolkit's ``scripts/eval_bop19_pose.py`` (with ``eval_calc_errors.py``, ``eval_calc_scores.py``,
``pose_matching.py`` and ``score.calc_localization_scores``), for the 6D localization task:

* **Targets**: ``test_targets_bop19.json`` in the dataset root when it exists and the split is a test split (its
  targets of images the split does not have are left out, and said so); else every object in every image of the
  split with ``inst_count`` = its instances with ``visib_fract`` >= 0.1 (the toolkit's ``get_im_targets``). The
  ground-truth instances that count are the ``inst_count`` most visible ones of each target object (``visib_fract``
  from ``scene_gt_info.json``; without it every instance counts as fully visible); the number of targets is their
  number.
* **Estimates**: per target, the ``inst_count`` estimates of the object in the image with the highest score (ties
  in file order); the others, and estimates of objects or images that are no target, are not evaluated.
* **Errors**: VSD, MSSD, MSPD of each estimate against each counted instance of its object
  (:mod:`poserefine.eval.bop19`). VSD needs the image's depth: targets in images without depth are left out of
  AR_VSD (said so), and where no target has depth AR is the mean of AR_MSSD and AR_MSPD.
* **Matching**, for every threshold (and every VSD tau) apart: in each image and object, the estimates in order of
  decreasing score each take the not yet matched instance with the lowest error strictly below the threshold.
* **Recall** at a threshold: matched instances / targets; AR of an error: the mean over its thresholds (VSD: over
  the 10 x 10 tau and threshold pairs). Per object over its targets; ``all`` pools every target (the toolkit's
  dataset score, ``bop19_average_recall``); ``mean`` is the mean over objects.

Poses are model-to-camera (``X_cam = R X + t``, metres), OpenCV camera (x right, y down, z forward).
"""

from __future__ import annotations

import math
from collections import defaultdict
from dataclasses import dataclass, field
from pathlib import Path
from typing import Collection, Iterable, Sequence

import numpy as np

from ..errors import InputError
from ..io.bop import BopDataset, GtInstance
from ..io.bop_files import MODELS_INFO, SCENE_CAMERA, TEST_TARGETS_BOP19, EvalTarget, PoseEstimate, read_test_targets
from ..io.frame import load_depth, load_rgb
from .bop19 import MSPD_THRESHOLDS, MSSD_THRESHOLDS, VSD_THRESHOLDS, ObjectModel, pose_errors, vsd_delta

__all__ = ["ERRORS", "VISIB_GT_MIN", "Bop19Evaluation", "dataset_targets", "check_estimate_objects",
           "evaluate_bop19", "match_count"]

ERRORS = ("vsd", "mssd", "mspd")
THRESHOLDS = {"vsd": VSD_THRESHOLDS, "mssd": MSSD_THRESHOLDS, "mspd": MSPD_THRESHOLDS}
VISIB_GT_MIN = 0.1  # the visible fraction above which an instance is a target when there is no targets file


def match_count(errors: np.ndarray, threshold: float) -> int:
    """Instances matched greedily (``pose_matching.match_poses``): ``errors (n_est, n_gt)`` with the estimates in
    order of decreasing score; each takes the free instance with the lowest error strictly below ``threshold``
    (the first of equal ones)."""
    n_est, n_gt = errors.shape
    if n_est == 0 or n_gt == 0:
        return 0
    if n_est == 1 or n_gt == 1:  # one match at most: any error below the threshold makes it
        return int(errors.min() < threshold)
    free = np.ones(n_gt, bool)
    for row in errors:
        candidates = np.where(free & (row < threshold), row, np.inf)
        j = int(np.argmin(candidates))
        if candidates[j] < np.inf:
            free[j] = False
    return int((~free).sum())


@dataclass
class _Group:
    """One target: the normalised errors ``(n_est, n_gt, columns)`` per error (VSD: a column per tau) of its
    evaluated estimates against its counted instances."""

    obj_id: int
    n_gt: int
    errors: dict[str, np.ndarray]
    has_depth: bool

    def matched(self, name: str) -> np.ndarray:
        """Matched instances ``(columns, thresholds)`` of one error."""
        e, ths = self.errors[name], THRESHOLDS[name]
        n_est, n_gt, cols = e.shape
        if n_est == 0 or n_gt == 0:
            return np.zeros((cols, len(ths)), np.int64)
        if n_est == 1 or n_gt == 1:
            return (e.min(axis=(0, 1))[:, None] < ths[None, :]).astype(np.int64)
        return np.array([[match_count(e[:, :, c], th) for th in ths] for c in range(cols)], np.int64)


@dataclass
class Bop19Evaluation:
    """Matched instances and targets per object and error; :meth:`summary` gives the AR table.

    Attributes:
        matched: ``{obj_id: {error: (columns, thresholds) counts}}``.
        targets: ``{obj_id: {error: targets}}`` (VSD: those in images with depth).
        notes: what the evaluation left out or assumed (targets source, RGB-only images, missing visibilities).
    """

    matched: dict[int, dict[str, np.ndarray]] = field(default_factory=dict)
    targets: dict[int, dict[str, int]] = field(default_factory=dict)
    notes: list[str] = field(default_factory=list)

    def add(self, group: _Group) -> None:
        m = self.matched.setdefault(group.obj_id, {})
        n = self.targets.setdefault(group.obj_id, {k: 0 for k in ERRORS})
        for name in ERRORS:
            if name == "vsd" and not group.has_depth:
                continue
            m[name] = m.get(name, 0) + group.matched(name)
            n[name] += group.n_gt

    def recalls(self, obj_ids: Iterable[int]) -> dict[str, float]:
        """``ar_vsd``, ``ar_mssd``, ``ar_mspd`` and ``ar`` (fractions) pooled over the targets of ``obj_ids``
        (NaN for an error without targets; AR the mean of the others)."""
        out = {}
        for name in ERRORS:
            n = sum(self.targets[o][name] for o in obj_ids)
            hits = [self.matched[o][name] for o in obj_ids if name in self.matched[o]]
            out[f"ar_{name}"] = float(np.mean(sum(hits) / n)) if n else math.nan
        parts = [out[f"ar_{k}"] for k in ERRORS if not math.isnan(out[f"ar_{k}"])]
        out["ar"] = float(np.mean(parts)) if parts else math.nan
        return out

    def summary(self) -> dict[str, dict[str, float]]:
        """Per object (``obj_<id>``), ``mean`` over objects and ``all`` (every target pooled): ``ar``, ``ar_vsd``,
        ``ar_mssd``, ``ar_mspd`` in percent and ``targets``."""
        out = {}
        for obj_id in sorted(self.targets):
            out[f"obj_{obj_id}"] = self._row([obj_id])
        if out:
            rows = list(out.values())
            out["mean"] = {k: _mean_of_finite([r[k] for r in rows]) for k in rows[0]}
            out["mean"]["targets"] = float(sum(r["targets"] for r in rows))
            out["all"] = self._row(list(self.targets))
        return out

    def _row(self, obj_ids: list[int]) -> dict[str, float]:
        r = self.recalls(obj_ids)
        row = {k: 100.0 * r[k] for k in ("ar", "ar_vsd", "ar_mssd", "ar_mspd")}
        row["targets"] = float(sum(self.targets[o]["mssd"] for o in obj_ids))
        return row


def _mean_of_finite(values: Sequence[float]) -> float:
    finite = [v for v in values if not math.isnan(v)]
    return float(np.mean(finite)) if finite else math.nan


def _targets_from_gt(dataset: BopDataset, scene_ids: Sequence[int] | None) -> list[EvalTarget]:
    """Every object of every image with ground truth, ``inst_count`` its instances with ``visib_fract`` >= 0.1."""
    out = []
    for ref in dataset.frames(scene_ids):
        counts: dict[int, int] = defaultdict(int)
        for inst in dataset.instances(ref.scene_id, ref.im_id):
            counts[inst.obj_id] += int(inst.visib_fract is None or inst.visib_fract >= VISIB_GT_MIN)
        out += [EvalTarget(ref.scene_id, ref.im_id, o, n) for o, n in counts.items() if n > 0]
    return out


def dataset_targets(dataset: BopDataset, scene_ids: Sequence[int] | None = None) -> tuple[list[EvalTarget], str]:
    """The targets of the split and where they came from: the root's ``test_targets_bop19.json`` (test splits),
    those of its images the split has; else the ground truth's instances with ``visib_fract`` >= 0.1."""
    path = dataset.root / TEST_TARGETS_BOP19
    if not (path.exists() and dataset.split.startswith("test")):
        return _targets_from_gt(dataset, scene_ids), f"instances with visib_fract >= {VISIB_GT_MIN} (no {path.name})"
    have = {(f.scene_id, f.im_id) for f in dataset.frames(scene_ids)}
    listed = [t for t in read_test_targets(path) if scene_ids is None or t.scene_id in scene_ids]
    kept = [t for t in listed if (t.scene_id, t.im_id) in have]
    left = f"; {len(listed) - len(kept)} of them name images the split does not have, left out" \
        if len(kept) < len(listed) else ""
    return kept, f"{path}{left}"


def check_estimate_objects(dataset: BopDataset, estimates: Iterable[PoseEstimate], source: str | Path) -> None:
    """:class:`InputError` naming ``source`` when an estimate names an object ``models_info.json`` does not list."""
    unknown = sorted({e.obj_id for e in estimates} - set(dataset.objects))
    if unknown:
        raise InputError(source, f"names object(s) {unknown}, which {dataset.models_dir / MODELS_INFO} does not list "
                                 f"(it has {sorted(dataset.objects)})")


def _counted(gts: list[GtInstance], obj_id: int, inst_count: int) -> list[GtInstance]:
    """The ``inst_count`` most visible instances of an object (visibility unknown: 1; ties in scene_gt order)."""
    ranked = sorted(gts, key=lambda g: -(1.0 if g.visib_fract is None else g.visib_fract))
    return [g for g in ranked if g.obj_id == obj_id][:inst_count]


class _ImageData:
    """An image's camera, width and depth (metres; None when it has none), read when first asked for."""

    def __init__(self, dataset: BopDataset, scene_id: int, im_id: int):
        self.K, scale = dataset.camera(scene_id, im_id)
        path = dataset.depth_path(scene_id, im_id)
        if path is not None and scale is None:
            raise InputError(dataset.scene_dir(scene_id) / SCENE_CAMERA, f"image {im_id} has depth but no depth_scale")
        self.depth = None if path is None else load_depth(path, scale, allow_empty=True)
        shape = self.depth.shape if self.depth is not None else load_rgb(dataset.rgb_path(scene_id, im_id)).shape
        self.width = int(shape[1])


def _group(target: EvalTarget, gts: list[GtInstance], ests: list[PoseEstimate], image: _ImageData | None,
           model: ObjectModel | None, delta: float, has_depth: bool) -> _Group:
    """The errors of a target's top-scored estimates against its counted instances."""
    counted = _counted(gts, target.obj_id, target.inst_count)
    top = sorted(ests, key=lambda e: -e.score)[:target.inst_count]
    shape = (len(top), len(counted))
    errors = {"vsd": np.zeros((*shape, len(VSD_THRESHOLDS))), "mssd": np.zeros((*shape, 1)),
              "mspd": np.zeros((*shape, 1))}
    for i, est in enumerate(top):
        for j, gt in enumerate(counted):
            e = pose_errors(model, est.pose.R, est.pose.t, gt.pose.R, gt.pose.t, image.K, image.width,
                            image.depth, delta).normalized()
            for name in ERRORS:
                errors[name][i, j] = e[name]
    return _Group(target.obj_id, len(counted), errors, has_depth)


def evaluate_bop19(
    dataset: BopDataset,
    estimates: Sequence[PoseEstimate],
    scene_ids: Sequence[int] | None = None,
    obj_ids: Sequence[int] | None = None,
    frames: Collection[tuple[int, int]] | None = None,
    source: str | Path | None = None,
    delta: float | None = None,
) -> Bop19Evaluation:
    """BOP19 average recalls of ``estimates`` (model-to-camera poses, metres; OpenCV camera) on the dataset split's
    targets (optionally filtered by scene, object and ``(scene_id, im_id)`` frame).

    Args:
        source: the results file the estimates came from; given, an estimate of an object the dataset does not
            have is an :class:`InputError` naming it (else such estimates are no target's and ignored).
        delta: VSD's visibility tolerance in metres (default 15 mm, 5 mm for a root named ``itodd...``).
    """
    if source is not None:
        check_estimate_objects(dataset, estimates, source)
    delta = vsd_delta(dataset.root) if delta is None else delta
    targets, origin = dataset_targets(dataset, scene_ids)
    targets = [t for t in targets if (obj_ids is None or t.obj_id in obj_ids)
               and (frames is None or (t.scene_id, t.im_id) in frames)]
    by_key: dict[tuple[int, int, int], list[PoseEstimate]] = defaultdict(list)
    for e in estimates:
        by_key[(e.scene_id, e.im_id, e.obj_id)].append(e)
    by_image: dict[tuple[int, int], list[EvalTarget]] = defaultdict(list)
    for t in targets:
        by_image[(t.scene_id, t.im_id)].append(t)
    result = Bop19Evaluation(notes=[f"targets: {origin}", f"VSD delta {1e3 * delta:g} mm"])
    models: dict[int, ObjectModel] = {}
    rgb_only, unknown_visibility = 0, False
    for (scene_id, im_id), image_targets in sorted(by_image.items()):
        gts = dataset.instances(scene_id, im_id)
        unknown_visibility |= any(g.visib_fract is None for g in gts)
        has_depth = dataset.depth_path(scene_id, im_id) is not None
        rgb_only += not has_depth
        image = _ImageData(dataset, scene_id, im_id) \
            if any(by_key.get((scene_id, im_id, t.obj_id)) for t in image_targets) else None
        for t in image_targets:
            ests = by_key.get((scene_id, im_id, t.obj_id), [])
            if ests and t.obj_id not in models:
                models[t.obj_id] = _object_model(dataset, t.obj_id)
            result.add(_group(t, gts, ests, image, models.get(t.obj_id), delta, has_depth))
    symmetric = sorted(o for o in result.targets if dataset.object_info(o).has_symmetry)
    result.notes.append(f"MSSD/MSPD symmetries from {MODELS_INFO}: objects {symmetric or 'none'}"
                        + (", the others asymmetric" if len(symmetric) < len(result.targets) else ""))
    _note_gaps(result, rgb_only, unknown_visibility)
    return result


def _object_model(dataset: BopDataset, obj_id: int) -> ObjectModel:
    info = dataset.object_info(obj_id)
    return ObjectModel.from_mesh(dataset.mesh(obj_id), info.diameter, info.symmetries_discrete,
                                 info.symmetries_continuous)


def _note_gaps(result: Bop19Evaluation, rgb_only: int, unknown_visibility: bool) -> None:
    if rgb_only:
        no_vsd = not any(n["vsd"] for n in result.targets.values())
        result.notes.append(f"{rgb_only} image(s) without depth: VSD is not defined there and leaves their targets "
                            "out" + ("; AR = mean(AR_MSSD, AR_MSPD)" if no_vsd else " of AR_VSD"))
    if unknown_visibility:
        result.notes.append("instances without visib_fract (no scene_gt_info.json) count as fully visible")

