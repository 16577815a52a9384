"""Copies between host and device that do not wait for the device.

``cpu_tensor.to("cuda")`` copies from pageable memory, and torch synchronises the stream around such a copy:
the host waits until every kernel already queued has finished, and the GPU then idles until the host has
queued more. The training step draws its random numbers on the CPU (a seed gives the same scenes on every
device) and moves a few dozen small tensors to the GPU in each step; each of those copies was such a wait.
:func:`to_device` stages a CPU tensor bound for CUDA in pinned memory and copies it with ``non_blocking=True``:
the copy is queued on the current stream behind the work already there, and torch's pinned-memory allocator
keeps the staging block until the copy has run. Anything else is plain ``Tensor.to``. The other way,
:func:`to_host_later` queues a CUDA tensor's copy into pinned host memory and returns the event that marks it, so
the host reads it later, waiting for that copy only and not for the work queued after it.
"""

from __future__ import annotations

import torch

__all__ = ["to_device", "to_host_later"]


def to_device(x: torch.Tensor, device: torch.device | str, dtype: torch.dtype | None = None) -> torch.Tensor:
    """``x.to(device, dtype)``, without a host wait where ``x`` is on the CPU and ``device`` is CUDA (the cast,
    if any, is done on the CPU first)."""
    device = torch.device(device)
    if device.type != "cuda" or x.device.type != "cpu":
        return x.to(device=device, dtype=dtype)
    if dtype is not None:
        x = x.to(dtype)
    return x.pin_memory().to(device, non_blocking=True)


def to_host_later(x: torch.Tensor) -> tuple[torch.Tensor, torch.cuda.Event | None]:
    """A host copy of ``x`` and the event to wait on before reading it: on CUDA, pinned memory filled by a copy
    queued on ``x``'s device's current stream (``event.synchronize()`` before use); elsewhere ``x`` itself and
    ``None``."""
    if x.device.type != "cuda":
        return x, None
    host = torch.empty(x.shape, dtype=x.dtype, pin_memory=True)
    host.copy_(x, non_blocking=True)
    ready = torch.cuda.Event()
    ready.record(torch.cuda.current_stream(x.device))  # the copy's stream: x's device's, not the current device's
    return host, ready
