"""The one place that sets warp up for deepim-warp: quiet start, device and stream from torch.

warp prints a banner at initialisation and a line per module load at its default log level; a library
should not, so the level is raised to warnings unless ``DEEPIM_WARP_VERBOSE=1`` is set. On a machine
without a GPU, warp's native library also writes "Warp CUDA warning: Could not find or load the NVIDIA CUDA
driver" to stderr at initialisation: expected there, so :func:`init` drops that one line (and passes on
anything else warp writes) when torch sees no CUDA device either. Kernels compile once per device into
warp's kernel cache (``WARP_CACHE_PATH`` moves it).
"""

from __future__ import annotations

import os
import sys
import tempfile
from collections.abc import Iterator
from contextlib import contextmanager

import torch
import warp as wp

__all__ = ["init", "warp_device", "warp_stream"]

VERBOSE = os.environ.get("DEEPIM_WARP_VERBOSE") == "1"
_NO_DRIVER = "Could not find or load the NVIDIA CUDA driver"

if not VERBOSE and wp.config.log_level <= wp.LOG_INFO:
    wp.config.log_level = wp.LOG_WARNING

_initialised = False


def init() -> None:
    """``wp.init()``, without warp's no-CUDA-driver line on a machine where torch sees no GPU either."""
    global _initialised
    if _initialised:
        return
    if VERBOSE or torch.cuda.is_available():
        wp.init()
    else:
        with _dropping_stderr_lines(_NO_DRIVER):
            wp.init()
    _initialised = True


@contextmanager
def _dropping_stderr_lines(text: str) -> Iterator[None]:
    """Capture file descriptor 2 (where native libraries write, past ``sys.stderr``) for the block, then pass
    on every captured line that does not contain ``text``. A process without a stderr (``sys.stderr`` None:
    descriptor 2 closed, or pythonw) runs the block as it is."""
    if sys.stderr is not None:
        sys.stderr.flush()
    try:
        saved = os.dup(2)
    except OSError:  # no descriptor 2: nothing to filter, nowhere to pass lines on to
        saved = None
    if saved is None:
        yield
        return
    with tempfile.TemporaryFile() as tmp:
        os.dup2(tmp.fileno(), 2)
        try:
            yield
        finally:
            os.dup2(saved, 2)
            os.close(saved)
            tmp.seek(0)
            captured = tmp.read().decode(errors="replace")
            rest = "".join(line for line in captured.splitlines(keepends=True) if text not in line)
            if rest and sys.stderr is not None:
                sys.stderr.write(rest)
                sys.stderr.flush()
            elif rest:
                os.write(2, rest.encode())


def warp_device(device: torch.device) -> wp.context.Device:
    """The warp device for a torch device (initialises warp on first use)."""
    init()
    device = torch.device(device)
    if device.type == "cuda" and device.index is None:  # warp needs the index; "cuda" means torch's current one
        device = torch.device("cuda", torch.cuda.current_device())
    return wp.device_from_torch(device)


def launch_array(t: torch.Tensor, keep: list, dtype=None):
    """A warp array descriptor of ``t`` (no gradient) for ``wp.launch``: a third of a ``wp.array``'s host cost
    (``wp.from_torch(..., return_ctype=True)``). The descriptor does not keep ``t`` alive, so ``t`` is appended to
    ``keep``, a list the caller holds until the launch has been issued (a temporary freed before it would let
    the caching allocator hand its memory to the next tensor)."""
    keep.append(t)
    return wp.from_torch(t, dtype=dtype, requires_grad=False, return_ctype=True)


def warp_stream(device: torch.device):
    """warp's view of torch's current stream on ``device`` (None on the CPU), so launches follow torch."""
    return wp.stream_from_torch(device) if device.type == "cuda" else None
