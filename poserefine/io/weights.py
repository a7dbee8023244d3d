"""Pretrained weights: a state dict from a user's file or torch hub's download, or one warning when there is none.

A part that can run without its weights (a randomly initialised backbone, a switched-off loss term) gets None and one
:class:`WeightsMissingWarning` instead of an exception, so that an offline machine still trains and refines.
"""

from __future__ import annotations

import os
import socket
import warnings
from pathlib import Path
from typing import Callable, TypeVar

import torch

__all__ = ["WeightsMissingWarning", "load_weights", "DOWNLOAD_TIMEOUT_S"]

T = TypeVar("T")

# torch hub's download has no timeout of its own: behind a firewall that drops packets one attempt waited for the
# operating system's (minutes), and every Refiner built tried again
DOWNLOAD_TIMEOUT_S = 30.0
_FAILED_DOWNLOADS: dict[str, Exception] = {}  # url -> why it failed, so a process tries each url once


def _download(url: str) -> dict:
    """torch hub's cache or download of ``url``, at most once per process when it fails, within
    :data:`DOWNLOAD_TIMEOUT_S` seconds a network operation."""
    if url in _FAILED_DOWNLOADS:
        raise _FAILED_DOWNLOADS[url].with_traceback(None)
    before = socket.getdefaulttimeout()
    socket.setdefaulttimeout(DOWNLOAD_TIMEOUT_S)  # urllib's sockets take it; restored at once
    try:
        return torch.hub.load_state_dict_from_url(url, map_location="cpu", progress=False)
    except Exception as exc:
        _FAILED_DOWNLOADS[url] = exc
        raise
    finally:
        socket.setdefaulttimeout(before)


class WeightsMissingWarning(UserWarning):
    """Pretrained weights could not be loaded; the dependent part is disabled or randomly initialised."""


def load_weights(
    use: Callable[[dict], T],
    url: str,
    weights: str | Path | None = None,
    env_var: str | None = None,
    allow_download: bool = True,
    *,
    what: str,
    consequence: str,
    parameter: str,
    unavailable: str | None = None,
) -> T | None:
    """``use(state_dict)`` of the weights in ``weights`` (a file), else in ``$env_var``, else torch hub's cache /
    download of ``url`` (tried once per process, :data:`DOWNLOAD_TIMEOUT_S` per network operation); None, with one
    :class:`WeightsMissingWarning`, when any step fails.

    Args:
        use: takes the loaded state dict (CPU tensors) and returns the result; it raises when the weights do not fit.
        allow_download: try ``url`` when no file is given.
        what: the network, for messages (``"AlexNet"``).
        consequence: what happens without the weights (``"perceptual loss disabled"``), the warning's first words.
        parameter: the setting that takes a weights file, named in the warning.
        unavailable: a reason why no weights can exist (nothing is loaded then).
    """
    path = weights or (os.environ.get(env_var) if env_var else None)
    try:
        if unavailable is not None:
            raise ValueError(unavailable)
        if path is not None:
            state = torch.load(Path(path), map_location="cpu", weights_only=True)
        elif allow_download:
            state = _download(url)
        else:
            raise FileNotFoundError(f"no {what} weights file given")
        return use(state)
    except Exception as exc:  # offline, missing or corrupt file: the caller goes on without, but says so
        where = parameter + (f" or ${env_var}" if env_var else "")
        warnings.warn(
            f"{consequence}: no ImageNet {what} weights ({type(exc).__name__}: {exc}). "
            f"Give a weights file as {where} (torchvision's {url.rsplit('/', 1)[1]}).",
            WeightsMissingWarning,
            stacklevel=3,
        )
        return None
