"""Input checks at the public boundary.

Every public function checks its tensor arguments with these helpers, so that a bad input fails with an
error that names the argument, what was expected and what came. They raise (never ``assert``), so the
checks survive ``python -O``.

Checks of tensor *values* (finite, focal lengths, rotation matrices, index ranges) read a result back to the
host: on CUDA each one waits for the GPU to finish all queued work. Internal loops that feed the library's
own, already checked, outputs back into it (``refine``'s iterations, the training step) run inside
:func:`trusted`, which turns those value checks off; shape, dtype and device checks always run.
"""

from __future__ import annotations

import contextvars
import math
from collections.abc import Iterator, Sequence
from contextlib import contextmanager

import numpy as np
import torch

__all__ = [
    "BoolTypeError",
    "IntTypeError",
    "ShapeError",
    "check_bool",
    "check_device",
    "check_finite",
    "check_float",
    "check_has_data",
    "check_image_size",
    "check_int",
    "check_int_pair",
    "check_intrinsics",
    "check_number",
    "check_rotation",
    "check_same_device",
    "check_shape",
    "checking_values",
    "finite",
    "trusted",
]


class ShapeError(ValueError):
    """A tensor argument has the wrong shape (number of dimensions or size of one)."""


class IntTypeError(TypeError, ValueError):
    """An integer argument is not an integer (a bool, a float even if whole, a string, None).

    Both a ``TypeError`` and a ``ValueError``: the library's integer checks raised one or the other for it
    before :func:`check_int` (most ``ValueError``, ``refine``'s ``iters`` ``TypeError``), so either
    ``except`` still catches it.
    """


class BoolTypeError(TypeError, ValueError):
    """A flag argument is not a bool (an int such as 0 or 1, a string such as ``"no"``, None).

    Both a ``TypeError`` and a ``ValueError``, as :class:`IntTypeError`: the library's few bool checks before
    :func:`check_bool` raised one or the other (``NetworkConfig``'s ``TypeError``, ``SynthConfig``'s
    ``ValueError``).
    """


_TRUSTED = contextvars.ContextVar("deepim_warp_trusted", default=False)


@contextmanager
def trusted() -> Iterator[None]:
    """Within this block, skip the value checks that synchronise with the device (see the module docstring).

    For internal code paths whose inputs were checked once at the public boundary; never around user input.
    """
    token = _TRUSTED.set(True)
    try:
        yield
    finally:
        _TRUSTED.reset(token)


def checking_values() -> bool:
    """False inside :func:`trusted`: value checks that read tensors back to the host are skipped."""
    return not _TRUSTED.get()


def check_number(v: object, name: str, lower: float = 0.0, strict: bool = True) -> None:
    """Raise ``ValueError`` unless ``v`` is a finite real number (a bool is not) ``> lower`` (``>= lower``
    with ``strict=False``): for scalar settings such as weights, scales and learning rates."""
    if (isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v)
            or not (v > lower if strict else v >= lower)):
        raise ValueError(f"{name}: expected a finite number {'>' if strict else '>='} {lower:g}, got {v!r}")


def check_int(v: object, name: str, lower: int = 0, upper: int | None = None) -> int:
    """Check an integer setting (a count, a size, a seed, a step) and return it as a Python ``int``.

    ``v`` must be an ``int`` or a numpy integer (a bool is not, nor is a float such as ``3.0``) with
    ``lower <= v`` and, if ``upper`` is given, ``v <= upper``.

    Raises:
        IntTypeError: ``v`` is not an integer (a ``TypeError`` and a ``ValueError``).
        ValueError: ``v`` is out of range. Both messages name ``name``, the range and ``v``.
    """
    want = f"an int >= {lower}" if upper is None else f"an int in [{lower}, {upper}]"
    if isinstance(v, (bool, np.bool_)) or not isinstance(v, (int, np.integer)):
        raise IntTypeError(f"{name}: expected {want}, got {v!r}")
    if v < lower or (upper is not None and v > upper):
        raise ValueError(f"{name}: expected {want}, got {int(v)}")
    return int(v)


def check_bool(v: object, name: str) -> bool:
    """Check a flag setting and return it as a Python ``bool``.

    ``v`` must be a ``bool`` or a ``numpy.bool_``; nothing else is taken for one (not ``0`` or ``1``, not a
    string: ``"no"`` would otherwise act as True, nor None).

    Raises:
        BoolTypeError: ``v`` is not a bool (a ``TypeError`` and a ``ValueError``); the message names ``name``
            and ``v``.
    """
    if not isinstance(v, (bool, np.bool_)):
        raise BoolTypeError(f"{name}: expected a bool, got {v!r}")
    return bool(v)


def check_int_pair(v: object, name: str, lower: int = 0, what: str = "(H, W)",
                   types: type | tuple[type, ...] = (tuple, list)) -> tuple[int, int]:
    """Two integer settings given together (an image size, a ``(low, high)`` range): ``v`` a tuple or list
    (``types``) of two, each checked by :func:`check_int` under ``name``; returned as a tuple of Python ints."""
    if not isinstance(v, types) or len(v) != 2:
        raise ValueError(f"{name}: expected {what}, two ints >= {lower}, got {v!r}")
    return check_int(v[0], name, lower), check_int(v[1], name, lower)


MAX_IMAGE_SIDE = 65536
"""Largest image height or width: the rasterizer culls every triangle with a vertex more than 2**16 px from the
image origin (``deepim_warp.kernels.raster.GUARD_PX``), so columns or rows past it could never be drawn."""

MAX_IMAGE_PIXELS = 1 << 27
"""Largest ``H * W`` of one image: warp addresses arrays with 32-bit byte strides, and a view's ``(3, H, W)``
float32 image (12 bytes a pixel) must stay below 2 GiB; 2**27 pixels (e.g. 8192 x 16384) is 1.5 GiB."""


def check_image_size(v: object, name: str, lower: int = 1, what: str = "(H, W)",
                     types: type | tuple[type, ...] = (tuple, list)) -> tuple[int, int]:
    """An image size: :func:`check_int_pair` (each side ``>= lower``), each side at most :data:`MAX_IMAGE_SIDE`
    and ``H * W`` at most :data:`MAX_IMAGE_PIXELS`; returned as a tuple of Python ints."""
    h, w = check_int_pair(v, name, lower, what, types)
    if h > MAX_IMAGE_SIDE or w > MAX_IMAGE_SIDE or h * w > MAX_IMAGE_PIXELS:
        raise ValueError(
            f"{name}: expected {what} with each side at most {MAX_IMAGE_SIDE} and at most {MAX_IMAGE_PIXELS} "
            f"pixels, got ({h}, {w})"
        )
    return h, w


def check_shape(x: torch.Tensor, spec: Sequence[str | int], name: str) -> dict[str, int]:
    """Check ``x`` against a shape spec and return the sizes bound to the named dimensions.

    ``spec`` holds one entry per dimension: an int (that exact size), a digit string (``"4"``), a name
    (``"B"``; every occurrence of one name must have the same size) or ``"*"`` (any size). A leading
    ``"..."`` allows any number of leading dimensions. Example: ``check_shape(T_co, ("B", 4, 4), "T_co")``.

    Raises:
        TypeError: ``x`` is not a tensor.
        ShapeError: the shape does not match; the message names ``name``, the spec and the shape.
    """
    if not isinstance(x, torch.Tensor):
        raise TypeError(f"{name}: expected a torch.Tensor of shape {_fmt(spec)}, got {type(x).__name__}")
    spec = list(spec)
    shape = tuple(x.shape)
    if spec and spec[0] == "...":
        spec = spec[1:]
        if len(shape) < len(spec):
            raise ShapeError(f"{name}: expected shape (..., {_fmt(spec)[1:-1]}), got {shape}")
        shape = shape[len(shape) - len(spec):]
    elif len(shape) != len(spec):
        raise ShapeError(f"{name}: expected shape {_fmt(spec)}, got {tuple(x.shape)}")
    bound: dict[str, int] = {}
    for want, got in zip(spec, shape):
        if want == "*":
            continue
        if isinstance(want, int) or (isinstance(want, str) and want.isdigit()):
            if int(want) != got:
                raise ShapeError(f"{name}: expected shape {_fmt(spec)}, got {tuple(x.shape)}")
            continue
        if want in bound and bound[want] != got:
            raise ShapeError(
                f"{name}: expected shape {_fmt(spec)} with one size for {want!r}, got {tuple(x.shape)}"
            )
        bound[want] = got
    return bound


def check_float(x: torch.Tensor, name: str) -> None:
    """Raise ``TypeError`` unless ``x`` is a floating-point tensor (float16/bfloat16/float32/float64)."""
    if not isinstance(x, torch.Tensor) or not x.is_floating_point():
        got = x.dtype if isinstance(x, torch.Tensor) else type(x).__name__
        raise TypeError(f"{name}: expected a floating-point tensor, got {got}")


def finite(x: torch.Tensor) -> torch.Tensor:
    """``torch.isfinite(x)`` for floating-point ``x`` in two kernels: ``x - x`` is 0 exactly where ``x`` is
    finite and NaN at NaN and +-inf. (``torch.isfinite`` is composed of four on every device; inside
    refine's loop each one is a launch.)"""
    return (x - x) == 0


def check_finite(x: torch.Tensor, name: str) -> None:
    """Raise ``ValueError`` if ``x`` holds NaN or infinity, naming how many entries and the first one."""
    if _TRUSTED.get():
        return
    bad = ~torch.isfinite(x)
    if bool(bad.any()):
        first = tuple(int(i) for i in bad.nonzero()[0])
        raise ValueError(
            f"{name}: expected finite values, got {int(bad.sum())} non-finite entries "
            f"(first at index {first}: {x[first].item()})"
        )


def check_has_data(x: object, name: str) -> None:
    """Raise ``ValueError`` if ``x`` is a tensor on the ``meta`` device, which holds shapes but no data: the
    value checks could not read it (torch's ``Tensor.item() cannot be called on meta tensors``), nor warp render
    from it; or on any other device than the CPU or a CUDA one (``mps``, ``xpu``, ...), which warp cannot
    render from (its ``Unsupported Torch device type``). Anything else passes (the other checks name it)."""
    if isinstance(x, torch.Tensor) and x.device.type not in ("cpu", "cuda"):
        if x.device.type == "meta":
            raise ValueError(f"{name}: expected a tensor on the CPU or a CUDA device, got one on the meta device "
                             f"(shape {tuple(x.shape)}, no data)")
        raise ValueError(f"{name}: expected a tensor on the CPU or a CUDA device, got one on {x.device}")


def check_device(device: object, name: str = "device") -> torch.device:
    """Check a device argument (a ``torch.device`` or a string such as ``"cuda:1"``) and return it as a
    ``torch.device``: the library renders with warp, on the CPU or a CUDA device only (not ``mps``, ``xpu``,
    ``meta``, ...), and this names such a device before torch or warp fails on it. A ``"cpu:N"`` comes back
    as ``cpu`` (torch puts every CPU tensor there). Whether a CUDA device is present is not checked here.

    Raises:
        ValueError: ``device`` is no device, or one of another type; the message names ``name`` and ``device``.
    """
    try:
        dev = torch.device(device)
    except (RuntimeError, TypeError) as e:
        raise ValueError(f"{name}: expected a torch device such as 'cpu' or 'cuda', got {device!r} ({e})") from None
    if dev.type not in ("cpu", "cuda"):
        raise ValueError(f"{name}: expected the CPU or a CUDA device, got {dev}")
    return torch.device("cpu") if dev.type == "cpu" else dev


def check_same_device(tensors: dict[str, torch.Tensor], device: torch.device | None = None) -> torch.device:
    """Check that all tensors live on one device (``device`` if given) and return it."""
    items = [(n, t) for n, t in tensors.items() if t is not None]
    if device is None:
        device = items[0][1].device
    for n, t in items:
        if t.device != torch.device(device):
            listing = ", ".join(f"{k} on {v.device}" for k, v in items)
            raise ValueError(f"{n}: expected a tensor on {device}, got one on {t.device} ({listing})")
    return torch.device(device)


def check_intrinsics(K: torch.Tensor, name: str = "K") -> None:
    """Check a pinhole intrinsics tensor ``(..., 3, 3)``: finite, positive focal lengths, last row 0 0 1."""
    check_shape(K, ("...", 3, 3), name)
    check_float(K, name)
    if _TRUSTED.get():
        return
    check_finite(K, name)
    fx, fy = K[..., 0, 0], K[..., 1, 1]
    if bool((fx <= 0).any()) or bool((fy <= 0).any()):
        raise ValueError(
            f"{name}: expected positive focal lengths K[..., 0, 0] and K[..., 1, 1], "
            f"got fx min {fx.min().item():.6g}, fy min {fy.min().item():.6g}"
        )
    last = K[..., 2, :]
    want = torch.tensor([0.0, 0.0, 1.0], dtype=K.dtype, device=K.device)
    if not bool(torch.allclose(last, want.expand_as(last), atol=1e-6)):
        raise ValueError(f"{name}: expected the last row to be (0, 0, 1), got {last.reshape(-1, 3)[0].tolist()}")


def check_rotation(R: torch.Tensor, name: str, atol: float | None = None) -> None:
    """Check that ``R (..., 3, 3)`` holds proper rotations: R R^T = I and det R = +1 within ``atol``.

    The default tolerance is 1e-4 for float32 and 1e-8 for float64.
    """
    check_shape(R, ("...", 3, 3), name)
    if _TRUSTED.get():
        return
    if atol is None:
        atol = 1e-8 if R.dtype == torch.float64 else 1e-4
    eye = torch.eye(3, dtype=R.dtype, device=R.device)
    ortho = (R @ R.transpose(-1, -2) - eye).abs().amax(dim=(-1, -2))
    det = torch.linalg.det(R)
    worst = ortho.max().item() if ortho.numel() else 0.0
    if worst > atol or bool(((det - 1).abs() > atol * 10).any()):
        raise ValueError(
            f"{name}: expected rotation matrices (R R^T = I, det R = 1), got max |R R^T - I| = {worst:.3g}, "
            f"det in [{det.min().item():.6g}, {det.max().item():.6g}]"
        )


def _fmt(spec: Sequence[str | int]) -> str:
    return "(" + ", ".join(str(s) for s in spec) + ")"
