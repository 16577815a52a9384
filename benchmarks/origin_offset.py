"""How far a mesh's origin may lie from its object before refinement suffers.

``refine`` centres its zoom on the projection of the mesh's origin and turns each rotation update about it, so
the frame a mesh comes in (a CAD export whose origin is a corner, a mounting hole) matters. This refines the
same synthetic scenes (the evaluation benchmark's ``seen`` split of a bundle) with every mesh as it is and with
copies whose origin is moved ``d`` away from the object: the vertices become ``X + d`` and the poses
``T @ translation(-d)``, so every image, initial pose and true pose is the same object in the same place; only
the frame the refiner works in moves. Errors are measured on the same physical points.

Prints a table (mean and median ADD, ADD < 0.1 d, the initial poses' mean ADD) and writes JSON after every
offset (``"complete": false`` until the end). Example (2-core CPU, the bundled weights: about 8 s an offset for
96 scenes)::

    python benchmarks/origin_offset.py --n 96 --json out/origin_offset.json
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np
import torch
import trimesh
from deepim_warp.training.assets import load_assets
from deepim_warp.training.synth import SynthConfig

from deepim_warp.bench import machine
from deepim_warp.checks import trusted
from deepim_warp.evaluate import synthetic_source
from deepim_warp.files import atomic_write
from deepim_warp.mesh import Mesh, mesh_from_trimesh
from deepim_warp.metrics import add
from deepim_warp.network import default_weights_path, load_model, trained_iterations
from deepim_warp.refine import refine


def _translation(d: np.ndarray) -> torch.Tensor:
    T = torch.eye(4, dtype=torch.float64)
    T[:3, 3] = torch.as_tensor(d, dtype=torch.float64)
    return T


def _moved(mesh: Mesh, d: np.ndarray) -> Mesh:
    """``mesh`` with its origin moved to ``-d`` in the object (vertices ``X + d``), colours kept."""
    colours = (mesh.vertex_colors.numpy() * 255).round().astype(np.uint8)
    tm = trimesh.Trimesh(mesh.vertices.double().numpy() + d, mesh.faces.numpy(), vertex_colors=colours,
                         process=False)
    return mesh_from_trimesh(tm, "m", 3000, torch.tensor([0.7, 0.7, 0.7]), f"{mesh.name}+{d.tolist()}", 0, 1.0)


def _write_json(path: str, result: dict) -> None:
    text = json.dumps(result, indent=1) + "\n"
    atomic_write(path, lambda tmp: tmp.write_text(text))


@torch.no_grad()
def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--assets", default=None, help="asset bundle (deepim-warp assets pack); default: bundled")
    ap.add_argument("--weights", default=None, help="a .safetensors file (default: the bundled weights)")
    ap.add_argument("--n", type=int, default=96, help="scenes (the benchmark's seen split)")
    ap.add_argument("--seed", type=int, default=11, help="seed of the scenes")
    ap.add_argument("--offsets-cm", default="0,5,10,20", help="origin distances from the object, cm")
    ap.add_argument("--direction", default="1,1,0.5", help="direction of the move in the object frame")
    ap.add_argument("--iters", type=int, default=None, help="refinement iterations (default: the weights')")
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--json", default=None)
    args = ap.parse_args()
    try:
        offsets = [float(x) for x in args.offsets_cm.split(",")]
        direction = np.array([float(x) for x in args.direction.split(",")], np.float64)
    except ValueError:
        ap.error(f"--offsets-cm / --direction: expected comma-separated numbers, got {args.offsets_cm!r}, "
                 f"{args.direction!r}")
    if len(direction) != 3 or not np.linalg.norm(direction) > 0:
        ap.error(f"--direction: expected three numbers, not all zero, got {args.direction!r}")
    if any(not (o >= 0) for o in offsets):
        ap.error(f"--offsets-cm: expected distances >= 0, got {args.offsets_cm!r}")
    if args.n < 1:
        ap.error(f"--n: expected an int >= 1, got {args.n}")
    if args.iters is not None and args.iters < 1:
        ap.error(f"--iters: expected an int >= 1, got {args.iters}")
    direction /= np.linalg.norm(direction)
    dev = torch.device(args.device)
    weights = args.weights or str(default_weights_path())
    iters = args.iters if args.iters is not None else (trained_iterations(weights) or 4)
    model = load_model(weights).to(dev).eval()
    assets = load_assets(args.assets, dev)
    chunks = list(synthetic_source(assets, "seen", n=args.n, seed=args.seed, synth_config=SynthConfig(),
                                   device=dev).chunks())
    result = {"machine": machine(dev), "weights": weights, "iters": iters, "n": args.n, "seed": args.seed,
              "direction": direction.tolist(), "rows": [], "complete": False}
    print(f"{'origin from object':>18} {'mean ADD cm':>11} {'median cm':>9} {'ADD<0.1d':>8} {'initial cm':>10}")
    for off in offsets:
        d = off / 100 * direction
        moved: dict[int, Mesh] = {}
        errors, passed, initial = [], [], []
        t0 = time.perf_counter()
        for c in chunks:
            objs = c.obj.tolist()
            meshes = [moved.setdefault(i, _moved(assets.meshes[i], d)) for i in objs]
            T0 = c.T_init.double().cpu() @ _translation(-d)
            T_gt = c.T_gt.double().cpu() @ _translation(-d)
            T = refine(c.images, c.K, meshes, T0.float().to(dev), iters=iters, model=model, device=dev)
            T = T.double().cpu()
            for b, i in enumerate(objs):
                P = assets.meshes[i].points.double().cpu() + torch.as_tensor(d)  # the same physical points
                with trusted():  # (float32 poses in float64: rigid to float32's rounding, not float64's)
                    errors.append(float(add(T[b][None], T_gt[b][None], P)))
                    initial.append(float(add(T0[b].float().double()[None], T_gt[b][None], P)))
                passed.append(errors[-1] < 0.1 * assets.meshes[i].diameter)
        row = {"offset_cm": off, "mean_add_cm": 100 * float(np.mean(errors)),
               "median_add_cm": 100 * float(np.median(errors)),
               "add_0.1d": 100 * float(np.mean(passed)), "initial_mean_add_cm": 100 * float(np.mean(initial)),
               "scenes": len(errors), "seconds": time.perf_counter() - t0}
        result["rows"].append(row)
        print(f"{off:>15.0f} cm {row['mean_add_cm']:>11.2f} {row['median_add_cm']:>9.2f} {row['add_0.1d']:>7.0f}% "
              f"{row['initial_mean_add_cm']:>10.2f}", flush=True)
        if args.json:
            _write_json(args.json, result)
    result["complete"] = True
    if args.json:
        _write_json(args.json, result)
        print(f"wrote {args.json}")


if __name__ == "__main__":
    main()
