"""Atomic file writes: a reader never sees a half-written output, and a killed run never leaves one."""

from __future__ import annotations

import os
import tempfile
from pathlib import Path
from typing import Callable

import numpy as np


def atomic_write(path: str | Path, write: Callable[[Path], None]) -> Path:
    """Call ``write(tmp_path)`` on a temporary file beside ``path``, then rename it over ``path`` atomically.

    The temporary name keeps the final suffix so that writers choosing a format by extension (cv2, matplotlib,
    numpy) still work.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.stem}.", suffix=f".tmp{path.suffix}")
    os.close(fd)
    try:
        write(Path(tmp))
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise
    return path


def atomic_write_text(path: str | Path, text: str) -> Path:
    """Write ``text`` to ``path`` atomically."""
    return atomic_write(path, lambda p: p.write_text(text))


def atomic_write_image(path: str | Path, image: np.ndarray) -> Path:
    """Write ``image`` (``(H, W)`` or ``(H, W, 3)`` BGR, uint8 or uint16; the format from the suffix) atomically.

    Raises:
        OSError: when OpenCV cannot encode or write it.
    """
    import cv2

    def write(tmp: Path) -> None:
        if not cv2.imwrite(str(tmp), image):
            raise OSError(f"cannot write image {path}")

    return atomic_write(path, write)
