"""Two of the network's memory-bound passes, timed alone: the bias + LeakyReLU after each encoder convolution,
the bilinear upsampling of the auxiliary heads, and the input stack.

The thirteenth session's H100 profiles (benchmarks/RESULTS.md) put the fused bias + LeakyReLU warp kernel, one
element a thread, at 17.6 ms of a batch-64 refinement (40 calls), and ``F.interpolate``'s backward pass for the
auxiliary heads at 45 ms of a 220 ms training step. This script times, on the activations' real shapes (bf16,
channels_last on CUDA, as the network runs them):

1. ``bias + LeakyReLU`` over the ten encoder activations of one forward pass, summed:
   - ``torch``: ``F.leaky_relu(x + bias[:, None, None])``, torch's broadcast add and its activation;
   - ``warp x1``: :func:`deepim_warp.fused.bias_leaky_relu` with one element a thread (the thirteenth session's);
   - ``warp runs``: up to :data:`deepim_warp.fused.PER_THREAD` consecutive elements a thread (the twelfth
     session's, :data:`deepim_warp.fused.STRIDED` off);
   - ``warp``: up to that many elements a thread, strided so that a warp's loads are coalesced (the default);
   and the effective bandwidth of each (one read and one write of the activations).
2. the auxiliary heads' upsampling, 3 channels from 1/16 of the input to the input size, forward + backward:
   - ``interpolate``: ``F.interpolate(bilinear)`` on the bf16 maps, as under autocast before;
   - ``interpolate f32``: the same on float32 maps;
   - ``matmul``: :func:`deepim_warp.fused.bilinear_resize` (the default), two matrix products.

3. the network's input stack (observed and rendered RGB, two masks: float32 NCHW parts -> bf16 channels_last,
   centred), as refinement and training write it every iteration:
   - ``torch``: one strided torch write per part (``network.stack_input`` without the kernel);
   - ``kernel``: :func:`deepim_warp.fused.stack_channels_last` (the default on CUDA);
   - ``torch s2d``: the torch writes, then rearranged into conv1's space-to-depth layout
     (:func:`deepim_warp.fused.space_to_depth_input`, what ``conv1_space_to_depth`` did before);
   - ``kernel s2d``: the kernel writing that layout itself (``space_to_depth=7``, what
     ``DeepIMNet.make_input`` does with ``conv1_space_to_depth``).

Every variant is compared with the first one before timing. Prints two tables and writes JSON. Example::

    python benchmarks/pointwise.py --batch 64 16 --json out/pointwise.json
"""

from __future__ import annotations

import argparse
import json

import torch
import torch.nn.functional as F

import deepim_warp.fused as fused
import deepim_warp.network as network
from deepim_warp.bench import machine, size_arg, timeit
from deepim_warp.files import atomic_write
from deepim_warp.network import _ENCODER

_SLOPE = 0.1


def _shapes(b: int, h: int, w: int, width: float) -> list[tuple[int, int, int, int]]:
    """The encoder's activation shapes at input ``h x w`` (each stride-2 layer halves, rounding up)."""
    out = []
    for _, _k, s, c in _ENCODER:
        if s == 2:
            h, w = (h + 1) // 2, (w + 1) // 2
        out.append((b, max(1, round(c * width)), h, w))
    return out


def _bias_act(variant: str):
    if variant == "torch":
        return lambda x, b: F.leaky_relu(x + b.to(x.dtype)[:, None, None], _SLOPE)

    def run(x, b, n=1 if variant == "warp x1" else fused.PER_THREAD, strided=variant == "warp"):
        saved = fused.PER_THREAD, fused.STRIDED
        fused.PER_THREAD, fused.STRIDED = n, strided
        try:
            return fused.bias_leaky_relu(x, b, _SLOPE)
        finally:
            fused.PER_THREAD, fused.STRIDED = saved
    return run


def _upsample(variant: str, size):
    if variant == "matmul":
        return lambda x: fused.bilinear_resize(x, size)
    if variant == "interpolate f32":
        return lambda x: F.interpolate(x.float(), size=size, mode="bilinear", align_corners=False)
    return lambda x: F.interpolate(x, size=size, mode="bilinear", align_corners=False)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    ap.add_argument("--batch", type=int, nargs="+", default=[64, 16])
    ap.add_argument("--input-sizes", type=size_arg, nargs="+", default=[(480, 640), (192, 256)])
    ap.add_argument("--widths", type=float, nargs="+", default=[1.0, 0.5], help="the network's width multipliers")
    ap.add_argument("--repeats", type=int, default=20)
    ap.add_argument("--json", default=None)
    args = ap.parse_args()
    if any(b < 1 for b in args.batch) or any(not w > 0 for w in args.widths) or args.repeats < 1:
        ap.error("--batch and --repeats: expected positive integers; --widths: positive numbers")
    device = torch.device(args.device)
    dtype = torch.bfloat16 if device.type == "cuda" else torch.float32
    fmt = torch.channels_last if device.type == "cuda" else torch.contiguous_format
    g = torch.Generator().manual_seed(0)
    result = {"machine": machine(device), "dtype": str(dtype), "bias_act": [], "upsample": []}

    def dump():
        if args.json:  # rewritten after every row, atomically: a run cut short keeps its rows
            atomic_write(args.json, lambda tmp: tmp.write_text(json.dumps(result, indent=1)))

    acts = ("torch", "warp x1", "warp runs", "warp")
    print(f"# bias + LeakyReLU over the 10 encoder activations of one forward pass, {dtype}, on {machine(device)}")
    cols = [f"{v} ms" for v in acts] + [f"{v} GB/s" for v in acts]
    print(f"| input | batch | width | MB | {' | '.join(cols)} | max diff |")
    print("| --- | ---: | ---: | ---: |" + " ---: |" * (2 * len(acts) + 1))
    for h, w in args.input_sizes:
        for b in args.batch:
            for width in args.widths:
                xs = [torch.randn(s, generator=g).to(device, dtype).contiguous(memory_format=fmt)
                      for s in _shapes(b, h, w, width)]
                bs = [torch.randn(x.shape[1], generator=g).to(device) for x in xs]
                fns = {v: _bias_act(v) for v in acts}
                with torch.no_grad():
                    ref = [fns["torch"](x, bb).float() for x, bb in zip(xs, bs, strict=True)]
                    diff = max(float((fns[v](x, bb).float() - r).abs().max())
                               for v in acts[1:] for x, bb, r in zip(xs, bs, ref, strict=True))
                del ref
                mb = 2 * sum(x.numel() * x.element_size() for x in xs) / 1e6  # one read, one write
                ms = {}
                for v in acts:
                    def run(fn=fns[v], xs=xs, bs=bs):
                        with torch.no_grad():
                            for x, bb in zip(xs, bs, strict=True):
                                fn(x, bb)
                    ms[v] = 1e3 * timeit(run, device, args.repeats, warmup=3)
                row = {"input": [h, w], "batch": b, "width": width, "MB": mb, "max_diff": diff,
                       **{f"{v}_ms": ms[v] for v in acts}}
                result["bias_act"].append(row)
                print(f"| {h}x{w} | {b} | {width:g} | {mb:.0f} | {' | '.join(f'{ms[v]:.3f}' for v in acts)} | "
                      f"{' | '.join(f'{mb / ms[v]:.0f}' for v in acts)} | {diff:.1e} |", flush=True)
                dump()
                del xs, run

    ups = ("interpolate", "interpolate f32", "matmul")
    print(f"\n# auxiliary heads' upsampling, 3 channels from 1/16 to the input size, forward + backward, on "
          f"{machine(device)}")
    print(f"| input | batch | {' | '.join(f'{v} ms' for v in ups)} | max rel. diff |")
    print("| --- | ---: |" + " ---: |" * (len(ups) + 1))
    for h, w in args.input_sizes:
        for b in args.batch:
            lo = torch.randn(b, 3, (h + 15) // 16, (w + 15) // 16, generator=g).to(device, dtype)
            lo.requires_grad_()
            fns = {v: _upsample(v, (h, w)) for v in ups}
            with torch.no_grad():
                ref = fns["interpolate"](lo).float()
                diff = max(float((fns[v](lo).float() - ref).abs().max()) for v in ups[1:]) / float(ref.abs().max())
            del ref
            ms = {}
            for v in ups:
                def run(fn=fns[v], lo=lo):
                    fn(lo).float().square().mean().backward()
                ms[v] = 1e3 * timeit(run, device, args.repeats, warmup=3)
            row = {"input": [h, w], "batch": b, "max_rel_diff": diff, **{f"{v}_ms": ms[v] for v in ups}}
            result["upsample"].append(row)
            print(f"| {h}x{w} | {b} | {' | '.join(f'{ms[v]:.3f}' for v in ups)} | {diff:.1e} |", flush=True)
            dump()

    stacks = ("torch", "kernel", "torch s2d", "kernel s2d")
    print(f"\n# the input stack, 4 float32 parts (3, 3, 1, 1 channels) -> {dtype} channels_last, on {machine(device)}")
    print(f"| input | batch | MB | {' | '.join(f'{v} ms' for v in stacks)} | equal |")
    print("| --- | ---: | ---: |" + " ---: |" * len(stacks) + " --- |")
    result["stack"] = []
    for h, w in args.input_sizes:
        for b in args.batch:
            parts = [torch.rand(b, c, h, w, generator=g).to(device) for c in (3, 3, 1, 1)]
            shifts = [-0.5] * 4

            def stack(variant, parts=parts, shifts=shifts):
                k = 7 if variant.endswith("s2d") else 0
                if variant.startswith("kernel"):
                    return fused.stack_channels_last(parts, dtype, shifts, space_to_depth=k)
                kernel, network.stack_channels_last = network.stack_channels_last, lambda *a: None
                try:  # stack_input's torch writes (and the torch rearrangement)
                    return network.stack_input(parts, channels_last=True, dtype=dtype, shifts=shifts,
                                               space_to_depth=k)
                finally:
                    network.stack_channels_last = kernel
            equal = (torch.equal(stack("torch"), stack("kernel"))
                     and torch.equal(stack("torch s2d"), stack("kernel s2d")))
            mb = sum(p.numel() * 4 for p in parts) / 1e6 + 8 * b * h * w * torch.finfo(dtype).bits / 8 / 1e6
            ms = {v: 1e3 * timeit(lambda v=v: stack(v), device, args.repeats, warmup=3) for v in stacks}
            result["stack"].append({"input": [h, w], "batch": b, "MB": mb, "equal": equal,
                                    **{f"{v}_ms": ms[v] for v in stacks}})
            print(f"| {h}x{w} | {b} | {mb:.0f} | {' | '.join(f'{ms[v]:.3f}' for v in stacks)} | {equal} |", flush=True)
            dump()
            del parts


if __name__ == "__main__":
    main()
