"""conv1 of the network (7x7, stride 2, on the 8-channel input stack) computed three ways, timed on its own.

cuDNN runs a convolution of few input channels far below the GPU's rate: in the tenth session's H100 profile of
a batch-64 refinement, conv1 took 11.0 of the network's 37.7 ms (see benchmarks/RESULTS.md). This script times,
for the network's input sizes and widths, in bf16 and channels_last as the network runs on CUDA:

- ``direct``: the convolution as the network runs it (``conv._conv_forward`` without the bias, which
  :func:`deepim_warp.fused.conv_leaky_relu` adds in its LeakyReLU pass);
- ``s2d``: :func:`deepim_warp.fused.space_to_depth_conv`, the same sum as a 4x4 stride-1 convolution over
  32 channels, including its padding and rearrangement of the input and the weight;
- ``s2d_conv``: only that stride-1 convolution, on an input rearranged beforehand (what writing the input
  stack straight into that layout would leave);

each as a forward pass without gradients (refinement) and as forward + backward with the weight's gradient
(training; the input needs none). Before timing, each variant's output is compared with ``direct`` (largest
difference relative to the output's largest value). Prints a table and writes JSON. Example::

    python benchmarks/conv1.py --batch 16 64 --json out/conv1.json
"""

from __future__ import annotations

import argparse
import json

import torch
import torch.nn.functional as F
from torch import nn

from deepim_warp.bench import machine, size_arg, timeit
from deepim_warp.files import atomic_write
from deepim_warp.fused import space_to_depth_conv, space_to_depth_input, space_to_depth_weight

VARIANTS = ("direct", "s2d", "s2d_conv")


def _ops(conv: nn.Conv2d, x: torch.Tensor) -> dict[str, callable]:
    z = space_to_depth_input(x, 7)
    wt = space_to_depth_weight(conv.weight).detach().requires_grad_()
    return {
        "direct": lambda: conv._conv_forward(x, conv.weight, None),
        "s2d": lambda: space_to_depth_conv(conv, x, bias=False),
        "s2d_conv": lambda: F.conv2d(z, wt),
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    ap.add_argument("--batch", type=int, nargs="+", default=[16, 64])
    ap.add_argument("--input-sizes", type=size_arg, nargs="+", default=[(480, 640), (192, 256)])
    ap.add_argument("--widths", type=int, nargs="+", default=[64, 32], help="conv1 output channels (width 1, 0.5)")
    ap.add_argument("--dtype", default=None, choices=["bfloat16", "float32"],
                    help="default: bfloat16 on CUDA (the network's autocast type), float32 on the CPU")
    ap.add_argument("--repeats", type=int, default=20)
    ap.add_argument("--json", default=None)
    args = ap.parse_args()
    for name in ("batch", "widths"):
        bad = [v for v in getattr(args, name) if v < 1]
        if bad:
            ap.error(f"--{name}: expected positive integers, got {bad}")
    device = torch.device(args.device)
    dtype = getattr(torch, args.dtype or ("bfloat16" if device.type == "cuda" else "float32"))
    torch.backends.cudnn.benchmark = True  # as in training and refinement
    rows = []
    print(f"# conv1 (7x7/2, 8 input channels), {dtype}, channels_last, on {machine(device)}")
    print(f"| input | batch | width | pass | {' | '.join(f'{v} ms' for v in VARIANTS)} | max rel. diff |")
    print(f"| --- | ---: | ---: | --- | {' | '.join('---:' for _ in VARIANTS)} | ---: |")
    for h, w in args.input_sizes:
        for b in args.batch:
            for width in args.widths:
                g = torch.Generator(device="cpu").manual_seed(0)
                conv = nn.Conv2d(8, width, 7, stride=2, padding=3)
                with torch.no_grad():
                    conv.weight.copy_(torch.randn(conv.weight.shape, generator=g) * 0.05)
                conv = conv.to(device, dtype).to(memory_format=torch.channels_last)
                x = torch.rand(b, 8, h, w, generator=g).to(device, dtype).contiguous(memory_format=torch.channels_last)
                ops = _ops(conv, x)
                with torch.no_grad():
                    ref = ops["direct"]().float()
                    diff = max(float((ops[v]().float() - ref).abs().max()) for v in VARIANTS[1:])
                    diff /= float(ref.abs().max())
                for pass_ in ("forward", "forward+backward"):
                    ms = {}
                    for v in VARIANTS:
                        fn = ops[v]
                        if pass_ == "forward":
                            def run(fn=fn):
                                with torch.no_grad():
                                    fn()
                        else:
                            def run(fn=fn):
                                fn().float().sum().backward()
                        ms[v] = 1e3 * timeit(run, device, args.repeats, warmup=3)
                    conv.zero_grad(set_to_none=True)
                    row = {"input": f"{h}x{w}", "batch": b, "width": width, "pass": pass_, "dtype": str(dtype),
                           **{f"{v}_ms": ms[v] for v in VARIANTS}, "max_rel_diff": diff,
                           "device": str(device), "machine": machine(device)}
                    rows.append(row)
                    print(f"| {h}x{w} | {b} | {width} | {pass_} | "
                          f"{' | '.join(f'{ms[v]:.3f}' for v in VARIANTS)} | {diff:.1e} |", flush=True)
                    if args.json:  # rewritten after every row, atomically: a run cut short keeps its rows
                        atomic_write(args.json, lambda tmp: tmp.write_text(json.dumps(rows, indent=1)))


if __name__ == "__main__":
    main()
