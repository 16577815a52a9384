"""Evaluation of a refiner: the held-out synthetic benchmark and BOP datasets (``deepim-warp eval``).

Two kinds of test sets, both streamed in chunks (never all images in memory):

- **The synthetic benchmark** (:func:`synthetic_source`): scenes synthesised by
  :func:`deepim_warp.training.synth.synthesize` from a fixed seed, in three splits (:data:`SPLITS`):
  ``"seen"`` (training objects, no occluder), ``"seen_occluded"`` (training objects with a YCB-style nearby
  occluder) and ``"unseen"`` (the bundle's held-out ``unseen`` objects, never trained on). Chunk ``c`` of a
  split is drawn from its own generator seeded by ``(seed, split, c)``, so the benchmark is the same whatever
  the batch size of the refiner and whichever chunks are run.
- **Any BOP dataset** (:func:`bop_source`) through :class:`deepim_warp.bop.BopDataset`: initial poses from a
  BOP results CSV when given (each annotated instance takes the estimate of its object in its image whose
  translation is nearest), else from the paper's noise around the ground truth (fixed seed).

:func:`evaluate_source` refines every object with :func:`deepim_warp.refine.refine` (``return_history``),
feeds :class:`deepim_warp.metrics.Evaluator` the pose after every iteration 0..iters and keeps the first
samples for an overlay grid: the observed image with the contour of the mesh rendered at the initial pose
(red) and at the refined pose (green), as in the paper's figures. :func:`run_evaluation` does it for several
sources, prints the paper's tables, writes ``eval.json`` (with the weights and settings used) and one
``overlays_<name>.png`` per source.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import os
import time
from collections.abc import Callable, Iterable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from deepim_warp.checks import ShapeError, check_device, check_int
from deepim_warp.files import atomic_write
from deepim_warp.mesh import Mesh, MeshSet, as_mesh_set
from deepim_warp.metrics import Evaluator
from deepim_warp.network import DeepIMNet, load_model
from deepim_warp.refine import refine, rendered_masks

__all__ = [
    "SPLITS",
    "EvalChunk",
    "EvalResult",
    "EvalSource",
    "benchmark_config",
    "bop_source",
    "contours",
    "draw_contours",
    "draw_poses",
    "evaluate_source",
    "overlay_grid",
    "pose_contours",
    "render_overlays",
    "rigid_float64",
    "run_evaluation",
    "synthetic_source",
]

SPLITS: tuple[str, ...] = ("seen", "seen_occluded", "unseen")
"""The synthetic benchmark's splits: training objects alone, training objects occluded, unseen objects."""

RED = (1.0, 0.1, 0.1)
"""Contour colour of the initial poses in the overlays (RGB in [0, 1])."""

GREEN = (0.1, 1.0, 0.2)
"""Contour colour of the refined poses in the overlays (RGB in [0, 1])."""


# --------------------------------------------------------------------------------------------------------------
# sources


@dataclass
class EvalChunk:
    """A few objects to refine, one per image.

    Attributes:
        images: (n, 3, H, W) float in [0, 1], the observed images.
        K: (n, 3, 3) float intrinsics, pixels.
        obj: (n,) int64 index into the source's ``meshes`` of each sample's object.
        T_gt: (n, 4, 4) float ground-truth ``T_co``, metres.
        T_init: (n, 4, 4) float initial ``T_co`` to refine, metres.
        depth: (n, 1, H, W) observed depth in metres (for depth-variant networks), or None.
    """

    images: torch.Tensor
    K: torch.Tensor
    obj: torch.Tensor
    T_gt: torch.Tensor
    T_init: torch.Tensor
    depth: torch.Tensor | None = None


@dataclass
class EvalSource:
    """A named test set: its objects and a function that yields its chunks.

    Attributes:
        name: the set's name (a benchmark split, or ``"bop:<dataset>/<split>"``).
        meshes: the objects, indexed by :attr:`EvalChunk.obj`.
        object_keys: one key per mesh for the evaluator's per-object rows (names or BOP ids).
        symmetries: one ``(S, 4, 4)`` symmetry set (identity first) or None per mesh.
        chunks: a callable returning an iterator of :class:`EvalChunk`.
        size: the number of samples it yields, when known.
        info: settings worth recording in the JSON (seed, noise, counts skipped, ...).
    """

    name: str
    meshes: list[Mesh]
    object_keys: list
    symmetries: list[torch.Tensor | None]
    chunks: Callable[[], Iterator[EvalChunk]]
    size: int | None = None
    info: dict = field(default_factory=dict)


def benchmark_config(base, split: str):
    """The :class:`~deepim_warp.training.synth.SynthConfig` of one benchmark split, derived from ``base``.

    ``"seen"``: style ``"single"`` (no occluder) on the ``"train"`` objects; ``"seen_occluded"``: style
    ``"ycb"`` (the target and a nearby occluder, paper 4.5) on the ``"train"`` objects; ``"unseen"``: style
    ``"single"`` on the bundle's ``"unseen"`` objects, so it differs from ``"seen"`` in the objects only.
    Everything else (image size, camera, pose distributions, augmentation, initial-pose noise) is ``base``'s.
    """
    if split not in SPLITS:
        raise ValueError(f"split: expected one of {SPLITS}, got {split!r}")
    style, objects = {"seen": ("single", "train"), "seen_occluded": ("ycb", "train"),
                      "unseen": ("single", "unseen")}[split]
    return dataclasses.replace(base, style=style, split=objects)


def _split_seed(seed: int, name: str, chunk: int) -> int:
    digest = hashlib.sha256(f"{seed}/{name}/{chunk}".encode()).digest()
    return int.from_bytes(digest[:8], "little") & ((1 << 63) - 1)


def synthetic_source(
    assets,
    split: str,
    n: int = 200,
    seed: int = 2024,
    synth_config=None,
    device: torch.device | str = "cpu",
    chunk: int = 8,
) -> EvalSource:
    """One split of the held-out synthetic benchmark (see the module docstring).

    Args:
        assets: a loaded bundle (:func:`deepim_warp.training.assets.load_assets`).
        split: one of :data:`SPLITS`.
        n: number of scenes (one target object each).
        seed: the benchmark's seed (the default is the benchmark; change it only for a different set).
        synth_config: the :class:`~deepim_warp.training.synth.SynthConfig` the splits are derived from (image
            size, pose distribution, augmentation); None: the default config.
        device: where scenes are synthesised (and refined).
        chunk: scenes per synthesis call; part of the benchmark's definition (keep the default).

    Raises:
        ValueError: an unknown ``split``. :class:`~deepim_warp.training.synth.MissingObjectsError` (a
        ValueError): the bundle has no objects for it (a bundle without ``unseen`` objects has no
        ``"unseen"`` benchmark), found here rather than when the first scenes are drawn.
    """
    from deepim_warp.training.synth import SynthConfig, check_objects, synthesize

    if split not in SPLITS:
        raise ValueError(f"split: expected one of {SPLITS}, got {split!r}")
    n = check_int(n, "n", 1)
    base = synth_config if synth_config is not None else SynthConfig()
    cfg = benchmark_config(base, split)
    check_objects(assets, cfg)
    dev = check_device(device)

    def chunks() -> Iterator[EvalChunk]:
        for c in range(math.ceil(n / chunk)):
            b = min(chunk, n - c * chunk)
            gen = torch.Generator().manual_seed(_split_seed(seed, split, c))
            batch = synthesize(assets, cfg, b, gen, dev)
            yield EvalChunk(images=batch.image, K=batch.K, obj=batch.target.long(), T_gt=batch.T_gt,
                            T_init=batch.T_init, depth=batch.depth)

    return EvalSource(
        name=split, meshes=list(assets.meshes), object_keys=list(assets.names),
        symmetries=list(assets.symmetries) if assets.symmetries is not None else [None] * len(assets.meshes),
        chunks=chunks, size=n,
        info={"kind": "synthetic", "split": split, "n": n, "seed": seed, "chunk": chunk,
              "assets": getattr(assets, "path", "")},
    )


def bop_source(
    root: str | os.PathLike,
    split: str = "test",
    obj_ids: Sequence[int] | None = None,
    results_csv: str | os.PathLike | None = None,
    max_items: int | None = None,
    seed: int = 0,
    targets: str | os.PathLike | None = None,
    min_visib_fract: float = 0.0,
    chunk: int = 8,
    noise=None,
    load_depth: bool = False,
) -> EvalSource:
    """A BOP-format dataset as a test set.

    Args:
        root: the dataset folder (``models/``, ``<split>/``).
        split: the split folder.
        obj_ids: evaluate only these objects (default all).
        results_csv: initial poses from a BOP results CSV (``scene_id,im_id,obj_id,score,R,t,time``); each
            annotated instance takes the estimate of the same object in the same image whose translation is
            nearest to its ground truth; instances without an estimate are skipped and counted. None: the
            paper's noise around the ground truth (:func:`deepim_warp.training.synth.sample_pose_noise` with
            ``noise``'s settings, seeded by ``seed``).
        max_items: evaluate at most this many instances (the first ones; default all); an int >= 1.
        seed: seed of the initial-pose noise.
        targets: a BOP targets file (``test_targets_bop19.json``) to restrict the instances.
        min_visib_fract: skip instances less visible than this.
        chunk: instances refined per call.
        noise: the :class:`~deepim_warp.training.synth.SynthConfig` whose ``rotation_noise_deg``,
            ``max_rotation_deg`` and ``translation_noise`` draw the initial poses; None: the paper's values.
        load_depth: read the observed depth maps into :attr:`EvalChunk.depth` (for a depth-variant network;
            the dataset's ``depth/`` folders must exist).
    """
    from deepim_warp.bop import BopDataset, read_bop_results
    from deepim_warp.symmetry import symmetries_from_bop
    from deepim_warp.training.synth import SynthConfig, sample_pose_noise

    noise = noise if noise is not None else SynthConfig()
    if max_items is not None:  # (0 or -1 evaluated nothing and wrote an eval.json of 0 instances)
        max_items = check_int(max_items, "max_items", 1)

    ds = BopDataset(root, split, obj_ids=obj_ids, targets=targets, min_visib_fract=min_visib_fract,
                    load_depth=load_depth, load_mask=False)
    ids = sorted(int(o) for o in obj_ids) if obj_ids is not None else sorted(ds.models_info)
    count = len(ds) if max_items is None else min(len(ds), int(max_items))
    estimates: dict[tuple[int, int, int], list[torch.Tensor]] = {}
    if results_csv is not None:
        for r in read_bop_results(results_csv):
            estimates.setdefault((r.scene_id, r.im_id, r.obj_id), []).append(torch.as_tensor(r.T_co).float())
    info = {"kind": "bop", "root": str(root), "split": split, "n": count,
            "init": "results_csv" if results_csv is not None else "paper_noise", "seed": seed,
            "results_csv": None if results_csv is None else str(results_csv)}
    index = {o: i for i, o in enumerate(ids)}
    # 1-degree steps for a continuous symmetry, as the BOP toolkit's default (a step of 1% of the diameter
    # along the rim) and the packer's sets: the closest symmetric ground truth is then within half a degree.
    symmetries = [symmetries_from_bop(ds.models_info[o], n_continuous=360) for o in ids]

    def chunks() -> Iterator[EvalChunk]:
        gen = torch.Generator().manual_seed(seed)
        skipped = 0
        buf: list[dict] = []

        def flush():
            by_size: dict[tuple, list[dict]] = {}
            for it in buf:
                by_size.setdefault(tuple(it["image"].shape), []).append(it)
            for items in by_size.values():
                T_gt = torch.stack([it["T_co"] for it in items])
                if results_csv is None:
                    T_init = sample_pose_noise(T_gt, noise, gen)
                else:
                    T_init = torch.stack([it["T_init"] for it in items])
                yield EvalChunk(
                    images=torch.stack([it["image"] for it in items]), K=torch.stack([it["K"] for it in items]),
                    obj=torch.tensor([index[it["obj_id"]] for it in items]), T_gt=T_gt, T_init=T_init,
                    depth=torch.stack([it["depth"] for it in items]) if load_depth else None,
                )
            buf.clear()

        for i in range(count):
            item = ds[i]
            if results_csv is not None:
                cands = estimates.get((item["scene_id"], item["im_id"], item["obj_id"]))
                if not cands:
                    skipped += 1
                    continue
                d = torch.stack([(c[:3, 3] - item["T_co"][:3, 3]).norm() for c in cands])
                item["T_init"] = cands[int(d.argmin())]
            buf.append(item)
            if len(buf) >= chunk:
                yield from flush()
        if buf:
            yield from flush()
        info["skipped_without_estimate"] = skipped

    name = f"bop:{Path(root).name}/{split}"
    return EvalSource(name=name, meshes=[ds.mesh(o) for o in ids], object_keys=ids, symmetries=symmetries,
                      chunks=chunks, size=count, info=info)


# --------------------------------------------------------------------------------------------------------------
# overlays


def contours(mask: torch.Tensor, width: int = 2) -> torch.Tensor:
    """The boundary of binary masks: pixels of the mask with a 4-neighbour outside it, thickened to ``width``.

    Args:
        mask: (B, 1, H, W) bool or float (foreground > 0.5).
        width: line width in pixels (>= 1), grown inwards and outwards from the boundary.

    Returns:
        (B, 1, H, W) bool.
    """
    m = (mask > 0.5).float() if mask.dtype != torch.bool else mask.float()
    eroded = -F.max_pool2d(-F.pad(m, (1, 1, 1, 1), value=0.0), 3, stride=1)
    edge = (m - eroded) > 0.5
    if width > 1:
        # A window past twice the image covers all of it from every pixel: the same edge, without the hang of a
        # huge pooling window (line_width=10**9).
        k = min(2 * (width // 2) + 1, 2 * max(m.shape[-2:]) + 1)
        edge = F.max_pool2d(edge.float(), k, stride=1, padding=k // 2) > 0.5
    return edge


def render_overlays(
    images: torch.Tensor,
    K: torch.Tensor,
    meshes: Sequence[Mesh],
    obj: torch.Tensor,
    T_init: torch.Tensor,
    T_refined: torch.Tensor,
    tile_width: int | None = 320,
    line_width: int = 2,
) -> torch.Tensor:
    """The observed images with the initial pose's contour in red and the refined pose's in green.

    Contours are the edges of the mesh's rendered mask (refine.rendered_masks), drawn at the
    tile resolution: the images are downscaled (area) to ``tile_width`` and the masks rendered with the
    correspondingly scaled intrinsics, so lines stay ``line_width`` pixels wide.

    Args:
        images: (n, 3, H, W) float in [0, 1].
        K: (n, 3, 3) intrinsics of the images.
        meshes: the objects; ``obj`` (n,) indexes them.
        T_init, T_refined: (n, 4, 4) poses.
        tile_width: width of each output tile (None: full size).
        line_width: contour width in pixels.

    Returns:
        (n, 3, h, w) float in [0, 1] on the images' device.
    """
    H, W = images.shape[-2:]
    dev = images.device
    s = 1.0 if tile_width is None else tile_width / W
    h, w = (H, W) if tile_width is None else (max(1, round(H * s)), int(tile_width))
    img = images.float() if (h, w) == (H, W) else F.interpolate(images.float(), size=(h, w), mode="area")
    # Pixel centres at integers: x' = s (x + 0.5) - 0.5.
    A = torch.tensor([[w / W, 0.0, 0.5 * w / W - 0.5], [0.0, h / H, 0.5 * h / H - 0.5], [0.0, 0.0, 1.0]],
                     device=dev)
    Ks = A @ K.to(dev).float()
    mesh_set = as_mesh_set(list(meshes))
    out = img.clone()
    for T, colour in ((T_init, RED), (T_refined, GREEN)):
        edge = pose_contours(mesh_set, T, Ks, obj, (h, w), line_width)
        c = torch.tensor(colour, device=dev).view(1, 3, 1, 1)
        out = torch.where(edge, c, out)
    return out.clamp(0, 1)


def pose_contours(meshes: Sequence[Mesh] | MeshSet, T: torch.Tensor, K: torch.Tensor, obj: torch.Tensor,
                  size: tuple[int, int], line_width: int = 2) -> torch.Tensor:
    """``(n, 1, H, W)`` bool: the contour of each object's silhouette (refine.rendered_masks) at ``T``
    (``(n, 4, 4)``) seen by ``K`` (``(n, 3, 3)``); empty for an object less than 1 cm in front of the camera.
    ``obj`` (n,) indexes ``meshes``. On the device of ``K``."""
    dev = K.device
    mesh_set = as_mesh_set(meshes)
    T, ids = T.to(dev).float(), obj.to(dev).long()
    edge = torch.zeros(T.shape[0], 1, *size, dtype=torch.bool, device=dev)
    front = T[:, 2, 3] > 0.01
    if bool(front.any()):
        sil = rendered_masks(mesh_set, T[front], K.float()[front], ids[front, None], size)
        edge[front] = contours(sil, line_width)
    return edge


def draw_contours(image: torch.Tensor, meshes: Sequence[Mesh] | MeshSet, T: torch.Tensor, K: torch.Tensor,
                  colours: Sequence[Sequence[float]], line_width: int = 2) -> torch.Tensor:
    """A copy of ``image`` ``(3, H, W)`` (float in [0, 1]) with object ``i``'s silhouette contour
    (:func:`pose_contours`: ``meshes[i]`` at ``T[i]``, ``(n, 4, 4)``, seen by ``K`` ``(3, 3)``) drawn in
    ``colours[i]`` (RGB in [0, 1]), later objects over earlier ones. On the image's device."""
    n = T.shape[0]
    edges = pose_contours(meshes, T, K.to(image.device).float().expand(n, 3, 3), torch.arange(n), image.shape[-2:],
                          line_width)[:, 0]
    out = image.clone()
    for i in range(n):
        out[:, edges[i]] = torch.tensor(colours[i], dtype=out.dtype, device=out.device)[:, None]
    return out


def draw_poses(image, K, mesh: Mesh | Sequence[Mesh], poses, colour: Sequence[float] = GREEN,
               line_width: int = 2, *, layout: str = "auto") -> np.ndarray:
    """A picture of poses: ``image`` with each object's silhouette contour at its pose drawn in ``colour``.

    It takes what :func:`~deepim_warp.refine.refine` takes and gives, so a refinement is looked at in one
    line, and its result goes back in to draw more poses over it::

        pic = draw_poses(draw_poses(image, K, mesh, pose0, colour=RED), K, mesh, T_co)  # before red, after green
        PIL.Image.fromarray(pic).save("refined.png")

    Args:
        image: one RGB image, ``(H, W, 3)`` or ``(3, H, W)``, uint8 or float in [0, 1], numpy or torch
            (``layout`` as in refine, for a shape that fits both).
        K: ``(3, 3)`` intrinsics in pixels.
        mesh: a :class:`~deepim_warp.mesh.Mesh` for every object, or a list of ``B`` (one per pose).
        poses: ``(4, 4)`` or ``(B, 4, 4)`` ``T_co`` in metres (an object less than 1 cm in front of the
            camera draws nothing).
        colour: RGB in [0, 1] (``evaluate.RED``, ``evaluate.GREEN``).
        line_width: contour width in pixels, >= 1.

    Returns:
        ``(H, W, 3)`` uint8 numpy array.
    """
    from deepim_warp.refine import _prepare_images, _prepare_K, _prepare_meshes, _prepare_pose

    if layout not in ("auto", "CHW", "HWC"):
        raise ValueError(f"layout: expected 'auto', 'CHW' or 'HWC', got {layout!r}")
    img, _ = _prepare_images(image, layout, torch.device("cpu"))
    if img.shape[0] != 1:
        raise ShapeError(f"image: draw_poses draws on one image, got {img.shape[0]} (shape {tuple(img.shape)}, as CHW)")
    T, _, _ = _prepare_pose(poses, "poses")
    B = T.shape[0]
    Kt = _prepare_K(K, 1, B, torch.zeros(B, dtype=torch.int64), torch.device("cpu"))
    mesh_set, mesh_ids = _prepare_meshes(mesh, B, torch.device("cpu"))
    try:
        c = [float(v) for v in colour]
    except (TypeError, ValueError):
        raise TypeError(f"colour: expected 3 numbers (RGB in [0, 1]), got {colour!r}") from None
    if len(c) != 3 or not all(0.0 <= v <= 1.0 for v in c):
        raise ValueError(f"colour: expected 3 numbers in [0, 1] (RGB; divide 0-255 values by 255), got {colour!r}")
    line_width = check_int(line_width, "line_width", 1)
    edge = pose_contours(mesh_set, T, Kt, mesh_ids[:, 0], tuple(img.shape[-2:]), line_width).any(0)
    out = torch.where(edge, torch.tensor(c).view(3, 1, 1), img[0])
    return (out.permute(1, 2, 0).numpy() * 255 + 0.5).astype(np.uint8)


def overlay_grid(tiles: torch.Tensor, ncols: int = 4, pad: int = 4) -> np.ndarray:
    """Tiles (n, 3, h, w) in [0, 1] arranged row by row into one (H, W, 3) uint8 image, white padding."""
    n, _, h, w = tiles.shape
    ncols = max(1, min(ncols, n))
    nrows = math.ceil(n / ncols)
    grid = torch.ones(3, nrows * (h + pad) + pad, ncols * (w + pad) + pad)
    for i in range(n):
        r, c = divmod(i, ncols)
        y, x = pad + r * (h + pad), pad + c * (w + pad)
        grid[:, y:y + h, x:x + w] = tiles[i].detach().float().cpu()
    return (grid.clamp(0, 1).permute(1, 2, 0).numpy() * 255 + 0.5).astype(np.uint8)


# --------------------------------------------------------------------------------------------------------------
# evaluation


@dataclass
class EvalResult:
    """The outcome of :func:`evaluate_source`.

    Attributes:
        name: the source's name.
        evaluator: the filled :class:`~deepim_warp.metrics.Evaluator` (iterations 0..iters).
        summary: ``evaluator.summary()`` (nested dict, see :class:`~deepim_warp.metrics.Evaluator`).
        overlays: (k, 3, h, w) overlay tiles of the first samples (red initial, green refined), CPU.
        n: samples refined.
        outside: samples refine() flagged (behind the camera / out of view / non-finite update).
        seconds: wall time of the refinement (synthesis and metrics excluded).
        info: the source's info.
    """

    name: str
    evaluator: Evaluator
    summary: dict
    overlays: torch.Tensor
    n: int
    outside: int
    seconds: float
    info: dict


def evaluate_source(
    model: DeepIMNet,
    source: EvalSource,
    iters: int = 4,
    device: torch.device | str | None = None,
    overlay_count: int = 16,
    tile_width: int = 320,
    progress: bool = True,
) -> EvalResult:
    """Refine every sample of ``source`` and measure the poses at iterations 0..iters.

    Args:
        model: the network (on ``device``).
        source: the test set.
        iters: refinement iterations (the paper tests 4).
        device: where to refine; None: the model's device.
        overlay_count: how many of the first samples get an overlay tile.
        tile_width: width of the overlay tiles in pixels.
        progress: a tqdm bar over the samples.

    Returns:
        An :class:`EvalResult`.
    """
    from tqdm import tqdm

    if not isinstance(model, DeepIMNet):
        raise TypeError(f"model: expected a DeepIMNet, got {type(model).__name__}")
    dev = check_device(device) if device is not None else next(model.parameters()).device
    ev = Evaluator()
    registered: set[int] = set()
    tiles: list[torch.Tensor] = []
    n_done, n_outside, seconds = 0, 0, 0.0
    bar = tqdm(total=source.size, desc=f"eval {source.name}", unit="obj", disable=not progress, leave=False)
    for chunk in source.chunks():
        obj = chunk.obj.cpu().long()
        meshes = [source.meshes[int(i)] for i in obj]
        depth = chunk.depth if model.config.use_depth else None
        t = time.perf_counter()
        _, hist = refine(chunk.images.to(dev), chunk.K.to(dev).float(), meshes, chunk.T_init.to(dev).float(),
                         iters=iters, model=model, device=dev, return_history=True,
                         depth=None if depth is None else depth.to(dev))
        if dev.type == "cuda":
            torch.cuda.synchronize(dev)
        seconds += time.perf_counter() - t
        poses = rigid_float64(hist.poses)  # (iters + 1, n, 4, 4)
        T_gt = rigid_float64(chunk.T_gt)
        K = chunk.K.detach().cpu().double()
        for i in obj.unique().tolist():
            if i not in registered:
                mesh = source.meshes[i]
                syms = source.symmetries[i]
                ev.register_object(source.object_keys[i], mesh.points.double(), float(mesh.diameter),
                                   None if syms is None else syms.double(), name=_display_name(source.object_keys[i]))
                registered.add(i)
            sel = (obj == i).nonzero().flatten()
            for it in range(poses.shape[0]):
                ev.add(source.object_keys[i], it, poses[it, sel], T_gt[sel], K[sel])
        n_done += len(obj)
        n_outside += int(hist.outside.sum())
        if len(tiles) < overlay_count:
            k = min(overlay_count - len(tiles), len(obj))
            tiles.append(render_overlays(chunk.images[:k].to(dev), chunk.K[:k].to(dev), source.meshes, obj[:k],
                                         poses[0, :k].float(), poses[-1, :k].float(), tile_width).cpu())
        bar.update(len(obj))
    bar.close()
    overlays = torch.cat(tiles) if tiles else torch.zeros(0, 3, 1, 1)
    return EvalResult(name=source.name, evaluator=ev, summary=ev.summary(), overlays=overlays, n=n_done,
                      outside=n_outside, seconds=seconds, info=dict(source.info))


def rigid_float64(T: torch.Tensor) -> torch.Tensor:
    """Poses in float64 on the CPU with their rotations projected onto SO(3) (SVD): float32 rotations are
    orthonormal to float32 precision only, and the metrics check float64 poses at float64 precision."""
    T = T.detach().cpu().double().clone()
    U, _, Vh = torch.linalg.svd(T[..., :3, :3])
    d = torch.linalg.det(U @ Vh)
    D = torch.diag_embed(torch.stack([torch.ones_like(d), torch.ones_like(d), d], -1))
    T[..., :3, :3] = U @ D @ Vh
    T[..., 3, :] = torch.tensor([0.0, 0.0, 0.0, 1.0], dtype=torch.float64)
    return T


def _display_name(key) -> str:
    s = str(key)
    return s.split("/", 1)[1] if s.startswith(("ycb/", "sh3d/")) else s


def _jsonable(x):
    if isinstance(x, dict):
        return {str(k): _jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    if isinstance(x, float) and not math.isfinite(x):
        return None
    return x


def run_evaluation(
    model: DeepIMNet | str | os.PathLike,
    sources: Iterable[EvalSource],
    out_dir: str | os.PathLike,
    iters: int = 4,
    device: torch.device | str = "cpu",
    overlay_count: int = 16,
    progress: bool = True,
    print_fn: Callable[[str], None] | None = print,
    extra: dict | None = None,
) -> dict:
    """Evaluate ``model`` on each source; print the paper's tables; write ``eval.json`` and overlay PNGs.

    Args:
        model: a network, or the path of a ``.safetensors`` file (:func:`deepim_warp.network.load_model`).
        sources: test sets (:func:`synthetic_source`, :func:`bop_source`).
        out_dir: where ``eval.json`` and ``overlays_<name>.png`` go (created).
        iters: refinement iterations.
        device: where to refine.
        overlay_count: tiles per overlay PNG.
        progress: tqdm bars.
        print_fn: where the tables go (None: nowhere).
        extra: more entries for the JSON (e.g. the command line).

    Returns:
        The JSON document as a dict: ``{"weights", "iters", "device", "sets": {name: {"summary", "n",
        "outside", "refine_seconds", "objects_per_second", "info", "overlays"}}, ...extra}``.
    """
    from PIL import Image

    dev = check_device(device)
    weights = None
    if not isinstance(model, DeepIMNet):
        weights = str(model)
        model = load_model(model, device=dev)
    else:
        model = model.to(dev)
    iters = check_int(iters, "iters", 1)  # (before the folder is made: refine checks it only per batch)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    doc: dict = {"weights": weights, "network": model.config.to_dict(), "iters": iters, "device": str(dev),
                 "sets": {}}
    doc.update(extra or {})
    for source in sources:
        res = evaluate_source(model, source, iters=iters, device=dev, overlay_count=overlay_count,
                              progress=progress)
        png = None
        if res.overlays.shape[0]:
            png = out / f"overlays_{_safe(res.name)}.png"
            Image.fromarray(overlay_grid(res.overlays)).save(png)
        doc["sets"][res.name] = {
            "summary": res.summary, "n": res.n, "outside": res.outside, "refine_seconds": res.seconds,
            "objects_per_second": res.n / res.seconds if res.seconds > 0 else None, "info": res.info,
            "overlays": None if png is None else png.name,
        }
        if print_fn is not None:
            print_fn(f"\n== {res.name}: {res.n} object instance{'s' * (res.n != 1)}, {iters} iterations "
                     f"({res.outside} flagged by refine); overlays: {png}")
            print_fn(res.evaluator.format_tables())
    path = atomic_write(out / "eval.json", lambda tmp: tmp.write_text(json.dumps(_jsonable(doc), indent=1) + "\n"))
    if print_fn is not None:
        print_fn(f"\nwrote {path}")
    return doc


def _safe(name: str) -> str:
    return "".join(c if c.isalnum() or c in "-_." else "_" for c in name)
