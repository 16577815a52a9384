"""Benchmark of ``deepim_warp.refine``: latency and throughput, split into render / zoom / network / update.

For each batch size (objects refined together in one ``refine`` call, all in one image) the script times
whole calls of ``refine(..., iters=N)`` and reads the per-phase seconds that refine itself reports through its
``profile=`` dict (CUDA is synchronised at each phase boundary only while profiling, so the phase split
comes from profiled calls and the headline latency from unprofiled ones, the two alternating). Phases:

- ``prepare``: input checks, conversion and transfer (once per call);
- ``render``: the render into the crop;
- ``zoom``: the projected vertices' bounds, zoom box, crop intrinsics, resampling of the observed image;
- ``network``: building the input stack and the forward pass (bf16 autocast on CUDA; channels_last weights);
- ``update``: the disentangled update (``delta_to_pose``) and the update sizes.

The network is a randomly initialised ``DeepIMNet`` of the chosen width and input size (timing needs no trained
weights; the bundled ones are much smaller than the paper's network) with small random head
weights, so that poses move and every iteration renders a new pose. The object is a procedural sphere
(``--subdivisions``) or any mesh file (``--mesh``), seen by a VGA-like camera (LINEMOD's focal length, scaled
to ``--image-size``) at 0.5 - 0.9 m.

Examples::

    python benchmarks/refine.py --device cpu --width-mult 0.25 --input-size 192x256 --json cpu.json
    python benchmarks/refine.py --device cuda --json h100.json           # 480x640, full width, batches 1/16/64
"""

from __future__ import annotations

import argparse
import functools
import json
import math
import platform
import statistics
import time

import torch
import warp as wp

from deepim_warp.bench import profiler_options, size_arg
from deepim_warp.files import atomic_write
from deepim_warp.geometry import euler_to_rotation_matrix
from deepim_warp.mesh import load_mesh, make_sphere
from deepim_warp.network import DeepIMNet, NetworkConfig, count_parameters
from deepim_warp.refine import PHASES, refine

# Targets from issue 4 (480x640, full width, one H100): a reference for the printed table, not a result.
TARGET_LATENCY_MS_1x4 = 8.0
TARGET_OBJECT_ITERS_PER_S = 1200 * 4


def _batches(text: str) -> list[int]:
    try:
        values = [int(v) for v in text.split(",") if v.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated ints such as 1,16,64, got {text!r}") from None
    if not values or min(values) < 1:
        raise argparse.ArgumentTypeError(f"expected positive batch sizes, got {text!r}")
    return values


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu", help="cpu or cuda")
    p.add_argument("--iters", type=int, default=4, help="refinement iterations per call (default 4)")
    p.add_argument("--batch", type=_batches, default=[1, 16, 64], help="objects per call, e.g. 1,16,64")
    p.add_argument("--width-mult", type=float, default=1.0, help="network width multiplier (1.0 = paper)")
    p.add_argument("--input-size", type=size_arg, default=(480, 640),
                   help="network input HxW, multiples of 32 (default 480x640)")
    p.add_argument("--image-size", type=size_arg, default=(480, 640), help="observed image HxW (default 480x640)")
    p.add_argument("--mesh", default=None, help="a mesh file (trimesh-readable); default: a sphere")
    p.add_argument("--mesh-units", default="auto", choices=["auto", "m", "mm", "cm"], help="units of --mesh")
    p.add_argument("--subdivisions", type=int, default=4, help="icosphere subdivisions of the default mesh")
    p.add_argument("--repeats", type=int, default=10, help="timed calls per batch size")
    p.add_argument("--warmup", type=int, default=2, help="untimed calls per batch size first")
    p.add_argument("--amp", choices=["auto", "on", "off"], default="auto",
                   help="bf16 autocast for the network: auto = on for CUDA, off for CPU")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--json", default=None,
                   help='write the results to this JSON file, rewritten after every batch size ("complete": false '
                        'until the last)')
    p.add_argument("--count-ops", action="store_true",
                   help="count the torch operators one call at the smallest batch dispatches (torch.profiler), "
                        "views and metadata excluded: each is a kernel launch on CUDA, so this device-independent "
                        "count bounds the per-call launch overhead")
    p.add_argument("--cuda-graph", action="store_true",
                   help="also time refine(..., cuda_graph=True) (the loop captured as one CUDA graph and replayed; "
                        "on the CPU the same fixed-shape loop runs eagerly): the 'graph' columns")
    p.add_argument("--conv1-s2d", action="store_true",
                   help="with --cuda-graph: time the graph path again with conv1 computed as a space-to-depth "
                        "convolution (DeepIMNet.conv1_space_to_depth; the same result, see benchmarks/conv1.py)")
    p.add_argument("--cprofile", default=None,
                   help="also write a Python profile (cProfile, by cumulative and by own time) of one call at "
                        "the smallest batch to this text file: where host-side overhead goes")
    p.add_argument("--kernel-profile", default=None,
                   help="also write the device kernels of one call at the largest batch (torch.profiler, sorted by "
                        "their own device time; the default path and, with --cuda-graph, one graph replay) to this "
                        "text file: which kernels the time outside the network goes to")
    return p


def _scene(batch: int, image_size: tuple[int, int], gen: torch.Generator):
    """One camera, ``batch`` objects spread over the image, 0.5 - 0.9 m away, random rotations."""
    H, W = image_size
    f = 572.4 * W / 640  # LINEMOD's focal length, scaled to the image width
    K = torch.tensor([[f, 0.0, (W - 1) / 2], [0.0, f, (H - 1) / 2], [0.0, 0.0, 1.0]])
    z = 0.5 + 0.4 * torch.rand(batch, generator=gen, dtype=torch.float64)
    # Centres uniformly inside the middle 70% of the image.
    u = (torch.rand(batch, generator=gen, dtype=torch.float64) - 0.5) * 0.7 * W
    v = (torch.rand(batch, generator=gen, dtype=torch.float64) - 0.5) * 0.7 * H
    T = torch.eye(4, dtype=torch.float64).repeat(batch, 1, 1)
    angles = (torch.rand(batch, 3, generator=gen, dtype=torch.float64) - 0.5) * 2 * math.pi
    T[:, :3, :3] = euler_to_rotation_matrix(angles)
    T[:, 0, 3], T[:, 1, 3], T[:, 2, 3] = u / f * z, v / f * z, z
    image = torch.rand(3, H, W, generator=gen)
    return image, K, T.float()


# Operators that only make views or read metadata (no kernel on CUDA); nested dispatches are counted once
# through their innermost compute operator where torch.profiler reports both.
_NO_KERNEL = {
    "aten::as_strided", "aten::view", "aten::select", "aten::unsqueeze", "aten::reshape", "aten::slice",
    "aten::expand", "aten::resolve_conj", "aten::resolve_neg", "aten::empty", "aten::empty_strided",
    "aten::resize_", "aten::alias", "aten::t", "aten::transpose", "aten::permute", "aten::squeeze",
    "aten::detach", "aten::detach_", "aten::lift_fresh", "aten::_reshape_alias", "aten::unbind", "aten::split",
    "aten::chunk", "aten::contiguous", "aten::to", "aten::_unsafe_view", "aten::flatten", "aten::expand_as",
    "aten::item", "aten::is_nonzero", "aten::result_type", "aten::empty_like", "aten::narrow", "aten::movedim",
    "aten::unflatten", "aten::view_as", "aten::reshape_as", "aten::type_as", "aten::conv2d", "aten::convolution",
    "aten::_convolution", "aten::_nnpack_available", "aten::linear", "aten::matmul", "aten::__and__",
    "aten::index_put_", "aten::_to_copy", "aten::clone", "aten::zeros", "aten::full", "aten::new_zeros",
}
_HOST_SYNC = {"aten::_local_scalar_dense", "aten::nonzero"}


def _count_ops(call) -> dict:
    """Operators dispatched by one call: compute operators (kernel launches on CUDA) and host reads."""
    from torch.profiler import ProfilerActivity, profile

    with profile(activities=[ProfilerActivity.CPU]) as prof:
        call()
    counts = {e.key: e.count for e in prof.key_averages() if e.key.startswith("aten::")}
    compute = {k: v for k, v in counts.items() if k not in _NO_KERNEL}
    top = sorted(compute.items(), key=lambda kv: -kv[1])[:12]
    return {"compute_ops": sum(compute.values()), "host_syncs": sum(counts.get(k, 0) for k in _HOST_SYNC),
            "all_aten_ops": sum(counts.values()), "top": top}


def _write_cprofile(call, device: torch.device, path: str) -> None:
    """Profile one (warm) call with cProfile and write the top functions by cumulative and by own time."""
    import cProfile
    import io
    import pstats

    prof = cProfile.Profile()
    prof.enable()
    call()
    _sync(device)
    prof.disable()
    buf = io.StringIO()
    for key in ("cumulative", "tottime"):
        pstats.Stats(prof, stream=buf).sort_stats(key).print_stats(45)
    atomic_write(path, lambda tmp: tmp.write_text(buf.getvalue()))
    print(f"wrote {path}")


def _write_kernel_profile(calls: dict, device: torch.device, path: str, rows: int = 40) -> None:
    """Profile one (warm) call of each entry of ``calls`` and write its kernels by own device time."""
    from torch.profiler import profile

    activities, sort = profiler_options(device)
    parts = []
    for name, call in calls.items():
        call()  # warm: the profile shows a steady-state call (a graph replay, not its capture)
        _sync(device)
        with profile(activities=activities) as prof:
            call()
            _sync(device)
        parts.append(f"## {name}\n\n"
                     + prof.key_averages().table(sort_by=sort, row_limit=rows, max_name_column_width=70) + "\n\n")
    atomic_write(path, lambda tmp: tmp.write_text("".join(parts)))
    print(f"wrote {path}")


def _time_graph(args, device, image, K, T0, mesh, net, amp) -> dict:
    """Latency of ``refine(..., cuda_graph=True)``: the first call captures, later calls replay."""

    def call():
        return refine(image, K, mesh, T0, iters=args.iters, model=net, amp=amp, cuda_graph=True)

    first_s = _timed(call, device)
    for _ in range(args.warmup):
        call()
    _sync(device)
    times = [_timed(call, device) for _ in range(args.repeats)]
    median_ms = statistics.median(times) * 1e3
    B = T0.shape[0]
    return {"latency_ms_median": median_ms, "latency_ms_min": min(times) * 1e3, "first_call_s": first_s,
            "objects_per_s": B / (median_ms / 1e3), "object_iters_per_s": B * args.iters / (median_ms / 1e3)}


def _timed(call, device: torch.device) -> float:
    """Seconds of one ``call()``, the device synchronised before the clock stops."""
    t = time.perf_counter()
    call()
    _sync(device)
    return time.perf_counter() - t


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def main(argv: list[str] | None = None) -> dict:
    """Run the benchmark; print a table and return (and optionally write) the results as a dict."""
    args = _parser().parse_args(argv)
    device = torch.device(args.device)
    if device.type == "cuda" and not torch.cuda.is_available():
        raise SystemExit("--device cuda: torch sees no CUDA device")
    if args.conv1_s2d and not args.cuda_graph:
        raise SystemExit("--conv1-s2d: times the graph path, so it needs --cuda-graph")
    if args.iters < 1 or args.repeats < 1 or args.warmup < 0:
        raise SystemExit("--iters and --repeats must be >= 1, --warmup >= 0")
    amp = {"auto": None, "on": True, "off": False}[args.amp]
    gen = torch.Generator().manual_seed(args.seed)

    if args.mesh:
        mesh = load_mesh(args.mesh, units=args.mesh_units)
    else:
        mesh = make_sphere(0.05, subdivisions=args.subdivisions, color=(0.8, 0.5, 0.3), n_points=100)
    torch.manual_seed(args.seed)
    cfg = NetworkConfig(width_mult=args.width_mult, input_size=args.input_size, aux_heads=False)
    net = DeepIMNet(cfg)
    with torch.no_grad():  # small random heads: poses move, every iteration renders a new pose
        net.quat_head.weight.normal_(0.0, 1e-3)
        net.trans_head.weight.normal_(0.0, 1e-3)
    net = net.to(device).eval()
    if device.type == "cuda":
        net = net.to(memory_format=torch.channels_last)

    dev_name = torch.cuda.get_device_name(device) if device.type == "cuda" else platform.processor() or "cpu"
    print(f"device: {device} ({dev_name}); torch {torch.__version__}, warp {wp.__version__}")
    print(f"network: width {args.width_mult}, input {args.input_size[0]}x{args.input_size[1]}, "
          f"{count_parameters(net) / 1e6:.2f}M parameters; image {args.image_size[0]}x{args.image_size[1]}; "
          f"mesh {mesh.name} with {mesh.num_faces} faces; iters {args.iters}; "
          f"amp {'bf16' if (amp if amp is not None else device.type == 'cuda') else 'off'}")

    rows: list[dict] = []
    result = {
        "device": str(device),
        "device_name": dev_name,
        "torch": torch.__version__,
        "warp": wp.__version__,
        "config": {
            "width_mult": args.width_mult, "input_size": list(args.input_size),
            "image_size": list(args.image_size), "iters": args.iters, "amp": args.amp,
            "mesh": mesh.name, "mesh_faces": mesh.num_faces, "repeats": args.repeats, "warmup": args.warmup,
            "parameters": count_parameters(net),
        },
        "complete": False,
        "rows": rows,
    }

    def write(complete: bool) -> None:
        """The JSON so far, rewritten after every row (atomically): a run cut short keeps what it measured."""
        result["complete"] = complete
        if args.json:
            atomic_write(args.json, lambda tmp: tmp.write_text(json.dumps(result, indent=2) + "\n"))

    for B in args.batch:
        image, K, T0 = _scene(B, args.image_size, gen)
        image, K, T0 = image.to(device), K.to(device), T0.to(device)

        def call(profile=None, image=image, K=K, T0=T0):
            return refine(image, K, mesh, T0, iters=args.iters, model=net, amp=amp, profile=profile)

        first_s = _timed(call, device)  # first call: warp kernel compilation / cuDNN autotuning on a fresh process
        for _ in range(args.warmup):
            call()
        _sync(device)
        # Unprofiled and profiled calls alternate, so that a slow spell (a shared machine) hits both alike;
        # each column is the median over the repeats.
        times, prof_times, phase_runs = [], [], []
        for _ in range(args.repeats):
            times.append(_timed(call, device))
            phases: dict[str, float] = {}
            prof_times.append(_timed(lambda p=phases: call(profile=p), device))
            phase_runs.append(phases)
        if args.cprofile and B == min(args.batch):
            _write_cprofile(call, device, args.cprofile)
        ops = _count_ops(call) if args.count_ops and B == min(args.batch) else None
        graph = None
        if args.cuda_graph:
            try:
                graph = _time_graph(args, device, image, K, T0, mesh, net, amp)
            except Exception as e:  # keep the default path's rows; report why the graph path failed
                graph = {"error": f"{type(e).__name__}: {e}"}
                print(f"batch {B}: cuda_graph=True failed: {graph['error']}")
            if args.conv1_s2d and "error" not in graph:
                net.conv1_space_to_depth = True
                try:
                    graph["conv1_s2d"] = _time_graph(args, device, image, K, T0, mesh, net, amp)
                except Exception as e:
                    graph["conv1_s2d"] = {"error": f"{type(e).__name__}: {e}"}
                    print(f"batch {B}: cuda_graph=True with conv1_space_to_depth failed: {graph['conv1_s2d']['error']}")
                finally:
                    net.conv1_space_to_depth = False
        phase_ms = {k: statistics.median(p.get(k, 0.0) for p in phase_runs) * 1e3 for k in PHASES}
        prof_ms = statistics.median(prof_times) * 1e3
        phase_ms["other"] = max(0.0, prof_ms - sum(phase_ms.values()))
        median_ms = statistics.median(times) * 1e3
        rows.append({
            "batch": B,
            "iters": args.iters,
            "latency_ms_median": median_ms,
            "latency_ms_min": min(times) * 1e3,
            "latency_ms_profiled": prof_ms,
            "phases_ms": phase_ms,
            "objects_per_s": B / (median_ms / 1e3),
            "object_iters_per_s": B * args.iters / (median_ms / 1e3),
            "first_call_s": first_s,
            **({"ops": ops} if ops else {}),
            **({"graph": graph} if graph else {}),
        })
        write(False)
        g_ms = graph.get("latency_ms_median") if graph else None
        s2d_ms = graph.get("conv1_s2d", {}).get("latency_ms_median") if graph else None
        print(f"batch {B}: {median_ms:.2f} ms/call, {B * args.iters / (median_ms / 1e3):.0f} object-iterations/s"
              + (f"; cuda_graph=True {g_ms:.2f} ms/call" if g_ms is not None else "")
              + (f"; with conv1 as space-to-depth {s2d_ms:.2f} ms/call" if s2d_ms is not None else ""), flush=True)
        if ops:
            print(f"batch {B}: {ops['compute_ops']} compute operators per call ({ops['compute_ops'] / args.iters:.0f} "
                  f"per iteration), {ops['host_syncs']} host reads (item / nonzero), {ops['all_aten_ops']} aten "
                  f"calls in all; most frequent: {', '.join(f'{k[6:]} {v}' for k, v in ops['top'][:8])}")
        # After the graph timing, whose first call must be the one that captures the graph (a profile's warm-up
        # call with the same graph-cache key would capture it, and "first call (capture)" would time a replay),
        # and after the row is written, so that a profile cut short costs no row.
        if args.kernel_profile and B == max(args.batch):
            calls = {f"default path, batch {B}": call}
            if graph is not None and "error" not in graph:
                calls[f"cuda_graph=True replay, batch {B}"] = functools.partial(
                    refine, image, K, mesh, T0, iters=args.iters, model=net, amp=amp, cuda_graph=True)
            try:
                _write_kernel_profile(calls, device, args.kernel_profile)
            except Exception as e:  # a profiler without device support must not cost the timing rows
                print(f"--kernel-profile failed: {type(e).__name__}: {e}")

    cols = ["batch", "ms/call", "min ms", *[f"{k} ms" for k in (*PHASES, "other")], "obj/s", "obj*it/s"]
    print()
    print("| " + " | ".join(cols) + " |")
    print("|" + "|".join("---:" for _ in cols) + "|")
    for r in rows:
        ph = r["phases_ms"]
        cells = [str(r["batch"]), f"{r['latency_ms_median']:.2f}", f"{r['latency_ms_min']:.2f}",
                 *[f"{ph[k]:.2f}" for k in (*PHASES, "other")],
                 f"{r['objects_per_s']:.1f}", f"{r['object_iters_per_s']:.1f}"]
        print("| " + " | ".join(cells) + " |")
    print("\nms/call: unprofiled calls; phase columns: profiled calls (CUDA synchronised at each phase "
          "boundary), alternating with them; all medians of --repeats.")
    if args.cuda_graph:
        print("\n| batch | graph ms/call | graph min ms | first call (capture) s | obj*it/s | vs default |")
        print("|---:|---:|---:|---:|---:|---:|")
        for r in rows:
            g = r["graph"]
            if "error" in g:
                print(f"| {r['batch']} | failed: {g['error'][:80]} | | | | |")
                continue
            print(f"| {r['batch']} | {g['latency_ms_median']:.2f} | {g['latency_ms_min']:.2f} | "
                  f"{g['first_call_s']:.2f} | {g['object_iters_per_s']:.1f} | "
                  f"{r['latency_ms_median'] / g['latency_ms_median']:.2f}x |")
        if args.conv1_s2d:
            print("\nThe graph path with conv1 as a space-to-depth convolution (DeepIMNet.conv1_space_to_depth):\n")
            print("| batch | graph ms/call | graph min ms | obj*it/s | vs direct conv1 |")
            print("|---:|---:|---:|---:|---:|")
            for r in rows:
                g = r["graph"]
                s2d = g.get("conv1_s2d", {"error": g.get("error", "not run")})
                if "error" in s2d:
                    print(f"| {r['batch']} | failed: {s2d['error'][:80]} | | | |")
                    continue
                print(f"| {r['batch']} | {s2d['latency_ms_median']:.2f} | {s2d['latency_ms_min']:.2f} | "
                      f"{s2d['object_iters_per_s']:.1f} | {g['latency_ms_median'] / s2d['latency_ms_median']:.2f}x |")
    if args.input_size == (480, 640) and args.width_mult == 1.0:
        print(f"issue 4 targets (480x640, full width, H100): 1 object x 4 iters < {TARGET_LATENCY_MS_1x4} ms; "
              f">= {TARGET_OBJECT_ITERS_PER_S} object-iterations/s batched.")

    write(True)
    if args.json:
        print(f"wrote {args.json}")
    return result


if __name__ == "__main__":
    main()
