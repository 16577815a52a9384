"""Rendering speed: views per second at 640x480 for the warp rasterizer and the BVH ray-cast reference.

Rows: mesh (a 12-triangle box close to the camera, spheres of about 1k, 20k and 100k triangles) x
objects per view (1 or 5) x batch (views), for three operations:

- ``raster``: depth + triangle ids (``rasterize``: z-buffer kernels and resolve),
- ``render``: the full ``render()`` (RGB shaded, depth, mask, instance, barycentrics),
- ``raycast``: warp's BVH ray caster (``mesh_query_ray``) on the same views, the reference row.

Prints a table and writes JSON. Example::

    python benchmarks/render.py --device cuda --json out/render_cuda.json
    python benchmarks/render.py --device cpu --batches 1 --json out/render_cpu.json
"""

from __future__ import annotations

import argparse
import json

import torch

from deepim_warp.bench import SIZE, bench_render, format_render_table, machine
from deepim_warp.files import atomic_write


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    ap.add_argument("--batches", type=int, nargs="+", default=None,
                    help="views per call (default 1 16 64 on CUDA, 1 on CPU)")
    ap.add_argument("--meshes", nargs="+", default=["box12", "1k", "20k", "100k"])
    ap.add_argument("--objects", type=int, nargs="+", default=[1, 5])
    ap.add_argument("--ops", nargs="+", default=["raster", "render", "raycast"])
    ap.add_argument("--repeat", type=int, default=None)
    ap.add_argument("--json", default=None, help="write the rows here")
    args = ap.parse_args()
    device = torch.device(args.device)
    batches = args.batches or ([1, 16, 64] if device.type == "cuda" else [1])
    repeat = args.repeat or (20 if device.type == "cuda" else 3)
    print(f"machine: {machine(device)}; image {SIZE[1]}x{SIZE[0]}; median of {repeat}")
    done: list[dict] = []

    def write(complete: bool) -> None:
        """The JSON so far, rewritten after every row (atomically): a run cut short keeps what it measured."""
        if args.json:
            doc = {"machine": machine(device), "size": SIZE, "repeat": repeat, "complete": complete, "rows": done}
            atomic_write(args.json, lambda tmp: tmp.write_text(json.dumps(doc, indent=1)))

    def on_row(row: dict) -> None:
        done.append(row)
        write(False)

    rows = bench_render(device, batches, args.meshes, args.objects, args.ops, repeat, on_row=on_row)
    print(format_render_table(rows))
    write(True)
    if args.json:
        print(f"wrote {args.json}")


if __name__ == "__main__":
    main()
