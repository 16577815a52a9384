"""Fused network operations: ``leaky_relu(conv(x) + bias)`` with the bias added inside the activation pass.

On CUDA, :func:`conv_leaky_relu` runs the convolution without its bias and adds the bias in the LeakyReLU's
own pass over the output (``deepim_warp.kernels.pointwise``), instead of torch's separate broadcast add;
measured on one H100 the separate bias adds took 8.7 of the 55.8 ms of a batch-64 refinement (see
benchmarks/RESULTS.md). On the CPU it is the plain ``F.leaky_relu(conv(x))`` (warp's CPU kernels run on one
thread). The gradient is LeakyReLU's, taken from the output (for a positive slope the output is negative
exactly where the input is), and the bias' gradient is its sum over batch and pixels.

:func:`space_to_depth_conv` computes a stride-2 convolution (conv1's 7x7/2 on the 8-channel input) as the
equal stride-1 convolution over 2x2 pixel blocks made channels (4x4 over 32 channels for conv1), for cuDNN,
which runs few-channel strided convolutions far below the GPU's rate (11.0 of the network's 37.7 ms in the
same profile went to conv1); ``DeepIMNet.conv1_space_to_depth`` uses it.
"""

from __future__ import annotations

import functools

import torch
import torch.nn.functional as F
import warp as wp
from torch import nn

from deepim_warp.kernels.pointwise import bias_leaky_relu_kernel, stack_nhwc_kernel, vec6f, vec6i
from deepim_warp.warp_runtime import warp_device, warp_stream

__all__ = ["bias_leaky_relu", "bilinear_resize", "conv_leaky_relu", "space_to_depth_conv", "space_to_depth_input",
           "space_to_depth_layout", "space_to_depth_weight", "stack_channels_last"]

_WP = {torch.float32: wp.float32, torch.float64: wp.float64, torch.float16: wp.float16, torch.bfloat16: wp.bfloat16}


def _bias_dtype(x_dtype: torch.dtype) -> torch.dtype:
    """The arithmetic (and bias) type for activations of ``x_dtype``."""
    return torch.float64 if x_dtype == torch.float64 else torch.float32


# Every overload declared up front, so the kernel module compiles once (a later overload would rebuild it).
_OVERLOADS = {
    dt: wp.overload(bias_leaky_relu_kernel, {"x": wp.array(dtype=_WP[dt]), "bias": wp.array(dtype=_WP[_bias_dtype(dt)]),
                                             "slope": _WP[_bias_dtype(dt)], "y": wp.array(dtype=_WP[dt])})
    for dt in _WP
}

_STACK_DTYPES = (torch.float32, torch.bfloat16, torch.float16)
_STACK_OVERLOADS = {dt: wp.overload(stack_nhwc_kernel, {"y": wp.array(dtype=_WP[dt])}) for dt in _STACK_DTYPES}
STACK_MAX_PARTS = 6
"""The most parts :func:`stack_channels_last` takes."""


def stack_channels_last(parts: list[torch.Tensor], dtype: torch.dtype, shifts: list[float],
                        space_to_depth: int = 0) -> torch.Tensor | None:
    """``torch.cat([p + s for p, s in zip(parts, shifts)], 1)`` in channels_last memory and ``dtype``, written by
    one warp kernel (one thread a pixel, its channels stored together), or None where the kernel does not apply:
    more than :data:`STACK_MAX_PARTS` parts, a part that is not a contiguous (NCHW) float32 tensor of the same
    batch, height, width and device as the first, a part that wants a gradient, or ``dtype`` not float32,
    bfloat16 or float16. torch writes a channels_last slice with a strided, unvectorised kernel; in the thirteenth
    session's H100 profile of a batch-64 refinement the four parts' writes took 4.6 ms (0.29 ms each).

    ``space_to_depth=k`` (an odd kernel size, conv1's 7) writes that stack straight into the layout of
    :func:`space_to_depth_input` ``(stack, k)`` instead: zero-padded, each 2x2 block of pixels one pixel of 4x
    the channels, channels_last, the same values (an even height and width needed, else None). The
    rearrangement then costs no pass of its own: in the thirteenth session's H100 timing of conv1 at 480x640,
    batch 64, it was 1.0 of the space-to-depth form's 1.8 ms forward (``benchmarks/conv1.py``)."""
    if not parts or len(parts) > STACK_MAX_PARTS or dtype not in _STACK_DTYPES:
        return None
    b, _, h, w = parts[0].shape
    dev = parts[0].device
    if any(p.dim() != 4 or p.dtype != torch.float32 or not p.is_contiguous() or p.device != dev
           or p.shape[0] != b or p.shape[2:] != (h, w) for p in parts):
        return None
    if torch.is_grad_enabled() and any(p.requires_grad for p in parts):  # the kernel has no backward
        return None
    if space_to_depth and (space_to_depth % 2 == 0 or h % 2 or w % 2):
        return None
    chans = [p.shape[1] for p in parts]
    c = sum(chans)
    pad = STACK_MAX_PARTS - len(parts)
    device = warp_device(dev)  # initialises warp, before any from_torch
    arrays = [wp.from_torch(p.detach().view(-1), requires_grad=False, return_ctype=True) for p in parts]
    arrays += [arrays[0]] * pad  # unused (0 channels)
    if space_to_depth:  # 2x2 blocks of the padded stack
        block, (before, hh, wh) = 2, space_to_depth_layout(h, w, space_to_depth)
    else:
        block, before, hh, wh = 1, 0, h, w
    y = torch.empty(b, block * block * c, hh, wh, dtype=dtype, device=dev, memory_format=torch.channels_last)
    if y.numel() == 0:
        return y
    wp.launch(
        _STACK_OVERLOADS[dtype],
        dim=b * hh * wh,
        inputs=[*arrays, vec6i(*(chans + [0] * pad)), vec6f(*([float(v) for v in shifts] + [0.0] * pad)),
                h, w, block, before, hh, wh, wp.from_torch(y.permute(0, 2, 3, 1).reshape(-1), return_ctype=True)],
        device=device,
        stream=warp_stream(dev),
    )
    return y


def _flat(x: torch.Tensor) -> tuple[torch.Tensor, int] | None:
    """``x`` (N, C, H, W) flattened in memory order, with the distance between its channels; None when it is
    in neither NCHW nor NHWC order."""
    h, w = x.shape[-2:]
    if x.is_contiguous():
        return x.view(-1), h * w
    if x.is_contiguous(memory_format=torch.channels_last):
        return x.permute(0, 2, 3, 1).reshape(-1), 1
    return None


PER_THREAD = 8
"""The most elements one thread of the bias + LeakyReLU kernel takes (see ``deepim_warp.kernels.pointwise``)."""


STRIDED = True
"""Let the bias + LeakyReLU kernel take its elements strided (coalesced) where that layout divides; False: always
consecutive runs (the twelfth session's kernel; ``benchmarks/pointwise.py`` times both)."""


def per_thread(numel: int, inner: int, channels: int) -> int:
    """Elements per thread for the bias + LeakyReLU kernel laid out as consecutive runs: the largest power of two
    up to :data:`PER_THREAD` that divides the run of elements sharing one channel (NCHW, ``inner`` > 1) or the
    channel count (NHWC, ``inner`` 1), and so the element count."""
    run = channels if inner == 1 else inner
    return _most_per_thread(lambda n: run % n == 0 and numel % n == 0)


def per_thread_strided(numel: int, inner: int, channels: int) -> int:
    """Elements per thread for the kernel's strided layout: the largest power of two up to :data:`PER_THREAD`
    that divides ``numel`` into a thread count that is a whole number of channel periods (``inner * channels``
    elements), so each thread's elements share one channel; 1 where none does."""
    return _most_per_thread(lambda n: numel % n == 0 and (numel // n) % (inner * channels) == 0)


def _most_per_thread(fits) -> int:
    """The largest power of two up to :data:`PER_THREAD` for which ``fits(n)``, else 1."""
    n = PER_THREAD
    while n > 1 and not fits(n):
        n //= 2
    return n


def work_layout(numel: int, inner: int, channels: int) -> tuple[int, int, int, int]:
    """How the kernel covers ``numel`` elements: ``(per_thread, thread_step, elem_step, channel_step)``, strided
    (coalesced, see ``deepim_warp.kernels.pointwise``) where that takes at least as many elements a thread as
    consecutive runs do and :data:`STRIDED` is on, else consecutive runs."""
    n = per_thread(numel, inner, channels)
    ns = per_thread_strided(numel, inner, channels)
    if STRIDED and ns >= n and ns > 1:
        return ns, 1, numel // ns, 0
    return n, n, 1, int(inner == 1)


def _launch(x: torch.Tensor, bias: torch.Tensor, slope: float) -> torch.Tensor:
    # Detached: inside the autograd Function's forward ``x`` still says requires_grad, and ``wp.from_torch`` of
    # such a tensor allocates a warp gradient buffer the size of ``x`` (and needs warp initialised first).
    # The kernel has no warp-side backward; the Function's backward is torch's.
    x = x.detach()
    fx = _flat(x)
    if fx is None:  # an odd layout: make it NCHW first
        x = x.contiguous()
        fx = _flat(x)
    xf, inner = fx
    y = torch.empty_like(x)  # keeps x's memory format
    yf, _ = _flat(y)
    b = bias.detach().to(_bias_dtype(x.dtype)).contiguous()
    if xf.numel():
        device = warp_device(x.device)  # initialises warp, before any from_torch
        n, thread_step, elem_step, channel_step = work_layout(xf.numel(), inner, x.shape[1])
        wp.launch(
            _OVERLOADS[x.dtype],
            dim=xf.numel() // n,
            inputs=[
                wp.from_torch(xf, requires_grad=False, return_ctype=True),
                wp.from_torch(b, requires_grad=False, return_ctype=True),
                inner,
                x.shape[1],
                _WP[_bias_dtype(x.dtype)](float(slope)),  # in the arithmetic's type: float64 keeps all its digits
                n,
                thread_step,
                elem_step,
                channel_step,
                wp.from_torch(yf, requires_grad=False, return_ctype=True),
            ],
            device=device,
            stream=warp_stream(x.device),
        )
    return y


class _BiasLeakyReLU(torch.autograd.Function):
    @staticmethod
    def forward(ctx, x: torch.Tensor, bias: torch.Tensor, slope: float) -> torch.Tensor:
        y = _launch(x, bias, slope)
        ctx.save_for_backward(y)
        ctx.slope = slope
        ctx.bias_dtype = bias.dtype
        return y

    @staticmethod
    def backward(ctx, g: torch.Tensor):
        (y,) = ctx.saved_tensors
        gx = torch.ops.aten.leaky_relu_backward(g, y, ctx.slope, True)  # from the output: same sign as the input
        gb = None
        if ctx.needs_input_grad[1]:
            gb = gx.sum((0, 2, 3), dtype=torch.promote_types(gx.dtype, torch.float32)).to(ctx.bias_dtype)
        return gx, gb, None


def bias_leaky_relu(x: torch.Tensor, bias: torch.Tensor, slope: float) -> torch.Tensor:
    """``F.leaky_relu(x + bias[:, None, None], slope)`` for an ``(N, C, H, W)`` ``x`` in one warp kernel pass
    (any device warp runs on; differentiable in ``x`` and ``bias``). The result has ``x``'s dtype and memory
    format; the sum is formed in float32 (float64 for a float64 ``x``) and rounded once."""
    if x.dim() != 4:
        raise ValueError(f"x: expected an (N, C, H, W) tensor, got shape {tuple(x.shape)}")
    if x.dtype not in _WP:
        raise TypeError(f"x: expected float32, float64, float16 or bfloat16, got {x.dtype}")
    if bias.shape != (x.shape[1],):
        raise ValueError(
            f"bias: expected shape ({x.shape[1]},) for x of {x.shape[1]} channels, got {tuple(bias.shape)}"
        )
    if not float(slope) >= 0:  # the gradient is taken from the output's sign, which a negative slope flips
        raise ValueError(f"slope: expected a number >= 0, got {slope!r}")
    return _BiasLeakyReLU.apply(x, bias, float(slope))


def conv_leaky_relu(conv: nn.Conv2d | nn.ConvTranspose2d, x: torch.Tensor, slope: float,
                    space_to_depth: bool = False, prepared: bool = False) -> torch.Tensor:
    """``F.leaky_relu(conv(x), slope)``; on CUDA with the bias added in the activation pass. ``space_to_depth``:
    compute the convolution (a stride-2 ``nn.Conv2d``) with :func:`space_to_depth_conv` (``prepared``: on ``x``
    rearranged already)."""
    if not x.is_cuda or conv.bias is None:
        return F.leaky_relu(space_to_depth_conv(conv, x, prepared=prepared) if space_to_depth else conv(x), slope)
    if space_to_depth:
        out = space_to_depth_conv(conv, x, bias=False, prepared=prepared)
    elif isinstance(conv, nn.ConvTranspose2d):
        out = F.conv_transpose2d(x, conv.weight, None, conv.stride, conv.padding, conv.output_padding, conv.groups,
                                 conv.dilation)
    else:
        out = conv._conv_forward(x, conv.weight, None)
    return bias_leaky_relu(out, conv.bias, slope)


def space_to_depth_layout(h: int, w: int, kernel: int) -> tuple[int, int, int]:
    """The geometry of :func:`space_to_depth_input`'s layout for an ``h x w`` input (even) and an odd ``kernel``
    ``k``: ``(before, hh, wh)``, the zero padding before the first row and column (``k // 2 + 1``; ``k // 2 - 1``
    after the last) and the height and width of the rearranged input, ``(h + k - 1) / 2`` and ``(w + k - 1) / 2``.
    One definition for the torch rearrangement, the input stack's kernel writing the same layout, and the
    network's check of what it is given."""
    r = kernel // 2
    return r + 1, (h + 2 * r) // 2, (w + 2 * r) // 2


def space_to_depth_input(x: torch.Tensor, kernel: int) -> torch.Tensor:
    """``(b, c, h, w)`` -> ``(b, 4c, (h + k - 1) / 2, (w + k - 1) / 2)``: ``x`` padded by ``k // 2 + 1`` before
    and ``k // 2 - 1`` after, each 2x2 block of pixels made one pixel of 4x the channels (channel ``4c + 2p + q``
    holds row offset ``p``, column offset ``q`` of channel ``c``, ``F.pixel_unshuffle``'s order), in the memory
    format of ``x``: the input of :func:`space_to_depth_conv`'s stride-1 convolution."""
    b, c, h, w = x.shape
    if h % 2 or w % 2:
        raise ValueError(f"x: expected an even height and width, got {h} x {w}")
    before, hh, wh = space_to_depth_layout(h, w, kernel)
    after = 2 * hh - h - before
    xp = F.pad(x, (before, after, before, after))  # (b, c, 2 hh, 2 wh)
    if not _channels_last(x):
        return F.pixel_unshuffle(xp, 2)
    # NHWC memory: (b, hh, 2, wh, 2, c) -> (b, hh, wh, c, 2, 2), i.e. channels_last (b, 4c, hh, wh)
    nhwc = xp.permute(0, 2, 3, 1).contiguous().view(b, hh, 2, wh, 2, c)
    return nhwc.permute(0, 1, 3, 5, 2, 4).reshape(b, hh, wh, 4 * c).permute(0, 3, 1, 2)


def space_to_depth_weight(weight: torch.Tensor) -> torch.Tensor:
    """``(o, c, k, k)`` (odd ``k``) -> ``(o, 4c, (k + 1) / 2, (k + 1) / 2)``: zero-padded in front to ``k + 1`` and
    rearranged as :func:`space_to_depth_input` rearranges the input (differentiable), in ``weight``'s memory
    format."""
    o, c, k, _ = weight.shape
    kh = (k + 1) // 2
    wt = F.pad(weight, (1, 0, 1, 0)).view(o, c, kh, 2, kh, 2).permute(0, 1, 3, 5, 2, 4).reshape(o, 4 * c, kh, kh)
    return wt.contiguous(memory_format=torch.channels_last) if _channels_last(weight) else wt


def _channels_last(x: torch.Tensor) -> bool:
    return x.is_contiguous(memory_format=torch.channels_last) and not x.is_contiguous()


def space_to_depth_conv(conv: nn.Conv2d, x: torch.Tensor, bias: bool = True, prepared: bool = False) -> torch.Tensor:
    """``conv(x)`` for a stride-2 convolution with an odd kernel ``k`` and "same" padding ``k // 2`` (conv1's
    7x7/2), computed as a stride-1 convolution with a ``(k + 1) / 2`` kernel over ``4 * C`` channels.

    The input is padded and rearranged by :func:`space_to_depth_input` (each 2x2 block of pixels one pixel of 4x
    the channels) and the weight the same way by :func:`space_to_depth_weight`. The two convolutions are the
    same sum over the same products, so the result equals ``conv(x)`` to rounding, with gradients for ``x``,
    the weight and the bias. It exists because cuDNN runs a few-channel stride-2 convolution far below the
    GPU's rate (``benchmarks/conv1.py`` times the two); the result has the memory format of ``x``.
    ``bias=False`` leaves the bias out (for :func:`conv_leaky_relu`'s fused pass). ``prepared``: ``x`` is the
    rearranged input already (``space_to_depth_input(x, k)``, or :func:`stack_channels_last` with
    ``space_to_depth=k``, which writes it in the input stack's own pass).
    """
    k, pad = conv.kernel_size[0], conv.padding
    if (conv.kernel_size != (k, k) or k % 2 == 0 or conv.stride != (2, 2) or pad != (k // 2, k // 2)
            or conv.dilation != (1, 1) or conv.groups != 1 or conv.padding_mode != "zeros"):
        raise ValueError(f"conv: expected an odd square kernel, stride 2, padding k // 2, no dilation or groups; got "
                         f"kernel {conv.kernel_size}, stride {conv.stride}, padding {pad}, dilation {conv.dilation}, "
                         f"groups {conv.groups}, padding_mode {conv.padding_mode!r}")
    if prepared and x.shape[1] != 4 * conv.in_channels:
        raise ValueError(f"x: expected the rearranged input of {4 * conv.in_channels} channels (prepared=True), got "
                         f"{x.shape[1]}")
    xs = x if prepared else space_to_depth_input(x, k)
    return F.conv2d(xs, space_to_depth_weight(conv.weight), conv.bias if bias else None)


def bilinear_resize(x: torch.Tensor, size: tuple[int, int]) -> torch.Tensor:
    """``F.interpolate(x, size, mode="bilinear", align_corners=False)`` as two matrix products, in float32 (float64
    for a float64 ``x``) whatever the autocast state; differentiable in ``x``.

    Bilinear resizing is separable: ``y = A_h @ x @ A_w^T`` per image and channel, with ``A_h`` ``(H, h)`` and
    ``A_w`` ``(W, w)`` holding each output row's (column's) two weights, the ones ``F.interpolate`` computes
    (source index ``(i + 0.5) * in / out - 0.5``, clamped at 0 and at the last input pixel). The products give
    the same sums to rounding. Their gradient is two more products, where ``F.interpolate``'s backward adds each
    output pixel's gradient into its four inputs with atomic adds: upsampling the auxiliary heads' 1/16-scale
    maps to 480x640 makes 256 output pixels add into every input one, and in the H100 training profile those
    atomics took 45 ms of a 220 ms step (batch 64, ``benchmarks/RESULTS.md``).

    Args:
        x: ``(B, C, h, w)`` float.
        size: ``(H, W)``, the output size.
    """
    if x.dim() != 4:
        raise ValueError(f"x: expected a (B, C, h, w) tensor, got shape {tuple(x.shape)}")
    if not x.is_floating_point():
        raise TypeError(f"x: expected a float tensor, got {x.dtype}")
    H, W = (int(v) for v in size)
    if H < 1 or W < 1:
        raise ValueError(f"size: expected two sizes >= 1, got {tuple(size)}")
    b, c, h, w = x.shape
    dt = torch.promote_types(x.dtype, torch.float32)
    a_h, a_w = _resize_matrix(h, H, x.device, dt), _resize_matrix(w, W, x.device, dt)
    with torch.autocast(x.device.type, enabled=False):
        y = a_h @ (x.to(dt).reshape(b * c, h, w) @ a_w.T)  # the narrow product first: (bc, h, W), then (bc, H, W)
    return y.view(b, c, H, W)


@functools.lru_cache(maxsize=64)
def _resize_matrix(n_in: int, n_out: int, device: torch.device, dtype: torch.dtype) -> torch.Tensor:
    """``(n_out, n_in)``: the weights of bilinear resizing along one axis, ``align_corners=False`` (cached)."""
    src = ((torch.arange(n_out, dtype=torch.float64) + 0.5) * (n_in / n_out) - 0.5).clamp(min=0)
    i0 = src.floor().long().clamp(max=n_in - 1)
    i1 = (i0 + 1).clamp(max=n_in - 1)
    lam = src - i0
    rows = torch.arange(n_out)
    a = torch.zeros(n_out, n_in, dtype=torch.float64)
    a.index_put_((rows, i0), 1 - lam, accumulate=True)
    a.index_put_((rows, i1), lam, accumulate=True)
    return a.to(device=device, dtype=dtype)
