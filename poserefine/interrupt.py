"""Ctrl-C for the command line: a SIGINT handler that also records the interrupt, so that one swallowed on the
way still stops the run before it publishes a result.

A KeyboardInterrupt raised inside a callback from native code (llvmlite calls back into numba's compiler while it
compiles the loops of :mod:`poserefine.render.cpu_kernels`) is printed and dropped by ctypes: the run would go on
and replace an earlier result. :func:`handling_sigint` (installed by the CLI around each command, never by the
library itself) makes SIGINT set a flag as well as raise; :func:`check` raises KeyboardInterrupt again while the
flag is set, and the output writers of :mod:`poserefine.io.files` call it before they move any file into place.
Meanwhile the report of a dropped KeyboardInterrupt ("Exception ignored on calling ctypes callback function" and
a traceback) is left out: the CLI says ``interrupted``.
A library user who installs no handler gets Python's default behaviour: the flag is never set.
"""

from __future__ import annotations

import signal
import sys
import threading
from contextlib import contextmanager
from typing import Iterator

__all__ = ["requested", "check", "handling_sigint"]

_requested = False


def requested() -> bool:
    """Whether SIGINT arrived while :func:`handling_sigint` was installed."""
    return _requested


def check() -> None:
    """Raise KeyboardInterrupt when an interrupt was requested (also one that was raised and swallowed since)."""
    if _requested:
        raise KeyboardInterrupt


def _on_sigint(signum, frame) -> None:
    global _requested
    _requested = True
    raise KeyboardInterrupt


@contextmanager
def handling_sigint() -> Iterator[None]:
    """Within the block, SIGINT records the interrupt (:func:`requested`) and raises KeyboardInterrupt; the
    previous handler is restored and the flag cleared afterwards. Outside the main thread (where no signal
    handler can be set) and where SIGINT is ignored it does nothing."""
    global _requested
    if threading.current_thread() is not threading.main_thread() or signal.getsignal(signal.SIGINT) is signal.SIG_IGN:
        yield  # no handler can be set here, or SIGINT is meant to be ignored (a background job of a script)
        return
    previous = signal.signal(signal.SIGINT, _on_sigint)
    previous_hook = sys.unraisablehook
    _requested = False

    def quiet_hook(unraisable) -> None:  # ctypes' report of the KeyboardInterrupt it dropped: the CLI says it
        if not (_requested and isinstance(unraisable.exc_value, KeyboardInterrupt)):
            previous_hook(unraisable)

    sys.unraisablehook = quiet_hook
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, signal.SIG_DFL if previous is None else previous)
        sys.unraisablehook = previous_hook
        _requested = False
