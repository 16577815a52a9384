"""``deepim-warp demo``: refine the poses of the bundled objects in a built-in scene with the bundled weights.

The scene: the bundle's training objects (:func:`deepim_warp.training.assets.load_assets` with no path reads
the small bundle inside the package) standing in a row in front of the camera, each at a seeded random
rotation, rendered into one 480x640 image over a bundled background photo under a seeded random light.
Initial poses are the ground truth with the paper's noise (:func:`deepim_warp.training.synth.sample_pose_noise`:
15 degrees per Euler angle, 1/1/5 cm), and :func:`deepim_warp.refine.refine` runs ``iters`` iterations on all
objects of the image at once. Before/after metrics are printed (per object and the paper's table) and a PNG
is written: the observed image, the initial poses' contours (red) and the refined poses' contours (green).

The weights are ``deepim_warp/weights/deepim_warp.safetensors`` (set ``DEEPIM_WARP_WEIGHTS`` or pass
``weights=`` to use another file). When the file is missing the demo says so and fails
(:class:`MissingWeightsError`): it never shows results of an untrained network as if they were real.
"""

from __future__ import annotations

import json
import math
import os
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from deepim_warp.checks import check_device, check_int
from deepim_warp.evaluate import GREEN, RED, contours, rigid_float64
from deepim_warp.files import atomic_write, check_write_path
from deepim_warp.mesh import as_mesh_set
from deepim_warp.metrics import Evaluator, pose_errors
from deepim_warp.network import (
    DEFAULT_WEIGHTS,
    WEIGHTS_ENV,
    default_weights_path,
    load_model,
    trained_iterations,
)
from deepim_warp.refine import refine, rendered_masks
from deepim_warp.render import random_lights, render
from deepim_warp.scenes import default_intrinsics

__all__ = [
    "DEFAULT_WEIGHTS",
    "WEIGHTS_ENV",
    "DemoResult",
    "DemoScene",
    "MissingWeightsError",
    "default_weights_path",
    "demo_scene",
    "run_demo",
]

class MissingWeightsError(FileNotFoundError):
    """The weights file the demo needs does not exist."""


@dataclass
class DemoScene:
    """The built-in scene: one observed image of several objects.

    Attributes:
        image: (1, 3, H, W) float in [0, 1].
        K: (3, 3) float intrinsics.
        meshes: the objects (one per pose).
        names: their display names.
        T_gt: (n, 4, 4) ground-truth poses, metres.
        T_init: (n, 4, 4) initial poses (ground truth + the paper's noise).
        symmetries: per object, its ``(S, 4, 4)`` symmetry set from the bundle (identity first), or None
            (asymmetric, or a bundle packed without symmetries).
    """

    image: torch.Tensor
    K: torch.Tensor
    meshes: list
    names: list[str]
    T_gt: torch.Tensor
    T_init: torch.Tensor
    symmetries: list[torch.Tensor | None]


def _random_rotations(n: int, gen: torch.Generator) -> torch.Tensor:
    q = torch.randn(n, 4, generator=gen, dtype=torch.float64)
    q = q / q.norm(dim=-1, keepdim=True)
    w, x, y, z = q.unbind(-1)
    return torch.stack([
        1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
        2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
        2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y),
    ], dim=-1).reshape(n, 3, 3)


def demo_scene(
    assets=None,
    size: tuple[int, int] = (480, 640),
    seed: int = 7,
    max_objects: int = 5,
    device: torch.device | str = "cpu",
) -> DemoScene:
    """Build the demo's scene from the bundled (or given) assets.

    Args:
        assets: a loaded bundle; None loads the one inside the package.
        size: (H, W) of the image.
        seed: seed of rotations, light, background choice and initial-pose noise.
        max_objects: at most this many of the bundle's training objects (in bundle order).
        device: where to render.
    """
    from deepim_warp.training.assets import load_assets
    from deepim_warp.training.synth import SynthConfig, sample_pose_noise

    max_objects = check_int(max_objects, "max_objects", 1)  # (0 gave one object, -2 all but the last two)
    dev = check_device(device)
    if assets is None:
        assets = load_assets(None, dev)
    idx = [i for i, s in enumerate(assets.splits) if s == "train"][:max_objects] or list(range(len(assets)))[:1]
    meshes = [assets.meshes[i] for i in idx]
    names = [assets.names[i].split("/", 1)[-1] for i in idx]
    H, W = size
    K = default_intrinsics(size)
    gen = torch.Generator().manual_seed(seed)
    n = len(meshes)
    # A row of objects, spaced by their diameters, at the depth where the row spans 80% of the image width.
    d = torch.tensor([float(m.diameter) for m in meshes], dtype=torch.float64)
    gaps = 0.85 * d
    centres = torch.cumsum(gaps, 0) - gaps / 2
    span = float(gaps.sum())
    centres = centres - span / 2  # the row [0, span] centred on the optical axis
    z = max(float(K[0, 0]) * span / (0.8 * W), 0.45)
    T = torch.eye(4, dtype=torch.float64).repeat(n, 1, 1)
    T[:, :3, :3] = _random_rotations(n, gen)
    T[:, 0, 3] = centres
    T[:, 1, 3] = torch.randn(n, generator=gen, dtype=torch.float64) * 0.01
    T[:, 2, 3] = z + torch.randn(n, generator=gen, dtype=torch.float64) * 0.02
    T = T.float()
    if assets.backgrounds.shape[0]:
        b = int(torch.randint(assets.backgrounds.shape[0], (1,), generator=gen))
        bg = assets.backgrounds[b:b + 1].to(dev).float() / 255.0
        bg = F.interpolate(bg, size=size, mode="bilinear", align_corners=False, antialias=True)[0]
    else:  # a bundle without photos: a plain vertical gradient
        ramp = torch.linspace(0.25, 0.75, H, device=dev)[:, None].expand(H, W)
        bg = torch.stack([ramp, ramp * 0.9, ramp * 0.8])
    light = random_lights(1, gen, dev)
    out = render(meshes, T[None].to(dev), K.to(dev), size, light=light, background=bg)
    T_init = sample_pose_noise(T, SynthConfig(), gen)
    syms = [None if assets.symmetries is None or assets.symmetries[i] is None else assets.symmetries[i].cpu()
            for i in idx]
    return DemoScene(image=out.rgb.clamp(0, 1), K=K, meshes=meshes, names=names, T_gt=T, T_init=T_init,
                     symmetries=syms)


@dataclass
class DemoResult:
    """What :func:`run_demo` returns.

    Attributes:
        scene: the :class:`DemoScene`.
        T_refined: (n, 4, 4) refined poses.
        summary: the :class:`~deepim_warp.metrics.Evaluator` summary (iterations 0..iters).
        png: the overlay image written.
        seconds: wall time of the refinement.
        weights: the weights file used.
    """

    scene: DemoScene
    T_refined: torch.Tensor
    summary: dict
    png: Path
    seconds: float
    weights: Path


def _scene_contours(scene: DemoScene, T: torch.Tensor, device, width: int = 2) -> torch.Tensor:
    """(1, 1, H, W) union of each object's own silhouette contour (objects rendered one per view)."""
    H, W = scene.image.shape[-2:]
    mesh_set = as_mesh_set(scene.meshes)
    n = len(scene.meshes)
    ids = torch.arange(n, device=device)[:, None]
    T = T.to(device).float()
    K = scene.K.to(device).expand(n, 3, 3)
    front = T[:, 2, 3] > 0.01
    sil = rendered_masks(mesh_set, T[front], K[front], ids[front], (H, W))
    return contours(sil, width).any(dim=0, keepdim=True)


def run_demo(
    weights: str | os.PathLike | None = None,
    out: str | os.PathLike = "out/demo.png",
    iters: int | None = None,
    device: torch.device | str = "cpu",
    seed: int = 7,
    max_objects: int = 5,
    json_path: str | os.PathLike | None = None,
    print_fn: Callable[[str], None] | None = print,
    assets_path: str | os.PathLike | None = None,
) -> DemoResult:
    """Run the demo (see the module docstring): build the scene, refine, print metrics, write the PNG.

    Args:
        weights: the ``.safetensors`` file; None: :func:`default_weights_path`.
        out: the PNG to write (observed | initial contours in red | refined contours in green).
        iters: refinement iterations; None: as many as the weights were trained to unroll (recorded in the
            file by training, see :func:`~deepim_warp.network.trained_iterations`), else 4.
        device: where to render and refine.
        seed: the scene's seed.
        max_objects: objects in the scene.
        json_path: also write the metrics as JSON here.
        print_fn: where the report goes (None: nowhere).
        assets_path: the asset bundle to take the objects from; None: the small one inside the package.

    Raises:
        MissingWeightsError: the weights file does not exist (nothing is computed).
        ValueError: ``out`` does not end in ``.png`` (nothing is computed). IsADirectoryError /
        NotADirectoryError: ``out`` or ``json_path`` is a folder, or a file is in the way of its folder (nothing is
        computed).
    """
    from PIL import Image

    from deepim_warp.training.assets import load_assets

    if Path(out).suffix.lower() != ".png":
        raise ValueError(f"out: expected a path ending in .png for the overlay picture, got {str(out)!r}")
    # (before the work, and named: atomic_write's own check says 'path:' after the refinement)
    check_write_path(out, "out")
    if json_path is not None:
        check_write_path(json_path, "json_path")
    path = Path(weights) if weights is not None else default_weights_path()
    if not path.is_file():
        whence = "" if weights is not None else (f" (${WEIGHTS_ENV}'s)" if os.environ.get(WEIGHTS_ENV)
                                                 else " (the bundled weights)")
        raise MissingWeightsError(
            f"weights: no weights file at {path}{whence}. The demo refines with trained weights only: train them "
            f"(deepim-warp train --preset h100_20min) and copy the run's model.safetensors to {DEFAULT_WEIGHTS} "
            f"(its model.json beside it as {DEFAULT_WEIGHTS.with_suffix('.json').name}), or point --weights / "
            f"${WEIGHTS_ENV} at a file written by save_model"
        )
    dev = check_device(device)
    model = load_model(path, device=dev)
    if iters is None:
        iters = trained_iterations(path) or 4
    scene = demo_scene(load_assets(assets_path, dev), seed=seed, max_objects=max_objects, device=dev)
    n = len(scene.meshes)
    t = time.perf_counter()
    _, hist = refine(scene.image, scene.K.to(dev), scene.meshes, scene.T_init.to(dev), iters=iters, model=model,
                     device=dev, return_history=True)
    seconds = time.perf_counter() - t
    poses = rigid_float64(hist.poses)

    ev = Evaluator()
    K = scene.K.double()
    T_gt = rigid_float64(scene.T_gt)
    syms = [None if S is None else S.double() for S in scene.symmetries]
    for i, (mesh, name) in enumerate(zip(scene.meshes, scene.names, strict=True)):
        ev.register_object(i, mesh.points.double(), float(mesh.diameter), symmetries=syms[i], name=name)
        for it in range(poses.shape[0]):
            ev.add(i, it, poses[it, i:i + 1], T_gt[i:i + 1], K)
    summary = ev.summary()

    def errors(T):  # per object; a symmetric one against its closest equivalent pose, as the evaluator does
        e = [pose_errors(T[i:i + 1], T_gt[i:i + 1], m.points.double(), K, syms[i])
             for i, m in enumerate(scene.meshes)]
        return torch.cat([x["rot_deg"] for x in e]), torch.cat([x["trans_cm"] for x in e])

    r0, t0 = errors(poses[0])
    r1, t1 = errors(poses[-1])

    img = scene.image.to(dev)
    red = torch.where(_scene_contours(scene, poses[0].float(), dev),
                      torch.tensor(RED, device=dev).view(1, 3, 1, 1), img)
    green = torch.where(_scene_contours(scene, poses[-1].float(), dev),
                        torch.tensor(GREEN, device=dev).view(1, 3, 1, 1), img)
    strip = torch.cat([img, red, green], dim=3)[0]
    pixels = Image.fromarray((strip.clamp(0, 1).permute(1, 2, 0).cpu().numpy() * 255 + 0.5).astype(np.uint8))
    png = atomic_write(out, lambda tmp: pixels.save(tmp, format="PNG"))

    if print_fn is not None:
        print_fn(f"deepim-warp demo: {n} objects in one {scene.image.shape[-1]}x{scene.image.shape[-2]} image, "
                 f"initial poses from the paper's noise, {iters} iterations on {dev} in {seconds:.2f} s "
                 f"with {path}")
        w = max(len(s) for s in scene.names)
        print_fn(f"{'object'.ljust(w)} | rot err deg: init -> refined | trans err cm: init -> refined")
        for i, name in enumerate(scene.names):
            print_fn(f"{name.ljust(w)} | {r0[i]:8.2f} -> {r1[i]:8.2f}         | {t0[i]:7.2f} -> {t1[i]:7.2f}")
        print_fn(f"{'mean'.ljust(w)} | {r0.mean():8.2f} -> {r1.mean():8.2f}         | "
                 f"{t0.mean():7.2f} -> {t1.mean():7.2f}")
        print_fn("")
        print_fn(ev.format_tables())
        print_fn(f"\nwrote {png} (left to right: observed image, initial poses in red, refined poses in green)")
    if json_path is not None:
        doc = {"weights": str(path), "iters": iters, "seed": seed, "objects": scene.names, "seconds": seconds,
               "rot_err_deg": {"init": r0.tolist(), "refined": r1.tolist()},
               "trans_err_cm": {"init": t0.tolist(), "refined": t1.tolist()},
               "summary": summary}
        text = json.dumps(_finite(doc), indent=1) + "\n"
        atomic_write(json_path, lambda tmp: tmp.write_text(text))
        if print_fn is not None:
            print_fn(f"wrote {json_path} (the errors per object and the metrics per iteration)")
    return DemoResult(scene=scene, T_refined=poses[-1].float(), summary=summary, png=png, seconds=seconds,
                      weights=path)


def _finite(x):
    if isinstance(x, dict):
        return {str(k): _finite(v) for k, v in x.items()}
    if isinstance(x, list):
        return [_finite(v) for v in x]
    if isinstance(x, float) and not math.isfinite(x):
        return None
    return x
