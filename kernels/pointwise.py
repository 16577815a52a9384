"""Per-element kernels for the network: a convolution's bias and its LeakyReLU in one pass.

cuDNN returns a convolution without its bias, and torch then adds the bias in a broadcast kernel that cannot
vectorise over a channels_last tensor, before LeakyReLU reads and writes the whole activation again. Here both
happen in one read and one write. ``x`` and ``y`` are the activations flattened in memory order (NCHW or
NHWC); ``inner`` is the distance between two channels in that order (H * W for NCHW, 1 for NHWC), so channel
``(i // inner) % channels`` of element ``i``. The arithmetic is in the bias' type (float32 for bfloat16 and
float16 activations), rounded once to the activation's type on the store.

Each thread takes ``per_thread`` consecutive elements, which the caller picks so that they share one channel
(NCHW: ``inner`` a multiple of it) or run through consecutive channels (NHWC: ``channels`` a multiple of it;
``channel_step`` 1), and so that it divides the element count: the channel's integer division and remainder are
then paid once per ``per_thread`` elements instead of once per element. (With one element a thread, the H100
profile of a batch-64 refinement had this kernel at 17.6 ms for its 40 calls, where reading and writing the
activations once takes about 4 ms.)
"""

from typing import Any

import warp as wp


@wp.kernel
def bias_leaky_relu_kernel(
    x: wp.array(dtype=Any),
    bias: wp.array(dtype=Any),
    inner: int,
    channels: int,
    slope: float,
    per_thread: int,
    channel_step: int,
    y: wp.array(dtype=Any),
):
    i0 = wp.tid() * per_thread
    c = (i0 // inner) % channels
    for k in range(per_thread):
        v = bias.dtype(x[i0 + k]) + bias[c + k * channel_step]
        if v < bias.dtype(0.0):
            v = v * bias.dtype(slope)
        y[i0 + k] = y.dtype(v)
