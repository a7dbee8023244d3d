"""A plain folder of RGB-D frames, read through the same interface as :class:`~poserefine.io.bop.BopDataset`.

Layout (everything but ``rgb/`` and a camera is optional)::

    FOLDER/
      rgb/<name>.png|jpg       image id = the integer in the file name (000012.png -> 12); all names need one
      depth/<name>.png         uint16 depth, same names; value x depth_scale = millimetres
      camera.json              {"cam_K": [9 numbers], "depth_scale": 1.0} for all frames, or BOP scene_camera.json
                               form {"<im_id>": {"cam_K": ..., "depth_scale": ...}}; or give K to the constructor
      models/obj_<id:06d>.ply  meshes in millimetres (BOP), with an optional models_info.json (diameters,
                               symmetries); or give model paths to the constructor
      init.csv                 initial poses as a BOP results CSV (scene_id 0)
      mask_pred_info.json      predicted visible masks, as in a BOP scene folder (files relative to FOLDER)

The folder is one scene with ``scene_id`` 0 and no ground truth. Poses stay model-to-camera in the OpenCV camera;
depth is returned in metres.
"""

from __future__ import annotations

import json
import re
from pathlib import Path
from typing import Iterable, Iterator, Sequence

import numpy as np

from .bop import BopDataset, FrameRef, GtInstance, ObjectInfo
from ..errors import InputError
from .mesh import load_mesh

__all__ = ["FolderDataset", "open_dataset", "is_bop_root"]

_IMAGE_EXTS = (".png", ".jpg", ".jpeg", ".tif")


def is_bop_root(root: str | Path, split: str) -> bool:
    """True when ``root`` looks like a BOP dataset with the given split folder."""
    return (Path(root) / split).is_dir()


class FolderDataset(BopDataset):
    """Frames in a plain folder (see the module docstring) as a one-scene dataset without ground truth.

    Args:
        root: the folder.
        K: ``(3, 3)`` intrinsics for every frame, instead of ``camera.json``.
        depth_scale: millimetres per depth unit, overriding ``camera.json`` (default there, else 1).
        model_paths: ``{obj_id: mesh path}``, instead of ``models/obj_<id>.ply``.
        model_units: units of those meshes (``"mm"`` as in BOP, ``"m"`` or ``"auto"``).
        symmetric_obj_ids: objects to treat as symmetric (ADD-S).
    """

    def __init__(
        self,
        root: str | Path,
        K: np.ndarray | None = None,
        depth_scale: float | None = None,
        model_paths: dict[int, str | Path] | None = None,
        model_units: str = "mm",
        symmetric_obj_ids: Iterable[int] = (),
    ):
        self.root = Path(root)
        if not self.root.is_dir():
            raise InputError(self.root, "folder not found (not a directory)")
        self.split = "."
        self.split_dir = self.root
        self.models_dir = self.root / "models"
        self.extra_symmetric = frozenset(int(i) for i in symmetric_obj_ids)
        self._scene_cache = {}
        self._mesh_cache = {}
        self._objects_cache = None
        self._K = None if K is None else np.asarray(K, dtype=np.float64).reshape(3, 3)
        self._depth_scale = depth_scale
        self._model_paths = {int(k): Path(v) for k, v in (model_paths or {}).items()}
        self._model_units = model_units
        self._images = self._index_images()

    def _index_images(self) -> dict[int, Path]:
        rgb_dir = self.root / "rgb"
        if not rgb_dir.is_dir():
            raise InputError(rgb_dir, "folder of RGB images not found (expected FOLDER/rgb/)")
        images: dict[int, Path] = {}
        for p in sorted(rgb_dir.iterdir()):
            if p.suffix.lower() not in _IMAGE_EXTS:
                continue
            digits = re.findall(r"\d+", p.stem)
            if not digits:
                raise InputError(p, "image names must contain an integer image id (e.g. 000012.png)")
            im_id = int(digits[-1])
            if im_id in images:
                raise InputError(p, f"image id {im_id} is also used by {images[im_id].name}")
            images[im_id] = p
        if not images:
            raise InputError(rgb_dir, "no RGB images (png/jpg/tif)")
        return images

    # -- objects -------------------------------------------------------------------------------------------
    def _read_models_info(self) -> dict[int, ObjectInfo]:
        if self._model_paths:
            info = {}
            for obj_id, path in self._model_paths.items():
                mesh = self._load(obj_id, path, None)
                info[obj_id] = ObjectInfo(obj_id, path, mesh.diameter)
            return info
        if (self.models_dir / "models_info.json").exists():
            return super()._read_models_info()
        if not self.models_dir.is_dir():
            raise InputError(self.models_dir, "no models/ folder and no model paths given")
        info = {}
        for p in sorted(self.models_dir.glob("obj_*.ply")):
            obj_id = int(re.findall(r"\d+", p.stem)[-1])
            info[obj_id] = ObjectInfo(obj_id, p, self._load(obj_id, p, None).diameter)
        if not info:
            raise InputError(self.models_dir, "no obj_<id>.ply meshes")
        return info

    def _load(self, obj_id: int, path: Path, decimate: int | None):
        key = (obj_id, decimate)
        if key not in self._mesh_cache:
            self._mesh_cache[key] = load_mesh(path, units=self._model_units, decimate=decimate)
        return self._mesh_cache[key]

    def mesh(self, obj_id: int, decimate: int | None = None):
        """The object's model in metres (cached)."""
        return self._load(obj_id, self.object_info(obj_id).model_path, decimate)

    # -- frames --------------------------------------------------------------------------------------------
    def scene_ids(self) -> list[int]:
        return [0]

    def scene_dir(self, scene_id: int) -> Path:
        if scene_id != 0:
            raise InputError(self.root, f"a plain folder is scene 0, not scene {scene_id}")
        return self.root

    def has_gt(self, scene_id: int) -> bool:
        return False

    def frames(self, scene_ids: Sequence[int] | None = None) -> Iterator[FrameRef]:
        if scene_ids is not None and 0 not in scene_ids:
            return
        for im_id in sorted(self._images):
            yield FrameRef(0, im_id)

    def camera(self, scene_id: int, im_id: int) -> tuple[np.ndarray, float | None]:
        scale = self._depth_scale
        if self._K is not None:
            return self._K, scale if scale is not None else 1.0
        path = self.root / "camera.json"
        if not path.exists():
            raise InputError(path, "no camera.json in the folder and no K given")
        doc = self._scene_json(0, "camera.json")
        entry = doc.get(str(im_id), doc) if "cam_K" not in doc else doc
        try:
            K = np.asarray(entry["cam_K"], dtype=np.float64).reshape(3, 3)
        except (KeyError, TypeError, ValueError) as exc:
            raise InputError(path, f"image {im_id}: expected cam_K (9 numbers) ({exc!r})") from exc
        if scale is None:
            scale = float(entry.get("depth_scale", 1.0))
        return K, scale

    def rgb_path(self, scene_id: int, im_id: int) -> Path:
        self.scene_dir(scene_id)
        if im_id not in self._images:
            raise InputError(self.root / "rgb", f"no image with id {im_id}")
        return self._images[im_id]

    def depth_path(self, scene_id: int, im_id: int) -> Path | None:
        stem = self.rgb_path(scene_id, im_id).stem
        for ext in _IMAGE_EXTS:
            p = self.root / "depth" / f"{stem}{ext}"
            if p.exists():
                return p
        return None

    def instances(self, scene_id: int, im_id: int) -> list[GtInstance]:
        return []


def open_dataset(
    root: str | Path,
    split: str = "test",
    symmetric_obj_ids: Iterable[int] = (),
    K: np.ndarray | None = None,
    depth_scale: float | None = None,
    model_paths: dict[int, str | Path] | None = None,
) -> BopDataset:
    """A BOP dataset when ``root/split`` exists, else a :class:`FolderDataset` (``root/rgb`` must exist)."""
    root = Path(root)
    if not root.is_dir():
        raise InputError(root, "dataset not found (not a directory)")
    if is_bop_root(root, split) and not (root / "rgb").is_dir():
        return BopDataset(root, split=split, symmetric_obj_ids=symmetric_obj_ids)
    if (root / "rgb").is_dir():
        return FolderDataset(root, K=K, depth_scale=depth_scale, model_paths=model_paths, symmetric_obj_ids=symmetric_obj_ids)
    have = sorted(p.name for p in root.iterdir() if p.is_dir())
    raise InputError(root, f"neither a BOP dataset with split {split!r} nor a folder with rgb/ (it has {have})")


def read_mask_pred_info(scene_dir: Path) -> dict[int, list[dict]]:
    """``mask_pred_info.json`` of a scene folder: ``{im_id: [{"file", "obj_id", ...}]}`` with absolute file paths."""
    path = scene_dir / "mask_pred_info.json"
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
