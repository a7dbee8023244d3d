"""Shared CLI plumbing: turning library input errors into one-line messages and a non-zero exit code, and Ctrl-C
into exit 130."""

from __future__ import annotations

import functools
import os
import sys
import time
import warnings
from pathlib import Path

import click

from poserefine import interrupt
from poserefine.errors import InputError

_IMPORTED = time.perf_counter()


def _show_warning(message, category, filename, lineno, file=None, line=None) -> None:
    click.echo(f"warning: {message}", err=True)


# Library errors name an input by its parameter or settings field; the user gave it as a command-line flag.
FLAGS = {
    # runs: batch, study, demo
    "shard": "--shard", "masks": "--masks", "init": "--init", "init_csv": "--init", "out_dir": "--out",
    "sample_root": "--sample",
    # io: cameras, pose rows, symmetric objects
    "K": "--K", "im_id": "--im-id", "scene_id": "--scene-id", "obj_id": "--obj-id",
    "symmetric": "--symmetric", "depth_scale": "--depth-scale", "split": "--split",
    # synth: models and SynthConfig
    "models": "--models", "obj_ids": "--obj-ids", "models_info": "--models-info", "units": "--model-units",
    "n_images": "--n-images", "out_root": "--out", "backgrounds": "--backgrounds", "width": "--width",
    "height": "--height", "distance": "--distance", "elevation": "--elevation", "azimuth": "--azimuth",
    "inplane": "--inplane", "objects_per_image": "--objects-per-image", "in_view": "--in-view",
    "lighting": "--light", "depth_noise": "--depth-noise", "background_depth": "--background-depth",
    "images_per_scene": "--images-per-scene",
    # train, finetune
    "image_size": "--image-size", "batch_size": "--batch-size", "pseudo_labels": "--pseudo-labels",
    "loss_quantile": "--label-loss-quantile",
    # outputs and devices (checked before any work)
    "out_path": "--out", "out_csv": "--out", "save_depth": "--save-depth", "save_mask": "--save-mask",
    "device": "--device",
}


class DeviceType(click.ParamType):
    """``--device``: a torch device that exists on this machine (:func:`poserefine.device.resolve_device`), checked
    while the arguments are parsed, before anything is loaded."""

    name = "device"

    def convert(self, value, param, ctx):
        from poserefine.device import resolve_device

        try:
            return resolve_device(value)
        except InputError as exc:
            self.fail(exc.problem, param, ctx)


DEVICE = DeviceType()


def seconds_since_process_start() -> float:
    """Wall seconds since this process started (Linux: from ``/proc``, so the interpreter's start and the imports
    count; elsewhere since this package was imported)."""
    try:
        ticks = int(Path("/proc/self/stat").read_text().rsplit(")", 1)[1].split()[19])  # field 22: starttime
        return time.clock_gettime(time.CLOCK_BOOTTIME) - ticks / os.sysconf("SC_CLK_TCK")
    except (OSError, ValueError, IndexError, AttributeError):
        return time.perf_counter() - _IMPORTED


def refinement_threads() -> None:
    """One torch thread for the refinement commands, unless the user set ``OMP_NUM_THREADS`` (see ``cli/__init__``):
    their many small ops gain little from a second thread and lose much beside other busy processes."""
    if "OMP_NUM_THREADS" not in os.environ:
        import torch

        torch.set_num_threads(1)


def error_line(exc: InputError) -> str:
    """``error: <source>: <problem>``, an input the library names by its field shown as its flag (``shard`` ->
    ``--shard``)."""
    if exc.source in FLAGS:
        return f"error: {FLAGS[exc.source]}: {exc.problem}"
    return f"error: {exc}"


INTERRUPTED = 130  # the shell's code for a process stopped by SIGINT (128 + 2)


def interrupted() -> None:
    """Say ``interrupted`` on stderr and exit with code 130."""
    click.echo("interrupted", err=True)
    _forget_unhandled_interrupt()
    sys.exit(INTERRUPTED)


def _forget_unhandled_interrupt() -> None:
    """Clear CPython's note of an unhandled KeyboardInterrupt (``_Py_UnhandledKeyboardInterrupt``), set by some
    Python code run from C even when the interrupt is handled later: once set, the interpreter ends itself by SIGINT
    at exit instead of with our exit code (seen when Ctrl-C landed while the demo set up its loss: 2 of 14 runs;
    where it is set was not traced)."""
    try:
        import ctypes

        ctypes.c_int.in_dll(ctypes.pythonapi, "_Py_UnhandledKeyboardInterrupt").value = 0
    except (ImportError, AttributeError, ValueError):  # not CPython, or a version without it: SIGINT it is
        pass


def handle_errors(fn):
    """Decorator: report :class:`InputError` as ``error: <file or flag>: <problem>`` on stderr and exit with code 2;
    on Ctrl-C say ``interrupted`` and exit with code 130.

    While the command runs, SIGINT also records the interrupt (:func:`poserefine.interrupt.handling_sigint`), so
    that one swallowed inside a native callback (numba compiling the loops) still stops the run before anything is
    moved into place (:mod:`poserefine.io.files`), and the command still exits with 130.
    """

    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        warnings.showwarning = _show_warning
        with interrupt.handling_sigint():  # (cli.main's group says "interrupted" for a Ctrl-C outside it)
            try:
                result = fn(*args, **kwargs)
                interrupt.check()  # an interrupt swallowed after the last file was published
                return result
            except KeyboardInterrupt:
                interrupted()
            except Exception as exc:
                if interrupt.requested():  # an error that follows from a swallowed Ctrl-C (numba's compile left
                    interrupted()          # without its object code: RuntimeError "no compiled object yet")
                if not isinstance(exc, InputError):
                    raise
                click.echo(error_line(exc), err=True)
                sys.exit(2)

    return wrapper


def parse_ids(text: str | None, what: str) -> list[int] | None:
    """``"1,2,5"`` to ``[1, 2, 5]``; None stays None."""
    if text is None:
        return None
    try:
        return [int(v) for v in text.split(",") if v.strip()]
    except ValueError:
        raise InputError(what, f"expected comma-separated integers, got {text!r}") from None


class IterationBar:
    """A tqdm progress bar over refinement iterations (rate and ETA), as an ``on_iteration`` callback."""

    def __init__(self, total: int, desc: str = "refining"):
        from tqdm import tqdm

        self.bar = tqdm(total=total, desc=desc, unit="it", leave=False, file=sys.stderr)

    def __call__(self, it: int) -> None:
        interrupt.check()  # stop at once after a Ctrl-C that the compiler of the loops swallowed
        self.bar.update(1)

    def __enter__(self) -> "IterationBar":
        return self

    def __exit__(self, *exc) -> None:
        self.bar.close()
