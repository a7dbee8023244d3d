"""BOP datasets and BOP results files.

A BOP root holds ``models/`` (``obj_{id:06d}.ply`` in mm and ``models_info.json``) and split folders
(``test/``, ``train_pbr/``...) of scenes ``{scene_id:06d}/`` with ``scene_camera.json``, ``scene_gt.json``,
``scene_gt_info.json``, ``rgb/``, ``depth/``, ``mask/`` and ``mask_visib/`` (see bop_toolkit's
``docs/bop_datasets_format.md``). Everything read here is converted to metres at this edge; everything written is
converted back to millimetres.

Results CSV (bop_toolkit's ``save_bop_results``/``load_bop_results``): header ``scene_id,im_id,obj_id,score,R,t,time``,
``R`` 9 row-major floats and ``t`` 3 floats in mm, each space-separated inside its field, ``time`` in seconds, the same
for every estimate of one image (-1 if not measured).
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterable, Iterator, Sequence

import numpy as np

from ..errors import InputError, require_file
from .files import atomic_write_text
from .frame import Frame, load_depth, load_mask, load_rgb
from .mesh import Mesh, load_mesh
from ..geometry.pose import Pose

__all__ = [
    "Pose",
    "ObjectInfo",
    "GtInstance",
    "BopDataset",
    "PoseEstimate",
    "read_results_csv",
    "write_results_csv",
    "SYMMETRIC_OBJ_IDS",
]

# bop_toolkit's dataset_params: objects evaluated with ADD-S in the classic ADD(-S) protocol, whatever models_info says.
SYMMETRIC_OBJ_IDS: dict[str, tuple[int, ...]] = {
    "lm": (3, 7, 10, 11),
    "lmo": (10, 11),
    "ycbv": (1, 13, 14, 16, 18, 19, 20, 21),
}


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


@dataclass(frozen=True)
class GtInstance:
    """A ground-truth object instance in one image (``gt_idx`` = position in that image's scene_gt list)."""

    scene_id: int
    im_id: int
    gt_idx: int
    obj_id: int
    pose: Pose
    mask_path: Path | None = None
    mask_visib_path: Path | None = None
    visib_fract: float | None = None
    bbox_visib: tuple[int, int, int, int] | None = None
    bbox_obj: tuple[int, int, int, int] | None = None


@dataclass(frozen=True)
class FrameRef:
    scene_id: int
    im_id: int


def _read_json(path: Path, what: str):
    path = require_file(path, what)
    try:
        return json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise InputError(path, f"malformed {what}: {exc}") from exc


def _parse_gt_entry(entry, path: Path, im_key: str, idx: int) -> tuple[int, Pose]:
    try:
        obj_id = int(entry["obj_id"])
        R = np.asarray(entry["cam_R_m2c"], dtype=np.float64)
        t = np.asarray(entry["cam_t_m2c"], dtype=np.float64)
    except (KeyError, TypeError, ValueError) as exc:
        raise InputError(path, f"image {im_key}, entry {idx}: missing or malformed field ({exc!r})") from exc
    if R.size != 9 or t.size != 3:
        raise InputError(path, f"image {im_key}, entry {idx}: cam_R_m2c needs 9 numbers and cam_t_m2c 3")
    return obj_id, Pose(R.reshape(3, 3), t.reshape(3) * 1e-3)


class BopDataset:
    """Read-only access to a BOP dataset root.

    Args:
        root: the dataset root (with ``models/`` and split folders).
        split: split folder name, e.g. ``"test"``, ``"train_pbr"``.
        models_dir: model folder inside ``root`` (``"models"``, ``"models_eval"``...).
        symmetric_obj_ids: objects to evaluate with ADD-S in addition to those with symmetries in models_info.
    """

    def __init__(
        self,
        root: str | Path,
        split: str = "test",
        models_dir: str = "models",
        symmetric_obj_ids: Iterable[int] = (),
    ):
        self.root = Path(root)
        if not self.root.is_dir():
            raise InputError(self.root, "dataset root not found (not a directory)")
        self.split = split
        self.split_dir = self.root / split
        if not self.split_dir.is_dir():
            have = sorted(p.name for p in self.root.iterdir() if p.is_dir() and p.name != models_dir)
            raise InputError(self.split_dir, f"split {split!r} not found; the root has {have}")
        self.models_dir = self.root / models_dir
        self.extra_symmetric = frozenset(int(i) for i in symmetric_obj_ids)
        self._scene_cache: dict[tuple[int, str], dict] = {}
        self._mesh_cache: dict[tuple[int, int | None], Mesh] = {}
        self._objects_cache: dict[int, ObjectInfo] | None = None

    # -- objects ---------------------------------------------------------------------------------------------
    @property
    def objects(self) -> dict[int, ObjectInfo]:
        """Objects listed in ``models_info.json``, keyed by obj_id."""
        if self._objects_cache is None:
            self._objects_cache = self._read_models_info()
        return self._objects_cache

    def _read_models_info(self) -> dict[int, ObjectInfo]:
        info_path = self.models_dir / "models_info.json"
        data = _read_json(info_path, "models_info.json")
        objects = {}
        for key, entry in data.items():
            try:
                obj_id = int(key)
                diameter = float(entry["diameter"]) * 1e-3
            except (KeyError, TypeError, ValueError) as exc:
                raise InputError(info_path, f"object {key}: missing or malformed diameter ({exc!r})") from exc
            discrete = []
            for s in entry.get("symmetries_discrete", []):
                T = np.asarray(s, dtype=np.float64).reshape(4, 4).copy()
                T[:3, 3] *= 1e-3
                discrete.append(T)
            continuous = tuple(
                {"axis": np.asarray(s["axis"], float), "offset": np.asarray(s.get("offset", [0, 0, 0]), float) * 1e-3}
                for s in entry.get("symmetries_continuous", [])
            )
            objects[obj_id] = ObjectInfo(
                obj_id, self.models_dir / f"obj_{obj_id:06d}.ply", diameter, tuple(discrete), continuous
            )
        return objects

    def object_info(self, obj_id: int) -> ObjectInfo:
        objs = self.objects
        if obj_id not in objs:
            raise InputError(self.models_dir / "models_info.json", f"has no object {obj_id}")
        return objs[obj_id]

    def is_symmetric(self, obj_id: int) -> bool:
        """True when the object is evaluated with ADD-S: symmetries in models_info or listed explicitly."""
        return obj_id in self.extra_symmetric or self.object_info(obj_id).has_symmetry

    def mesh(self, obj_id: int, decimate: int | None = None) -> Mesh:
        """The object's model in metres (cached)."""
        key = (obj_id, decimate)
        if key not in self._mesh_cache:
            self._mesh_cache[key] = load_mesh(self.object_info(obj_id).model_path, units="mm", decimate=decimate)
        return self._mesh_cache[key]

    # -- scenes and frames -----------------------------------------------------------------------------------
    def scene_ids(self) -> list[int]:
        return sorted(int(p.name) for p in self.split_dir.iterdir() if p.is_dir() and p.name.isdigit())

    def scene_dir(self, scene_id: int) -> Path:
        d = self.split_dir / f"{scene_id:06d}"
        if not d.is_dir():
            raise InputError(d, "scene folder not found")
        return d

    def _scene_json(self, scene_id: int, name: str, required: bool = True) -> dict:
        key = (scene_id, name)
        if key not in self._scene_cache:
            path = self.scene_dir(scene_id) / name
            if not path.exists() and not required:
                self._scene_cache[key] = {}
            else:
                data = _read_json(path, name)
                if not isinstance(data, dict):
                    raise InputError(path, f"{name} must map image ids to entries")
                self._scene_cache[key] = data
        return self._scene_cache[key]

    def has_gt(self, scene_id: int) -> bool:
        return (self.scene_dir(scene_id) / "scene_gt.json").exists()

    def frames(self, scene_ids: Sequence[int] | None = None) -> Iterator[FrameRef]:
        """All (scene_id, im_id) of the split, from scene_camera.json, sorted."""
        for scene_id in scene_ids if scene_ids is not None else self.scene_ids():
            cams = self._scene_json(scene_id, "scene_camera.json")
            for im_key in sorted(cams, key=int):
                yield FrameRef(scene_id, int(im_key))

    def camera(self, scene_id: int, im_id: int) -> tuple[np.ndarray, float | None]:
        """``(K, depth_scale)`` of an image; depth_scale is None in RGB-only scenes."""
        path = self.scene_dir(scene_id) / "scene_camera.json"
        cams = self._scene_json(scene_id, "scene_camera.json")
        entry = cams.get(str(im_id))
        if entry is None:
            raise InputError(path, f"has no entry for image {im_id}")
        try:
            K = np.asarray(entry["cam_K"], dtype=np.float64).reshape(3, 3)
        except (KeyError, TypeError, ValueError) as exc:
            raise InputError(path, f"image {im_id}: missing or malformed cam_K ({exc!r})") from exc
        scale = entry.get("depth_scale")
        return K, None if scale is None else float(scale)

    def _image_path(self, scene_id: int, folder: str, im_id: int) -> Path | None:
        d = self.scene_dir(scene_id) / folder
        for ext in (".png", ".jpg", ".jpeg", ".tif"):
            p = d / f"{im_id:06d}{ext}"
            if p.exists():
                return p
        return None

    def rgb_path(self, scene_id: int, im_id: int) -> Path:
        p = self._image_path(scene_id, "rgb", im_id)
        if p is None:
            raise InputError(self.scene_dir(scene_id) / "rgb" / f"{im_id:06d}.png", "RGB image not found")
        return p

    def depth_path(self, scene_id: int, im_id: int) -> Path | None:
        return self._image_path(scene_id, "depth", im_id)

    def load_frame(self, scene_id: int, im_id: int, with_depth: bool = True) -> Frame:
        """The image as a :class:`Frame` (depth in metres when present and asked for)."""
        K, depth_scale = self.camera(scene_id, im_id)
        rgb_path = self.rgb_path(scene_id, im_id)
        rgb = load_rgb(rgb_path)
        depth = None
        if with_depth:
            dpath = self.depth_path(scene_id, im_id)
            if dpath is not None:
                if depth_scale is None:
                    raise InputError(self.scene_dir(scene_id) / "scene_camera.json", f"image {im_id} has depth but no depth_scale")
                depth = load_depth(dpath, depth_scale)
                if depth.shape != rgb.shape[:2]:
                    raise InputError(dpath, f"depth image is {depth.shape[1]}x{depth.shape[0]} but {rgb_path} is {rgb.shape[1]}x{rgb.shape[0]}")
        return Frame(rgb=rgb, K=K, depth=depth, source=str(rgb_path))

    def instances(self, scene_id: int, im_id: int) -> list[GtInstance]:
        """Ground-truth instances of an image (empty when the scene has no scene_gt.json)."""
        if not self.has_gt(scene_id):
            return []
        gt_path = self.scene_dir(scene_id) / "scene_gt.json"
        gts = self._scene_json(scene_id, "scene_gt.json")
        entries = gts.get(str(im_id), [])
        if not isinstance(entries, list):
            raise InputError(gt_path, f"image {im_id}: expected a list of instances")
        infos = self._scene_json(scene_id, "scene_gt_info.json", required=False).get(str(im_id), [])
        out = []
        sdir = self.scene_dir(scene_id)
        for idx, entry in enumerate(entries):
            obj_id, pose = _parse_gt_entry(entry, gt_path, str(im_id), idx)
            info = infos[idx] if idx < len(infos) else {}
            name = f"{im_id:06d}_{idx:06d}.png"
            mask, visib = sdir / "mask" / name, sdir / "mask_visib" / name
            out.append(
                GtInstance(
                    scene_id, im_id, idx, obj_id, pose,
                    mask_path=mask if mask.exists() else None,
                    mask_visib_path=visib if visib.exists() else None,
                    visib_fract=info.get("visib_fract"),
                    bbox_visib=tuple(info["bbox_visib"]) if "bbox_visib" in info else None,
                    bbox_obj=tuple(info["bbox_obj"]) if "bbox_obj" in info else None,
                )
            )
        return out

    def all_instances(
        self, scene_ids: Sequence[int] | None = None, obj_ids: Sequence[int] | None = None
    ) -> Iterator[GtInstance]:
        for ref in self.frames(scene_ids):
            for inst in self.instances(ref.scene_id, ref.im_id):
                if obj_ids is None or inst.obj_id in obj_ids:
                    yield inst

    def load_mask_visib(self, inst: GtInstance, shape: tuple[int, int] | None = None) -> np.ndarray:
        if inst.mask_visib_path is None:
            raise InputError(self.scene_dir(inst.scene_id) / "mask_visib", f"no visible mask for image {inst.im_id}, instance {inst.gt_idx}")
        return load_mask(inst.mask_visib_path, shape)


# ---------------------------------------------------------------------------------------------------------------
# BOP results CSV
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


def read_results_csv(path: str | Path, check_times: bool = True) -> list[PoseEstimate]:
    """Read a BOP results CSV (bop_toolkit's ``load_bop_results``); ``t`` converted to metres.

    Args:
        check_times: raise when the estimates of one image have different times, as bop_toolkit's evaluation does.
    """
    path = require_file(path, "results CSV")
    lines = path.read_text().splitlines()
    if not lines or lines[0].strip().replace(" ", "") != RESULTS_HEADER:
        raise InputError(path, f"first line must be the header {RESULTS_HEADER!r}")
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
        out.append(PoseEstimate(scene_id, im_id, obj_id, Pose(R.reshape(3, 3), t * 1e-3), score, time))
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
        raise InputError(source, f"{len(rows)} poses match; select one with --scene-id/--im-id/--obj-id")
    return max(rows, key=lambda e: e.score)


def parse_symmetric_spec(spec: str | None, dataset_root: str | Path | None = None) -> tuple[tuple[int, ...], str]:
    """Objects to evaluate with ADD-S, from a spec, and a phrase saying where they came from.

    ``spec`` is a comma-separated id list (``"13,21"``), a bop_toolkit dataset name (``"ycbv"``, ``"lm"``, ``"lmo"``),
    ``"none"``, or None/``"auto"``: the dataset name is then taken from the first ``-``/``_`` token of the root folder's
    name (``ycbv-real`` -> ``ycbv``), and nothing is added when it is not a known name. Objects with symmetries in
    models_info.json are always evaluated with ADD-S.
    """
    if spec is None or spec == "auto":
        if dataset_root is not None:
            token = Path(dataset_root).resolve().name.replace("_", "-").split("-")[0].lower()
            if token in SYMMETRIC_OBJ_IDS:
                return SYMMETRIC_OBJ_IDS[token], f"bop_toolkit's list for {token!r} (from the folder name)"
        return (), "models_info.json symmetries only"
    spec = spec.strip().lower()
    if spec == "none":
        return (), "models_info.json symmetries only"
    if spec in SYMMETRIC_OBJ_IDS:
        return SYMMETRIC_OBJ_IDS[spec], f"bop_toolkit's list for {spec!r}"
    try:
        ids = tuple(int(v) for v in spec.split(",") if v.strip())
    except ValueError as exc:
        raise InputError("--symmetric", f"expected ids like 13,21 or one of {sorted(SYMMETRIC_OBJ_IDS)}, got {spec!r}") from exc
    return ids, "the given list"
