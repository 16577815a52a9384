"""Tracking on synthetic sequences: the tracker against refining every frame alone, and against no update.

Each sequence is one object of the bundle swinging about a point in view (up to ``--speed-cm`` a frame) and
turning steadily (``--speed-deg`` a frame about a random axis) in front of a background photo, rendered with a
random light. Three ways to
follow it, all from the first frame's true pose (the paper's tracking experiment, 4.5):

- ``tracked``: :class:`deepim_warp.tracking.Tracker`, each frame refined from the last (lost objects are not
  re-initialised: there is no detector here; the table counts the frames marked lost);
- ``per-frame``: every frame refined alone from its true pose with the paper's training noise (what a refiner
  fed by a detector of that accuracy gets);
- ``held``: the first frame's pose kept (what a tracker that does nothing scores).

Prints a table of the YCB-Video metrics over all frames and writes JSON (after every sequence, ``"complete":
false`` until the end) and a picture of the first sequence's tracked contours. Example (2-core CPU, the bundled
weights: about 0.2 s a frame and method)::

    python benchmarks/track.py --assets out/assets.npz --split train --sequences 6 --frames 30 \\
        --json out/track.json --picture out/track.png
"""

from __future__ import annotations

import argparse
import json
import math
import re
import time

import torch
import torch.nn.functional as F
from deepim_warp.training.assets import load_assets
from deepim_warp.training.synth import SynthConfig, sample_pose_noise
from kornia.geometry.conversions import axis_angle_to_rotation_matrix
from tqdm import tqdm

from deepim_warp.bench import machine
from deepim_warp.evaluate import GREEN, RED, draw_contours, overlay_grid
from deepim_warp.files import atomic_write
from deepim_warp.geometry import quaternion_to_rotation_matrix
from deepim_warp.metrics import Evaluator, rotation_error, translation_error
from deepim_warp.network import default_weights_path, load_model, trained_iterations
from deepim_warp.refine import refine
from deepim_warp.render import random_lights, render
from deepim_warp.tracking import Tracker

METHODS = ("tracked", "per-frame", "held")
COLUMNS = (("auc_add(-s)", "AUC ADD(-S)"), ("add(-s)_0.1d", "ADD(-S) 0.1d"), ("deg_cm_5", "(5deg, 5cm)"),
           ("proj2d_5px", "Proj.2D 5px"), ("mean_rot_deg", "rot deg"), ("mean_trans_cm", "trans cm"))


def _random_rotation(g: torch.Generator) -> torch.Tensor:
    return quaternion_to_rotation_matrix(torch.randn(4, generator=g, dtype=torch.float64))  # uniform


def _unit(g: torch.Generator) -> torch.Tensor:
    v = torch.randn(3, generator=g, dtype=torch.float64)
    return v / v.norm()


def sequence(assets, obj: int, frames: int, K: torch.Tensor, size: tuple[int, int], speed_cm: float,
             speed_deg: float, g: torch.Generator, device) -> tuple[torch.Tensor, torch.Tensor]:
    """``(frames, 3, H, W)`` images and ``(frames, 4, 4)`` float64 true poses of one object moving steadily."""
    H, W = size
    T = torch.eye(4, dtype=torch.float64).repeat(frames, 1, 1)
    R0 = _random_rotation(g)
    z0 = 0.6 + 0.3 * float(torch.rand(1, generator=g))
    t0 = torch.tensor([0.0, 0.0, z0], dtype=torch.float64)
    t0[:2] = (torch.rand(2, generator=g, dtype=torch.float64) - 0.5) * 0.1
    # The centre starts at t0 and swings on a sine per axis (one period in 40 frames, random phases, half as far
    # in depth), about a point up to 6.4 cm from t0: at 1 cm a frame 8.5 cm peak to peak in x and y, 4.2 cm in z.
    # The speed never exceeds speed_cm a frame. At 1 cm a frame the object's centre stayed in the 480x640 image in
    # 40 of 40 sequences per split (parts of large objects left it in 4 to 8 of 40; at 2 cm the centre left in 9
    # of 20).
    amp = torch.tensor([1.0, 1.0, 0.5], dtype=torch.float64) / 1.5 * (speed_cm / 100) * 40 / (2 * math.pi)
    phase = torch.rand(3, generator=g, dtype=torch.float64) * 2 * math.pi
    axis = _unit(g)
    for f in range(frames):
        T[f, :3, :3] = axis_angle_to_rotation_matrix((axis * math.radians(speed_deg) * f)[None])[0] @ R0
        T[f, :3, 3] = t0 + amp * (torch.sin(2 * math.pi * f / 40 + phase) - torch.sin(phase))
    bg = assets.backgrounds
    if bg.shape[0]:
        photo = bg[int(torch.randint(0, bg.shape[0], (1,), generator=g))][None].float() / 255
        background = F.interpolate(photo, size=size, mode="bilinear", align_corners=False).to(device)
    else:
        background = torch.full((1, 3, H, W), 0.5, device=device)
    light = random_lights(1, g, device)
    images = []
    for f in range(frames):
        out = render([assets.meshes[obj]], T[f][None, None].float().to(device), K.float().to(device), size,
                     mesh_ids=torch.zeros(1, 1, dtype=torch.long, device=device), light=light, background=background)
        images.append(out.rgb[0].clamp(0, 1))
    return torch.stack(images), T


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--assets", default=None, help="asset bundle (deepim-warp assets pack); default: bundled")
    ap.add_argument("--split", default="train", choices=["train", "unseen"], help="which objects move")
    ap.add_argument("--sequences", type=int, default=6)
    ap.add_argument("--frames", type=int, default=30)
    ap.add_argument("--size", default="480x640", help="HxW of the frames")
    ap.add_argument("--speed-cm", type=float, default=1.0, help="peak translation a frame, cm")
    ap.add_argument("--speed-deg", type=float, default=3.0, help="rotation a frame, degrees")
    ap.add_argument("--weights", default=None, help="default: the bundled weights")
    ap.add_argument("--iters", type=int, default=None, help="default: as the weights were trained")
    ap.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--json", default=None)
    ap.add_argument("--picture", default=None, help="PNG of the first sequence's tracked contours")
    args = ap.parse_args()
    if args.iters is not None and args.iters < 1:
        raise SystemExit(f"--iters: expected an int >= 1 (or none: as the weights were trained), got {args.iters}")
    for name in ("sequences", "frames"):
        if getattr(args, name) < 1:
            raise SystemExit(f"--{name}: expected an int >= 1, got {getattr(args, name)}")
    size = re.fullmatch(r"\s*(\d+)\s*[xX]\s*(\d+)\s*", args.size)
    if size is None or min(int(size[1]), int(size[2])) < 1:
        raise SystemExit(f"--size: expected HxW, two ints >= 1 (480x640), got {args.size!r}")
    H, W = int(size[1]), int(size[2])
    device = torch.device(args.device)
    assets = load_assets(args.assets)
    pool = [i for i, s in enumerate(assets.splits) if s == args.split]
    if not pool:
        raise SystemExit(f"--split: the bundle has no {args.split!r} objects")
    weights = args.weights or default_weights_path()
    model = load_model(weights, device)
    iters = args.iters if args.iters is not None else (trained_iterations(weights) or 4)
    scale = W / 640  # YCB-Video's focal lengths, scaled to the frame width; the principal point in the middle
    K = torch.tensor([[1066.8 * scale, 0, (W - 1) / 2], [0, 1067.5 * scale, (H - 1) / 2], [0, 0, 1]],
                     dtype=torch.float64)
    g = torch.Generator().manual_seed(args.seed)
    noise = SynthConfig()  # the paper's rendered-pose noise, as the training scenes draw it
    evals = {m: Evaluator() for m in METHODS}
    registered, lost_frames, seconds, rows = set(), 0, {m: 0.0 for m in METHODS}, []
    result = {"machine": machine(device), "args": vars(args), "iters": iters, "complete": False}

    def write():
        if args.json:
            text = json.dumps(result, indent=1) + "\n"
            atomic_write(args.json, lambda tmp: tmp.write_text(text))

    for s in tqdm(range(args.sequences), desc="sequences"):
        obj = pool[int(torch.randint(0, len(pool), (1,), generator=g))]
        images, T_gt = sequence(assets, obj, args.frames, K, (H, W), args.speed_cm, args.speed_deg, g, device)
        if obj not in registered:
            mesh = assets.meshes[obj]
            syms = None if assets.symmetries is None else assets.symmetries[obj]
            for e in evals.values():
                e.register_object(obj, mesh.points, float(assets.diameters[obj]), syms, assets.names[obj])
            registered.add(obj)
        t = time.perf_counter()
        steps = Tracker(assets.meshes[obj], K, T_gt[0], model=model, iters=iters, device=device).track(
            images, progress=False)
        seconds["tracked"] += time.perf_counter() - t
        tracked = torch.stack([st.T_co for st in steps])
        lost = sum(bool(st.lost) for st in steps)
        lost_frames += lost
        T_noisy = sample_pose_noise(T_gt, noise, g)
        t = time.perf_counter()
        per_frame = torch.stack([torch.as_tensor(refine(images[f], K, assets.meshes[obj], T_noisy[f], iters=iters,
                                                        model=model, device=device)).cpu().double()
                                 for f in range(args.frames)])
        seconds["per-frame"] += time.perf_counter() - t
        held = T_gt[0].expand(args.frames, 4, 4)
        Kb = K.expand(args.frames, 3, 3)
        for m, T in (("tracked", tracked), ("per-frame", per_frame), ("held", held)):
            evals[m].add(obj, 0, T.double(), T_gt, Kb)
        row = {"sequence": s, "object": assets.names[obj], "lost_frames": lost}
        for m, T in (("tracked", tracked), ("per-frame", per_frame), ("held", held)):
            row[f"{m} trans cm"] = float(translation_error(T.double(), T_gt).mean())
            row[f"{m} rot deg"] = float(rotation_error(T.double(), T_gt).mean())
        rows.append(row)
        if s == 0 and args.picture:
            picks = sorted({0, args.frames // 3, 2 * args.frames // 3, args.frames - 1})
            tiles = [draw_contours(images[f].cpu(), [assets.meshes[obj]], tracked[f][None], K,
                                   [RED if bool(steps[f].lost) else GREEN]) for f in picks]
            grid = overlay_grid(torch.stack(tiles), ncols=len(tiles))
            from PIL import Image

            atomic_write(args.picture, lambda tmp, im=grid: Image.fromarray(im).save(tmp, format="PNG"))
        result.update(sequences=rows, lost_frames=lost_frames,
                      methods={m: e.summary()["all"][0] for m, e in evals.items()},
                      frames_per_s={m: (s + 1) * args.frames / max(seconds[m], 1e-9) for m in ("tracked", "per-frame")})
        write()

    n = args.sequences * args.frames
    print(f"{args.sequences} sequences x {args.frames} frames of {args.split} objects at {H}x{W}, "
          f"{args.speed_cm:g} cm and {args.speed_deg:g} deg a frame, {iters} iterations, on {device}")
    print(f"{'method':<10} | " + " | ".join(f"{h:>12}" for _, h in COLUMNS) + " | frames/s")
    for m in METHODS:
        summ = result["methods"][m]
        fps = result["frames_per_s"].get(m)
        print(f"{m:<10} | " + " | ".join(f"{summ[k]:>12.2f}" for k, _ in COLUMNS) + " | "
              + (f"{fps:8.1f}" if fps else "       -"))
    print("per sequence, mean translation / rotation error (cm / deg; not symmetry-aware) and lost frames:")
    for r in rows:
        print(f"  {r['object'][:36]:<36} " + "  ".join(f"{m} {r[m + ' trans cm']:5.2f} / {r[m + ' rot deg']:5.1f}"
                                                   for m in METHODS) + f"  lost {r['lost_frames']}")
    print(f"tracked: {lost_frames} of {n} frames marked lost (the paper's rule: mean last update over 10 frames "
          "> 10 deg or 1 cm)")
    result["complete"] = True
    write()
    if args.json:
        print(f"wrote {args.json}")
    if args.picture:
        print(f"wrote {args.picture}")


if __name__ == "__main__":
    main()
