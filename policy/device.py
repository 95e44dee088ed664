"""Where the networks run: `--device auto|cpu|cuda` (auto: CUDA when present)."""

from __future__ import annotations

from typing import Literal

import torch

DeviceName = Literal["auto", "cpu", "cuda"]


def resolve_device(name: str) -> torch.device:
    """The torch device for `name`; ValueError naming the problem for CUDA without a GPU or an
    unknown name ("cuda:1" picks a GPU)."""
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if name == "cpu":
        return torch.device("cpu")
    if name == "cuda" or name.startswith("cuda:"):
        if not torch.cuda.is_available():
            raise ValueError(
                f"--device {name}: this machine has no CUDA device (torch {torch.__version__}); "
                "use --device cpu or auto"
            )
        device = torch.device(name)
        if device.index is not None and device.index >= torch.cuda.device_count():
            raise ValueError(f"--device {name}: only {torch.cuda.device_count()} CUDA device(s)")
        return device
    raise ValueError(f"--device {name!r}: choose auto, cpu, cuda or cuda:N")


__all__ = ["DeviceName", "resolve_device"]
