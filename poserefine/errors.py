"""Error types. Every error about user input names the file (or argument) and the problem."""

from __future__ import annotations

from pathlib import Path


class InputError(ValueError):
    """Unusable input: a missing or unreadable file, a wrong shape, an empty mask, a bad pose...

    ``str(err)`` is one line, ``"<source>: <problem>"``, fit for a CLI's stderr.
    """

    def __init__(self, source: str | Path | None, problem: str):
        self.source = None if source is None else str(source)
        self.problem = problem
        super().__init__(problem if source is None else f"{source}: {problem}")


def require_file(path: str | Path, what: str = "file") -> Path:
    """Return ``path`` as a Path, or raise :class:`InputError` when it is not an existing file."""
    p = Path(path)
    if not p.exists():
        raise InputError(p, f"{what} not found")
    if not p.is_file():
        raise InputError(p, f"{what} is not a regular file")
    return p
