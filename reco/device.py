"""Which torch device a command runs the network on: ``auto``, ``cpu`` or ``cuda``.

One resolver for every command that runs the model (the monitor's replay and fleet; training and evaluation
may share it): ``auto`` is the first CUDA GPU when ``torch.cuda.is_available()``, else the CPU; ``cuda``
without a GPU is a one-line :class:`DeviceError` rather than a CUDA traceback later.
"""

from __future__ import annotations

import torch

__all__ = ["DEVICES", "DeviceError", "resolve_device"]

#: The names a ``--device`` option accepts.
DEVICES: tuple[str, ...] = ("auto", "cpu", "cuda")


class DeviceError(ValueError):
    """A device that cannot be used here; the message is one line naming the option."""


def resolve_device(name: str = "auto") -> torch.device:
    """``name`` ("auto" | "cpu" | "cuda", or "cuda:N") -> the torch device to run on.

    Raises :class:`DeviceError` for an unknown name and for CUDA on a machine without a usable GPU.
    """
    base = name.split(":", 1)[0]
    if base not in DEVICES or (base != "cuda" and ":" in name):
        raise DeviceError(f"--device {name}: unknown device; use one of {', '.join(DEVICES)}")
    if base == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if base == "cuda":
        if not torch.cuda.is_available():
            raise DeviceError(f"--device {name}: no CUDA device is available (torch.cuda.is_available() is False)")
        device = torch.device(name)
        if device.index is not None and device.index >= torch.cuda.device_count():
            raise DeviceError(f"--device {name}: only {torch.cuda.device_count()} CUDA device(s) here")
        return device
    return torch.device("cpu")
