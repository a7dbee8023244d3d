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

import re
from pathlib import Path
from typing import Iterable, Iterator, Sequence

import numpy as np

from ..errors import InputError
from .bop import BopDataset, FrameRef, GtInstance
from .bop_files import IMAGE_EXTS, MODELS_INFO, ObjectInfo, parse_camera_entry

__all__ = ["FolderDataset", "open_dataset", "is_bop_root"]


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
        if not Path(root).is_dir():
            raise InputError(Path(root), "folder not found (not a directory)")
        # the folder is its own split folder (split "."), with models/ inside it
        super().__init__(root, split=".", symmetric_obj_ids=symmetric_obj_ids, model_units=model_units)
        self._K = None if K is None else np.asarray(K, dtype=np.float64).reshape(3, 3)
        self._depth_scale = depth_scale
        self._model_paths = {int(k): Path(v) for k, v in (model_paths or {}).items()}
        self._images = self._index_images()

    def _index_images(self) -> dict[int, Path]:
        rgb_dir = self.root / "rgb"
        if not rgb_dir.is_dir():
            raise InputError(rgb_dir, "folder of RGB images not found (expected FOLDER/rgb/)")
        images: dict[int, Path] = {}
        for p in sorted(rgb_dir.iterdir()):
            if p.suffix.lower() not in IMAGE_EXTS:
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
                mesh = self._cached_mesh(obj_id, path, None)
                info[obj_id] = ObjectInfo(obj_id, path, mesh.diameter)
            return info
        if (self.models_dir / MODELS_INFO).exists():
            return super()._read_models_info()
        if not self.models_dir.is_dir():
            raise InputError(self.models_dir, "no models/ folder and no model paths given")
        info = {}
        for p in sorted(self.models_dir.glob("obj_*.ply")):
            obj_id = int(re.findall(r"\d+", p.stem)[-1])
            info[obj_id] = ObjectInfo(obj_id, p, self._cached_mesh(obj_id, p, None).diameter)
        if not info:
            raise InputError(self.models_dir, "no obj_<id>.ply meshes")
        return info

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
        K, file_scale = parse_camera_entry(doc if "cam_K" in doc else doc.get(str(im_id), doc), path, im_id)
        if scale is None:
            scale = file_scale if file_scale is not None else 1.0
        return K, scale

    def rgb_path(self, scene_id: int, im_id: int) -> Path:
        self.scene_dir(scene_id)
        if im_id not in self._images:
            raise InputError(self.root / "rgb", f"no image with id {im_id}")
        return self._images[im_id]

    def depth_path(self, scene_id: int, im_id: int) -> Path | None:
        stem = self.rgb_path(scene_id, im_id).stem
        for ext in IMAGE_EXTS:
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
