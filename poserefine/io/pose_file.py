"""Pose files: the one JSON form of a pose (written and read back alike) and the pose files a user may give.

The JSON form is ``{"R": 3x3 rows, "t_m": [3], "t_mm": [3]}`` (model-to-camera, OpenCV camera: x right, y down,
z forward). Reading also takes ``R`` as 9 row-major numbers and ``t_m`` alone or ``t_mm`` alone. When both
translations are there, ``t_mm`` is read: files hold BOP units, and a pose read back then gives the very millimetres
it was written with (so a BOP CSV made from it is the same to the byte, however often it is read and written).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from ..errors import InputError, require_file
from ..geometry.pose import Pose
from .bop_files import read_results_csv, select_estimate

__all__ = ["pose_to_json", "pose_from_json", "read_pose_file"]

POSE_JSON_HINT = "expected JSON with R (3x3 or 9 numbers) and t_mm (or t_m)"


def pose_to_json(pose: Pose) -> dict:
    """``{"R": 3x3 rows, "t_m": [3], "t_mm": [3]}`` of a model-to-camera pose (t in metres inside)."""
    return {"R": pose.R.tolist(), "t_m": pose.t.tolist(), "t_mm": (pose.t * 1e3).tolist()}


def pose_from_json(doc: dict, source: str | Path | None = None) -> Pose:
    """The pose of a JSON pose (see the module docstring for the accepted forms); ``t`` in metres.

    Raises:
        InputError: (naming ``source``) no ``R``, no translation, or the wrong number of values.
    """
    try:
        R = np.asarray(doc["R"], float).reshape(3, 3)
        t = np.asarray(doc["t_mm"], float) * 1e-3 if "t_mm" in doc else np.asarray(doc["t_m"], float)
        return Pose(R, t)
    except (ValueError, KeyError, TypeError) as exc:
        raise InputError(source, f"{POSE_JSON_HINT}: {exc!r}") from exc


def read_pose_file(path: str | Path, obj_id: int | None = None, im_id: int | None = None,
                   scene_id: int | None = None) -> tuple[Pose, tuple[int, int, int]]:
    """A checked pose and its ``(scene_id, im_id, obj_id)`` from a pose file.

    ``path`` is a JSON pose (or a document holding one under ``"pose"``, such as ``refined.json``; the ids are then
    the given ones, 0 when not given) or a BOP results CSV, where the ids select the row.

    Raises:
        InputError: a missing or malformed file, no (or no single) matching row, or an unusable pose.
    """
    path = require_file(path, "pose file")
    if path.suffix.lower() == ".json":
        try:
            doc = json.loads(path.read_text())
        except ValueError as exc:
            raise InputError(path, f"{POSE_JSON_HINT}: {exc!r}") from exc
        if isinstance(doc, dict):
            doc = doc.get("pose", doc)
        if not isinstance(doc, dict):
            raise InputError(path, f"{POSE_JSON_HINT}: not a JSON object")
        return pose_from_json(doc, path).check(path), (scene_id or 0, im_id or 0, obj_id or 0)
    est = select_estimate(read_results_csv(path, check_times=False), obj_id, im_id, scene_id, source=path)
    return est.pose.check(path), (est.scene_id, est.im_id, est.obj_id)
