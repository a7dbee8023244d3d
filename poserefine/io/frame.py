"""RGB-D frames, cameras and masks.

Depth PNGs are uint16; ``value * depth_scale`` is millimetres (BOP), converted here to **metres**; 0 means no
measurement. Intrinsics come from a BOP ``scene_camera.json`` or a small JSON (``{"fx", "fy", "cx", "cy"}`` or
``{"K": 3x3}``), always as a ``(3, 3)`` float64 matrix in the OpenCV convention.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from ..errors import InputError, require_file, warn_input
from .bop_files import decode_depth

__all__ = ["Camera", "Frame", "load_rgb", "load_depth", "load_mask", "load_camera", "parse_K", "load_frame"]


@dataclass
class Camera:
    """Pinhole intrinsics ``K`` (3x3, OpenCV) and the depth scale (depth PNG value x depth_scale = mm)."""

    K: np.ndarray
    depth_scale: float | None = None


@dataclass
class Frame:
    """One RGB(-D) image with its camera.

    Attributes:
        rgb: ``(H, W, 3)`` uint8, RGB order.
        K: ``(3, 3)`` float64 intrinsics, OpenCV convention.
        depth: ``(H, W)`` float32 metres, 0 = no measurement; None for RGB-only frames.
        source: a label for messages (usually the RGB path).
        notes: warnings about the inputs found while reading them (8-bit depth...), for the run's record.
    """

    rgb: np.ndarray
    K: np.ndarray
    depth: np.ndarray | None = None
    source: str = "frame"
    notes: list[str] = field(default_factory=list)

    def __post_init__(self) -> None:
        if self.rgb.ndim != 3 or self.rgb.shape[2] != 3:
            raise InputError(self.source, f"RGB image must be (H, W, 3), got {self.rgb.shape}")
        self.K = _check_K(np.asarray(self.K, dtype=np.float64), self.source)
        if self.depth is not None:
            if self.depth.shape != self.rgb.shape[:2]:
                raise InputError(
                    self.source,
                    f"depth image is {self.depth.shape[1]}x{self.depth.shape[0]} but the RGB image is "
                    f"{self.rgb.shape[1]}x{self.rgb.shape[0]}",
                )

    @property
    def height(self) -> int:
        return int(self.rgb.shape[0])

    @property
    def width(self) -> int:
        return int(self.rgb.shape[1])


def _check_K(K: np.ndarray, source: str | Path) -> np.ndarray:
    if K.shape != (3, 3):
        raise InputError(source, f"camera matrix must be 3x3, got shape {K.shape}")
    if not np.isfinite(K).all() or K[0, 0] <= 0 or K[1, 1] <= 0 or abs(K[2, 2] - 1) > 1e-9:
        raise InputError(source, f"not a valid pinhole camera matrix: {K.tolist()}")
    return K


def _read_image(path: str | Path, what: str, flags: int) -> np.ndarray:
    path = require_file(path, what)
    img = cv2.imread(str(path), flags)
    if img is None:
        raise InputError(path, f"cannot decode {what} (not a readable image)")
    return img


def load_rgb(path: str | Path) -> np.ndarray:
    """Read a colour image (PNG/JPG) as ``(H, W, 3)`` uint8 RGB."""
    img = _read_image(path, "RGB image", cv2.IMREAD_COLOR)
    return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)


def load_depth(path: str | Path, depth_scale: float = 1.0, allow_empty: bool = False,
               notes: list[str] | None = None) -> np.ndarray:
    """Read a uint16 depth PNG as ``(H, W)`` float32 **metres**: ``value * depth_scale`` is millimetres, 0 = invalid.

    An 8-bit image is read with a warning (its 255 steps cannot hold a depth range; usually the wrong file), a float
    TIFF's NaN, infinite and negative values count as no measurement.

    Args:
        allow_empty: if False, an image without a single valid pixel raises.
        notes: where the warnings about the file are recorded as well.

    Raises:
        InputError: missing file, not a single-channel 16-bit image, or (unless allowed) no valid pixel at all.
    """
    img = _read_image(path, "depth image", cv2.IMREAD_UNCHANGED)
    if img.ndim != 2:
        raise InputError(path, f"depth image must have one channel, got shape {img.shape}")
    if img.dtype not in (np.uint16, np.uint8, np.float32):
        raise InputError(path, f"depth image must be uint16, got {img.dtype}")
    if depth_scale is None or not np.isfinite(depth_scale) or depth_scale <= 0:
        raise InputError(path, f"depth_scale must be a positive number, got {depth_scale}")
    if img.dtype == np.float32:
        finite = np.isfinite(img)
        if not allow_empty and not finite.any():
            raise InputError(path, "depth image has no finite value (all NaN or infinite)")
        img = np.where(finite & (img > 0), img, np.float32(0))
    if not allow_empty and not (img > 0).any():
        raise InputError(path, "depth image is all zeros (no valid measurement)")
    if img.dtype == np.uint8:
        warn_input(notes, path, "depth image is 8-bit; depth PNGs are uint16 (value x depth_scale = mm)")
    return decode_depth(img, depth_scale)


def load_mask(path: str | Path, shape: tuple[int, int] | None = None, allow_empty: bool = False) -> np.ndarray:
    """Read an 8-bit mask (non-zero = object) as ``(H, W)`` bool.

    Args:
        shape: expected ``(H, W)``; a mismatch raises.
        allow_empty: if False, a mask without a single object pixel raises.
    """
    img = _read_image(path, "mask", cv2.IMREAD_UNCHANGED)
    if img.ndim == 3:
        img = img.max(axis=2)
    mask = img > 0
    if shape is not None and mask.shape != tuple(shape):
        raise InputError(path, f"mask is {mask.shape[1]}x{mask.shape[0]}, expected {shape[1]}x{shape[0]}")
    if not allow_empty and not mask.any():
        raise InputError(path, "mask is empty (no object pixel)")
    return mask


def parse_K(text: str) -> np.ndarray:
    """``"fx,fy,cx,cy"`` (or 9 comma-separated numbers, row-major) to a ``(3, 3)`` float64 matrix."""
    try:
        vals = [float(v) for v in text.replace(" ", "").split(",") if v]
    except ValueError as exc:
        raise InputError("K", f"not a list of numbers: {text!r}") from exc
    if len(vals) == 4:
        fx, fy, cx, cy = vals
        K = np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1]], np.float64)
    elif len(vals) == 9:
        K = np.array(vals, np.float64).reshape(3, 3)
    else:
        raise InputError("K", f"expected fx,fy,cx,cy or 9 numbers, got {len(vals)} numbers")
    return _check_K(K, "K")


def load_camera(path: str | Path, im_id: int | None = None) -> Camera:
    """Read intrinsics from a BOP ``scene_camera.json`` or a small camera JSON.

    Accepted forms: BOP ``{im_id: {"cam_K": [9], "depth_scale": s}}`` (``im_id`` required when it lists several
    images); ``{"cam_K": [9], "depth_scale": s}``; ``{"K": [[3x3]] or [9]}``; ``{"fx", "fy", "cx", "cy"}``, each with
    an optional ``depth_scale`` (mm per depth unit).
    """
    path = require_file(path, "camera file")
    try:
        data = json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise InputError(path, f"not valid JSON: {exc}") from exc
    if not isinstance(data, dict) or not data:
        raise InputError(path, "camera file must be a JSON object")

    entry = data
    if all(k.isdigit() for k in data):  # BOP scene_camera.json keyed by image id
        if im_id is None:
            if len(data) != 1:
                raise InputError(path, f"lists {len(data)} images; give the image id")
            entry = next(iter(data.values()))
        else:
            if str(int(im_id)) not in data:
                raise InputError(path, f"has no entry for image {im_id}")
            entry = data[str(int(im_id))]
    if not any(k in entry for k in ("cam_K", "K", "fx")):
        raise InputError(path, "no intrinsics found (expected cam_K, K or fx/fy/cx/cy)")
    try:
        if "cam_K" in entry:
            K = np.array(entry["cam_K"], np.float64).reshape(3, 3)
        elif "K" in entry:
            K = np.array(entry["K"], np.float64).reshape(3, 3)
        else:
            K = np.array([[entry["fx"], 0, entry["cx"]], [0, entry["fy"], entry["cy"]], [0, 0, 1]], np.float64)
    except (KeyError, TypeError, ValueError) as exc:
        raise InputError(path, f"malformed intrinsics: {exc}") from exc
    scale = entry.get("depth_scale")
    return Camera(_check_K(K, path), None if scale is None else float(scale))


def load_frame(
    rgb_path: str | Path,
    K: np.ndarray,
    depth_path: str | Path | None = None,
    depth_scale: float = 1.0,
) -> Frame:
    """Read an RGB(-D) frame; depth in metres. Raises :class:`InputError` on missing files or mismatched sizes."""
    rgb = load_rgb(rgb_path)
    depth, notes = None, []
    if depth_path is not None:
        depth = load_depth(depth_path, depth_scale, notes=notes)
        if depth.shape != rgb.shape[:2]:
            raise InputError(
                depth_path,
                f"depth image is {depth.shape[1]}x{depth.shape[0]} but the RGB image {rgb_path} is "
                f"{rgb.shape[1]}x{rgb.shape[0]}",
            )
    return Frame(rgb=rgb, K=K, depth=depth, source=str(rgb_path), notes=notes)
