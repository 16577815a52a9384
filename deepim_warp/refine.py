"""Iterative pose refinement: ``refine(image, K, mesh, pose0, iters=4)`` (DeepIM paper, sections 3 and 4.2).

Each iteration, for every object that is still being refined:

1. **Zoom box** (phase ``"zoom"``). :func:`deepim_warp.zoom.zoom_box` on the bounds of the object rendered at
   the current pose into the *full* image (``(H, W)`` of ``image``, with ``K``), alone: at test time there is no
   observed mask, and the paper uses "the tightest bounding box of the rendered mask instead" (paper 4.2,
   "Testing Parameters"). The bounds come from the mesh's projected vertices, clipped to the image
   (:func:`projected_bounds`), with no rasterization: a rendered mask's pixels lie inside them, and its box
   (pixel extents) differs from theirs by pixel quantisation, or, for an object that leaves the image past a
   corner, by the part of its vertex box that the image cuts off but the silhouette does not fill (over 96
   synthesised 480x640 training scenes the zoom boxes' widths differed by a median of -0.01%, at most +2.2%;
   benchmarks/RESULTS.md). The full-image visibility pass this replaces was one of the two rasterizations
   of each iteration. The box keeps the aspect ratio of the network input, is centred on the projection of
   the object origin and enlarged by lambda = 1.4 (eq. 1; the network's ``zoom_lambda``). Its intrinsics ``K_crop``
   (:func:`deepim_warp.zoom.crop_intrinsics`) map the box onto the network input.
2. **Rendering into the crop** (phase ``"render"``). The mesh is rendered straight into the network input
   (``model.config.input_size``) with ``K_crop``: RGB, mask and (depth variant) depth, as sharp as the
   network's resolution allows. Rendering full-size and upsampling the crop would give the same rays
   (``tests/test_zoom.py`` checks that a crop of a render equals the render at ``K_crop``), only blurrier.
3. **Observed crop** (phase ``"zoom"``). :func:`deepim_warp.zoom.zoom` resamples the observed image (and
   depth) in the same box, bilinearly (depth: the zoom module's ``"depth"`` mode).
4. **Network** (phase ``"network"``). The input stack follows :data:`deepim_warp.network.INPUT_CHANNELS`:
   observed RGB, rendered RGB, observed mask, rendered mask (+ rendered and observed depth minus the current
   pose's ``t_z``, 0 where there is no depth, for the depth variant). **There is no observed mask at test
   time; the rendered mask of the current pose fills both mask channels.** This follows the paper's
   test-time use of the rendered mask and the original implementation (mx-DeepIM's tester with
   ``UPDATE_MASK='box_rendered'`` copies a rendered mask into the observed-mask input; it uses the previous
   iteration's, which equals the current one at the first iteration). The network runs in eval mode, with
   its auxiliary heads off and without gradients; on CUDA under bfloat16 autocast by default (``amp``).
5. **Update** (phase ``"update"``). :func:`deepim_warp.geometry.delta_to_pose` applies the predicted
   quaternion and translation (``mode="disentangled"``, paper 3.3, unless the network was trained otherwise).

Objects that cannot be refined are returned unchanged and flagged (``RefineResult.outside``), never an error:
an object whose origin is behind the camera (``t_z <= 0``), that projects outside the image (no vertex
within the depth range projects into it), or whose update was non-finite (a non-finite network output,
or a pose that overflows) or would put it behind the camera. Such an object stops at its last valid pose and
is left out of the following iterations.

Timing: pass a dict as ``profile=`` and refine adds the seconds spent in each phase (``"prepare"``,
``"render"``, ``"zoom"``, ``"network"``, ``"update"``) to it, synchronising CUDA at each phase boundary
(only then). ``benchmarks/refine.py`` uses this.
"""

from __future__ import annotations

import os
import time
import warnings
import weakref
from collections import OrderedDict
from collections.abc import Sequence
from contextlib import contextmanager, nullcontext
from dataclasses import dataclass, replace
from typing import Literal, get_args

import numpy as np
import torch

from deepim_warp.checks import (
    ShapeError,
    check_bool,
    check_device,
    check_finite,
    check_has_data,
    check_image_size,
    check_int,
    check_intrinsics,
    check_shape,
    finite,
    trusted,
)
from deepim_warp.geometry import DeltaMode, check_pose, delta_to_pose, sanitize_delta
from deepim_warp.mesh import Mesh, MeshSet, as_mesh_set, check_mesh
from deepim_warp.network import WEIGHTS_ENV, DeepIMNet, default_weights_path, depth_parts, load_model
from deepim_warp.network import _usage as network_usage
from deepim_warp.render import (
    _LIGHT_SHAPES,
    HEADLIGHT,
    ROTATION_ATOL,
    Light,
    _light_tensor,
    check_light,
    coverage,
    project_vertices,
    render,
)
from deepim_warp.zoom import crop_intrinsics, zoom, zoom_box

__all__ = ["PHASES", "RefineResult", "projected_bounds", "refine", "rendered_masks"]

PHASES: tuple[str, ...] = ("prepare", "render", "zoom", "network", "update")
"""Names of the phases ``refine(..., profile=dict)`` reports, in order of one iteration (``prepare`` runs
once per call: input checks, conversion and transfer to the device)."""

_NEAR, _FAR = 0.01, 100.0  # render()'s defaults: the vertex bounds, masks and crop render must agree
_MM_HINT_M = 20.0  # a hand-held object beyond this many metres is a sign of millimetres


@dataclass
class RefineResult:
    """Everything :func:`refine` knows about a call (``return_history=True``).

    ``*`` below is the leading shape of ``pose0``: ``()`` for one ``(4, 4)`` pose, ``(B,)`` for a batch.
    All tensors are on the device (and, for poses, of the dtype) of the returned pose; CPU when ``pose0`` was
    a numpy array.

    Attributes:
        poses: ``(iters + 1, *, 4, 4)`` float, ``T_co`` in metres after each iteration; ``poses[0]`` is
            ``pose0``, ``poses[-1]`` the result. A flagged object repeats its last valid pose.
        rot_update_deg: ``(iters, *)`` float32, angle of each iteration's rotation update, degrees (0 for an
            object that was not updated in that iteration).
        trans_update_cm: ``(iters, *)`` float32, length of each iteration's translation update, centimetres.
        outside: ``(*)`` bool, True for objects that could not be refined (behind the camera, projecting
            outside the image, or a non-finite update) and were returned at their last valid pose.
        iterations: ``(*)`` int64, the number of updates applied to each object (``iters`` unless flagged).
        boxes: ``(iters, *, 4)`` float32 zoom boxes ``(x0, y0, x1, y1)`` in full-image pixels (box edges,
            pixel centres at integers; see :mod:`deepim_warp.zoom`) each iteration zoomed on, NaN where an object
            was not zoomed (flagged before that iteration, or out of view in it). The iteration that flags an
            object for an unusable update keeps the box it used.
        image_layout: ``"CHW"`` or ``"HWC"``: how ``image`` was read.
    """

    poses: torch.Tensor
    rot_update_deg: torch.Tensor
    trans_update_cm: torch.Tensor
    outside: torch.Tensor
    iterations: torch.Tensor
    boxes: torch.Tensor
    image_layout: str

    @property
    def T_co(self) -> torch.Tensor:
        """``(*, 4, 4)`` the refined poses, ``poses[-1]``."""
        return self.poses[-1]


# --------------------------------------------------------------------------------------------------------------
# the public entry point


def refine(
    image,
    K,
    mesh: Mesh | Sequence[Mesh],
    pose0,
    iters: int = 4,
    model: DeepIMNet | str | os.PathLike | None = None,
    device: torch.device | str | None = None,
    *,
    return_history: bool = False,
    batch_size: int | None = None,
    image_ids=None,
    depth=None,
    obj_idx=None,
    layout: Literal["auto", "CHW", "HWC"] = "auto",
    K_per: Literal["auto", "image", "object"] = "auto",
    light: Light | None = None,
    mode: DeltaMode | None = None,
    amp: bool | None = None,
    cuda_graph: bool = False,
    profile: dict[str, float] | None = None,
):
    """Refine 6D object poses with DeepIM: render, zoom, match, update, ``iters`` times.

    One object in one image, several objects in one image, one object per image, or any mapping of objects
    to images (``image_ids``). See the module docstring for what one iteration does.

    Args:
        image: the observed RGB image(s) (RGB order, not OpenCV's BGR): ``(3, H, W)`` / ``(N, 3, H, W)``
            (CHW) or ``(H, W, 3)`` / ``(N, H, W, 3)`` (HWC), a numpy array or a torch tensor; uint8 in
            [0, 255] or float in [0, 1]. When both layouts fit the shape (``(3, H, 3)``) pass ``layout``.
        K: ``(3, 3)``, ``(N, 3, 3)`` (per image) or ``(B, 3, 3)`` (per object) intrinsics in pixels (OpenCV,
            pixel centres at integer coordinates), numpy or torch. When ``N == B`` and ``image_ids`` maps
            objects to other images, say which is meant with ``K_per`` (where the readings differ, "auto"
            raises rather than guess).
        mesh: a :class:`~deepim_warp.mesh.Mesh` shared by all objects, or a list of ``B`` meshes (one per
            object; repeated meshes are rendered from one packed copy).
        pose0: ``(4, 4)`` or ``(B, 4, 4)`` float32/float64 initial ``T_co`` (object to camera, metres),
            numpy or torch; rotation blocks orthonormal to 1e-4 (they are re-orthonormalised inside).
        iters: number of refinement iterations, >= 1 (the paper tests with 2 and 4).
        model: a :class:`~deepim_warp.network.DeepIMNet`, or the path of a ``.safetensors`` file written by
            :func:`~deepim_warp.network.save_model` (loaded with :func:`~deepim_warp.network.load_model`;
            no pickle; a file is loaded once per device and kept while it is unchanged). None: the bundled
            weights (``$DEEPIM_WARP_WEIGHTS`` overrides), a half-width model trained for 20 minutes on one
            GPU: see the README for what it scores.
        device: where to compute. Default: the device of the torch inputs (``image``, ``pose0``, ``K``,
            ``depth``) if one is not the CPU, else the model's device, else the CPU.
        return_history: also return a :class:`RefineResult`.
        batch_size: refine at most this many objects at once (memory); None: all at once.
        image_ids: ``(B,)`` int, the image of each object. Default: every object in the single image when
            ``N == 1``, object ``i`` in image ``i`` when ``N == B``.
        depth: observed depth for a depth-variant network (``model.config.use_depth``): ``(H, W)``,
            ``(N, H, W)`` or ``(N, 1, H, W)`` float metres, 0 where unknown. Required by such a model and
            rejected by an RGB one.
        obj_idx: ``(B,)`` int object index for a network with separate per-object heads.
        layout: ``"auto"`` (tell CHW from HWC by the shape), ``"CHW"`` or ``"HWC"``.
        K_per: ``"auto"`` (tell per-image from per-object ``K`` by its length), ``"image"`` or ``"object"``.
        light: the light used to render (default: :class:`~deepim_warp.render.Light`'s headlight). Each object
            is rendered as its own view, so a per-view entry has one row per object of ``pose0``.
        mode: the delta parameterisation to apply; None: the one the network was trained with
            (:attr:`~deepim_warp.network.DeepIMNet.delta_mode`, recorded in its weights file; by default
            ``"disentangled"``, paper 3.3). The zoom box's lambda is likewise the network's
            (:attr:`~deepim_warp.network.DeepIMNet.zoom_lambda`, 1.4 by default).
        amp: run the network under bfloat16 autocast. None: on CUDA yes, on CPU no.
        cuda_graph: run the whole loop (all ``iters`` iterations of a batch) as one CUDA graph: captured
            on the first call for a given model, meshes, batch size, image size, ``iters`` and options,
            then replayed, which removes the Python and launch overhead of the ~450 operators of each
            iteration (the latency of small batches). Every object goes through every iteration in
            fixed-shape tensors (one left out is computed on a stand-in and discarded), so a call does more
            GPU work and the first call pays for the
            capture (a few hundred ms); results equal the default path's. Up to 4 captured graphs are
            kept per model. Weights changed in place are seen by later replays; a new mesh tensor (or
            moved weights) triggers a new capture. On the CPU the same fixed-shape loop runs without
            capture. With ``profile``, a replay's time is added under ``"graph"``.
        profile: a dict to which the seconds of each phase in :data:`PHASES` are added.

    Returns:
        The refined ``T_co`` with the leading shape and dtype of ``pose0``: a numpy array if ``pose0`` was
        one, else a tensor on ``pose0``'s device. With ``return_history=True``, ``(T_co, RefineResult)``.

    Raises:
        FileNotFoundError: ``model`` names no file (or is None and no bundled weights are found).
        ValueError: an argument has a bad value (non-finite or non-rigid ``pose0``,
            non-positive focal length in ``K``, float ``image`` outside [0, 1], ``iters < 1``, missing
            ``depth`` for a depth model, a model on another device); the message names the argument.
        ShapeError: a shape is wrong or the batch sizes of ``image``, ``K``, ``mesh``, ``pose0``,
            ``image_ids``, ``depth`` or ``obj_idx`` disagree.
        TypeError: an argument has the wrong type or dtype.
    """
    t_start = time.perf_counter()
    iters, batch_size, cuda_graph, return_history, amp = _check_options(
        iters=iters, batch_size=batch_size, layout=layout, K_per=K_per, mode=mode, cuda_graph=cuda_graph,
        return_history=return_history, amp=amp, profile=profile)
    if light is not None:
        check_light(light)  # its type, and its tensors' values (the loop renders inside trusted())
    model = _check_model(model)
    for name, x in (("image_ids", image_ids), ("obj_idx", obj_idx)):
        check_has_data(x, name)
    dev = _resolve_device(device, {"image": image, "pose0": pose0, "K": K, "depth": depth}, model)
    net = _load_cached(model, dev) if not isinstance(model, DeepIMNet) else model
    _check_model_device(net, dev)
    cfg = net.config
    amp = dev.type == "cuda" if amp is None else amp
    usage = network_usage(net)  # the network's own delta_mode and zoom_lambda, checked as save_model checks them
    mode = usage["delta_mode"] if mode is None else mode
    lam = usage["zoom_lambda"]

    T0, pose_lead, pose_kind = _prepare_pose(pose0)
    B = T0.shape[0]
    imgs, img_layout = _prepare_images(image, layout, dev)
    N, H, W = imgs.shape[0], imgs.shape[-2], imgs.shape[-1]
    ids_img = _prepare_image_ids(image_ids, N, B, dev)
    K_obj = _prepare_K(K, N, B, ids_img, dev, K_per)
    mesh_set, mesh_ids = _prepare_meshes(mesh, B, dev)
    depth_obs = _prepare_depth(depth, cfg.use_depth, N, H, W, dev)
    obj = _prepare_obj_idx(obj_idx, B, cfg.num_objects, dev)
    T = _orthonormalise(T0.to(dev))
    far = T[:, 2, 3] > _MM_HINT_M
    if bool(far.any()):
        warnings.warn(
            f"pose0: objects {far.nonzero().flatten().tolist()} are more than {_MM_HINT_M:g} m from the "
            f"camera (t_z up to {T[:, 2, 3].max().item():.6g}); deepim-warp works in metres: are these "
            "translations in millimetres?",
            stacklevel=2,
        )
    if light is not None:
        _check_light_rows(light, B)
    _sync(dev, profile)
    _add(profile, "prepare", time.perf_counter() - t_start)

    ctx = _Context(
        net=net, images=imgs, depth=depth_obs, size=(H, W), light=light, mode=mode, lam=lam, amp=amp,
        device=dev, profile=profile, mesh_set=mesh_set,
    )
    step = B if batch_size is None else batch_size
    chunks = []
    was_training = net.training
    net.eval()
    try:
        # Inputs were checked above; the loop feeds refine's own outputs back in, so the value checks that
        # synchronise with the GPU are skipped there (trusted()); shape and dtype checks still run.
        with torch.no_grad(), trusted():
            run = _refine_graphed if cuda_graph else _refine_chunk
            for s in range(0, B, step):
                sl = slice(s, min(B, s + step))
                part = ctx if light is None or sl == slice(0, B) else replace(ctx, light=_light_rows(light, sl))
                chunks.append(
                    run(part, T[sl], K_obj[sl], mesh_ids[sl], ids_img[sl], None if obj is None else obj[sl], iters)
                )
    finally:
        net.train(was_training)

    hist = {k: torch.cat([c[k] for c in chunks], dim=1) for k in chunks[0]}  # (iters[+1], B, ...)
    out_device = T0.device if pose_kind == "torch" else torch.device("cpu")
    # Objects never updated come back exactly as given (not as their re-orthonormalised copy).
    untouched = (hist["iterations"][0] == 0).to(out_device)[None, :, None, None]
    poses = torch.where(untouched, T0.to(out_device)[None], hist["poses"].to(out_device))
    poses[0] = T0.to(out_device)
    lead = tuple(pose_lead)

    def reshape(x: torch.Tensor, it_first: bool = True) -> torch.Tensor:
        x = x.to(out_device)
        if it_first:
            return x.reshape((x.shape[0], *lead, *x.shape[2:]))
        return x.reshape((*lead, *x.shape[1:]))

    poses = reshape(poses)
    T_out = poses[-1]
    T_ret = T_out.numpy() if pose_kind == "numpy" else T_out
    if not return_history:
        return T_ret
    result = RefineResult(
        poses=poses,
        rot_update_deg=reshape(hist["rot_deg"]),
        trans_update_cm=reshape(hist["trans_cm"]),
        outside=reshape(hist["outside"][0], it_first=False),
        iterations=reshape(hist["iterations"][0], it_first=False),
        boxes=reshape(hist["boxes"]),
        image_layout=img_layout,
    )
    return T_ret, result


def _check_options(*, iters=4, batch_size=None, layout="auto", K_per="auto", mode=None, cuda_graph=False,
                   return_history=False, amp=None, profile=None) -> tuple[int, int | None, bool, bool, bool | None]:
    """refine's checks of its settings (its defaults for those not given; :class:`~deepim_warp.tracking.Tracker`
    runs them when it is made): ``(iters, batch_size, cuda_graph, return_history, amp)`` as Python values."""
    iters = check_int(iters, "iters", 1)
    if batch_size is not None:
        batch_size = check_int(batch_size, "batch_size", 1)
    if layout not in ("auto", "CHW", "HWC"):
        raise ValueError(f"layout: expected 'auto', 'CHW' or 'HWC', got {layout!r}")
    if K_per not in ("auto", "image", "object"):
        raise ValueError(f"K_per: expected 'auto', 'image' or 'object', got {K_per!r}")
    if mode is not None and mode not in get_args(DeltaMode):
        raise ValueError(f"mode: expected None or one of {get_args(DeltaMode)}, got {mode!r}")
    cuda_graph = check_bool(cuda_graph, "cuda_graph")
    return_history = check_bool(return_history, "return_history")
    if amp is not None:
        amp = check_bool(amp, "amp")
    if profile is not None and not isinstance(profile, dict):
        raise TypeError(f"profile: expected None or a dict to add phase timings to, got {type(profile).__name__}")
    return iters, batch_size, cuda_graph, return_history, amp


def _check_model(model):
    """refine's ``model`` argument: a DeepIMNet, or the path of an existing weights file (None: the bundled
    weights' path, which must exist)."""
    if model is None:
        model = default_weights_path()
        if not model.is_file():
            raise FileNotFoundError(
                f"model: none given, and no weights file at {model} (the bundled weights, or ${WEIGHTS_ENV}); "
                "pass model= a DeepIMNet or the path of a .safetensors file written by deepim_warp.save_model"
            )
    if not isinstance(model, (DeepIMNet, str, os.PathLike)):
        raise TypeError(
            f"model: expected a DeepIMNet or a path to a .safetensors file, got {type(model).__name__}"
        )

    if not isinstance(model, DeepIMNet) and not os.path.isfile(model):
        raise FileNotFoundError(f"model: no weights file at {os.fspath(model)!r}")
    return model


# --------------------------------------------------------------------------------------------------------------
# the iteration


@dataclass
class _Context:
    net: DeepIMNet
    images: torch.Tensor  # (N, 3, H, W) float32 in [0, 1]
    depth: torch.Tensor | None  # (N, 1, H, W) float32 metres
    size: tuple[int, int]
    light: Light | None
    mode: str
    lam: float  # the zoom box's enlargement
    amp: bool
    device: torch.device
    profile: dict[str, float] | None
    mesh_set: MeshSet


def _refine_chunk(ctx: _Context, T: torch.Tensor, K: torch.Tensor, mesh_ids: torch.Tensor,
                  ids_img: torch.Tensor, obj: torch.Tensor | None, iters: int) -> dict[str, torch.Tensor]:
    """Run ``iters`` iterations on ``b`` objects; histories with the iteration first, the object second."""
    b = T.shape[0]
    dev = T.device
    T = T.clone()
    done = T[:, 2, 3] <= 0  # behind the camera: flagged before anything is rendered
    iterations = torch.zeros(b, dtype=torch.int64, device=dev)
    poses = [T.clone()]
    rot_deg, trans_cm, boxes = [], [], []
    for _ in range(iters):
        r_it = t_it = box_it = None
        active = (~done).nonzero().flatten()
        if active.numel():
            # Where every object takes part (the common case, known from the sizes the host reads anyway),
            # the tensors are used whole: no gathers and scatters, fewer kernel launches.
            whole = active.numel() == b
            with _phase(ctx, "zoom"):
                T_a = (T if whole else T[active]).float()
                bounds, seen = projected_bounds(ctx.mesh_set, T_a, K if whole else K[active],
                                                mesh_ids if whole else mesh_ids[active], ctx.size)
                idx = seen.nonzero().flatten()  # the one host sync of this step
                every = whole and idx.numel() == b
                if not every:
                    done[active] = ~seen  # projects outside the image: stop here, flagged
                keep = active[idx]
            if every:
                with _phase(ctx, "zoom"):
                    box = _zoom_box(ctx, bounds, T_a, K)
                T_new, ok, r_it, t_it = _iterate(ctx, T, box, K, mesh_ids, ids_img, obj)
                done = ~ok
                iterations = iterations + ok.long()
                T = T_new
                box_it = box.float()
            elif keep.numel():
                with _phase(ctx, "zoom"):
                    box = _zoom_box(ctx, bounds[idx], T_a[idx], K[keep])
                T_new, ok, r, t = _iterate(ctx, T[keep], box, K[keep], mesh_ids[keep], ids_img[keep],
                                           None if obj is None else obj[keep])
                done[keep] = ~ok  # (index tensors, not boolean masks: no host sync)
                iterations[keep] += ok.long()
                T[keep] = T_new
                r_it, t_it, box_it = _blank_history(b, dev)
                r_it[keep], t_it[keep], box_it[keep] = r, t, box.float()
        if r_it is None:  # no object was refined in this iteration
            r_it, t_it, box_it = _blank_history(b, dev)
        poses.append(T.clone())
        rot_deg.append(r_it)
        trans_cm.append(t_it)
        boxes.append(box_it)
    return _histories(poses, rot_deg, trans_cm, boxes, done, iterations)


def _blank_history(b: int, dev: torch.device) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """One iteration's ``(b,)`` update angles, ``(b,)`` update lengths and ``(b, 4)`` boxes of objects that
    were not refined: 0, 0 and NaN."""
    return (torch.zeros(b, dtype=torch.float32, device=dev), torch.zeros(b, dtype=torch.float32, device=dev),
            torch.full((b, 4), float("nan"), dtype=torch.float32, device=dev))


def _refine_static(ctx: _Context, T: torch.Tensor, K: torch.Tensor, mesh_ids: torch.Tensor,
                   ids_img: torch.Tensor, obj: torch.Tensor | None, iters: int) -> dict[str, torch.Tensor]:
    """:func:`_refine_chunk` with shapes that do not depend on the data and no host sync (CUDA-graph safe).

    Every object goes through every step of every iteration; one that :func:`_refine_chunk` would leave out
    (behind the camera, out of view, unusable update) is computed on a stand-in pose (1 m in front of the
    camera) and a stand-in box, and its result is discarded (``torch.where``), so the returned histories are
    those of :func:`_refine_chunk`. Nothing here reads a tensor back to the host or copies host data to the
    device (``tests/test_refine.py`` checks both), which a CUDA graph capture needs.
    """
    b = T.shape[0]
    dev = T.device
    H, W = ctx.size
    T = T.clone()
    done = T[:, 2, 3] <= 0
    iterations = torch.zeros(b, dtype=torch.int64, device=dev)
    # (fill_, not "x[i] = 1.0": torch copies a Python scalar assigned to a 0-d view from the host)
    stand_in = torch.eye(4, dtype=T.dtype, device=dev).expand(b, 4, 4).clone()
    stand_in[:, 2, 3].fill_(1.0)
    full_box = torch.empty(b, 4, dtype=torch.float32, device=dev)
    full_box[:, :2].fill_(-0.5)
    full_box[:, 2].fill_(W - 0.5)
    full_box[:, 3].fill_(H - 0.5)
    poses = [T.clone()]
    rot_deg, trans_cm, boxes = [], [], []
    for _ in range(iters):
        active = ~done
        with _phase(ctx, "zoom"):
            T_prev = torch.where(active[:, None, None], T, stand_in)
            T_a = T_prev.float()
            bounds, seen = projected_bounds(ctx.mesh_set, T_a, K, mesh_ids, ctx.size)
            done = done | (active & ~seen)  # projects outside the image: stop here, flagged
            keep = active & seen
            box = torch.where(keep[:, None], _zoom_box(ctx, bounds, T_a, K), full_box)  # bounds: finite (clipped)
        T_new, ok, r, t = _iterate(ctx, T_prev, box, K, mesh_ids, ids_img, obj)
        ok = ok & keep
        done = done | (keep & ~ok)
        iterations = iterations + ok.long()
        T = torch.where(ok[:, None, None], T_new, T)
        rot_deg.append(torch.where(ok, r, 0.0))
        trans_cm.append(torch.where(ok, t, 0.0))
        boxes.append(torch.where(keep[:, None], box, float("nan")))
        poses.append(T.clone())
    return _histories(poses, rot_deg, trans_cm, boxes, done, iterations)


def _iterate(ctx: _Context, T_prev: torch.Tensor, box: torch.Tensor, K: torch.Tensor, mesh_ids: torch.Tensor,
             ids_img: torch.Tensor, obj: torch.Tensor | None):
    """One iteration after the zoom box: crops, render, network, update, for every object given.

    Returns ``(T_new, ok, rot_deg, trans_cm)``: the updated poses (``T_prev`` where ``ok`` is False: the
    network's update was unusable, the pose overflowed or went behind the camera) and the update sizes
    (0 where not ``ok``).
    """
    T_a = T_prev.float()
    with _phase(ctx, "zoom"):
        K_crop = crop_intrinsics(K, box, ctx.net.config.input_size)
        obs = _observed_crops(ctx, box, ids_img)
    with _phase(ctx, "render"):
        rend = render(ctx.mesh_set, T_a, K_crop, ctx.net.config.input_size, mesh_ids=mesh_ids, light=ctx.light,
                      near=_NEAR, far=_FAR, outputs=("rgb", "mask", "depth"))
    with _phase(ctx, "network"):
        x = _network_input(ctx, obs, rend, T_a)
        quat, trans = _predict(ctx, x, obj)
    with _phase(ctx, "update"):
        # A non-finite or zero prediction (a broken model) flags its object instead of raising.
        quat, trans, sane = sanitize_delta(quat, trans)
        T_new = delta_to_pose(T_prev, quat.to(T_prev.dtype), trans.to(T_prev.dtype), mode=ctx.mode)
        ok = sane & finite(T_new).flatten(1).all(dim=1) & (T_new[:, 2, 3] > 0)
        T_new = torch.where(ok[:, None, None], T_new, T_prev)
        # The angle between R_prev and R_new is that of R_d (R_new = R_d R_prev, or R_prev R_d in the
        # "model" mode): 2 atan2(|v|, |w|) of its quaternion (any scale: atan2 needs no normalising), no
        # rotation-matrix checks.
        angle = 2 * torch.atan2(quat[:, 1:].norm(dim=-1), quat[:, 0].abs())
        rot_deg = torch.where(ok, torch.rad2deg(angle), 0.0).float()
        trans_cm = ((T_new[:, :3, 3] - T_prev[:, :3, 3]).norm(dim=-1) * 100.0).float()
    return T_new, ok, rot_deg, trans_cm


def _histories(poses, rot_deg, trans_cm, boxes, done, iterations) -> dict[str, torch.Tensor]:
    return {
        "poses": torch.stack(poses),
        "rot_deg": torch.stack(rot_deg),
        "trans_cm": torch.stack(trans_cm),
        "boxes": torch.stack(boxes),
        "outside": done[None],
        "iterations": iterations[None],
    }


_GRAPHS_PER_MODEL = 4
_graphs: weakref.WeakKeyDictionary[DeepIMNet, OrderedDict] = weakref.WeakKeyDictionary()


@dataclass
class _Graph:
    graph: object  # torch.cuda.CUDAGraph
    inputs: dict[str, torch.Tensor]  # the static tensors the graph reads; copied into before each replay
    outputs: dict[str, torch.Tensor]  # the static tensors it writes
    mesh_set: MeshSet  # kept alive: its cached device buffers are baked into the graph
    sources: tuple  # the meshes' tensors at capture time (a new tensor means new device buffers)
    params: tuple[int, ...]  # data pointers of the model's parameters and buffers at capture time


def _refine_graphed(ctx: _Context, T: torch.Tensor, K: torch.Tensor, mesh_ids: torch.Tensor,
                    ids_img: torch.Tensor, obj: torch.Tensor | None, iters: int) -> dict[str, torch.Tensor]:
    """:func:`_refine_static`, captured once as a CUDA graph per configuration and replayed (CPU: eager)."""
    light = _light_inputs(ctx.light, T.shape[0], ctx.device)
    inputs = {"T": T, "K": K, "mesh_ids": mesh_ids, "ids_img": ids_img, "images": ctx.images,
              **({"depth": ctx.depth} if ctx.depth is not None else {}),
              **({"obj": obj} if obj is not None else {}),
              **{f"light_{k}": v for k, v in light.items()}}
    shininess = float((ctx.light or HEADLIGHT).shininess)
    if ctx.device.type != "cuda":
        return _refine_static(_static_context(ctx, inputs, shininess), T, K, mesh_ids, ids_img, obj, iters)
    sources = _mesh_sources(ctx.mesh_set)
    if any(t.requires_grad for t in sources):
        raise ValueError("cuda_graph: a mesh tensor requires grad, so its device copy is rebuilt on every call and "
                         "cannot be baked into a graph; pass meshes without requires_grad, or cuda_graph=False")
    params = tuple(t.data_ptr() for t in (*ctx.net.parameters(), *ctx.net.buffers()))
    key = (str(ctx.device), id(ctx.mesh_set), iters, ctx.mode, ctx.lam, ctx.amp, shininess, ctx.size,
           ctx.net.conv1_space_to_depth,  # a different conv1 computation is a different graph
           *((k, tuple(v.shape), v.dtype) for k, v in inputs.items()))
    cache = _graphs.setdefault(ctx.net, OrderedDict())
    entry = cache.get(key)
    if entry is not None and (entry.params != params or len(entry.sources) != len(sources)
                              or any(a is not b for a, b in zip(entry.sources, sources, strict=True))):
        del cache[key]
        entry = None
    if entry is None:
        entry = _capture(ctx, inputs, shininess, iters, sources, params)
        cache[key] = entry
        while len(cache) > _GRAPHS_PER_MODEL:
            cache.popitem(last=False)
    cache.move_to_end(key)
    t = time.perf_counter() if ctx.profile is not None else 0.0
    for k, v in inputs.items():
        entry.inputs[k].copy_(v)
    entry.graph.replay()
    out = {k: v.clone() for k, v in entry.outputs.items()}  # the next replay overwrites the static outputs
    if ctx.profile is not None:
        _sync(ctx.device, ctx.profile)
        _add(ctx.profile, "graph", time.perf_counter() - t)
    return out


def _capture(ctx: _Context, inputs: dict[str, torch.Tensor], shininess: float, iters: int, sources: tuple,
             params: tuple[int, ...]) -> _Graph:
    static = {k: v.clone(memory_format=torch.contiguous_format) for k, v in inputs.items()}
    sctx = _static_context(ctx, static, shininess)
    args = (static["T"], static["K"], static["mesh_ids"], static["ids_img"], static.get("obj"), iters)
    dev = ctx.device
    # Warm-up on a side stream (as torch's graph docs ask): loads warp's kernels, creates the cuDNN/cuBLAS
    # workspaces and the meshes' device buffers before anything is captured.
    side = torch.cuda.Stream(dev)
    side.wait_stream(torch.cuda.current_stream(dev))
    with torch.cuda.stream(side):
        _refine_static(sctx, *args)
    torch.cuda.current_stream(dev).wait_stream(side)
    graph = torch.cuda.CUDAGraph()
    with torch.cuda.graph(graph):  # warp launches on torch's current stream, the capture stream here
        outputs = _refine_static(sctx, *args)
    return _Graph(graph=graph, inputs=static, outputs=outputs, mesh_set=ctx.mesh_set, sources=sources,
                  params=params)


def _static_context(ctx: _Context, inputs: dict[str, torch.Tensor], shininess: float) -> _Context:
    """``ctx`` reading the images, depth and light from ``inputs`` (tensors on the device), no profiling."""
    light = Light(direction=inputs["light_direction"], ambient=inputs["light_ambient"],
                  diffuse=inputs["light_diffuse"], specular=inputs["light_specular"], shininess=shininess,
                  color=inputs["light_color"])
    return replace(ctx, images=inputs["images"], depth=inputs.get("depth"), light=light, profile=None)


def _check_light_rows(light: Light, b: int) -> None:
    """A light's per-view entries must have one row per object (refine renders each object as its own view)."""
    for name, shape in _LIGHT_SHAPES.items():
        t = _light_tensor(getattr(light, name), name)
        if t.dim() == len(shape) + 1 and t.shape[0] != b:
            raise ShapeError(f"light.{name}: expected shape {shape} (shared) or {(b, *shape)} (one row per object "
                             f"of pose0), got {tuple(t.shape)}")


def _light_rows(light: Light, rows: slice) -> Light:
    """The light of the objects ``rows`` (its per-view entries sliced; shared entries as they are)."""
    per = {}
    for name, shape in _LIGHT_SHAPES.items():
        t = _light_tensor(getattr(light, name), name)
        if t.dim() == len(shape) + 1:
            per[name] = t[rows]
    return replace(light, **per)


def _light_inputs(light: Light | None, b: int, device: torch.device) -> dict[str, torch.Tensor]:
    """The light as per-view float32 tensors on ``device`` (a graph cannot copy Python numbers in)."""
    return {k: v.contiguous() for k, v in (light or HEADLIGHT).per_view(b, device).items()}


def _mesh_sources(mesh_set: MeshSet) -> tuple:
    return tuple(t for m in mesh_set.meshes for t in (m.vertices, m.faces, m.normals, m.vertex_colors, m.uvs,
                                                      m.texture, m.color, m.points) if t is not None)


def rendered_masks(mesh_set: MeshSet, T: torch.Tensor, K: torch.Tensor, mesh_ids: torch.Tensor,
                   size: tuple[int, int], windowed: bool = True) -> torch.Tensor:
    """``(b, 1, H, W)`` bool: where each object is visible in the full image (z-buffer only, no shading).

    Exactly the mask :func:`render` would return at ``size`` (same projection, same rasterizer), computed in
    a window: every covered pixel centre lies inside the bounding box of the projected vertices that are
    within the depth range (the rasterizer culls any triangle with a vertex outside it), so only the
    part of that box inside the image is rasterized, in one window of the batch's largest box size, and
    pasted into the full-size mask. The vertices are shifted by whole pixels, which the rasterizer's
    fixed-point snapping (1/4096 px) maps to exact whole-pixel shifts: the coverage is unchanged. For a
    batch of hand-sized objects in a VGA image this rasterizes ~30x fewer pixels than the full images.

    The window's size is read back to the host (one sync). ``windowed=False`` rasterizes the full images
    instead: the same mask, with no host sync and shapes that do not depend on the poses (for a caller that
    captures a CUDA graph; :func:`refine` itself no longer rasterizes the full image, see
    :func:`projected_bounds`).
    """
    windowed = check_bool(windowed, "windowed")
    H, W = size
    b = T.shape[0]
    dev = T.device
    if not windowed:
        _, verts_pix, ids = project_vertices(mesh_set, T, K, mesh_ids)
        return coverage(mesh_set, verts_pix, ids, (H, W), near=_NEAR, far=_FAR)[:, None]
    verts_pix, ids, lo, hi, ok = _vertex_bounds(mesh_set, T, K, mesh_ids)
    last = torch.arange(2, device=dev) * (H - W) + (W - 1)  # (W - 1, H - 1), made on the device (no copy)
    # Integer pixel ranges (one pixel of margin for the 1/4096 px snapping), clipped to the image; an
    # infinite bound (no usable vertex) clips like any other.
    first_px = torch.minimum((lo.floor() - 1).clamp(min=0), last)
    last_px = torch.minimum((hi.ceil() + 1).clamp(min=0), last)
    in_view = ok.any(dim=-1)[:, 0] & (hi >= -1).all(dim=1) & (lo <= last + 1).all(dim=1)
    mask = torch.zeros(b, 1, H, W, dtype=torch.bool, device=dev)
    sel = in_view.nonzero().flatten()
    if sel.numel() == 0:
        return mask
    extent = (last_px - first_px)[sel].amax(dim=0)  # (2,): the batch's window is the largest box
    ww, wh = (int(v) + 1 for v in extent.tolist())
    # One window size for the batch, moved left/up where it would leave the image (ww <= W, wh <= H).
    origin = torch.minimum(first_px[sel], last - extent)  # (s, 2) whole pixels
    shift = torch.nn.functional.pad(origin, (0, 1)).to(verts_pix.dtype)  # (x, y, 0)
    drawn = coverage(mesh_set, verts_pix[sel] - shift[:, None, None], ids[sel], (wh, ww), near=_NEAR, far=_FAR)
    origin = origin.long()
    rows = origin[:, 1:] + torch.arange(wh, device=dev)[None]  # (s, wh)
    cols = origin[:, :1] + torch.arange(ww, device=dev)[None]  # (s, ww)
    mask[sel[:, None, None], 0, rows[:, :, None], cols[:, None, :]] = drawn
    return mask


def _vertex_bounds(mesh_set: MeshSet, T: torch.Tensor, K: torch.Tensor, mesh_ids: torch.Tensor):
    """The projected vertices ``(b, 1, V, 3)``, their mesh ids, and the ``(b, 2)`` lower and upper ``(x, y)``
    bounds of the usable ones (real, not padding; within the depth range the rasterizer keeps; finite), with
    ``(b, 1, V)`` which are usable (bounds +-inf where none is)."""
    vertex_count = mesh_set.vertex_counts(T.device)  # cached on the mesh set: copied to the device once
    _, verts_pix, ids = project_vertices(mesh_set, T, K, mesh_ids)  # (b, 1, V, 3) x px, y px, z m
    # x and y are handled together as (b, 2) pairs: each tensor operation here is a kernel launch on CUDA.
    # (b, 2, V) in one copy: the reductions below then run along contiguous memory (on the CPU the strided
    # (b, V, 2) slice made them slower than the two separate passes they replace).
    uv, z = verts_pix[:, 0, :, :2].transpose(1, 2).contiguous(), verts_pix[:, 0, :, 2]  # (b, 2, V), (b, V)
    real = torch.arange(z.shape[1], device=T.device)[None] < vertex_count[ids[:, 0]][:, None]  # not padding
    ok = (real & (z >= _NEAR) & (z <= _FAR) & finite(uv).all(dim=1))[:, None]  # (b, 1, V)
    lo = torch.where(ok, uv, float("inf")).amin(dim=-1)  # (b, 2) bounding box of the usable vertices
    hi = torch.where(ok, uv, float("-inf")).amax(dim=-1)
    return verts_pix, ids, lo, hi, ok


def projected_bounds(mesh_set: MeshSet, T: torch.Tensor, K: torch.Tensor, mesh_ids: torch.Tensor,
                     size: tuple[int, int]) -> tuple[torch.Tensor, torch.Tensor]:
    """Where each object lies in the full image, from its projected vertices alone (no rasterization): the
    ``(b, 4)`` bounds ``(left, top, right, bottom)`` in full-image pixels (box edges, pixel centres at integers)
    of the vertices within the rasterizer's depth range, clipped to the image ``[-0.5, W - 0.5] x [-0.5,
    H - 0.5]``, and ``(b,)`` bool: whether that clipped box has an area (the object is in view).

    This is the zoom box's input in :func:`refine` and in training (paper eq. 1 takes the bounds of the rendered
    mask). A covered pixel centre lies inside the projected triangles and so inside these bounds: the bounds of
    the mask :func:`rendered_masks` would rasterize (pixel extents, +-0.5 px around its outermost centres) are
    within these up to half a pixel on each side; for an object inside the image the two agree within half a
    pixel (the silhouette's extremes are vertices), and for one that the image's border cuts these can be wider
    where it leaves past a corner (``tests/test_refine.py``). No host sync, shapes independent of the poses.
    """
    H, W = size
    _, _, lo, hi, ok = _vertex_bounds(mesh_set, T, K, mesh_ids)
    edge = torch.arange(2, device=T.device) * (H - W) + (W - 0.5)  # (W - 0.5, H - 0.5), no host copy
    lo_c = torch.minimum(lo.clamp(min=-0.5), edge)  # an infinite bound clips like any other
    hi_c = torch.minimum(hi.clamp(min=-0.5), edge)
    seen = ok.any(dim=-1)[:, 0] & (hi_c > lo_c).all(dim=-1)
    return torch.cat([lo_c, hi_c], dim=-1), seen


def _zoom_box(ctx: _Context, bounds: torch.Tensor, T: torch.Tensor, K: torch.Tensor) -> torch.Tensor:
    """Zoom boxes from the rendered objects' bounds only (test time; :func:`projected_bounds`), in the aspect
    ratio of the network input."""
    h, w = ctx.net.config.input_size
    return zoom_box(None, T, K, lam=ctx.lam, aspect=w / h, rend_bounds=bounds)


def _observed_crops(ctx: _Context, box: torch.Tensor, ids_img: torch.Tensor) -> dict[str, torch.Tensor]:
    """The observed image (and depth) resampled in each object's box, ``(b, C, h, w)``."""
    inputs = {"rgb": _per_object(ctx.images, ids_img)}
    if ctx.depth is not None:
        inputs["depth"] = _per_object(ctx.depth, ids_img)
    return zoom(inputs, box, out_size=ctx.net.config.input_size).crops


def _per_object(x: torch.Tensor, ids: torch.Tensor) -> torch.Tensor:
    """``x[ids]`` without copying a single image ``b`` times (grid_sample reads an expanded batch)."""
    if x.shape[0] == 1:
        return x.expand(ids.shape[0], *x.shape[1:])
    return x.index_select(0, ids)


def _network_input(ctx: _Context, obs: dict[str, torch.Tensor], rend, T: torch.Tensor) -> torch.Tensor:
    """The ``(b, 8 or 10, h, w)`` stack in the order of :data:`deepim_warp.network.INPUT_CHANNELS`."""
    mask = rend.mask
    parts = [obs["rgb"], rend.rgb, mask, mask]  # no observed mask at test time: the rendered one
    if ctx.net.config.use_depth:
        parts += depth_parts(rend.depth, obs["depth"], T)
    # written once, centred and (under autocast) in bfloat16: for forward(..., centered=True)
    return ctx.net.make_input(parts, dtype=torch.bfloat16 if ctx.amp else torch.float32)


def _predict(ctx: _Context, x: torch.Tensor, obj: torch.Tensor | None) -> tuple[torch.Tensor, torch.Tensor]:
    # (no cast cache: nothing here needs a gradient, and a cache must not outlive a CUDA graph capture)
    amp = (torch.autocast(device_type=ctx.device.type, dtype=torch.bfloat16, cache_enabled=False)
           if ctx.amp else nullcontext())
    with amp:
        out = ctx.net(x, obj_idx=obj, aux=False, centered=True)
    return out["quat"].float(), out["trans"].float()


@contextmanager
def _phase(ctx: _Context, name: str):
    if ctx.profile is None:
        yield
        return
    t = time.perf_counter()
    try:
        yield
    finally:
        _sync(ctx.device, ctx.profile)
        _add(ctx.profile, name, time.perf_counter() - t)


def _sync(device: torch.device, profile: dict | None) -> None:
    if profile is not None and device.type == "cuda":
        torch.cuda.synchronize(device)


def _add(profile: dict | None, name: str, seconds: float) -> None:
    if profile is not None:
        profile[name] = profile.get(name, 0.0) + seconds


# --------------------------------------------------------------------------------------------------------------
# input checks and conversion


_loaded: OrderedDict[tuple, DeepIMNet] = OrderedDict()


def _load_cached(path, dev: torch.device) -> DeepIMNet:
    """``load_model(path)`` on ``dev``, reused while the file is unchanged (a few files, most recent kept)."""
    p = os.path.abspath(os.fspath(path))
    st = os.stat(p)
    key = (p, st.st_mtime_ns, st.st_size, str(dev))
    net = _loaded.get(key)
    if net is None:
        net = load_model(p, device=dev)
        if dev.type == "cuda":  # cuDNN's fast convolutions under bf16 want NHWC; the input follows the weights
            net = net.to(memory_format=torch.channels_last)
        _loaded[key] = net
        while len(_loaded) > 4:
            _loaded.popitem(last=False)
    _loaded.move_to_end(key)
    return net


def _to_tensor(x, name: str) -> torch.Tensor:
    if isinstance(x, torch.Tensor):
        return x
    if isinstance(x, np.ndarray):
        if x.dtype == object:
            raise TypeError(f"{name}: expected a numeric array, got a numpy array of dtype object")
        x = np.ascontiguousarray(x)
        # A read-only array (np.asarray of a PIL image, a memory map) is copied: torch cannot share it safely.
        return torch.from_numpy(x if x.flags.writeable else x.copy())
    if isinstance(x, (list, tuple)):
        try:
            return torch.as_tensor(np.asarray(x))
        except (TypeError, ValueError) as e:
            raise TypeError(
                f"{name}: expected a numpy array or a torch tensor, got a {type(x).__name__} ({e})"
            ) from None
    raise TypeError(f"{name}: expected a numpy array or a torch tensor, got {type(x).__name__}")


def _resolve_device(device, inputs: dict, model) -> torch.device:
    for n, x in inputs.items():
        check_has_data(x, n)
    if isinstance(model, DeepIMNet) and next(model.parameters()).device.type == "meta":
        raise ValueError("model: its weights are on the meta device (shapes, no values); load them, or build it on "
                         "the CPU or a CUDA device")
    if device is not None:
        dev = check_device(device, "device")
    else:
        found = {n: x.device for n, x in inputs.items() if isinstance(x, torch.Tensor) and x.device.type != "cpu"}
        if len({str(_normalise(d)) for d in found.values()}) > 1:
            listing = ", ".join(f"{n} on {d}" for n, d in found.items())
            raise ValueError(f"device: the inputs are on different devices ({listing}); pass device= or move them")
        if found:
            dev = next(iter(found.values()))  # CUDA (check_has_data named any other)
        elif isinstance(model, DeepIMNet):
            dev = next(model.parameters()).device
            if dev.type not in ("cpu", "cuda"):
                raise ValueError(f"model: its weights are on {dev}; refine computes on the CPU or a CUDA device")
        else:
            dev = torch.device("cpu")
    dev = _normalise(dev)
    if dev.type == "cuda" and not torch.cuda.is_available():
        raise ValueError(f"device: {dev} was asked for, but torch sees no CUDA device")
    return dev


def _normalise(dev: torch.device) -> torch.device:
    if dev.type == "cuda" and dev.index is None and torch.cuda.is_available():
        return torch.device("cuda", torch.cuda.current_device())
    return dev


def _check_model_device(net: DeepIMNet, dev: torch.device) -> None:
    p = next(net.parameters())
    if _normalise(p.device) != dev:
        raise ValueError(
            f"model: its weights are on {p.device} but refine computes on {dev}; move it with "
            f"model.to({str(dev)!r}) or pass device={str(p.device)!r}"
        )


def _prepare_pose(pose0, name: str = "pose0") -> tuple[torch.Tensor, tuple[int, ...], str]:
    kind = "numpy" if isinstance(pose0, np.ndarray) else "torch" if isinstance(pose0, torch.Tensor) else None
    if kind is None:
        raise TypeError(
            f"{name}: expected a (4, 4) or (B, 4, 4) numpy array or torch tensor, got {type(pose0).__name__}"
        )
    T = _to_tensor(pose0, name)
    if T.dim() not in (2, 3):
        raise ShapeError(f"{name}: expected shape (4, 4) or (B, 4, 4), got {tuple(T.shape)}")
    check_shape(T, ("...", 4, 4), name)
    # Poses often come from float32 sources or rounded text files (BOP): accept rotation blocks that are
    # orthonormal to 1e-4 whatever the dtype; the computation re-orthonormalises them (_orthonormalise).
    check_pose(T, name, atol=ROTATION_ATOL)  # as render() accepts T_co
    lead = tuple(T.shape[:-2])
    T = T.detach().reshape(-1, 4, 4)
    if T.shape[0] == 0:
        raise ShapeError(f"{name}: expected at least one pose, got shape {tuple(pose0.shape)}")
    return T, lead, kind


def _orthonormalise(T: torch.Tensor) -> torch.Tensor:
    """Project rotation blocks that are not orthonormal to the dtype's precision onto SO(3) (SVD).

    Rotations already orthonormal to the tolerance of :func:`~deepim_warp.geometry.check_pose` for their
    dtype are left bit for bit as they are, so an unchanged pose stays unchanged.
    """
    R = T[:, :3, :3]
    strict = 1e-8 if T.dtype == torch.float64 else 1e-4
    eye = torch.eye(3, dtype=T.dtype, device=T.device)
    off = (R @ R.transpose(-1, -2) - eye).abs().amax(dim=(-1, -2)) > strict * 0.5
    last = torch.tensor([0.0, 0.0, 0.0, 1.0], dtype=T.dtype, device=T.device)
    if not bool(off.any()) and not bool(((T[:, 3] - last).abs() > strict * 0.5).any()):
        return T
    U, _, Vh = torch.linalg.svd(R)
    d = torch.linalg.det(U @ Vh)
    S = torch.diag_embed(torch.stack([torch.ones_like(d), torch.ones_like(d), d], dim=-1))
    T = T.clone()
    T[:, :3, :3] = torch.where(off[:, None, None], U @ S @ Vh, R)
    T[:, 3] = last
    return T


def _prepare_images(image, layout: str, dev: torch.device) -> tuple[torch.Tensor, str]:
    x = _to_tensor(image, "image")
    shape = tuple(x.shape)  # as given (a list or array too), for the messages
    if x.dim() not in (3, 4):
        raise ShapeError(
            f"image: expected (3, H, W), (H, W, 3), (N, 3, H, W) or (N, H, W, 3), got shape {shape}"
        )
    if x.numel() == 0:
        raise ShapeError(f"image: expected at least one image of at least one pixel, got shape {shape}")
    if x.dim() == 3:
        x = x[None]
    first, last = x.shape[1], x.shape[3]
    if layout == "auto":
        if first == 3 and last == 3:
            raise ShapeError(
                f"image: shape {shape} fits both CHW and HWC (3 channels first and 3 columns "
                "last, or 3 rows); pass layout='CHW' or layout='HWC'"
            )
        if first == 3:
            layout = "CHW"
        elif last == 3:
            layout = "HWC"
        else:
            raise ShapeError(
                f"image: expected 3 colour channels first (CHW) or last (HWC), got shape {shape}"
            )
    elif (layout == "CHW" and first != 3) or (layout == "HWC" and last != 3):
        raise ShapeError(f"image: layout={layout!r} needs 3 channels there, got shape {shape}")
    if layout == "HWC":
        x = x.permute(0, 3, 1, 2)
    try:
        check_image_size(tuple(x.shape[-2:]), "image", 1)
    except ValueError as e:
        raise ValueError(f"{e} (shape {shape}, read as {layout})") from None
    if x.dtype == torch.uint8:
        x = x.to(dev).float().div_(255.0)
    elif x.is_floating_point():
        x = x.to(device=dev, dtype=torch.float32)
        check_finite(x, "image")
        lo, hi = x.min().item(), x.max().item()
        if lo < 0.0 or hi > 1.0:
            raise ValueError(
                f"image: expected float values in [0, 1] (or a uint8 image in [0, 255]), got values in "
                f"[{lo:.6g}, {hi:.6g}]"
            )
    else:
        raise TypeError(f"image: expected uint8 in [0, 255] or a float dtype in [0, 1], got {x.dtype}")
    return x.contiguous(), layout


def _prepare_image_ids(image_ids, N: int, B: int, dev: torch.device) -> torch.Tensor:
    if image_ids is None:
        if N == 1:
            return torch.zeros(B, dtype=torch.int64, device=dev)
        if N == B:
            return torch.arange(B, device=dev)
        raise ShapeError(
            f"image: got {N} images for {B} objects (pose0); pass one image, one image per object, or "
            "image_ids (B,) giving each object's image"
        )
    ids = _to_tensor(image_ids, "image_ids")
    if ids.is_floating_point() or ids.is_complex() or ids.dtype == torch.bool:
        raise TypeError(f"image_ids: expected an integer tensor or array, got {ids.dtype}")
    check_shape(ids, (B,), "image_ids")
    ids = ids.to(device=dev, dtype=torch.int64)
    if bool(((ids < 0) | (ids >= N)).any()):
        raise ValueError(
            f"image_ids: expected values in [0, {N}) ({N} images), got min {int(ids.min())}, max {int(ids.max())}"
        )
    return ids


def _prepare_K(K, N: int, B: int, ids_img: torch.Tensor, dev: torch.device, per: str = "auto") -> torch.Tensor:
    Kt = _to_tensor(K, "K")
    if not Kt.is_floating_point():
        if Kt.dtype == torch.bool or Kt.is_complex():
            raise TypeError(f"K: expected a float (or integer) intrinsics matrix, got {Kt.dtype}")
        Kt = Kt.float()
    if Kt.dim() not in (2, 3):
        raise ShapeError(f"K: expected shape (3, 3), (N, 3, 3) or (B, 3, 3), got {tuple(Kt.shape)}")
    check_intrinsics(Kt, "K")
    Kt = Kt.to(device=dev, dtype=torch.float32)
    if Kt.dim() == 2 or Kt.shape[0] == 1:
        return Kt.reshape(1, 3, 3).expand(B, 3, 3)
    n = Kt.shape[0]
    if per == "image" and n != N:
        raise ShapeError(f"K: K_per='image' needs one per image ({N}, 3, 3), got {tuple(Kt.shape)}")
    if per == "object" and n != B:
        raise ShapeError(f"K: K_per='object' needs one per object ({B}, 3, 3), got {tuple(Kt.shape)}")
    if n == N and n == B and per == "auto":
        per_image = Kt.index_select(0, ids_img)
        if not torch.equal(per_image, Kt):  # image_ids maps objects to other images, and the K's differ
            raise ShapeError(
                f"K: shape {tuple(Kt.shape)} fits both one per image and one per object ({N} images, {B} "
                "objects), and the two readings differ under image_ids; pass K_per='image' or K_per='object'"
            )
        return Kt
    if n == N and per != "object":
        return Kt.index_select(0, ids_img)
    if n == B:
        return Kt
    raise ShapeError(
        f"K: expected (3, 3), one per image ({N}, 3, 3) or one per object ({B}, 3, 3), got {tuple(Kt.shape)}"
    )


def _prepare_meshes(mesh, B: int, dev: torch.device) -> tuple[MeshSet, torch.Tensor]:
    if isinstance(mesh, Mesh):
        meshes = [mesh]
    elif isinstance(mesh, (list, tuple)):
        meshes = list(mesh)
        for i, m in enumerate(meshes):
            if not isinstance(m, Mesh):
                raise TypeError(f"mesh[{i}]: expected a deepim_warp.Mesh (see load_mesh), got {type(m).__name__}")
        if len(meshes) not in (1, B):
            raise ShapeError(
                f"mesh: expected one Mesh, or a list of B = {B} meshes (one per pose in pose0), "
                f"got a list of {len(meshes)}"
            )
    else:
        raise TypeError(f"mesh: expected a deepim_warp.Mesh or a list of them, got {type(mesh).__name__}")
    unique: list[Mesh] = []
    index: dict[int, int] = {}
    ids = []
    for i, m in enumerate(meshes):
        if id(m) not in index:
            check_mesh(m, "mesh" if isinstance(mesh, Mesh) else f"mesh[{i}]")
            index[id(m)] = len(unique)
            unique.append(m)
        ids.append(index[id(m)])
    mesh_ids = torch.tensor(ids, dtype=torch.int64, device=dev)
    if len(meshes) == 1:
        mesh_ids = mesh_ids.expand(B)
    return as_mesh_set(unique), mesh_ids.reshape(B, 1)


def _prepare_depth(depth, use_depth: bool, N: int, H: int, W: int, dev: torch.device) -> torch.Tensor | None:
    if depth is None:
        if use_depth:
            raise ValueError(
                "depth: this model is a depth variant (config.use_depth=True) and needs the observed depth: "
                "pass depth=(H, W), (N, H, W) or (N, 1, H, W) float metres, 0 where unknown"
            )
        return None
    if not use_depth:
        raise ValueError(
            "depth: given, but this model uses no depth (config.use_depth=False); leave depth out or pass a "
            "depth-variant model"
        )
    d = _to_tensor(depth, "depth")
    if not d.is_floating_point():
        raise TypeError(
            f"depth: expected float metres, got {d.dtype} (convert sensor units first, e.g. BOP's "
            "depth_scale: depth_mm * depth_scale / 1000)"
        )
    if d.dim() == 2:
        d = d[None, None]
    elif d.dim() == 3:
        d = d[:, None]
    elif d.dim() != 4:
        raise ShapeError(f"depth: expected (H, W), (N, H, W) or (N, 1, H, W), got shape {tuple(d.shape)}")
    check_shape(d, (N, 1, H, W), "depth")
    d = d.to(device=dev, dtype=torch.float32)
    check_finite(d, "depth")
    if bool((d < 0).any()):
        raise ValueError(f"depth: expected metres >= 0 (0 where unknown), got min {d.min().item():.6g}")
    return d


def _prepare_obj_idx(obj_idx, B: int, num_objects: int, dev: torch.device) -> torch.Tensor | None:
    if obj_idx is None:
        return None
    o = _to_tensor(obj_idx, "obj_idx")
    if o.is_floating_point() or o.is_complex() or o.dtype == torch.bool:
        raise TypeError(f"obj_idx: expected an integer tensor or array, got {o.dtype}")
    check_shape(o, (B,), "obj_idx")
    o = o.to(device=dev, dtype=torch.int64)
    # Checked here: the iterations run the network under trusted(), which skips its own range check.
    if B and bool(((o < 0) | (o >= num_objects)).any()):
        raise ValueError(
            f"obj_idx: expected values in [0, {num_objects}) (the model's config.num_objects), got min "
            f"{int(o.min())}, max {int(o.max())}"
        )
    return o
