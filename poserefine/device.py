"""The one check of a torch device name, made by every command that takes one before it loads anything heavy."""

from __future__ import annotations

import re

from .errors import InputError

__all__ = ["resolve_device"]

# torch's device types (torch.device accepts these names); only cpu and cuda are supported here
_TORCH_DEVICE_TYPES = ("cpu", "cuda", "mps", "xpu", "xla", "meta", "hip", "ipu", "mtia", "hpu", "vulkan", "ort",
                       "lazy", "mkldnn", "opengl", "opencl", "ideep", "fpga", "ve", "privateuseone", "maia")


def resolve_device(text: str | None, source: str = "device") -> str:
    """The canonical name of the torch device ``text`` (None: ``cpu``), once it is known to exist here.

    Raises:
        InputError: (naming ``source``) not a device name, or a CUDA device this machine does not have.
    """
    if text is None:
        return "cpu"
    # parsed here, as torch.device would, so that the CPU needs no torch yet (the CLI checks it before loading)
    match = re.fullmatch(r"([a-z_]+)(?::(\d+))?", text.strip())
    if match is None or match[1] not in _TORCH_DEVICE_TYPES:
        raise InputError(source, f"not a torch device: {text!r} (use cpu, cuda or cuda:N)")
    if match[1] == "cpu":
        return "cpu"
    if match[1] != "cuda":
        raise InputError(source, f"device type {match[1]!r} is not supported (use cpu, cuda or cuda:N)")
    import torch

    device = torch.device(text.strip())
    if not torch.cuda.is_available():
        raise InputError(source, f"{text!r} asked for, but no CUDA GPU is available (use cpu)")
    count = torch.cuda.device_count()
    if device.index is not None and device.index >= count:
        raise InputError(source, f"{text!r} asked for, but this machine has {count} CUDA device(s)")
    return str(device)
