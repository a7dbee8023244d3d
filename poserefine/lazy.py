"""Packages whose names load on first use: a package's ``__init__`` lists what it exports and from which of its
modules, and nothing is imported until a name is read. ``import poserefine.losses`` then costs nothing, and the CLI
answers ``--help`` and refuses bad input before torch loads."""

from __future__ import annotations

import importlib
from typing import Callable

__all__ = ["lazy_exports"]


def lazy_exports(package: str, exports: dict[str, str]) -> tuple[Callable[[str], object], Callable[[], list[str]]]:
    """``__getattr__`` and ``__dir__`` for ``package`` exporting each name of ``exports`` from the module it maps to
    (relative to the package, ``"refine.config"`` or ``"config"``); a name read once is kept in the package."""
    module = importlib.import_module(package)

    def __getattr__(name: str):
        if name not in exports:
            raise AttributeError(f"module {package!r} has no attribute {name!r}")
        value = getattr(importlib.import_module(f".{exports[name]}", package), name)
        setattr(module, name, value)
        return value

    def __dir__() -> list[str]:
        return sorted(set(vars(module)) | set(exports))

    return __getattr__, __dir__
