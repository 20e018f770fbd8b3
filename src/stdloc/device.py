"""Device choice (``--device {auto,cpu,cuda[:N]}``), timing on asynchronous devices, and
tensors of any device as numpy arrays."""

from __future__ import annotations

import re
from typing import Any

import numpy as np
import torch

__all__ = ["DEVICE_HELP", "resolve_device", "synchronize", "to_numpy"]

#: The help text of every command's ``--device``.
DEVICE_HELP = ("where to compute: auto (CUDA when available, else the CPU; default), cpu, "
               "cuda or cuda:N")

_PATTERN = re.compile(r"^(auto|cpu|cuda(:\d+)?)$")


def resolve_device(name: str | torch.device = "auto") -> torch.device:
    """The :class:`torch.device` ``name`` stands for (``auto``: ``cuda`` when available).

    Raises:
        ValueError: an unknown name, or CUDA asked for where there is none or not that index.
    """
    if isinstance(name, torch.device):
        name = str(name)
    if not _PATTERN.match(name):
        raise ValueError(f"--device: expected auto, cpu, cuda or cuda:N, got {name!r}")
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    device = torch.device(name)
    if device.type == "cuda":
        if not torch.cuda.is_available():
            raise ValueError(f"--device {name}: no CUDA device here (torch "
                             f"{torch.__version__} sees none; install a CUDA build of torch, "
                             "or use --device cpu)")
        if device.index is not None and device.index >= torch.cuda.device_count():
            raise ValueError(f"--device {name}: only {torch.cuda.device_count()} CUDA "
                             "device(s) here")
    return device


def synchronize(device: torch.device | str) -> None:
    """Wait for queued kernels so a timing is real (CUDA is asynchronous); no-op on CPU."""
    device = torch.device(device)
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def to_numpy(x: Any) -> np.ndarray:
    """A torch tensor on any device (any dtype, grad or not) or an array-like as a numpy
    array; half-precision tensors become float32 (numpy has no bfloat16)."""
    if isinstance(x, torch.Tensor):
        x = x.detach().cpu()
        if x.dtype in (torch.bfloat16, torch.float16):
            x = x.float()
        return x.numpy()
    return np.asarray(x)
