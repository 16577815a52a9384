"""deepim_warp.fused: the bias + LeakyReLU kernel against torch's separate add and LeakyReLU (float64 for the
gradient), on warp's CPU kernels here and on CUDA where a GPU is present; the space-to-depth form of a
stride-2 convolution against the convolution itself (float64, values and gradients)."""

from __future__ import annotations

import pytest
import torch
import torch.nn.functional as F
from torch import nn

from deepim_warp.fused import bias_leaky_relu, conv_leaky_relu, space_to_depth_conv, space_to_depth_input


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


@pytest.mark.parametrize("shape", [(2, 16, 3, 5), (2, 12, 4, 6), (1, 8, 1, 1), (3, 6, 2, 2), (2, 32, 5, 3)])
@pytest.mark.parametrize("fmt", [torch.contiguous_format, torch.channels_last])
@pytest.mark.parametrize("strided", [True, False])
def test_several_elements_per_thread(device, gen, shape, fmt, strided, monkeypatch):
    # Shapes whose channel runs take 8, 4, 2 and 1 elements per thread, in both memory layouts and both layouts
    # of the work (strided where it divides, else consecutive runs): every element once, with its own channel.
    import deepim_warp.fused as fused

    monkeypatch.setattr(fused, "STRIDED", strided)
    x = torch.randn(*shape, generator=gen).to(device).contiguous(memory_format=fmt)
    b = torch.randn(shape[1], generator=gen).to(device)
    torch.testing.assert_close(bias_leaky_relu(x, b, 0.1), _reference(x, b, 0.1), rtol=0, atol=0)
    n, c, h, w = shape
    assert fused.per_thread(x.numel(), 1, c) == {16: 8, 12: 4, 8: 8, 6: 2, 32: 8}[c]
    assert fused.per_thread(x.numel(), h * w, c) == {15: 1, 24: 8, 1: 8, 4: 4}[h * w]  # 1x1: both layouts are one
    # Strided: a thread count that is a whole number of channel periods (NHWC: the largest power of two up to 8
    # dividing N * H * W; NCHW: dividing N).
    assert fused.per_thread_strided(x.numel(), 1, c) == {30: 2, 48: 8, 1: 1, 12: 4}[n * h * w]
    assert fused.per_thread_strided(x.numel(), h * w, c) == {2: 2, 1: 1, 3: 1}[n]


def test_the_network_activations_take_the_strided_layout():
    # A batch-64 encoder activation in channels_last (refinement at 480x640: conv1's output): 8 elements a
    # thread, neighbouring threads on neighbouring elements, one channel a thread.
    from deepim_warp.fused import work_layout

    numel = 64 * 240 * 320 * 64
    assert work_layout(numel, 1, 64) == (8, 1, numel // 8, 0)
    assert work_layout(3 * 5 * 5 * 7, 5 * 7, 5) == (1, 1, 1, 0)  # (3, 5, 5, 7) NCHW: odd batch and plane, one a thread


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


def test_float64_keeps_the_slope_in_float64(device, gen):
    # The negative branch in float64 multiplies by the slope as given, not by its float32 rounding.
    x = torch.randn(2, 3, 4, 5, generator=gen, dtype=torch.float64).to(device)
    b = torch.randn(3, generator=gen, dtype=torch.float64).to(device)
    torch.testing.assert_close(bias_leaky_relu(x, b, 0.1), F.leaky_relu(x + b[:, None, None], 0.1), rtol=0, atol=0)


def test_bad_input_is_named():
    x = torch.zeros(2, 3, 4, 4)
    with pytest.raises(ValueError, match=r"bias: expected shape \(3,\)"):
        bias_leaky_relu(x, torch.zeros(4), 0.1)
    with pytest.raises(ValueError, match=r"x: expected an \(N, C, H, W\)"):
        bias_leaky_relu(x[0], torch.zeros(3), 0.1)
    with pytest.raises(TypeError, match="x: expected float32"):
        bias_leaky_relu(x.to(torch.int32), torch.zeros(3), 0.1)
    with pytest.raises(ValueError, match="slope: expected a number >= 0"):  # its backward could not run
        bias_leaky_relu(x, torch.zeros(3), -0.1)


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


@pytest.mark.parametrize("k", [7, 5, 3])
@pytest.mark.parametrize("fmt", [torch.contiguous_format, torch.channels_last])
def test_space_to_depth_conv_equals_the_strided_conv_in_float64(gen, k, fmt):
    conv = nn.Conv2d(8, 6, k, stride=2, padding=k // 2).double().to(memory_format=fmt)
    nn.init.normal_(conv.bias)
    x = torch.randn(2, 8, 10, 14, generator=gen, dtype=torch.float64).contiguous(memory_format=fmt).requires_grad_()
    g = torch.randn(2, 6, 5, 7, generator=gen, dtype=torch.float64)
    y = space_to_depth_conv(conv, x)
    assert y.shape == (2, 6, 5, 7) and y.is_contiguous(memory_format=fmt)
    ref = conv(x)
    torch.testing.assert_close(y, ref, rtol=1e-12, atol=1e-12)
    got = torch.autograd.grad(y, (x, conv.weight, conv.bias), g)
    want = torch.autograd.grad(ref, (x, conv.weight, conv.bias), g)
    for a, b in zip(got, want, strict=True):
        torch.testing.assert_close(a, b, rtol=1e-12, atol=1e-12)
    no_bias = space_to_depth_conv(conv, x, bias=False)
    torch.testing.assert_close(no_bias, ref - conv.bias[:, None, None], rtol=1e-12, atol=1e-12)


def test_space_to_depth_input_layout(gen):
    """Channel 4c + 2p + q of output pixel (m, n) is input pixel (2m + p - r - 1, 2n + q - r - 1) of channel c."""
    x = torch.randn(1, 2, 4, 6, generator=gen)
    z = space_to_depth_input(x, 3)  # r = 1: padded 2 before, 0 after
    assert z.shape == (1, 8, 3, 4)
    for c in range(2):
        for p in range(2):
            for q in range(2):
                for m in range(3):
                    for n in range(4):
                        i, j = 2 * m + p - 2, 2 * n + q - 2
                        want = x[0, c, i, j] if 0 <= i < 4 and 0 <= j < 6 else 0.0
                        assert z[0, 4 * c + 2 * p + q, m, n] == want
    torch.testing.assert_close(space_to_depth_input(x.contiguous(memory_format=torch.channels_last), 3), z)


def test_space_to_depth_bad_input_is_named():
    x = torch.zeros(1, 8, 10, 14)
    with pytest.raises(ValueError, match=r"conv: expected an odd square kernel, stride 2"):
        space_to_depth_conv(nn.Conv2d(8, 4, 3, stride=1, padding=1), x)
    with pytest.raises(ValueError, match=r"conv: expected an odd square kernel"):
        space_to_depth_conv(nn.Conv2d(8, 4, 4, stride=2, padding=2), x)
    with pytest.raises(ValueError, match=r"x: expected an even height and width, got 9 x 14"):
        space_to_depth_conv(nn.Conv2d(8, 4, 7, stride=2, padding=3), x[..., :9, :])


@pytest.mark.parametrize("sizes", [((30, 40), (480, 640)), ((6, 8), (96, 128)), ((7, 5), (45, 13)),
                                   ((12, 16), (5, 7)), ((1, 1), (3, 4)), ((4, 4), (4, 4))])
def test_bilinear_resize_equals_interpolate_in_float64(device, gen, sizes):
    # Up 16x (the auxiliary heads), up by a non-integer factor, down, from one pixel, the identity.
    from deepim_warp.fused import bilinear_resize

    (h, w), (H, W) = sizes
    x = torch.randn(2, 3, h, w, generator=gen, dtype=torch.float64).to(device).requires_grad_()
    g = torch.randn(2, 3, H, W, generator=gen, dtype=torch.float64).to(device)
    want = F.interpolate(x, size=(H, W), mode="bilinear", align_corners=False)
    got = bilinear_resize(x, (H, W))
    assert got.dtype == torch.float64 and got.shape == (2, 3, H, W)
    torch.testing.assert_close(got, want, rtol=0, atol=1e-12)
    (g_want,), (g_got,) = torch.autograd.grad(want, x, g), torch.autograd.grad(got, x, g)
    torch.testing.assert_close(g_got, g_want, rtol=0, atol=1e-12)


def test_bilinear_resize_is_float32_under_autocast(device, gen):
    from deepim_warp.fused import bilinear_resize

    x = torch.randn(2, 3, 6, 8, generator=gen).to(device, torch.bfloat16).contiguous(memory_format=torch.channels_last)
    with torch.autocast(device.type, dtype=torch.bfloat16):
        y = bilinear_resize(x, (96, 128))
    assert y.dtype == torch.float32
    torch.testing.assert_close(y, F.interpolate(x.float(), size=(96, 128), mode="bilinear", align_corners=False),
                               rtol=1e-6, atol=1e-6)


def test_bilinear_resize_bad_input_is_named():
    from deepim_warp.fused import bilinear_resize

    with pytest.raises(ValueError, match=r"x: expected a \(B, C, h, w\)"):
        bilinear_resize(torch.zeros(3, 4, 4), (8, 8))
    with pytest.raises(TypeError, match="x: expected a float tensor"):
        bilinear_resize(torch.zeros(1, 1, 4, 4, dtype=torch.int64), (8, 8))
    with pytest.raises(ValueError, match=r"size: expected two sizes >= 1, got \(0, 8\)"):
        bilinear_resize(torch.zeros(1, 1, 4, 4), (0, 8))


def _stack_parts(gen, b=2, h=5, w=7, chans=(3, 3, 1, 1), device="cpu"):
    return [torch.rand(b, c, h, w, generator=gen).to(device) for c in chans]


@pytest.mark.parametrize("dtype", [torch.float32, torch.bfloat16, torch.float16])
@pytest.mark.parametrize("chans", [(3, 3, 1, 1), (3, 3, 1, 1, 1, 1)])
def test_stack_channels_last_equals_the_torch_writes(device, gen, dtype, chans):
    # The kernel (on warp's CPU here, on CUDA where a GPU is present) against stack_input's torch path: the
    # same values, rounded once.
    from deepim_warp.fused import stack_channels_last
    from deepim_warp.network import stack_input

    parts = _stack_parts(gen, chans=chans, device=device)
    shifts = [-0.5] * 4 + [0.0] * (len(chans) - 4)
    got = stack_channels_last(parts, dtype, shifts)
    want = stack_input(parts, channels_last=True, dtype=dtype, shifts=shifts)
    assert got.dtype == dtype and got.shape == want.shape and got.is_contiguous(memory_format=torch.channels_last)
    assert torch.equal(got, want)
    assert torch.equal(got[:, 3:6], (parts[1] - 0.5).to(dtype))  # the second part, shifted, in its channels


@pytest.mark.parametrize("dtype", [torch.float32, torch.bfloat16])
@pytest.mark.parametrize("k", [3, 7])
def test_stack_channels_last_writes_the_space_to_depth_layout(device, gen, dtype, k):
    # The kernel's padded 2x2-block layout against the torch stack rearranged by space_to_depth_input.
    from deepim_warp.fused import stack_channels_last
    from deepim_warp.network import stack_input

    parts = _stack_parts(gen, h=6, w=10, device=device)
    shifts = [-0.5, -0.5, 0.25, 0.0]
    got = stack_channels_last(parts, dtype, shifts, space_to_depth=k)
    want = space_to_depth_input(stack_input(parts, channels_last=True, dtype=dtype, shifts=shifts), k)
    r = k // 2
    assert got.shape == (2, 32, (6 + 2 * r) // 2, (10 + 2 * r) // 2) and got.dtype == dtype
    assert got.is_contiguous(memory_format=torch.channels_last)
    assert torch.equal(got, want)
    # the padding is zero, not the shift: the first output row holds the stack's rows -r-1 and -r; the next one
    # starts with the stack's first row (at offset 1 in 2x2 block order for r odd: rows -r+1, -r+2 -> k=3: 0, 1)
    assert torch.equal(got[:, :, 0], torch.zeros_like(got[:, :, 0]))
    i, dy = divmod(r + 1, 2)  # where the stack's row 0 lands: output row i, block row dy
    assert torch.equal(got[0, 4 * 3 + 2 * dy + 1, i, 2], (parts[1][0, 0, 0, 2 * 2 + 1 - r - 1] - 0.5).to(dtype))


def test_stack_channels_last_declines_what_it_cannot_write(device, gen):
    from deepim_warp.fused import stack_channels_last

    parts = _stack_parts(gen, device=device)
    zero = [0.0] * 4
    assert stack_channels_last(parts, torch.float64, zero) is None  # no float64 overload
    assert stack_channels_last([*parts[:3], parts[3] > 0.5], torch.float32, zero) is None  # a bool part
    nhwc = parts[0].contiguous(memory_format=torch.channels_last)
    assert stack_channels_last([nhwc, *parts[1:]], torch.float32, zero) is None  # not NCHW
    assert stack_channels_last(parts, torch.float32, zero, space_to_depth=7) is None  # odd width (7)
    even = _stack_parts(gen, h=6, w=8, device=device)
    assert stack_channels_last(even, torch.float32, zero, space_to_depth=4) is None  # an even kernel size
    assert stack_channels_last(parts + parts[:3], torch.float32, zero + [0.0] * 3) is None  # 7 parts
    assert stack_channels_last([*parts[:3], parts[3][:, :, :4]], torch.float32, zero) is None  # another size
    grad = parts[0].clone().requires_grad_()
    assert stack_channels_last([grad, *parts[1:]], torch.float32, zero) is None  # the kernel has no backward
    with torch.no_grad():
        assert stack_channels_last([grad, *parts[1:]], torch.float32, zero) is not None


def test_grad_requiring_input_allocates_no_warp_gradient(device, gen, monkeypatch):
    # Inside the autograd Function x still requires grad; wrapping it as it is made warp allocate (and zero) a
    # gradient buffer the size of x in every forward, and needs warp initialised before the first wrap (a
    # fresh process failed). The kernel is given detached arrays, after warp is set up.
    import warp as wp

    import deepim_warp.fused as fused

    events = []
    zeros, from_torch, warp_device = wp.zeros, fused.wp.from_torch, fused.warp_device
    monkeypatch.setattr(wp, "zeros", lambda *a, **k: events.append("zeros") or zeros(*a, **k))
    monkeypatch.setattr(fused.wp, "from_torch", lambda *a, **k: events.append("wrap") or from_torch(*a, **k))
    monkeypatch.setattr(fused, "warp_device", lambda *a: events.append("init") or warp_device(*a))
    x = torch.randn(2, 4, 3, 5, generator=gen).to(device).requires_grad_()
    b = torch.randn(4, generator=gen).to(device).requires_grad_()
    g = torch.randn(2, 4, 3, 5, generator=gen).to(device)
    for inp in (x, x * 1.0):  # a leaf, and an activation (a conv's output in the network)
        y = bias_leaky_relu(inp, b, 0.1)
        assert "zeros" not in events and events[0] == "init" and "wrap" in events, events
        events.clear()
        ref = F.leaky_relu(x + b[:, None, None], 0.1)
        torch.testing.assert_close(y, ref, rtol=0, atol=0)
        got = torch.autograd.grad(y, (x, b), g)
        want = torch.autograd.grad(ref, (x, b), g)
        for a_, r_ in zip(got, want):
            torch.testing.assert_close(a_, r_)
    assert x.grad is None
