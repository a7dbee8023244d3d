"""Error types. Every error about user input names the input and the problem.

The input is a file, or the parameter or settings field that carries the value (``"shard"``, ``"masks"``,
``"n_images"``), never a command-line flag: the CLI shows a known field as its flag (``cli/common.py``).
"""

from __future__ import annotations

from pathlib import Path


class InputError(ValueError):
    """Unusable input: a missing or unreadable file, a wrong shape, an empty mask, a bad pose...

    ``str(err)`` is one line, ``"<source>: <problem>"``, fit for a CLI's stderr. ``source`` is a file path or the
    name of the parameter / settings field holding the bad value.
    """

    def __init__(self, source: str | Path | None, problem: str):
        self.source = None if source is None else str(source)
        self.problem = problem
        super().__init__(problem if source is None else f"{source}: {problem}")

    def __reduce__(self):
        # rebuilt from both arguments: an error raised in a worker process must reach the parent intact
        return type(self), (self.source, self.problem)


def require_file(path: str | Path, what: str = "file") -> Path:
    """Return ``path`` as a Path, or raise :class:`InputError` when it is not an existing file."""
    p = Path(path)
    if not p.exists():
        raise InputError(p, f"{what} not found")
    if not p.is_file():
        raise InputError(p, f"{what} is not a regular file")
    return p


class InputWarning(UserWarning):
    """Input that is usable but implausible (8-bit depth, depth far from the pose, a mesh of the wrong size...)."""


def warn_input(notes: list[str] | None, source: str | Path | None, problem: str) -> str:
    """Warn about implausible input (``<source>: <problem>``, shown by the CLI as ``warning: ...``) and append the
    same line to ``notes`` (the run's record: ``refined.json``, ``instances.csv``); returns the line."""
    import warnings

    line = problem if source is None else f"{source}: {problem}"
    warnings.warn(line, InputWarning, stacklevel=2)
    if notes is not None:
        notes.append(line)
    return line
