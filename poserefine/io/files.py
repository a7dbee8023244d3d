"""Output files: atomic writes, the staging of a run's outputs, and the checks that an output path can be written.

A reader never sees a half-written output and a killed run never leaves one: every file is written to a temporary
name beside it, flushed to disk (fsync) and renamed into place. A run with several outputs writes them all into a
hidden staging folder first and moves them into place only once every one is written (:func:`staged_outputs`), so
a run that fails leaves the previous results complete and untouched. Files get the mode ``0666 & ~umask``, like
any file a program creates (``mkstemp`` alone would leave them ``0600``, unreadable for colleagues). Once the CLI
has seen Ctrl-C (:mod:`poserefine.interrupt`), nothing more is moved into place: a KeyboardInterrupt is raised
instead, also where the first one was swallowed on the way.
"""

from __future__ import annotations

import functools
import os
import shutil
import tempfile
from contextlib import contextmanager
from pathlib import Path
from typing import Callable, Iterator

import numpy as np

from .. import interrupt
from ..errors import InputError

__all__ = ["atomic_write", "atomic_write_text", "atomic_write_image", "staged_outputs", "check_output_dir",
           "check_output_file", "file_mode"]


@functools.cache
def file_mode() -> int:
    """``0o666 & ~umask``: the mode of a newly created file (the umask is read once; setting it is the only way)."""
    umask = os.umask(0o022)
    os.umask(umask)
    return 0o666 & ~umask


def _publish(tmp: str | Path, path: Path) -> None:
    """Give ``tmp`` the creation mode, flush it to disk and rename it over ``path``; KeyboardInterrupt instead once
    the CLI has seen Ctrl-C."""
    interrupt.check()
    os.chmod(tmp, file_mode())
    fd = os.open(tmp, os.O_RDONLY)
    try:
        os.fsync(fd)  # else a crash soon after the rename can leave an empty file under the final name
    finally:
        os.close(fd)
    os.replace(tmp, path)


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
        _publish(tmp, path)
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


def _nearest_existing(path: Path) -> Path:
    while not path.exists() and path != path.parent:
        path = path.parent
    return path


def check_output_dir(path: str | Path, source: str = "out_dir") -> Path:
    """``path`` as a Path, once it is known that it is (or can be created as) a folder this process can write into.

    Nothing is created: the nearest existing folder above it is probed with a temporary folder.

    Raises:
        InputError: (naming ``source``) ``path`` or a folder above it is a file, or the folder cannot be written.
    """
    path = Path(path)
    if path.exists() and not path.is_dir():
        raise InputError(source, f"{path} is a file, not a folder")
    base = _nearest_existing(path.absolute())
    if not base.is_dir():
        raise InputError(source, f"cannot create {path}: {base} is a file, not a folder")
    try:
        os.rmdir(tempfile.mkdtemp(dir=base, prefix=".poserefine-probe-"))
    except OSError as exc:
        raise InputError(source, f"cannot write in {base}: {exc.strerror or exc}") from None
    return path


def check_output_file(path: str | Path, source: str) -> Path:
    """``path`` as a Path, once it is known that it is not a folder and that its folder can be written (see
    :func:`check_output_dir`)."""
    path = Path(path)
    if path.is_dir():
        raise InputError(source, f"{path} is a folder, not a file")
    check_output_dir(path.parent, source)
    return path


@contextmanager
def staged_outputs(out_dir: str | Path, source: str = "out_dir") -> Iterator[Path]:
    """A hidden staging folder beside ``out_dir`` to write a run's outputs into; they are moved into ``out_dir``
    (each file renamed into place) only when the block finishes without an error.

    On an error the staging folder is deleted and ``out_dir`` is left as it was: an earlier result in it stays
    complete. Files already in ``out_dir`` that this run does not write are kept. Once the CLI has seen Ctrl-C
    (:mod:`poserefine.interrupt`; also one swallowed inside the block), KeyboardInterrupt is raised instead of
    moving anything.
    """
    out = check_output_dir(out_dir, source)
    out.parent.mkdir(parents=True, exist_ok=True)
    stage = Path(tempfile.mkdtemp(dir=out.parent, prefix=f".{out.name}.staging-"))
    try:
        yield stage
        interrupt.check()
        out.mkdir(exist_ok=True)
        for src in sorted(p for p in stage.rglob("*") if p.is_file()):
            dst = out / src.relative_to(stage)
            dst.parent.mkdir(parents=True, exist_ok=True)
            _publish(src, dst)
    finally:
        shutil.rmtree(stage, ignore_errors=True)
