"""Timing helpers shared by ``deepim-warp bench`` and the scripts in ``benchmarks/``.

:func:`bench_render` times the warp rasterizer (depth + ids), the full :func:`~deepim_warp.render.render`
and the BVH ray-cast reference on the same views and returns one row per (mesh, objects, batch, op).
"""

from __future__ import annotations

import os
import platform
import statistics
import time
from collections.abc import Callable, Sequence

import torch
import trimesh
from tqdm import tqdm

from deepim_warp.checks import check_device, check_int
from deepim_warp.mesh import as_mesh_set, make_box, mesh_from_trimesh
from deepim_warp.raycast import MeshBVH, raycast
from deepim_warp.render import project_vertices, rasterize, render

__all__ = ["bench_render", "format_render_table", "machine", "size_arg", "timeit"]

SIZE = (480, 640)
K = torch.tensor([[600.0, 0.0, 319.5], [0.0, 600.0, 239.5], [0.0, 0.0, 1.0]])


def sphere(n_faces: int):
    """A sphere of radius 5 cm with about ``n_faces`` triangles (1280, 20480, or about 100k)."""
    if n_faces <= 20480:
        sub = {1280: 3, 20480: 5}[n_faces]
        tm = trimesh.creation.icosphere(subdivisions=sub, radius=0.05)
    else:
        tm = trimesh.creation.uv_sphere(radius=0.05, count=[158, 160])
    return mesh_from_trimesh(tm, "m", 100, torch.tensor([0.7, 0.6, 0.5]), f"sphere{len(tm.faces)}", 0, 1.0)


def meshes_by_name() -> dict[str, Callable]:
    """The benchmark meshes: a 12-triangle box close to the camera and spheres of 1k, 20k, 100k faces."""
    return {
        "box12": lambda: make_box((0.3, 0.3, 0.3), n_points=100),
        "1k": lambda: sphere(1280),
        "20k": lambda: sphere(20480),
        "100k": lambda: sphere(100_000),
    }


def poses(name: str, batch: int, n_obj: int, seed: int = 0) -> torch.Tensor:
    """(B, N, 4, 4): the box close to the camera filling most of the view; spheres in a row at 0.6 m."""
    g = torch.Generator().manual_seed(seed)
    q = torch.randn(batch, n_obj, 4, generator=g)
    q = q / q.norm(dim=-1, keepdim=True)
    w, x, y, z = q.unbind(-1)
    R = torch.stack([
        1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
        2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
        2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y),
    ], -1).view(batch, n_obj, 3, 3)
    T = torch.eye(4).repeat(batch, n_obj, 1, 1)
    T[..., :3, :3] = R
    if name == "box12":
        T[..., 2, 3] = 0.45 + 0.05 * torch.arange(n_obj)
        T[..., 0, 3] = 0.04 * (torch.arange(n_obj) - (n_obj - 1) / 2)
    else:
        T[..., 2, 3] = 0.6 + 0.02 * torch.arange(n_obj)
        T[..., 0, 3] = 0.07 * (torch.arange(n_obj) - (n_obj - 1) / 2)
    return T


def timeit(fn: Callable[[], object], device: torch.device, repeat: int, warmup: int = 2) -> float:
    """Median seconds of ``fn`` over ``repeat`` runs, after ``warmup`` runs (events on CUDA)."""
    check_int(repeat, "repeat", 1)
    check_int(warmup, "warmup", 0)
    for _ in range(warmup):
        fn()
    times = []
    for _ in range(repeat):
        if device.type == "cuda":
            start, end = torch.cuda.Event(enable_timing=True), torch.cuda.Event(enable_timing=True)
            start.record()
            fn()
            end.record()
            torch.cuda.synchronize()
            times.append(start.elapsed_time(end) / 1e3)
        else:
            t0 = time.perf_counter()
            fn()
            times.append(time.perf_counter() - t0)
    return statistics.median(times)


def machine(device: torch.device) -> str:
    """A one-line description of the machine that ``device`` is on."""
    if device.type == "cuda":
        return torch.cuda.get_device_name(device)
    cpu = platform.processor() or platform.machine()
    return f"{cpu} CPU, {os.cpu_count()} cores (warp CPU kernels single-threaded)"


def size_arg(text: str) -> tuple[int, int]:
    """``(H, W)`` from an ``HxW`` (or ``H,W``) argument such as ``480x640``, for argparse's ``type=``."""
    import argparse

    parts = text.lower().replace(",", "x").split("x")
    if len(parts) != 2 or not all(p.strip().isdigit() for p in parts):
        raise argparse.ArgumentTypeError(f"expected HxW such as 480x640, got {text!r}")
    return int(parts[0]), int(parts[1])


def profiler_options(device: torch.device) -> tuple[list, str]:
    """torch.profiler activities for ``device`` and the ``key_averages().table`` column to sort kernels by
    (their own device time on CUDA, their own CPU time otherwise)."""
    from torch.profiler import ProfilerActivity

    if device.type == "cuda":
        return [ProfilerActivity.CPU, ProfilerActivity.CUDA], "self_cuda_time_total"
    return [ProfilerActivity.CPU], "self_cpu_time_total"


def bench_render(
    device: torch.device,
    batches: Sequence[int],
    meshes: Sequence[str] = ("box12", "1k", "20k", "100k"),
    objects: Sequence[int] = (1, 5),
    ops: Sequence[str] = ("raster", "render", "raycast"),
    repeat: int = 10,
    progress: bool = True,
    on_row: Callable[[dict], None] | None = None,
) -> list[dict]:
    """Time rasterize / render / raycast at 640x480 and return one dict per measurement.

    Each row: mesh, faces, objects (per view), batch (views), op, ms (median per call), views_per_s,
    fg_pixels_per_view, device, machine. ``on_row`` is called with each row as soon as it is measured (so
    a caller can keep what a run that is cut short had measured).
    """
    check_int(repeat, "repeat", 1)
    if not batches:
        raise ValueError("batches: expected at least one batch size, got none")
    for b in batches:
        check_int(b, "batches", 1)
    for n in objects:
        check_int(n, "objects", 1)
    device = check_device(device)
    Kd = K.to(device)
    rows = []
    combos = [(m, n, b) for m in meshes for n in objects for b in batches]
    bar = tqdm(total=len(combos) * len(ops), desc="bench render", disable=not progress, leave=False)
    cache = {}
    for name, n_obj, B in combos:
        if name not in cache:
            mesh = meshes_by_name()[name]()
            mset = as_mesh_set([mesh])
            cache = {name: (mesh, mset, MeshBVH(mset, device) if "raycast" in ops else None)}
        mesh, mset, bvh = cache[name]
        T = poses(name, B, n_obj).to(device)
        ids = torch.zeros(B, n_obj, dtype=torch.long, device=device)
        Kb = Kd.expand(B, 3, 3)
        with torch.no_grad():
            _, verts_pix, _ = project_vertices(mset, T, Kb, ids)
            fg = float((rasterize(mset, verts_pix, ids, SIZE).slot >= 0).float().sum()) / B
        run = {
            "raster": lambda m=mset, v=verts_pix, i=ids: rasterize(m, v, i, SIZE),
            "render": lambda m=mset, t=T, k=Kb, i=ids: render(m, t, k, SIZE, mesh_ids=i),
            "raycast": lambda b=bvh, t=T, k=Kb, i=ids: raycast(b, t, k, SIZE, mesh_ids=i),
        }
        for op in ops:
            with torch.no_grad():
                sec = timeit(run[op], device, repeat)
            rows.append(dict(mesh=name, faces=mesh.num_faces, objects=n_obj, batch=B, op=op, ms=sec * 1e3,
                             views_per_s=B / sec, fg_pixels_per_view=fg, device=str(device),
                             machine=machine(device)))
            if on_row is not None:
                on_row(rows[-1])
            bar.update()
    bar.close()
    return rows


def format_render_table(rows: Sequence[dict]) -> str:
    """The rows of :func:`bench_render` as an aligned text table."""
    head = (f"{'mesh':>6} {'faces':>7} {'obj':>3} {'batch':>5} {'op':>8} {'ms/call':>10} {'views/s':>10} "
            f"{'fg px/view':>10}")
    lines = [head, "-" * len(head)]
    for r in rows:
        lines.append(f"{r['mesh']:>6} {r['faces']:>7} {r['objects']:>3} {r['batch']:>5} {r['op']:>8} "
                     f"{r['ms']:>10.3f} {r['views_per_s']:>10.1f} {r['fg_pixels_per_view']:>10.0f}")
    return "\n".join(lines)
