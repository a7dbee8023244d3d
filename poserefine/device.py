"""The one check of a torch device name, made by every command that takes one before it loads anything heavy."""

from __future__ import annotations

from .errors import InputError

__all__ = ["resolve_device"]


def resolve_device(text: str | None, source: str = "device") -> str:
    """The canonical name of the torch device ``text`` (None: ``cpu``), once it is known to exist here.

    Raises:
        InputError: (naming ``source``) not a device name, or a CUDA device this machine does not have.
    """
    import torch

    if text is None:
        return "cpu"
    try:
        device = torch.device(text.strip())
    except (RuntimeError, ValueError):
        raise InputError(source, f"not a torch device: {text!r} (use cpu, cuda or cuda:N)") from None
    if device.type == "cpu":
        return "cpu"
    if device.type != "cuda":
        raise InputError(source, f"device type {device.type!r} is not supported (use cpu, cuda or cuda:N)")
    if not torch.cuda.is_available():
        raise InputError(source, f"{text!r} asked for, but no CUDA GPU is available (use cpu)")
    count = torch.cuda.device_count()
    if device.index is not None and device.index >= count:
        raise InputError(source, f"{text!r} asked for, but this machine has {count} CUDA device(s)")
    return str(device)
