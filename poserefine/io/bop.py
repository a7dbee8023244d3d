"""Read-only access to a BOP dataset root (:class:`BopDataset`) and the objects evaluated with ADD-S.

The file formats (scene JSONs, models_info, image conventions, results CSV) are read and written by
:mod:`poserefine.io.bop_files`; poses come out model-to-camera in metres (OpenCV camera: x right, y down, z forward).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Iterable, Iterator, Sequence

import numpy as np

from ..errors import InputError
from ..geometry.pose import Pose
from .bop_files import (
    IMAGE_EXTS, MODELS_INFO, SCENE_CAMERA, SCENE_GT, SCENE_GT_INFO, ObjectInfo, image_file_name, mask_file_name,
    parse_camera_entry, parse_gt_entry, parse_models_info, read_json, read_scene_file, scene_folder_name,
)
from .frame import Frame, load_depth, load_mask, load_rgb
from .mesh import Mesh, load_mesh

__all__ = ["GtInstance", "FrameRef", "BopDataset", "SYMMETRIC_OBJ_IDS", "parse_symmetric_spec"]

# bop_toolkit's dataset_params: objects evaluated with ADD-S in the classic ADD(-S) protocol, whatever models_info says.
SYMMETRIC_OBJ_IDS: dict[str, tuple[int, ...]] = {
    "lm": (3, 7, 10, 11),
    "lmo": (10, 11),
    "ycbv": (1, 13, 14, 16, 18, 19, 20, 21),
}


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
    """One image of a dataset."""

    scene_id: int
    im_id: int


class BopDataset:
    """Read-only access to a BOP dataset root.

    Args:
        root: the dataset root (with ``models/`` and split folders).
        split: split folder name, e.g. ``"test"``, ``"train_pbr"``; ``"."`` for a root that is itself the split.
        models_dir: model folder inside ``root`` (``"models"``, ``"models_eval"``...).
        symmetric_obj_ids: objects to evaluate with ADD-S in addition to those with symmetries in models_info.
        model_units: units of the model files (``"mm"`` in BOP; ``"m"`` or ``"auto"``, see :func:`load_mesh`).
    """

    def __init__(
        self,
        root: str | Path,
        split: str = "test",
        models_dir: str = "models",
        symmetric_obj_ids: Iterable[int] = (),
        model_units: str = "mm",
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
        self.model_units = model_units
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
        info_path = self.models_dir / MODELS_INFO
        return parse_models_info(read_json(info_path, MODELS_INFO), info_path, self.models_dir)

    def object_info(self, obj_id: int) -> ObjectInfo:
        objs = self.objects
        if obj_id not in objs:
            raise InputError(self.models_dir / MODELS_INFO, f"has no object {obj_id}")
        return objs[obj_id]

    def is_symmetric(self, obj_id: int) -> bool:
        """True when the object is evaluated with ADD-S: symmetries in models_info or listed explicitly."""
        return obj_id in self.extra_symmetric or self.object_info(obj_id).has_symmetry

    def mesh(self, obj_id: int, decimate: int | None = None) -> Mesh:
        """The object's model in metres (cached)."""
        return self._cached_mesh(obj_id, self.object_info(obj_id).model_path, decimate)

    def _cached_mesh(self, obj_id: int, path: Path, decimate: int | None) -> Mesh:
        key = (obj_id, decimate)
        if key not in self._mesh_cache:
            self._mesh_cache[key] = load_mesh(path, units=self.model_units, decimate=decimate)
        return self._mesh_cache[key]

    # -- scenes and frames -----------------------------------------------------------------------------------
    def scene_ids(self) -> list[int]:
        return sorted(int(p.name) for p in self.split_dir.iterdir() if p.is_dir() and p.name.isdigit())

    def scene_dir(self, scene_id: int) -> Path:
        d = self.split_dir / scene_folder_name(scene_id)
        if not d.is_dir():
            raise InputError(d, "scene folder not found")
        return d

    def _scene_json(self, scene_id: int, name: str, required: bool = True) -> dict:
        key = (scene_id, name)
        if key not in self._scene_cache:
            path = self.scene_dir(scene_id) / name
            self._scene_cache[key] = {} if not path.exists() and not required else read_scene_file(path, name)
        return self._scene_cache[key]

    def has_gt(self, scene_id: int) -> bool:
        return (self.scene_dir(scene_id) / SCENE_GT).exists()

    def frames(self, scene_ids: Sequence[int] | None = None) -> Iterator[FrameRef]:
        """All (scene_id, im_id) of the split, from scene_camera.json, sorted."""
        for scene_id in scene_ids if scene_ids is not None else self.scene_ids():
            cams = self._scene_json(scene_id, SCENE_CAMERA)
            for im_key in sorted(cams, key=int):
                yield FrameRef(scene_id, int(im_key))

    def camera(self, scene_id: int, im_id: int) -> tuple[np.ndarray, float | None]:
        """``(K, depth_scale)`` of an image; depth_scale is None in RGB-only scenes."""
        path = self.scene_dir(scene_id) / SCENE_CAMERA
        entry = self._scene_json(scene_id, SCENE_CAMERA).get(str(im_id))
        if entry is None:
            raise InputError(path, f"has no entry for image {im_id}")
        return parse_camera_entry(entry, path, im_id)

    def _image_path(self, scene_id: int, folder: str, im_id: int) -> Path | None:
        d = self.scene_dir(scene_id) / folder
        for ext in IMAGE_EXTS:
            p = d / image_file_name(im_id, ext)
            if p.exists():
                return p
        return None

    def rgb_path(self, scene_id: int, im_id: int) -> Path:
        p = self._image_path(scene_id, "rgb", im_id)
        if p is None:
            raise InputError(self.scene_dir(scene_id) / "rgb" / image_file_name(im_id), "RGB image not found")
        return p

    def depth_path(self, scene_id: int, im_id: int) -> Path | None:
        return self._image_path(scene_id, "depth", im_id)

    def load_frame(self, scene_id: int, im_id: int, with_depth: bool = True, allow_empty_depth: bool = False) -> Frame:
        """The image as a :class:`Frame` (depth in metres when present and asked for).

        Args:
            allow_empty_depth: accept a depth image without a single measurement (training renders may have none).
        """
        K, depth_scale = self.camera(scene_id, im_id)
        rgb_path = self.rgb_path(scene_id, im_id)
        rgb = load_rgb(rgb_path)
        depth, notes = None, []
        dpath = self.depth_path(scene_id, im_id) if with_depth else None
        if dpath is not None:
            if depth_scale is None:
                raise InputError(self.scene_dir(scene_id) / SCENE_CAMERA, f"image {im_id} has depth but no depth_scale")
            depth = load_depth(dpath, depth_scale, allow_empty=allow_empty_depth, notes=notes)
            if depth.shape != rgb.shape[:2]:
                raise InputError(dpath, f"depth image is {depth.shape[1]}x{depth.shape[0]} but {rgb_path} is {rgb.shape[1]}x{rgb.shape[0]}")
        elif with_depth:
            notes.append(f"no depth image for {rgb_path.name} (looked in {rgb_path.parent.parent / 'depth'}): RGB-only")
        return Frame(rgb=rgb, K=K, depth=depth, source=str(rgb_path), notes=notes)

    def instances(self, scene_id: int, im_id: int) -> list[GtInstance]:
        """Ground-truth instances of an image (empty when the scene has no scene_gt.json)."""
        if not self.has_gt(scene_id):
            return []
        sdir = self.scene_dir(scene_id)
        gt_path = sdir / SCENE_GT
        entries = self._scene_json(scene_id, SCENE_GT).get(str(im_id), [])
        if not isinstance(entries, list):
            raise InputError(gt_path, f"image {im_id}: expected a list of instances")
        infos = self._scene_json(scene_id, SCENE_GT_INFO, required=False).get(str(im_id), [])
        out = []
        for idx, entry in enumerate(entries):
            obj_id, pose = parse_gt_entry(entry, gt_path, str(im_id), idx)
            info = infos[idx] if idx < len(infos) else {}
            name = mask_file_name(im_id, idx)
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
        raise InputError("symmetric", f"expected ids like 13,21 or one of {sorted(SYMMETRIC_OBJ_IDS)}, got {spec!r}") from exc
    return ids, "the given list"
