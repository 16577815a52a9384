"""deepim_warp.fused: the bias + LeakyReLU kernel against torch's separate add and LeakyReLU (float64 for the
gradient), on warp's CPU kernels here and on CUDA where a GPU is present."""

from __future__ import annotations

import pytest
import torch
import torch.nn.functional as F
from torch import nn

from deepim_warp.fused import bias_leaky_relu, conv_leaky_relu


def _reference(x: torch.Tensor, b: torch.Tensor, slope: float) -> torch.Tensor:
    """The sum in float32 (float64 for float64), rounded once, as the kernel does."""
    acc = torch.float64 if x.dtype == torch.float64 else torch.float32
    return F.leaky_relu(x.to(acc) + b.to(acc)[:, None, None], slope).to(x.dtype)


@pytest.mark.parametrize("dtype", [torch.float32, torch.bfloat16, torch.float16])
@pytest.mark.parametrize("fmt", [torch.contiguous_format, torch.channels_last])
def test_matches_torch_bias_add_and_leaky_relu(device, gen, dtype, fmt):
    x = torch.randn(3, 5, 4, 6, generator=gen).to(device=device, dtype=dtype).contiguous(memory_format=fmt)
    b = torch.randn(5, generator=gen).to(device)
    y = bias_leaky_relu(x, b, 0.1)
    assert y.dtype == dtype and y.shape == x.shape and y.is_contiguous(memory_format=fmt)
    torch.testing.assert_close(y, _reference(x, b, 0.1), rtol=0, atol=0)
    assert (y < 0).any() and (y > 0).any()  # both branches ran


def test_an_odd_layout_is_handled(device, gen):
    x = torch.randn(2, 6, 3, 4, generator=gen).to(device)[:, ::2]  # every other channel: neither NCHW nor NHWC
    b = torch.randn(3, generator=gen).to(device)
    torch.testing.assert_close(bias_leaky_relu(x, b, 0.2), _reference(x, b, 0.2), rtol=0, atol=0)


def test_gradient_matches_torch_in_float64(device, gen):
    x = torch.randn(2, 4, 3, 5, generator=gen, dtype=torch.float64).to(device).contiguous(
        memory_format=torch.channels_last).requires_grad_()
    b = torch.randn(4, generator=gen, dtype=torch.float64).to(device).requires_grad_()
    g = torch.randn(2, 4, 3, 5, generator=gen, dtype=torch.float64).to(device)
    gx, gb = torch.autograd.grad(bias_leaky_relu(x, b, 0.1), (x, b), g)
    rx, rb = torch.autograd.grad(F.leaky_relu(x + b[:, None, None], 0.1), (x, b), g)
    torch.testing.assert_close(gx, rx, rtol=1e-12, atol=1e-12)
    torch.testing.assert_close(gb, rb, rtol=1e-12, atol=1e-12)


def test_bad_input_is_named():
    x = torch.zeros(2, 3, 4, 4)
    with pytest.raises(ValueError, match=r"bias: expected shape \(3,\)"):
        bias_leaky_relu(x, torch.zeros(4), 0.1)
    with pytest.raises(ValueError, match=r"x: expected an \(N, C, H, W\)"):
        bias_leaky_relu(x[0], torch.zeros(3), 0.1)
    with pytest.raises(TypeError, match="x: expected float32"):
        bias_leaky_relu(x.to(torch.int32), torch.zeros(3), 0.1)


@pytest.mark.parametrize("kind", ["conv", "deconv"])
def test_conv_leaky_relu_on_cuda_matches_the_modules(cuda_device, gen, kind):
    torch.manual_seed(0)
    conv = (nn.Conv2d(8, 16, 5, stride=2, padding=2) if kind == "conv"
            else nn.ConvTranspose2d(8, 16, 4, stride=2, padding=1)).to(cuda_device)
    nn.init.normal_(conv.bias)
    x = torch.randn(4, 8, 24, 32, generator=gen).to(cuda_device).contiguous(memory_format=torch.channels_last)
    conv = conv.to(memory_format=torch.channels_last)
    torch.testing.assert_close(conv_leaky_relu(conv, x, 0.1), F.leaky_relu(conv(x), 0.1), rtol=1e-5, atol=1e-5)
    with torch.autocast("cuda", dtype=torch.bfloat16):
        y, ref = conv_leaky_relu(conv, x, 0.1), F.leaky_relu(conv(x), 0.1)
    assert y.dtype == torch.bfloat16
    torch.testing.assert_close(y.float(), ref.float(), rtol=2e-2, atol=2e-2)  # torch adds the bias in bf16
