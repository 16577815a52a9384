"""Fused network operations: ``leaky_relu(conv(x) + bias)`` with the bias added inside the activation pass.

On CUDA, :func:`conv_leaky_relu` runs the convolution without its bias and adds the bias in the LeakyReLU's
own pass over the output (``deepim_warp.kernels.pointwise``), instead of torch's separate broadcast add;
measured on one H100 the separate bias adds took 8.7 of the 55.8 ms of a batch-64 refinement (see
benchmarks/RESULTS.md). On the CPU it is the plain ``F.leaky_relu(conv(x))`` (warp's CPU kernels run on one
thread). The gradient is LeakyReLU's, taken from the output (for a positive slope the output is negative
exactly where the input is), and the bias' gradient is its sum over batch and pixels.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
import warp as wp
from torch import nn

from deepim_warp.kernels.pointwise import bias_leaky_relu_kernel
from deepim_warp.warp_runtime import warp_device, warp_stream

__all__ = ["bias_leaky_relu", "conv_leaky_relu"]

_WP = {torch.float32: wp.float32, torch.float64: wp.float64, torch.float16: wp.float16, torch.bfloat16: wp.bfloat16}


def _bias_dtype(x_dtype: torch.dtype) -> torch.dtype:
    """The arithmetic (and bias) type for activations of ``x_dtype``."""
    return torch.float64 if x_dtype == torch.float64 else torch.float32


# Every overload declared up front, so the kernel module compiles once (a later overload would rebuild it).
_OVERLOADS = {
    dt: wp.overload(bias_leaky_relu_kernel, {"x": wp.array(dtype=_WP[dt]), "bias": wp.array(dtype=_WP[_bias_dtype(dt)]),
                                             "y": wp.array(dtype=_WP[dt])})
    for dt in _WP
}


def _flat(x: torch.Tensor) -> tuple[torch.Tensor, int] | None:
    """``x`` (N, C, H, W) flattened in memory order, with the distance between its channels; None when it is
    in neither NCHW nor NHWC order."""
    h, w = x.shape[-2:]
    if x.is_contiguous():
        return x.view(-1), h * w
    if x.is_contiguous(memory_format=torch.channels_last):
        return x.permute(0, 2, 3, 1).reshape(-1), 1
    return None


def _launch(x: torch.Tensor, bias: torch.Tensor, slope: float) -> torch.Tensor:
    fx = _flat(x)
    if fx is None:  # an odd layout: make it NCHW first
        x = x.contiguous()
        fx = _flat(x)
    xf, inner = fx
    y = torch.empty_like(x)  # keeps x's memory format
    yf, _ = _flat(y)
    b = bias.detach().to(_bias_dtype(x.dtype)).contiguous()
    if xf.numel():
        wp.launch(
            _OVERLOADS[x.dtype],
            dim=xf.numel(),
            inputs=[
                wp.from_torch(xf, return_ctype=True),
                wp.from_torch(b, return_ctype=True),
                inner,
                x.shape[1],
                float(slope),
                wp.from_torch(yf, return_ctype=True),
            ],
            device=warp_device(x.device),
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
    return _BiasLeakyReLU.apply(x, bias, float(slope))


def conv_leaky_relu(conv: nn.Conv2d | nn.ConvTranspose2d, x: torch.Tensor, slope: float) -> torch.Tensor:
    """``F.leaky_relu(conv(x), slope)``; on CUDA with the bias added in the activation pass."""
    if not x.is_cuda or conv.bias is None:
        return F.leaky_relu(conv(x), slope)
    if isinstance(conv, nn.ConvTranspose2d):
        out = F.conv_transpose2d(x, conv.weight, None, conv.stride, conv.padding, conv.output_padding, conv.groups,
                                 conv.dilation)
    else:
        out = conv._conv_forward(x, conv.weight, None)
    return bias_leaky_relu(out, conv.bias, slope)
