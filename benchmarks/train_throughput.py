"""Training throughput: samples/s, sample-iterations/s and the share of each phase of the step.

Runs ``deepim-warp train``'s loop (:func:`deepim_warp.training.train.train`) for a few dozen steps per
network input size on the asset bundle, in a temporary folder (nothing is exported), and reads its CSV log:
the first logged interval (cuDNN autotuning, warp's kernel loads) is dropped, the rest give medians.
The phase shares come from the one CUDA-synchronised step that closes each log interval. Prints a table and
writes JSON, rewritten (atomically) after every row with ``"complete": false`` until the last. SIGTERM / SIGINT
(``timeout``, a host taken back) stop the running row at the end of its step: it is kept with
``"stopped": "signal"`` (``"measured": false`` and null figures where no interval after the first closed),
no further row or kernel profile starts, and the script exits non-zero. Example (the issue's target is stated
at 480x640, batch 64, auxiliary heads on)::

    python benchmarks/train_throughput.py --assets out/assets.npz --input-sizes 480x640 192x256 \\
        --json out/train_throughput.json

``--raster groups=16384 fine=off,large=128`` adds a row per setting at the first input size with the
rasterizer's large-triangle queue set so (``deepim_warp.render``'s ``LARGE_GROUPS`` and ``FINE_TILES``, the
kernels' ``LARGE_TRI_PIXELS``; ``benchmarks/raster_queue.py`` times them alone): the z-buffer is the same, only
the time differs.
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import importlib
import json
import os
import statistics
import tempfile

import torch
from deepim_warp.kernels import raster as _raster
from deepim_warp.training.config import PRESETS, replace_path
from deepim_warp.training.train import LOG_NAME, PHASES, train

from deepim_warp.bench import machine, profiler_options, size_arg
from deepim_warp.files import atomic_write

_render = importlib.import_module("deepim_warp.render")  # (the package's `render` is the function)
_RASTER_KEYS = {"groups": (_render, "LARGE_GROUPS"), "large": (_raster, "LARGE_TRI_PIXELS"),
                "fine": (_render, "FINE_TILES")}


def raster_arg(text: str) -> dict:
    """``{"groups": 16384, "fine": False, ...}`` from ``groups=16384,fine=off`` (argparse's ``type=``)."""
    out = {}
    for part in text.split(","):
        key, _, value = part.partition("=")
        key, value = key.strip(), value.strip().lower()
        if key not in _RASTER_KEYS:
            raise argparse.ArgumentTypeError(f"expected keys among {sorted(_RASTER_KEYS)}, got {key!r} in {text!r}")
        if key == "fine":
            if value not in ("on", "off"):
                raise argparse.ArgumentTypeError(f"fine: expected on or off, got {value!r}")
            out[key] = value == "on"
        elif value.isdigit() and (int(value) > 0 or key == "large"):
            out[key] = int(value)
        else:
            least = 0 if key == "large" else 1
            raise argparse.ArgumentTypeError(f"{key}: expected a whole number >= {least}, got {value!r}")
    return out


class raster_setting:
    """Context: the rasterizer's queue defaults set to ``setting`` (see :func:`raster_arg`), restored after."""

    def __init__(self, setting: dict):
        self.setting, self.saved = setting, {}

    def __enter__(self):
        for key, value in self.setting.items():
            module, name = _RASTER_KEYS[key]
            self.saved[key] = getattr(module, name)
            setattr(module, name, value)

    def __exit__(self, *exc):
        for key, value in self.saved.items():
            module, name = _RASTER_KEYS[key]
            setattr(module, name, value)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--preset", default="h100_20min", choices=sorted(PRESETS))
    ap.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    ap.add_argument("--assets", default=None, help="asset bundle (deepim-warp assets pack); default: bundled")
    ap.add_argument("--input-sizes", type=size_arg, nargs="+", default=[(480, 640)], help="network input HxW")
    ap.add_argument("--batch-size", type=int, default=None, help="default: the preset's")
    ap.add_argument("--steps", type=int, default=60, help="steps per input size (one step = train_iter updates)")
    ap.add_argument("--log-interval", type=int, default=10)
    ap.add_argument("--json", default=None, help="write the rows here")
    ap.add_argument("--kernel-profile", default=None,
                    help="also write a torch.profiler table of --profile-steps steps at the first input size: "
                         "the phases (rows phase:NAME) and the kernels, by own device time")
    ap.add_argument("--profile-steps", type=int, default=3)
    ap.add_argument("--conv1-s2d", action="store_true",
                    help="also time the first input size with conv1 as a space-to-depth convolution "
                         "(conv1_space_to_depth: the same network, see benchmarks/conv1.py)")
    ap.add_argument("--raster", type=raster_arg, nargs="+", default=[],
                    help="also time the first input size with the rasterizer's queue set so, a row each: "
                         "comma-separated groups=N, large=PIXELS, fine=on|off")
    args = ap.parse_args()
    if args.steps < 2 * args.log_interval:
        ap.error(f"--steps: expected at least 2 x --log-interval = {2 * args.log_interval}, got {args.steps}")

    device = torch.device(args.device)
    rows: list[dict] = []

    def write(complete: bool) -> None:
        """The JSON so far, rewritten after every row (atomically): a run cut short keeps what it measured."""
        if args.json:
            doc = {"machine": machine(device), "preset": args.preset, "assets": args.assets, "steps": args.steps,
                   "complete": complete, "rows": rows}
            atomic_write(args.json, lambda tmp: tmp.write_text(json.dumps(doc, indent=1)))

    runs = [(h, w, False, {}) for h, w in args.input_sizes]
    if args.conv1_s2d:
        runs.append((*args.input_sizes[0], True, {}))
    runs += [(*args.input_sizes[0], False, setting) for setting in args.raster]
    stopped = None
    for h, w, s2d, setting in runs:
        cfg = replace_path(_config(args, h, w), "conv1_space_to_depth", s2d)
        with tempfile.TemporaryDirectory() as tmp, raster_setting(setting):
            cfg = dataclasses.replace(cfg, out_dir=tmp, log_interval=args.log_interval,
                                      checkpoint_interval=10**9, time_budget_minutes=None,
                                      total_steps=max(cfg.total_steps, args.steps))
            result = train(cfg, device=device, max_steps=args.steps, assets_path=args.assets, progress=False,
                           export=False)
            log_path = os.path.join(tmp, LOG_NAME)
            log = []  # no file: stopped before the first interval closed
            if os.path.exists(log_path):
                with open(log_path, newline="") as f:
                    log = list(csv.DictReader(f))[1:]  # the first interval holds the warm-up
        row = _row(cfg, h, w, s2d, log)
        row["raster"] = _raster_defaults() | setting
        if result.stop_reason not in (None, "max_steps"):  # "signal": SIGTERM / SIGINT (timeout, the host taken)
            stopped = result.stop_reason
            row.update(stopped=stopped, steps_done=result.step)
        rows.append(row)
        write(False)
        if stopped:
            break

    print(f"machine: {machine(device)}; preset {args.preset}; assets {args.assets or 'the bundled demo set'}; "
          f"{args.steps} steps per row, medians of {args.log_interval}-step intervals after the first")
    head = ["input", "conv1", "raster queue", "batch", "iters", "width", "samples/s", "sample-iters/s", "step ms"]
    head += [f"{p} %" for p in PHASES]
    print("| " + " | ".join(head) + " |")
    print("|" + "---:|" * len(head))
    for r in rows:
        conv1 = "space-to-depth" if r["conv1_space_to_depth"] else "direct"
        q = r["raster"]
        queue = f"groups {q['groups']}, large {q['large']}, fine {'on' if q['fine'] else 'off'}"
        cells = [f"{r['input_size'][0]}x{r['input_size'][1]}", conv1, queue, r["batch_size"], r["train_iter"],
                 r["width_mult"]]
        if r["measured"]:
            cells += [f"{r['samples_per_s']:.1f}", f"{r['sample_iters_per_s']:.1f}", f"{r['step_ms']:.1f}"]
            cells += [f"{100 * r['shares'][p]:.1f}" for p in PHASES]
        else:
            cells += ["not measured"] + [""] * (len(head) - len(cells) - 1)
        print("| " + " | ".join(str(c) for c in cells) + " |")
    if stopped:
        r = rows[-1]
        print(f"the last row was stopped ({stopped}) at step {r['steps_done']} of {args.steps}: "
              + (f"medians of its first {r['intervals']} intervals after the first" if r["measured"]
                 else "not measured"))
        raise SystemExit(f"train_throughput.py: stopped ({stopped}) after {len(rows)} of {len(runs)} rows"
                         + (f"; {args.json} holds them, with complete: false" if args.json else "")
                         + ("; no kernel profile" if args.kernel_profile else ""))
    write(True)
    if args.json:
        print(f"wrote {args.json}")
    if args.kernel_profile:  # last, so a call cut short keeps the rows above
        stopped = _kernel_profile(_config(args, *args.input_sizes[0]), device, args)
        if stopped:
            raise SystemExit(f"train_throughput.py: --kernel-profile stopped ({stopped}); nothing written to "
                             f"{args.kernel_profile}")


def _raster_defaults() -> dict:
    """The rasterizer's queue settings now in force (``{"groups": ..., "large": ..., "fine": ...}``)."""
    return {key: getattr(module, name) for key, (module, name) in _RASTER_KEYS.items()}


def _row(cfg, h: int, w: int, s2d: bool, log: list[dict]) -> dict:
    """One JSON row: the run's settings and the medians of its ``log`` rows (the CSV rows after the first).

    Without log rows (a run stopped before its second interval closed) the row says ``"measured": false`` and
    its figures are null.
    """
    measured = len(log) > 0

    def med(key: str) -> float | None:
        return statistics.median(float(r[key]) for r in log) if measured else None

    return {
        "input_size": [h, w],
        "batch_size": cfg.batch_size,
        "train_iter": cfg.train_iter,
        "width_mult": cfg.network.width_mult,
        "aux_heads": cfg.network.aux_heads,
        "conv1_space_to_depth": s2d,
        "image_size": list(cfg.synth.image_size),
        "intervals": len(log),
        "measured": measured,
        "samples_per_s": med("samples_per_s"),
        "sample_iters_per_s": med("sample_iters_per_s"),
        "step_ms": med("step_ms"),
        "profiled_step_ms": med("profiled_step_ms"),
        "shares": {p: med(f"share_{p}") for p in PHASES},
    }


def _config(args, h: int, w: int):
    """The preset at network input ``h x w``, with ``--batch-size`` where given."""
    cfg = replace_path(PRESETS[args.preset](), "network.input_size", (h, w))
    return cfg if args.batch_size is None else replace_path(cfg, "batch_size", args.batch_size)


def _kernel_profile(cfg, device: torch.device, args, rows: int = 50) -> str | None:
    """Profile ``--profile-steps`` training steps after one warm-up step (a run of its own) and write the table.

    The run's first step compiles and autotunes, so the profiler starts at the second (``schedule``); the
    training loop names each phase with ``record_function("phase:NAME")``. Returns why the run stopped early
    (``"signal"``: nothing is written), else None.
    """
    from torch.profiler import profile, schedule

    activities, sort = profiler_options(device)
    steps = args.profile_steps
    with tempfile.TemporaryDirectory() as tmp:
        cfg = dataclasses.replace(cfg, out_dir=tmp, log_interval=10**6, checkpoint_interval=10**9,
                                  time_budget_minutes=None, total_steps=max(cfg.total_steps, steps + 1))
        try:
            ready: list = []  # the active window's averages and per-range kernels, taken when it closes
            with profile(activities=activities, schedule=schedule(wait=0, warmup=1, active=steps, repeat=1),
                         on_trace_ready=lambda p: ready.append((p.key_averages(), _kernels_by_range(p)))) as prof:
                result = train(cfg, device=device, max_steps=steps + 1, assets_path=args.assets, progress=False,
                               export=False, on_step=prof.step)
        except Exception as e:  # a profiler without device support must not cost the timing rows
            print(f"--kernel-profile failed: {type(e).__name__}: {e}")
            return None
    if result.stop_reason not in (None, "max_steps"):
        return result.stop_reason
    if not ready:
        print("--kernel-profile: the profiler returned no trace")
        return None
    averages, by_range = ready[0]
    table = averages.table(sort_by=sort, row_limit=rows, max_name_column_width=70)
    # The step's phases ("phase:NAME", train.py) and the synthesis' stages within its synth phase ("synth:NAME").
    phases = ["| phase | calls | CPU total ms | device total ms |", "| --- | ---: | ---: | ---: |"]
    for e in sorted((e for e in averages if e.key.startswith(("phase:", "synth:"))), key=lambda e: e.key):
        dev_us = getattr(e, "device_time_total", getattr(e, "cuda_time_total", 0.0))
        name = e.key[6:] if e.key.startswith("phase:") else e.key
        phases.append(f"| {name} | {e.count} | {e.cpu_time_total / 1e3:.1f} | {dev_us / 1e3:.1f} |")
    text = (f"## {steps} training steps, input {cfg.network.input_size}, batch {cfg.batch_size}, "
            f"{cfg.train_iter} iterations ({machine(device)})\n\n" + "\n".join(phases) + "\n\n"
            + by_range + f"\n\n{table}\n")
    atomic_write(args.kernel_profile, lambda tmp: tmp.write_text(text))
    print(f"wrote {args.kernel_profile}")
    return None


def _kernels_by_range(prof, top: int = 8) -> str:
    """Markdown: per phase / synthesis stage, its ``top`` device kernels by total time.

    A kernel belongs to the innermost ``phase:`` or ``synth:`` range whose device-side span (the annotation the
    profiler puts on the GPU timeline) contains it; kernels outside every range (autograd's backward runs on
    its own thread) are listed under "(no range)". Returns a note instead where the trace has no device
    events (a CPU run) or the profiler's event API differs.
    """
    try:
        from torch.autograd import DeviceType

        events = [e for e in prof.events() if e.device_type != DeviceType.CPU]
        spans = [e for e in events if e.name.startswith(("phase:", "synth:"))]
        kernels = [e for e in events if not e.name.startswith(("phase:", "synth:", "ProfilerStep"))]
        if not kernels:
            return "(no device kernels in the trace)"
        spans.sort(key=lambda e: e.time_range.end - e.time_range.start)  # innermost first
        totals: dict[str, dict[str, list[float]]] = {}
        for k in kernels:
            a, b = k.time_range.start, k.time_range.end
            owner = next((s.name for s in spans if s.time_range.start <= a and b <= s.time_range.end), "(no range)")
            entry = totals.setdefault(owner, {}).setdefault(k.name, [0.0, 0])
            entry[0] += b - a
            entry[1] += 1
        out = ["| range | kernel | calls | device ms |", "| --- | --- | ---: | ---: |"]
        for owner in sorted(totals):
            ranked = sorted(totals[owner].items(), key=lambda kv: -kv[1][0])
            out.append(f"| **{owner}** | all {sum(v[1] for _, v in ranked)} kernels | | "
                       f"**{sum(v[0] for _, v in ranked) / 1e3:.2f}** |")
            for name, (us, n) in ranked[:top]:
                out.append(f"| | {name[:80]} | {n} | {us / 1e3:.2f} |")
        return "\n".join(out)
    except Exception as e:  # never cost the rest of the profile
        return f"(kernels by range failed: {type(e).__name__}: {e})"


if __name__ == "__main__":
    main()
