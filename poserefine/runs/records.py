"""Instance records: what a batch run keeps of each refined (or failed) instance, one JSON file each.

A record is written to ``OUT/instances/<key>.json`` as soon as its instance is done and read back to resume a run,
to merge shards and to compute the study's statistics. Its JSON (version 2) holds the fields of
:class:`InstanceRecord` under their names, ``"version": 2``, and the poses in the form of
:mod:`poserefine.io.pose_file`; a field that is None is left out. Version 1 (records of runs before the version
field: no ``"version"``, ``R`` as 9 numbers and ``t_mm`` only) reads the same way, so those runs still resume.

Poses are model-to-camera in the OpenCV camera, metres inside, millimetres in the files.
"""

from __future__ import annotations

import csv
import dataclasses
import io
import json
from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

from ..errors import InputError
from ..geometry.pose import Pose
from ..io.bop_files import PoseEstimate
from ..io.files import atomic_write_text
from ..io.pose_file import pose_from_json, pose_to_json

__all__ = ["RECORD_VERSION", "InstanceId", "InstanceRecord", "read_records", "records_to_estimates", "count_statuses",
           "write_instance_log", "LOG_FIELDS", "count_usage"]

RECORD_VERSION = 2
_POSE_FIELDS = ("init", "refined")


@dataclass(frozen=True)
class InstanceId:
    """Which instance: one initial estimate of an object in an image.

    Attributes:
        key: ``<scene>_<image>_<object>_<estimate>`` (see :func:`poserefine.runs.batch.item_key`).
        est_idx: rank of the estimate among those of its object in the image (highest score first).
        score: the estimate's score.
    """

    key: str
    scene_id: int
    im_id: int
    obj_id: int
    est_idx: int
    score: float

    def instance_id(self) -> dict:
        """The :class:`InstanceId` fields by name (to build a record of this instance)."""
        return {f.name: getattr(self, f.name) for f in dataclasses.fields(InstanceId)}


@dataclass(frozen=True)
class InstanceRecord(InstanceId):
    """The outcome of one instance (one initial estimate) of a batch run.

    Attributes:
        status: the refiner's status (``completed``, ``diverged``, ...) or ``failed`` (not refined: ``message`` says
            why).
        init, refined: initial and refined pose (``refined`` None when failed).
        seconds: time spent on the instance (0 when failed).
        best_iter ... notes: the refinement's outcome (None when failed); ``mask_file`` says which mask was M^P.
        gt_idx, errors: with ground truth, the matched instance and ``{"init" | "refined": {"rot_err_deg",
            "trans_err_mm", "add_mm"}}``.
        iterations: per-iteration losses (and errors), when the run logs them.
        confidence: :class:`~poserefine.refine.confidence.Confidence` of the refined pose as a dict (None when
            failed or written before it existed).
        hypotheses: with several starts, each start's summary (``RefineResult.hypotheses``).
        version: the layout the record was read from (records are always written as :data:`RECORD_VERSION`).
    """

    status: str
    message: str
    init: Pose
    refined: Pose | None = None
    seconds: float = 0.0
    best_iter: int | None = None
    best_loss: float | None = None
    init_loss: float | None = None
    iterations_run: int | None = None
    mask_source: str | None = None
    mask_file: str | None = None
    active_terms: list[str] | None = None
    notes: list[str] | None = None
    gt_idx: int | None = None
    errors: dict[str, dict[str, float]] | None = None
    iterations: list[dict] | None = None
    confidence: dict | None = None
    hypotheses: list[dict] | None = None
    version: int = RECORD_VERSION

    @property
    def failed(self) -> bool:
        return self.status == "failed"

    def to_json(self) -> dict:
        """The JSON document of the current layout (version :data:`RECORD_VERSION`)."""
        doc: dict = {"version": RECORD_VERSION}
        for f in dataclasses.fields(self):
            value = getattr(self, f.name)
            if f.name == "version" or value is None:
                continue
            doc[f.name] = pose_to_json(value) if f.name in _POSE_FIELDS else value
        return doc

    @classmethod
    def from_json(cls, doc: dict, source: str | Path | None = None) -> "InstanceRecord":
        """A record from its JSON document (version 1 or 2; unknown keys are ignored).

        Raises:
            InputError: (naming ``source``) a newer version, or a document that is not a record.
        """
        if not isinstance(doc, dict):
            raise InputError(source, "an instance record must be a JSON object")
        version = doc.get("version", 1)
        if version not in (1, RECORD_VERSION):
            raise InputError(source, f"instance record of version {version}; this poserefine reads 1 to {RECORD_VERSION}")
        values = {f.name: doc[f.name] for f in dataclasses.fields(cls) if f.name in doc}
        try:
            for name in _POSE_FIELDS:
                if values.get(name) is not None:
                    values[name] = pose_from_json(values[name], source)
            values["version"] = version
            return cls(**values)
        except TypeError as exc:  # a required field is missing
            raise InputError(source, f"not an instance record ({exc})") from exc

    @classmethod
    def read(cls, path: str | Path) -> "InstanceRecord":
        """The record in the JSON file ``path``.

        Raises:
            InputError: an unreadable or malformed file.
        """
        try:
            doc = json.loads(Path(path).read_text())
        except (OSError, ValueError) as exc:
            raise InputError(path, f"unreadable instance record: {exc}") from exc
        return cls.from_json(doc, path)

    def write(self, path: str | Path) -> "InstanceRecord":
        """Write the record to ``path`` atomically; return it as read back from the file.

        The copy read back is what a resumed run will see (translations through millimetres, as the file holds
        them), so outputs made from it are the same whether the run finished at once or was resumed.
        """
        text = json.dumps(self.to_json())
        atomic_write_text(path, text + "\n")
        return InstanceRecord.from_json(json.loads(text), path)

    def log_row(self) -> dict:
        """The record's line of ``instances.csv`` (keys :data:`LOG_FIELDS`; None for what the record lacks)."""
        row = {k: getattr(self, k, None) for k in LOG_FIELDS}
        row["active_terms"] = None if self.active_terms is None else "+".join(self.active_terms)
        row["notes"] = "; ".join(self.notes) if self.notes else None
        if self.confidence:
            row.update(iou=self.confidence["iou"], flagged=self.confidence["flagged"],
                       flag_reason=self.confidence["reason"] or None)
        for stage, prefix in (("init", "init_"), ("refined", "")):
            for k, v in (self.errors or {}).get(stage, {}).items():
                row[prefix + k] = v
        return row


LOG_FIELDS = ("key", "scene_id", "im_id", "obj_id", "est_idx", "score", "status", "message", "seconds", "best_iter",
              "init_loss", "best_loss", "mask_source", "mask_file", "active_terms", "notes", "iou", "flagged",
              "flag_reason", "init_rot_err_deg", "rot_err_deg", "init_trans_err_mm", "trans_err_mm", "init_add_mm",
              "add_mm")
"""Columns of ``instances.csv``: ``mask_source`` / ``mask_file`` say which M^P was used, ``active_terms`` the loss
terms (``+``-joined) and ``notes`` why terms were off (no depth: RGB-only) and the warnings about the inputs;
``iou``, ``flagged`` and ``flag_reason`` the refined pose's confidence (:mod:`poserefine.refine.confidence`)."""


def read_records(records_dir: str | Path) -> list[InstanceRecord]:
    """Every record in ``records_dir`` (``*.json``), in file name order (none when the folder does not exist)."""
    return [InstanceRecord.read(p) for p in sorted(Path(records_dir).glob("*.json"))]


def count_usage(records: Sequence[InstanceRecord]) -> dict:
    """How the refined records ran: ``{"masks": {mask_source: n}, "terms": {"mask+ab+...": n}, "rgb_only": [keys
    refined without depth], "flagged": [keys whose confidence flags them as probably wrong]}`` (the notes of the
    RGB-only ones say why: no depth image)."""
    usage: dict = {"masks": {}, "terms": {}, "rgb_only": [], "flagged": []}
    for r in records:
        if r.failed:
            continue
        for kind, value in (("masks", r.mask_source or "?"), ("terms", "+".join(r.active_terms or ()) or "none")):
            usage[kind][value] = usage[kind].get(value, 0) + 1
        if any("RGB-only" in n for n in r.notes or ()):
            usage["rgb_only"].append(r.key)
        if r.confidence and r.confidence.get("flagged"):
            usage["flagged"].append(r.key)
    return usage


def count_statuses(records: Sequence[InstanceRecord]) -> dict[str, int]:
    """Status -> number of records, in the order the statuses first occur."""
    statuses: dict[str, int] = {}
    for r in records:
        statuses[r.status] = statuses.get(r.status, 0) + 1
    return statuses


def records_to_estimates(records: Sequence[InstanceRecord]) -> list[PoseEstimate]:
    """BOP rows of the refined poses, in key order; time = seconds spent on the image (the sum over its records,
    failed ones included), as BOP wants one time per image."""
    times: dict[tuple[int, int], float] = {}
    for r in records:
        times[(r.scene_id, r.im_id)] = times.get((r.scene_id, r.im_id), 0.0) + float(r.seconds)
    return [PoseEstimate(r.scene_id, r.im_id, r.obj_id, r.refined, float(r.score), times[(r.scene_id, r.im_id)])
            for r in sorted(records, key=lambda r: r.key) if r.refined is not None]


def write_instance_log(path: str | Path, records: Sequence[InstanceRecord]) -> Path:
    """``instances.csv``: one line per record (key order): status, reason, time, losses and, with ground truth, the
    errors before and after refinement."""
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=LOG_FIELDS, extrasaction="ignore")
    w.writeheader()
    for r in sorted(records, key=lambda r: r.key):
        w.writerow(r.log_row())
    return atomic_write_text(path, buf.getvalue())
