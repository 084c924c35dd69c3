"""Constant tensors made once per (values, dtype, device): a training step must not copy Python values to the
GPU (torch.tensor(..., device="cuda") is a host-to-device copy the host waits for, every step)."""

from __future__ import annotations

import functools

import torch


@functools.lru_cache(maxsize=None)
def device_constant(values: tuple, dtype: torch.dtype, device: torch.device) -> torch.Tensor:
    """torch.tensor(values, dtype=dtype, device=device), made on the first call and shared by every later one
    (never modify it in place). Made outside inference mode, so a constant first asked for in validation or
    predict can still be saved for backward by a later training step."""
    with torch.inference_mode(False):
        return torch.tensor(values, dtype=dtype, device=device)
