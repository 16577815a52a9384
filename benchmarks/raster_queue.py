"""The rasterizer's large-triangle queue on the training scenes: z-buffer time per setting, per asset bundle.

Two workloads of a training step (``training/synth.py``, ``training/train.py``), per bundle:

- ``visibility``: the synthesis' visibility pass, ``2 B`` views at the preset's image size (each scene, then its
  target alone) of YCB-style scenes;
- ``crop``: the step's render, each scene's target alone at its initial pose, straight into the zoomed crop at
  the network's input size (``--crop-size``, default 480x640: the issue's target is stated there), where the
  object fills much of the view and most triangles are a little over the queue's threshold.

A triangle whose pixel box is larger than ``large_pixels`` (``LARGE_TRI_PIXELS``) goes to a queue that
``raster_large_kernel`` rasterizes in 8x8 tiles (4x4 for a box of fewer 8x8 tiles than an item has threads),
a warp's worth of threads an item; rows compare the queue's capacity, that kernel's launch, the threshold and
the finer tiling (``deepim_warp.render``'s ``QUEUE_MAX``, ``LARGE_GROUPS``, ``LARGE_SPREAD``, ``FINE_TILES``):

- ``default``: room for every triangle, ``LARGE_GROUPS`` items in flight, ``LARGE_SPREAD`` threads an item;
- ``capped``: the earlier rule, room for 64 triangles a view and slot (the rest rasterized by their own
  thread, looping over their whole box), one group per queue entry, 128 threads an item;
- ``spread S`` / ``groups G`` / ``large P`` / ``fine on|off``: the default with one of them changed;
  ``groups G, large P``: two changed.

Every setting must give the default's z-buffer (checked). Also per bundle and workload: triangles drawn and
queued per view, and one whole ``synthesize`` call. Prints a table and writes JSON. Example::

    python benchmarks/raster_queue.py --device cuda --assets demo out/assets.npz --json out/raster_queue.json
"""

from __future__ import annotations

import argparse
import json

import torch
from deepim_warp.kernels.raster import LARGE_TRI_PIXELS
from deepim_warp.training.assets import load_assets
from deepim_warp.training.config import PRESETS
from deepim_warp.training.synth import _scene_layout, synthesize
from deepim_warp.training.train import _zoom_window

from deepim_warp.bench import machine, size_arg, timeit
from deepim_warp.files import atomic_write
from deepim_warp.render import FINE_TILES, LARGE_GROUPS, LARGE_SPREAD, _zbuffer, project_vertices


def settings(B: int, N: int, fmax: int) -> dict[str, dict]:
    """Name -> ``_zbuffer`` keyword arguments."""
    cap = max(1, min(B * N * fmax, max(1024, 64 * B * N)))
    out = {"default": {}, "capped": {"queue_cap": cap, "groups": cap, "spread": 128}}
    for s in (8, 16, 64, 128):
        if s != LARGE_SPREAD:
            out[f"spread {s}"] = {"spread": s}
    for g in (4096, 16384, 32768, 65536):
        if g != LARGE_GROUPS:
            out[f"groups {g}"] = {"groups": g}
    for p in (64, 128, 512):
        if p != LARGE_TRI_PIXELS:
            out[f"large {p}"] = {"large_pixels": p}
    out[f"fine {'off' if FINE_TILES else 'on'}"] = {"fine_tiles": not FINE_TILES}
    for g, p in ((65536, 128), (65536, 512)):
        out[f"groups {g}, large {p}"] = {"groups": g, "large_pixels": p}
    return out


def crop_views(assets, cfg, batch: int, crop_size, lam: float, device: torch.device, generator: torch.Generator):
    """The training step's first render: ``(mesh_ids (B, 1), T (B, 4, 4), K_crop (B, 3, 3))`` of each synthesised
    scene's target at its initial pose, zoomed as ``training/train.py`` zooms it (the rendered object's
    projected bounds and the observed visible mask, the preset's ``zoom_lambda``)."""
    scenes = synthesize(assets, cfg, batch, generator, device)
    T, K = scenes.T_init.float(), scenes.K.float()
    ids = scenes.target.long()[:, None]
    _, K_crop = _zoom_window(assets.mesh_set, T, K, ids, scenes.mask_visible, lam, tuple(scenes.image.shape[-2:]),
                             tuple(crop_size))
    return ids, T, K_crop


def triangle_counts(mesh_set, vpix: torch.Tensor, ids: torch.Tensor, size) -> tuple[float, float]:
    """Triangles in front of the camera and, of them, those whose clipped pixel box exceeds the queue
    threshold, per view (the kernels' box rule, in float)."""
    H, W = size
    faces, fc = mesh_set.face_buffers(vpix.device)
    m = ids.clamp(min=0)
    f = faces[m].long()  # (V, N, F, 3)
    valid = (torch.arange(faces.shape[1], device=vpix.device) < fc[m][..., None]) & (ids >= 0)[..., None]
    V, N, F, _ = f.shape
    p = torch.gather(vpix, 2, f.reshape(V, N, F * 3, 1).expand(-1, -1, -1, 3)).reshape(V, N, F, 3, 3)
    x, y = p[..., 0], p[..., 1]
    u0, u1 = x.amin(-1).ceil().clamp(min=0), x.amax(-1).floor().clamp(max=W - 1)
    v0, v1 = y.amin(-1).ceil().clamp(min=0), y.amax(-1).floor().clamp(max=H - 1)
    box = (u1 - u0 + 1).clamp(min=0) * (v1 - v0 + 1).clamp(min=0)
    drawn = valid & (box > 0)
    return float(drawn.sum()) / V, float((drawn & (box > LARGE_TRI_PIXELS)).sum()) / V


def bench_bundle(path: str, cfg, batch: int, crop_size, lam: float, device: torch.device, repeat: int, rows: list[dict],
                 on_row) -> None:
    """Print the tables of one bundle (both workloads) and append their rows to ``rows``, calling ``on_row()``
    after each."""
    assets = load_assets(None if path == "demo" else path, device)
    ms = assets.mesh_set
    g = torch.Generator().manual_seed(0)
    ids, T, K = _scene_layout(assets, cfg, batch, g)
    N = ids.shape[1]
    ids, T, K = ids.to(device), T.to(device, torch.float32), K.to(device, torch.float32)
    ids2 = torch.cat([ids, torch.where(torch.arange(N, device=device) == 0, ids, -1)])
    crop_ids, crop_T, crop_K = crop_views(assets, cfg, batch, crop_size, lam, device, torch.Generator().manual_seed(2))
    gs = torch.Generator().manual_seed(1)
    synth_ms = 1e3 * timeit(lambda: synthesize(assets, cfg, batch, gs, device), device, max(2, repeat // 4), warmup=1)
    print(f"\n{path}: {len(assets)} meshes; synthesize() {synth_ms:.1f} ms a batch of {batch}")
    workloads = {
        "visibility": (ids2, torch.cat([T, T]), torch.cat([K, K]), tuple(cfg.image_size)),
        "crop": (crop_ids, crop_T, crop_K, tuple(crop_size)),
    }
    for workload, (wids, wT, wK, size) in workloads.items():
        _, vpix, _ = project_vertices(ms, wT, wK, wids)
        drawn, large = triangle_counts(ms, vpix, wids, size)

        def zbuffer(vpix=vpix, wids=wids, size=size, **kw):
            return _zbuffer(ms, vpix, wids, *size, 0.01, 100.0, False, **kw)

        reference = zbuffer()
        print(
            f"\n{workload}: {wids.shape[0]} views of {size[1]}x{size[0]}; {drawn:.0f} triangles drawn a view, "
            f"{large:.0f} of them queued (box > {LARGE_TRI_PIXELS} px)"
        )
        print("| setting | ms a call | vs default |")
        print("| --- | ---: | ---: |")
        first = len(rows)
        for name, kw in settings(wids.shape[0], wids.shape[1], ms.max_faces).items():
            if not torch.equal(zbuffer(**kw), reference):
                raise RuntimeError(f"setting {name!r} gave a different z-buffer ({workload})")
            t = 1e3 * timeit(lambda kw=kw: zbuffer(**kw), device, repeat)
            base = rows[first]["ms"] if len(rows) > first else t
            print(f"| {name} | {t:.2f} | {t / base:.2f} |")
            rows.append(
                {
                    "assets": path,
                    "meshes": len(assets),
                    "workload": workload,
                    "views": int(wids.shape[0]),
                    "size": list(size),
                    "setting": name,
                    "kwargs": kw,
                    "ms": t,
                    "triangles_per_view": drawn,
                    "queued_per_view": large,
                    "synthesize_ms": synth_ms,
                }
            )
            on_row()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    ap.add_argument("--assets", nargs="+", default=["demo"], help="bundles ('demo': the bundled one)")
    ap.add_argument("--preset", default="h100_20min", choices=sorted(PRESETS))
    ap.add_argument("--batch", type=int, default=64,
                    help="scenes (2x as many views in the visibility pass, one each in the crop)")
    ap.add_argument("--crop-size", type=size_arg, default=(480, 640), help="the crop's HxW (network input)")
    ap.add_argument("--repeat", type=int, default=None, help="default 20 on CUDA, 2 on CPU")
    ap.add_argument("--json", default=None, help="write the rows here")
    args = ap.parse_args()
    device = torch.device(args.device)
    repeat = args.repeat or (20 if device.type == "cuda" else 2)
    preset = PRESETS[args.preset]()
    cfg = preset.synth
    size = tuple(cfg.image_size)
    print(
        f"machine: {machine(device)}; preset {args.preset}: {cfg.style} scenes {size[1]}x{size[0]}, "
        f"{args.batch} scenes; crop {args.crop_size[1]}x{args.crop_size[0]}; median of {repeat}"
    )
    rows: list[dict] = []

    def write(complete: bool) -> None:
        if args.json:
            doc = {
                "machine": machine(device),
                "preset": args.preset,
                "size": list(size),
                "batch": args.batch,
                "crop_size": list(args.crop_size),
                "repeat": repeat,
                "complete": complete,
                "rows": rows,
            }
            atomic_write(args.json, lambda tmp: tmp.write_text(json.dumps(doc, indent=1)))

    for path in args.assets:
        bench_bundle(path, cfg, args.batch, args.crop_size, preset.zoom_lambda, device, repeat, rows,
                     lambda: write(False))
    write(True)
    if args.json:
        print(f"\nwrote {args.json}")


if __name__ == "__main__":
    main()
