"""BOP file formats, read and written: the one place for their names, fields, units and image conventions.

A BOP root holds ``models/`` (``obj_{id:06d}.ply`` in mm and ``models_info.json``) and split folders
(``test/``, ``train_pbr/``...) of scenes ``{scene_id:06d}/`` with ``scene_camera.json``, ``scene_gt.json``,
``scene_gt_info.json``, ``rgb/``, ``depth/``, ``mask/`` and ``mask_visib/`` (see bop_toolkit's
``docs/bop_datasets_format.md``). A scene folder may also hold ``mask_pred_info.json`` with predicted visible masks.
Everything read here is converted to metres at this edge; everything written is converted back to millimetres.

Images: ``{im_id:06d}.png`` (rgb may be jpg/tif too); depth PNGs are uint16 with ``value x depth_scale`` = mm (0 =
no measurement); masks ``{im_id:06d}_{gt_idx:06d}.png`` are 8-bit, 255 (any non-zero) = object.

Results CSV (bop_toolkit's ``save_bop_results``/``load_bop_results``): header ``scene_id,im_id,obj_id,score,R,t,time``,
``R`` 9 row-major floats and ``t`` 3 floats in mm, each space-separated inside its field, ``time`` in seconds, the same
for every estimate of one image (-1 if not measured).

Poses are model-to-camera (``X_cam = R X + t``) in the OpenCV camera (x right, y down, z forward).
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterable, Mapping, Sequence

import numpy as np

from ..errors import InputError, require_file
from ..geometry.pose import Pose
from .files import atomic_write_image, atomic_write_text

__all__ = [
    "SCENE_GT", "SCENE_GT_INFO", "SCENE_CAMERA", "MODELS_INFO", "MASK_PRED_INFO", "IMAGE_EXTS", "RESULTS_HEADER",
    "scene_folder_name", "image_file_name", "mask_file_name", "model_file_name",
    "encode_depth", "decode_depth", "encode_mask",
    "read_json", "read_scene_file", "read_scene_entries", "write_scene_entries",
    "parse_gt_entry", "gt_entry", "parse_camera_entry", "camera_entry", "bbox_2d", "gt_info",
    "ObjectInfo", "parse_models_info", "models_info_entry", "write_models_info",
    "read_mask_pred_info", "write_mask_pred_info",
    "PoseEstimate", "write_results_csv", "read_results_csv", "select_estimate",
    "TEST_TARGETS_BOP19", "EvalTarget", "read_test_targets",
]

SCENE_GT = "scene_gt.json"
SCENE_GT_INFO = "scene_gt_info.json"
SCENE_CAMERA = "scene_camera.json"
MODELS_INFO = "models_info.json"
MASK_PRED_INFO = "mask_pred_info.json"
TEST_TARGETS_BOP19 = "test_targets_bop19.json"  # in the dataset root, beside models/
IMAGE_EXTS = (".png", ".jpg", ".jpeg", ".tif")


# ---------------------------------------------------------------------------------------------------------------
# file names and image conventions
# ---------------------------------------------------------------------------------------------------------------


def scene_folder_name(scene_id: int) -> str:
    return f"{scene_id:06d}"


def image_file_name(im_id: int, ext: str = ".png") -> str:
    """``rgb/`` and ``depth/`` file name of an image."""
    return f"{im_id:06d}{ext}"


def mask_file_name(im_id: int, gt_idx: int) -> str:
    """``mask/``, ``mask_visib/`` (and predicted-mask) file name of instance ``gt_idx`` of an image."""
    return f"{im_id:06d}_{gt_idx:06d}.png"


def model_file_name(obj_id: int) -> str:
    return f"obj_{obj_id:06d}.ply"


def encode_depth(depth: np.ndarray, depth_scale: float) -> np.ndarray:
    """``(H, W)`` metres to the uint16 PNG values (``value x depth_scale`` = mm), rounded and clipped."""
    return np.clip(np.round(depth * 1e3 / depth_scale), 0, 65535).astype(np.uint16)


def decode_depth(raw: np.ndarray, depth_scale: float) -> np.ndarray:
    """Depth PNG values ``(H, W)`` to float32 metres (0 stays 0 = no measurement)."""
    return raw.astype(np.float32) * np.float32(depth_scale * 1e-3)


def encode_mask(mask: np.ndarray) -> np.ndarray:
    """``(H, W)`` bool to the 8-bit mask PNG values (255 = object)."""
    return mask.astype(np.uint8) * 255


# ---------------------------------------------------------------------------------------------------------------
# scene files: scene_gt.json, scene_gt_info.json, scene_camera.json
# ---------------------------------------------------------------------------------------------------------------


def read_json(path: str | Path, what: str) -> Any:
    """The parsed JSON file; :class:`InputError` naming ``what`` when it is missing or malformed."""
    path = require_file(path, what)
    try:
        return json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise InputError(path, f"malformed {what}: {exc}") from exc


def read_scene_file(path: Path, name: str) -> dict:
    """A scene JSON (``{"<im_id>": entry}``) as read, keys left as strings."""
    data = read_json(path, name)
    if not isinstance(data, dict):
        raise InputError(path, f"{name} must map image ids to entries")
    return data


def read_scene_entries(path: Path) -> dict[int, Any]:
    """A scene JSON keyed by integer image id; empty when the file does not exist (yet)."""
    if not path.exists():
        return {}
    return {int(k): v for k, v in read_scene_file(path, path.name).items()}


def write_scene_entries(path: Path, entries: Mapping[int, Any]) -> Path:
    """Write a scene JSON (image ids sorted, one-space indent) atomically."""
    return atomic_write_text(path, json.dumps({str(k): entries[k] for k in sorted(entries, key=int)}, indent=1) + "\n")


def parse_gt_entry(entry, path: Path, im_key: str, idx: int) -> tuple[int, Pose]:
    """``(obj_id, pose)`` of one scene_gt entry (``cam_t_m2c`` mm -> metres)."""
    try:
        obj_id = int(entry["obj_id"])
        R = np.asarray(entry["cam_R_m2c"], dtype=np.float64)
        t = np.asarray(entry["cam_t_m2c"], dtype=np.float64)
    except (KeyError, TypeError, ValueError) as exc:
        raise InputError(path, f"image {im_key}, entry {idx}: missing or malformed field ({exc!r})") from exc
    if R.size != 9 or t.size != 3:
        raise InputError(path, f"image {im_key}, entry {idx}: cam_R_m2c needs 9 numbers and cam_t_m2c 3")
    return obj_id, Pose(R.reshape(3, 3), t.reshape(3) * 1e-3)


def gt_entry(obj_id: int, pose: Pose) -> dict:
    """One scene_gt entry of a model-to-camera pose (metres -> ``cam_t_m2c`` mm)."""
    return {"cam_R_m2c": [float(x) for x in pose.R.reshape(-1)], "cam_t_m2c": [float(x) * 1e3 for x in pose.t],
            "obj_id": int(obj_id)}


def parse_camera_entry(entry, path: Path, im_id: int) -> tuple[np.ndarray, float | None]:
    """``(K (3, 3) float64, depth_scale or None)`` of one scene_camera entry."""
    try:
        K = np.asarray(entry["cam_K"], dtype=np.float64).reshape(3, 3)
    except (KeyError, TypeError, ValueError) as exc:
        raise InputError(path, f"image {im_id}: missing or malformed cam_K ({exc!r})") from exc
    scale = entry.get("depth_scale")
    return K, None if scale is None else float(scale)


def camera_entry(K: np.ndarray, depth_scale: float) -> dict:
    """One scene_camera entry: ``cam_K`` (9 row-major numbers) and ``depth_scale`` (mm per depth unit)."""
    return {"cam_K": [float(x) for x in np.asarray(K).reshape(-1)], "depth_scale": depth_scale}


def bbox_2d(mask: np.ndarray) -> list[int]:
    """bop_toolkit's ``calc_2d_bbox``: ``[x, y, x_max - x_min, y_max - y_min]``, ``[-1] * 4`` when empty."""
    ys, xs = np.nonzero(mask)
    if len(xs) == 0:
        return [-1, -1, -1, -1]
    return [int(xs.min()), int(ys.min()), int(xs.max() - xs.min()), int(ys.max() - ys.min())]


def gt_info(mask: np.ndarray, mask_visib: np.ndarray, depth: np.ndarray) -> dict:
    """One scene_gt_info entry, as bop_toolkit's ``calc_gt_info`` (``depth`` the written, possibly noisy, depth)."""
    valid = depth > 0
    n_all, n_vis = int(mask.sum()), int(mask_visib.sum())
    return {
        "bbox_obj": bbox_2d(mask),
        "bbox_visib": bbox_2d(mask_visib),
        "px_count_all": n_all,
        "px_count_valid": int((mask & valid).sum()),
        "px_count_visib": n_vis,
        "px_count_visib_valid": int((mask_visib & valid).sum()),
        "visib_fract": n_vis / n_all if n_all > 0 else 0.0,
    }


# ---------------------------------------------------------------------------------------------------------------
# models_info.json
# ---------------------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class ObjectInfo:
    """One object of a dataset: model path, diameter in metres and BOP symmetries (translations in metres)."""

    obj_id: int
    model_path: Path
    diameter: float
    symmetries_discrete: tuple[np.ndarray, ...] = ()
    symmetries_continuous: tuple[dict, ...] = ()

    @property
    def has_symmetry(self) -> bool:
        return bool(self.symmetries_discrete or self.symmetries_continuous)


def parse_models_info(data: dict, info_path: Path, models_dir: Path) -> dict[int, ObjectInfo]:
    """The objects of a parsed ``models_info.json`` keyed by obj_id, models in ``models_dir`` (mm -> metres)."""
    objects = {}
    for key, entry in data.items():
        try:
            obj_id = int(key)
            diameter = float(entry["diameter"]) * 1e-3
        except (KeyError, TypeError, ValueError) as exc:
            raise InputError(info_path, f"object {key}: missing or malformed diameter ({exc!r})") from exc
        discrete, continuous = _parse_symmetries(entry, key, info_path)
        objects[obj_id] = ObjectInfo(obj_id, models_dir / model_file_name(obj_id), diameter, discrete, continuous)
    return objects


def _numbers(value, n: int) -> np.ndarray | None:
    """``value`` as ``n`` finite float64 numbers, or None when it is not that."""
    try:
        a = np.asarray(value, dtype=np.float64).reshape(-1)
    except (TypeError, ValueError):
        return None
    return a if a.size == n and np.isfinite(a).all() else None


def _parse_symmetries(entry: dict, key: str, info_path: Path) -> tuple[tuple[np.ndarray, ...], tuple[dict, ...]]:
    """An object's ``symmetries_discrete`` (4 x 4, translation mm -> metres) and ``symmetries_continuous`` (axis,
    offset mm -> metres); :class:`InputError` naming the file, the object and the entry when one is malformed."""
    discrete = []
    for i, s in enumerate(entry.get("symmetries_discrete", [])):
        T = _numbers(s, 16)
        if T is None:
            raise InputError(info_path, f"object {key}: symmetries_discrete[{i}] must be 16 numbers (a 4x4 matrix)")
        T = T.reshape(4, 4).copy()
        T[:3, 3] *= 1e-3
        discrete.append(T)
    continuous = []
    for i, s in enumerate(entry.get("symmetries_continuous", [])):
        axis = _numbers(s.get("axis") if isinstance(s, dict) else None, 3)
        offset = _numbers(s.get("offset", [0, 0, 0]) if isinstance(s, dict) else None, 3)
        if axis is None or offset is None or not np.linalg.norm(axis) > 0:
            raise InputError(info_path, f"object {key}: symmetries_continuous[{i}] needs a non-zero 3-number "
                                        "'axis' and a 3-number 'offset' (mm)")
        continuous.append({"axis": axis, "offset": offset * 1e-3})
    return tuple(discrete), tuple(continuous)


def models_info_entry(vertices: np.ndarray, diameter: float, source_entry: dict | None = None) -> dict:
    """The models_info entry of a model (``vertices`` ``(V, 3)`` and ``diameter`` in metres; the file holds mm).

    Symmetries and the diameter of ``source_entry`` (the model's entry in its own models_info) are kept: the official
    diameter may be computed on another mesh.
    """
    v = vertices.astype(np.float64) * 1e3
    lo, hi = v.min(0), v.max(0)
    entry = {"diameter": diameter * 1e3}
    for k, axis in enumerate("xyz"):
        entry[f"min_{axis}"] = float(lo[k])
        entry[f"size_{axis}"] = float(hi[k] - lo[k])
    for key in ("symmetries_discrete", "symmetries_continuous"):
        if source_entry and key in source_entry:
            entry[key] = source_entry[key]
    if source_entry and "diameter" in source_entry:
        entry["diameter"] = float(source_entry["diameter"])
    return entry


def write_models_info(models_dir: Path, info: Mapping[str, dict]) -> Path:
    """Write ``models_dir/models_info.json`` (``{"<obj_id>": entry}``) atomically."""
    return atomic_write_text(models_dir / MODELS_INFO, json.dumps(info, indent=2) + "\n")


# ---------------------------------------------------------------------------------------------------------------
# mask_pred_info.json: predicted visible masks of a scene
# ---------------------------------------------------------------------------------------------------------------


def read_mask_pred_info(scene_dir: Path) -> dict[int, list[dict]]:
    """``mask_pred_info.json`` of a scene folder: ``{im_id: [{"file", "obj_id", ...}]}`` with absolute file paths."""
    path = scene_dir / MASK_PRED_INFO
    if not path.exists():
        return {}
    try:
        doc = json.loads(path.read_text())
        out = {}
        for key, entries in doc.items():
            out[int(key)] = [{**e, "obj_id": int(e["obj_id"]), "file": scene_dir / e["file"]} for e in entries]
        return out
    except (json.JSONDecodeError, KeyError, TypeError, ValueError, AttributeError) as exc:
        raise InputError(path, f"malformed mask_pred_info.json: {exc!r}") from exc


def write_mask_pred_info(scene_dir: Path, masks: Mapping[int, Sequence[tuple[int, int, float, np.ndarray]]]) -> Path:
    """Write ``scene_dir/mask_pred/<im>_<idx>.png`` and ``scene_dir/mask_pred_info.json`` for ``masks`` =
    ``{im_id: [(obj_id, pred_idx, score, mask (H, W) bool), ...]}``; the info file lists paths relative to
    ``scene_dir``."""
    info: dict[str, list[dict]] = {}
    for im_id in sorted(masks):
        entries = []
        for obj_id, idx, score, mask in masks[im_id]:
            rel = f"mask_pred/{mask_file_name(im_id, idx)}"
            atomic_write_image(scene_dir / rel, encode_mask(mask))
            entries.append({"file": rel, "obj_id": obj_id, "pred_idx": idx, "score": score})
        info[str(im_id)] = entries
    return atomic_write_text(scene_dir / MASK_PRED_INFO, json.dumps(info, indent=1) + "\n")


# ---------------------------------------------------------------------------------------------------------------
# results CSV
# ---------------------------------------------------------------------------------------------------------------

RESULTS_HEADER = "scene_id,im_id,obj_id,score,R,t,time"


@dataclass
class PoseEstimate:
    """One row of a BOP results file; ``pose.t`` in metres (mm in the file), ``time`` in seconds (-1 = unknown)."""

    scene_id: int
    im_id: int
    obj_id: int
    pose: Pose
    score: float = 1.0
    time: float = -1.0
    extra: dict = field(default_factory=dict)


def _fmt(x: float) -> str:
    return repr(float(x))


def write_results_csv(path: str | Path, estimates: Iterable[PoseEstimate]) -> None:
    """Write a BOP results CSV atomically (temp file + rename), as bop_toolkit's ``save_bop_results`` does.

    Raises:
        ValueError: when estimates of one image carry different times (BOP requires one time per image).
    """
    path = Path(path)
    estimates = list(estimates)
    times: dict[tuple[int, int], float] = {}
    lines = [RESULTS_HEADER]
    for e in estimates:
        key = (e.scene_id, e.im_id)
        if key in times and abs(times[key] - e.time) > 1e-9:
            raise ValueError(f"scene {e.scene_id} image {e.im_id}: estimates have different times ({times[key]} vs {e.time})")
        times[key] = e.time
        R = " ".join(_fmt(v) for v in e.pose.R.reshape(-1))
        t = " ".join(_fmt(v * 1e3) for v in e.pose.t.reshape(-1))
        lines.append(f"{e.scene_id},{e.im_id},{e.obj_id},{_fmt(e.score)},{R},{t},{_fmt(e.time)}")
    atomic_write_text(path, "\n".join(lines) + "\n")


def read_results_csv(path: str | Path, check_times: bool = True, check_poses: bool = False) -> list[PoseEstimate]:
    """Read a BOP results CSV (bop_toolkit's ``load_bop_results``); ``t`` converted to metres. A UTF-8 byte order
    mark (spreadsheet exports) is skipped.

    Args:
        check_times: raise when the estimates of one image have different times, as bop_toolkit's evaluation does.
        check_poses: raise for a pose with NaN or infinite values or an R that is not a rotation
            (:meth:`Pose.check`; an estimate behind the camera is allowed).
    """
    path = require_file(path, "results CSV")
    try:
        lines = path.read_text(encoding="utf-8-sig").splitlines()
    except UnicodeDecodeError:
        raise InputError(path, "not a text file (not UTF-8); expected a BOP results CSV") from None
    if not lines or lines[0].strip().replace(" ", "") != RESULTS_HEADER:
        got = repr(lines[0][:60]) if lines else "an empty file"
        raise InputError(path, f"first line must be the header {RESULTS_HEADER!r}, got {got}")
    out: list[PoseEstimate] = []
    times: dict[tuple[int, int], float] = {}
    for lineno, line in enumerate(lines[1:], start=2):
        if not line.strip():
            continue
        fields = line.split(",")
        if len(fields) != 7:
            raise InputError(path, f"line {lineno}: expected 7 comma-separated fields, got {len(fields)}")
        try:
            scene_id, im_id, obj_id = int(fields[0]), int(fields[1]), int(fields[2])
            score = float(fields[3])
            R = np.array([float(v) for v in fields[4].split()], dtype=np.float64)
            t = np.array([float(v) for v in fields[5].split()], dtype=np.float64)
            time = float(fields[6])
        except ValueError as exc:
            raise InputError(path, f"line {lineno}: {exc}") from exc
        if R.size != 9 or t.size != 3:
            raise InputError(path, f"line {lineno}: R needs 9 numbers and t 3, got {R.size} and {t.size}")
        key = (scene_id, im_id)
        if check_times and key in times and abs(times[key] - time) > 1e-9:
            raise InputError(path, f"line {lineno}: time {time} differs from {times[key]} for the same image (scene {scene_id}, image {im_id})")
        times[key] = time
        pose = Pose(R.reshape(3, 3), t * 1e-3)
        if check_poses:
            try:
                pose.check(path, in_front=False)
            except InputError as exc:
                raise InputError(path, f"line {lineno}: {exc.problem}") from None
        out.append(PoseEstimate(scene_id, im_id, obj_id, pose, score, time))
    return out


def select_estimate(
    estimates: Sequence[PoseEstimate],
    obj_id: int | None = None,
    im_id: int | None = None,
    scene_id: int | None = None,
    source: str | Path | None = None,
) -> PoseEstimate:
    """The one estimate matching the given ids (a single-row file needs none); the highest score wins ties."""
    rows = [
        e for e in estimates
        if (obj_id is None or e.obj_id == obj_id) and (im_id is None or e.im_id == im_id) and (scene_id is None or e.scene_id == scene_id)
    ]
    if not rows:
        raise InputError(source, f"no pose for scene {scene_id}, image {im_id}, object {obj_id}")
    keys = {(e.scene_id, e.im_id, e.obj_id) for e in rows}
    if len(keys) > 1:
        raise InputError(source, f"{len(rows)} poses match; give the scene, image and object ids to select one")
    return max(rows, key=lambda e: e.score)


# ---------------------------------------------------------------------------------------------------------------
# test_targets_bop19.json: what the BOP Challenge evaluates
# ---------------------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class EvalTarget:
    """One estimation target: ``inst_count`` instances of object ``obj_id`` to find in an image."""

    scene_id: int
    im_id: int
    obj_id: int
    inst_count: int


def read_test_targets(path: str | Path) -> list[EvalTarget]:
    """``test_targets_bop19.json``: a list of ``{"scene_id", "im_id", "obj_id", "inst_count"}``, as bop_toolkit
    writes it; :class:`InputError` naming the file and the entry when one is malformed."""
    data = read_json(path, TEST_TARGETS_BOP19)
    if not isinstance(data, list):
        raise InputError(path, "must be a list of targets {scene_id, im_id, obj_id, inst_count}")
    out = []
    for i, entry in enumerate(data):
        try:
            target = EvalTarget(*(int(entry[k]) for k in ("scene_id", "im_id", "obj_id", "inst_count")))
        except (KeyError, TypeError, ValueError) as exc:
            raise InputError(path, f"target {i}: missing or malformed field ({exc!r})") from exc
        if target.inst_count < 0:
            raise InputError(path, f"target {i}: inst_count must not be negative, got {target.inst_count}")
        out.append(target)
    return out
