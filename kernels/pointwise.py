"""Per-element kernels for the network: a convolution's bias and its LeakyReLU in one pass.

cuDNN returns a convolution without its bias, and torch then adds the bias in a broadcast kernel that cannot
vectorise over a channels_last tensor, before LeakyReLU reads and writes the whole activation again. Here both
happen in one read and one write. ``x`` and ``y`` are the activations flattened in memory order (NCHW or
NHWC); ``inner`` is the distance between two channels in that order (H * W for NCHW, 1 for NHWC), so channel
``(i // inner) % channels`` of element ``i``. The arithmetic is in the bias' type (float32 for bfloat16 and
float16 activations), rounded once to the activation's type on the store.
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
    y: wp.array(dtype=Any),
):
    i = wp.tid()
    v = bias.dtype(x[i]) + bias[(i // inner) % channels]
    if v < bias.dtype(0.0):
        v = v * bias.dtype(slope)
    y[i] = y.dtype(v)
