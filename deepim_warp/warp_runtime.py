"""The one place that sets warp up for deepim-warp: quiet start, device and stream from torch.

warp prints a banner at initialisation and a line per module load at its default log level; a library
should not, so the level is raised to warnings unless ``DEEPIM_WARP_VERBOSE=1`` is set. Kernels compile
once per device into warp's kernel cache (``WARP_CACHE_PATH`` moves it).
"""

from __future__ import annotations

import os

import torch
import warp as wp

__all__ = ["warp_device", "warp_stream"]

if os.environ.get("DEEPIM_WARP_VERBOSE") != "1" and wp.config.log_level <= wp.LOG_INFO:
    wp.config.log_level = wp.LOG_WARNING


def warp_device(device: torch.device) -> wp.context.Device:
    """The warp device for a torch device (initialises warp on first use)."""
    wp.init()  # a no-op after the first call
    device = torch.device(device)
    if device.type == "cuda" and device.index is None:  # warp needs the index; "cuda" means torch's current one
        device = torch.device("cuda", torch.cuda.current_device())
    return wp.device_from_torch(device)


def warp_stream(device: torch.device):
    """warp's view of torch's current stream on ``device`` (None on the CPU), so launches follow torch."""
    return wp.stream_from_torch(device) if device.type == "cuda" else None
