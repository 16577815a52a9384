"""Per-element kernels for the network: a convolution's bias and its LeakyReLU in one pass, and the input stack
written in channels_last order in one pass, or straight into the padded space-to-depth layout of conv1's
stride-1 form (``stack_nhwc_kernel``).

cuDNN returns a convolution without its bias, and torch then adds the bias in a broadcast kernel that cannot
vectorise over a channels_last tensor, before LeakyReLU reads and writes the whole activation again. Here both
happen in one read and one write. ``x`` and ``y`` are the activations flattened in memory order (NCHW or
NHWC); ``inner`` is the distance between two channels in that order (H * W for NCHW, 1 for NHWC), so channel
``(i // inner) % channels`` of element ``i``. The arithmetic is in the bias' type (float32 for bfloat16 and
float16 activations), rounded once to the activation's type on the store.

Each thread takes ``per_thread`` elements, ``elem_step`` apart, the first at ``thread_step`` times its index, so
the channel's integer division and remainder are paid once per ``per_thread`` elements instead of once per
element. Two layouts of the work (the caller, ``deepim_warp.fused``, picks one and ``per_thread`` dividing the
element count):

- strided (``thread_step`` 1, ``elem_step`` the thread count, ``channel_step`` 0): neighbouring threads take
  neighbouring elements at every step, so each load and store of a warp is one contiguous run (coalesced), and
  all of a thread's elements lie one whole number of channel periods apart (the thread count a multiple of
  ``channels`` for NHWC, of ``inner * channels`` for NCHW): one channel, one bias a thread;
- consecutive (``thread_step`` = ``per_thread``, ``elem_step`` 1): a thread takes a run of neighbours that share
  one channel (NCHW: ``inner`` a multiple of ``per_thread``; ``channel_step`` 0) or run through consecutive
  channels (NHWC: ``channels`` a multiple of it; ``channel_step`` 1), so a warp's load touches 32 runs
  ``per_thread`` elements apart: where the strided layout does not divide (NCHW with a batch not a multiple of
  ``per_thread``).

(With one element a thread, the H100 profile of a batch-64 refinement had this kernel at 17.6 ms for its 40
calls; reading and writing the activations once should take about 4 ms at the H100's memory bandwidth, an
estimate from their sizes.)
"""

from typing import Any

import warp as wp

vec6i = wp.types.vector(length=6, dtype=wp.int32)
vec6f = wp.types.vector(length=6, dtype=wp.float32)


@wp.kernel
def bias_leaky_relu_kernel(
    x: wp.array(dtype=Any),
    bias: wp.array(dtype=Any),
    inner: int,
    channels: int,
    slope: Any,
    per_thread: int,
    thread_step: int,
    elem_step: int,
    channel_step: int,
    y: wp.array(dtype=Any),
):
    i0 = wp.tid() * thread_step
    c = (i0 // inner) % channels
    for k in range(per_thread):
        i = i0 + k * elem_step
        v = bias.dtype(x[i]) + bias[c + k * channel_step]
        if v < bias.dtype(0.0):
            v = v * slope
        y[i] = y.dtype(v)


@wp.func
def _stack_part(p: wp.array(dtype=wp.float32), c: int, shift: float, b: int, r0: int, c0: int, h: int, w: int,
                block: int, y: Any, base: int):
    for k in range(c):
        for dy in range(block):
            for dx in range(block):
                r = r0 + dy
                col = c0 + dx
                v = float(0.0)  # the convolution's zero padding (of the shifted stack)
                if r >= 0 and r < h and col >= 0 and col < w:
                    v = p[((b * c + k) * h + r) * w + col] + shift
                y[base + (k * block + dy) * block + dx] = y.dtype(v)


@wp.kernel
def stack_nhwc_kernel(
    p0: wp.array(dtype=wp.float32),
    p1: wp.array(dtype=wp.float32),
    p2: wp.array(dtype=wp.float32),
    p3: wp.array(dtype=wp.float32),
    p4: wp.array(dtype=wp.float32),
    p5: wp.array(dtype=wp.float32),
    channels: vec6i,
    shifts: vec6f,
    h: int,
    w: int,
    block: int,
    pad: int,
    hh: int,
    wh: int,
    y: wp.array(dtype=Any),
):
    """The network input stack in NHWC order from up to six float32 NCHW parts (``channels[j]`` of part ``j``,
    0 for none), each plus ``shifts[j]``, rounded once to ``y``'s type; one thread an output pixel, its channels
    stored together (the parts' planes read coalesced).

    ``block`` 1 (``pad`` 0, ``(hh, wh) = (h, w)``): the plain stack, ``y`` ``(b, h, w, C)``. ``block`` 2: the
    stack zero-padded by ``pad`` before (the rest after) with each 2x2 block of pixels made one pixel of 4x the
    channels, conv1's space-to-depth input: ``y`` ``(b, hh, wh, 4 C)``, channel ``4 c + 2 dy + dx`` of output
    pixel ``(i, j)`` holding input channel ``c`` at row ``2 i + dy - pad``, column ``2 j + dx - pad``
    (``F.pixel_unshuffle``'s order)."""
    q = wp.tid()  # output pixel (b * hh + i) * wh + j
    b = q // (hh * wh)
    ij = q - b * hh * wh
    i = ij // wh
    j = ij - i * wh
    r0 = block * i - pad
    c0 = block * j - pad
    n = block * block  # output channels per input channel
    total = channels[0] + channels[1] + channels[2] + channels[3] + channels[4] + channels[5]
    base = q * n * total
    _stack_part(p0, channels[0], shifts[0], b, r0, c0, h, w, block, y, base)
    base += n * channels[0]
    _stack_part(p1, channels[1], shifts[1], b, r0, c0, h, w, block, y, base)
    base += n * channels[1]
    _stack_part(p2, channels[2], shifts[2], b, r0, c0, h, w, block, y, base)
    base += n * channels[2]
    _stack_part(p3, channels[3], shifts[3], b, r0, c0, h, w, block, y, base)
    base += n * channels[3]
    _stack_part(p4, channels[4], shifts[4], b, r0, c0, h, w, block, y, base)
    base += n * channels[4]
    _stack_part(p5, channels[5], shifts[5], b, r0, c0, h, w, block, y, base)
