"""Frame-to-frame tracking with DeepIM (paper 4.5, "Tracking in the YCB-Video Dataset").

Each frame is refined from the previous frame's refined pose (:func:`deepim_warp.refine.refine`). The paper's
rule for losing track: an object is *lost* when, over its last ``window`` (10) frames, the mean size of the
last iteration's update exceeds ``max_rot_deg`` (10 degrees) or ``max_trans_cm`` (1 cm): a tracker that
follows the object only needs small corrections by its last iteration. An object that refine could not refine
(behind the camera, outside the image, a non-finite update: ``RefineResult.outside``) is lost at once.

A lost object is re-initialised at the next frame from ``reinit`` where one is given (the paper re-initialises
from PoseCNN's prediction; here any callable ``reinit(frame, image, lost)`` that returns poses, e.g. a
detector's), else it goes on from its last pose. Either way its window starts afresh. An object ``reinit`` has
no pose for goes on from its last pose but stays lost, and ``reinit`` is asked again at the following frame
(a detector that runs on some frames only restarts it at the next of those).

::

    tracker = Tracker(mesh, K, pose0)               # pose0: the first frame's initial T_co
    for image in frames:
        step = tracker.step(image)                  # step.T_co, step.lost, step.reinitialised, ...
"""

from __future__ import annotations

import inspect
import math
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass

import numpy as np
import torch

from deepim_warp.checks import (
    ShapeError,
    check_bool,
    check_float,
    check_int,
    check_same_device,
    check_shape,
)
from deepim_warp.geometry import check_pose
from deepim_warp.network import DeepIMNet, weights_config
from deepim_warp.refine import (
    _check_light_rows,
    _check_model,
    _check_model_device,
    _check_options,
    _prepare_K,
    _prepare_obj_idx,
    _resolve_device,
    refine,
)
from deepim_warp.render import check_light

__all__ = ["TrackFrame", "Tracker", "lost_objects"]


@dataclass
class TrackFrame:
    """What :meth:`Tracker.step` knows about one frame. ``*`` is the leading shape of the tracker's ``pose0``:
    ``()`` for one ``(4, 4)`` pose, ``(B,)`` for a batch.

    Attributes:
        index: the frame's number, from 0.
        T_co: ``(*, 4, 4)`` the refined poses of this frame (float64, CPU).
        pose_init: ``(*, 4, 4)`` the poses this frame was refined from: the previous frame's, or ``reinit``'s.
        rot_update_deg: ``(*)`` the angle of the last iteration's rotation update, degrees.
        trans_update_cm: ``(*)`` the length of the last iteration's translation update, centimetres.
        outside: ``(*)`` bool, objects refine could not refine in this frame (they keep their pose).
        lost: ``(*)`` bool, objects marked lost after this frame (re-initialised at the next one).
        reinitialised: ``(*)`` bool, objects whose ``pose_init`` came from ``reinit``.
    """

    index: int
    T_co: torch.Tensor
    pose_init: torch.Tensor
    rot_update_deg: torch.Tensor
    trans_update_cm: torch.Tensor
    outside: torch.Tensor
    lost: torch.Tensor
    reinitialised: torch.Tensor


def lost_objects(rot_deg: torch.Tensor, trans_cm: torch.Tensor, count: torch.Tensor, max_rot_deg: float = 10.0,
                 max_trans_cm: float = 1.0) -> torch.Tensor:
    """The paper's rule: lost where the window is full and the mean update exceeds either limit.

    Args:
        rot_deg: ``(B, window)`` the last iterations' rotation updates of the last ``window`` frames, degrees.
        trans_cm: ``(B, window)`` the same for the translation updates, centimetres.
        count: ``(B,)`` int, how many frames each object's window holds (only the last ``count`` columns count;
            an object with fewer than ``window`` is not judged yet).

    Returns:
        ``(B,)`` bool.

    Raises:
        ShapeError: ``rot_deg`` not ``(B, window)``, ``trans_cm`` not that shape too, ``count`` not ``(B,)``.
        TypeError: float updates or an integer ``count`` they are not. ValueError: a limit that is not a number
        >= 0, tensors on different devices.
    """
    b = check_shape(rot_deg, ("B", "window"), "rot_deg")
    check_shape(trans_cm, (b["B"], b["window"]), "trans_cm")
    check_shape(count, (b["B"],), "count")
    check_float(rot_deg, "rot_deg")
    check_float(trans_cm, "trans_cm")
    if count.is_floating_point() or count.is_complex() or count.dtype == torch.bool:
        raise TypeError(f"count: expected an integer tensor, got {count.dtype}")
    check_same_device({"rot_deg": rot_deg, "trans_cm": trans_cm, "count": count})
    max_rot_deg, max_trans_cm = _check_limits(max_rot_deg, max_trans_cm)
    window = rot_deg.shape[1]
    full = count >= window
    return full & ((rot_deg.mean(1) > max_rot_deg) | (trans_cm.mean(1) > max_trans_cm))


def _check_limits(max_rot_deg: object, max_trans_cm: object) -> tuple[float, float]:
    """The limits as Python floats: real numbers >= 0 (inf: never lost), numpy numbers and one-element tensors
    read as lost_objects compared with them before (a bool is not one)."""
    out = []
    for name, v in (("max_rot_deg", max_rot_deg), ("max_trans_cm", max_trans_cm)):
        given = v
        if isinstance(v, torch.Tensor) and v.numel() == 1 and v.device.type != "meta" \
                and not (v.dtype == torch.bool or v.is_complex()):
            v = v.item()
        if isinstance(v, (bool, np.bool_)) or not isinstance(v, (int, float, np.integer, np.floating)) \
                or math.isnan(v) or v < 0:
            raise ValueError(f"{name}: expected a number >= 0 (inf: never lost), got {given!r}")
        out.append(float(v))
    return out[0], out[1]


_END = object()  # the end of a per-frame sequence


class Tracker:
    """Track objects through a sequence of frames (one image each) by refining every frame from the last.

    Args:
        mesh: a :class:`~deepim_warp.mesh.Mesh` or a list of ``B`` meshes, as :func:`refine` takes them.
        K: ``(3, 3)`` intrinsics of the camera (a frame may pass its own to :meth:`step`).
        pose0: ``(4, 4)`` or ``(B, 4, 4)`` the first frame's initial ``T_co``, metres (numpy or torch).
        model: weights as :func:`refine` takes them (None: the bundled ones).
        iters: refinement iterations per frame.
        device: where to compute (as :func:`refine`).
        reinit: None, or a callable ``reinit(frame, image, lost)`` (``lost``: ``(*)`` bool) returning ``(B, 4,
            4)`` (or, for one object, ``(4, 4)``) poses for that frame, numpy or torch; the rows of the lost
            objects are used. A row of NaN, or None for the whole frame: no pose (the object goes on from its
            pose, still lost: ``reinit`` is asked again at the next frame).
        window: frames in the loss rule's mean (paper: 10).
        max_rot_deg, max_trans_cm: the loss rule's limits on the mean last update (paper: 10 deg, 1 cm).
        **refine_kwargs: passed to every :func:`refine` call (``cuda_graph=True`` for a fast loop on CUDA,
            ``light``, ``amp``, ...).
    """

    def __init__(self, mesh, K, pose0, *, model=None, iters: int = 4, device=None,
                 reinit: Callable | None = None, window: int = 10, max_rot_deg: float = 10.0,
                 max_trans_cm: float = 1.0, **refine_kwargs):
        for name in ("return_history", "image_ids", "depth", "batch_size"):
            if name in refine_kwargs:
                raise TypeError(f"{name}: not a Tracker argument (each step refines one frame; depth goes to step)")
        window = check_int(window, "window", 1)
        max_rot_deg, max_trans_cm = _check_limits(max_rot_deg, max_trans_cm)
        if reinit is not None and not callable(reinit):
            raise TypeError(f"reinit: expected None or a callable (frame, image, lost) -> poses, got "
                            f"{type(reinit).__name__}")
        passed_on = set(inspect.signature(refine).parameters) - {"image", "K", "mesh", "pose0", "iters", "model",
                                                                 "device", "return_history", "image_ids",
                                                                 "depth", "batch_size"}
        for name in refine_kwargs:
            if name not in passed_on:
                raise TypeError(f"{name}: not a Tracker argument, nor one of refine's it passes on "
                                f"({', '.join(sorted(passed_on))})")
        # refine's own checks of its settings, model and device, here rather than at the first frame
        options = {k: v for k, v in refine_kwargs.items() if k in inspect.signature(_check_options).parameters}
        iters = _check_options(iters=iters, **options)[0]
        checked_model = _check_model(model)
        dev = _resolve_device(device, {}, checked_model)  # (the frames' images may move it at a step)
        if device is not None and isinstance(model, DeepIMNet):
            _check_model_device(model, dev)
        T = self._poses(pose0, "pose0")
        self._single = T.ndim == 2
        self.pose = T.reshape(-1, 4, 4)
        B = self.pose.shape[0]
        # and of K, light and obj_idx (the same for every frame)
        _prepare_K(K, 1, B, torch.zeros(B, dtype=torch.long), torch.device("cpu"), refine_kwargs.get("K_per", "auto"))
        if refine_kwargs.get("light") is not None:
            check_light(refine_kwargs["light"])
            _check_light_rows(refine_kwargs["light"], B)
        if refine_kwargs.get("obj_idx") is not None:
            cfg = checked_model.config if isinstance(checked_model, DeepIMNet) else weights_config(checked_model)
            _prepare_obj_idx(refine_kwargs["obj_idx"], B, cfg.num_objects, torch.device("cpu"))
        self.mesh, self.K, self.model, self.iters, self.device = mesh, K, model, iters, device
        self.reinit, self.window = reinit, window
        self.max_rot_deg, self.max_trans_cm = max_rot_deg, max_trans_cm
        self.refine_kwargs = refine_kwargs
        self._rot = torch.zeros(B, window)
        self._trans = torch.zeros(B, window)
        self._count = torch.zeros(B, dtype=torch.long)
        self._lost = torch.zeros(B, dtype=torch.bool)
        self.frame = 0

    @staticmethod
    def _poses(x, name: str) -> torch.Tensor:
        T = torch.as_tensor(np.asarray(x) if not isinstance(x, torch.Tensor) else x)
        if not T.is_floating_point():
            raise TypeError(f"{name}: expected float poses, got {T.dtype}")
        T = T.detach().to("cpu", torch.float64, copy=True)  # the tracker's own (a float64 CPU pose0 was shared)
        if T.ndim not in (2, 3):
            raise ShapeError(f"{name}: expected shape (4, 4) or (B, 4, 4), got {tuple(T.shape)}")
        check_shape(T, ("...", 4, 4), name)
        check_pose(T.reshape(-1, 4, 4), name, atol=1e-4)
        return T

    @property
    def lost(self) -> torch.Tensor:
        """``(*)`` bool, the objects marked lost after the last frame."""
        return self._lost[0] if self._single else self._lost.clone()

    def _shape(self, x: torch.Tensor) -> torch.Tensor:
        return x[0] if self._single else x

    def step(self, image, K=None, depth=None) -> TrackFrame:
        """Refine the next frame from the current poses (re-initialising the lost objects first).

        Args:
            image: the frame, as :func:`refine` takes one image (HWC or CHW, uint8 or float in [0, 1]).
            K: this frame's intrinsics, or None for the tracker's.
            depth: this frame's depth for a depth-variant network, as :func:`refine` takes it.
        """
        B = self.pose.shape[0]
        start = self.pose.clone()
        again = self._lost.clone() if self.reinit is not None else torch.zeros(B, dtype=torch.bool)
        if bool(again.any()):
            new = self.reinit(self.frame, image, self._shape(self._lost.clone()))
            if new is None:  # no poses for this frame
                again[:] = False
            else:
                new = torch.as_tensor(np.asarray(new) if not isinstance(new, torch.Tensor) else new)
                new = new.detach().to("cpu", torch.float64)
                if new.ndim not in (2, 3) or tuple(new.shape[-2:]) != (4, 4) or new.reshape(-1, 16).shape[0] != B:
                    raise ShapeError(f"reinit: expected poses for the {B} tracked object(s), (B, 4, 4) or (4, 4) "
                                     f"for one, got shape {tuple(new.shape)}")
                new = new.reshape(B, 4, 4)
                again &= ~torch.isnan(new).flatten(1).any(1)  # a NaN pose: none for that object
                if bool(again.any()):  # the rows used, checked in place: a message's index is the object's
                    check_pose(torch.where(again[:, None, None], new, torch.eye(4, dtype=new.dtype)), "reinit",
                               atol=1e-4)
                start[again] = new[again]
        T, res = refine(image, self.K if K is None else K, self.mesh, start, iters=self.iters, model=self.model,
                        device=self.device, return_history=True, depth=depth, **self.refine_kwargs)
        T = T.detach().to("cpu", torch.float64).reshape(B, 4, 4)
        rot = res.rot_update_deg[-1].detach().float().cpu().reshape(B)
        trans = res.trans_update_cm[-1].detach().float().cpu().reshape(B)
        outside = res.outside.detach().cpu().reshape(B)

        fresh = self._lost  # objects lost after the last frame start a new window, re-initialised or not
        self._count[fresh] = 0
        self._rot = torch.cat([self._rot[:, 1:], rot[:, None]], 1)
        self._trans = torch.cat([self._trans[:, 1:], trans[:, None]], 1)
        self._count += 1
        lost = outside | lost_objects(self._rot, self._trans, self._count, self.max_rot_deg, self.max_trans_cm)
        if self.reinit is not None:  # lost, and reinit had no pose for it: still lost, asked again next frame
            lost |= fresh & ~again
        self._lost = lost
        self.pose = T
        out = TrackFrame(index=self.frame, T_co=self._shape(T.clone()), pose_init=self._shape(start),
                         rot_update_deg=self._shape(rot), trans_update_cm=self._shape(trans),
                         outside=self._shape(outside), lost=self._shape(lost.clone()),
                         reinitialised=self._shape(again))
        self.frame += 1
        return out

    def track(self, frames: Iterable, progress: bool = True, *, K: Sequence | None = None,
              depth: Sequence | None = None) -> list[TrackFrame]:
        """:meth:`step` over every image of ``frames`` (an iterable of images), with a progress bar.

        ``K`` and ``depth``: None, or one entry per frame (each as :meth:`step` takes it: a frame's intrinsics,
        its observed depth), taken in step with ``frames``.
        """
        from tqdm.auto import tqdm

        progress = check_bool(progress, "progress")
        total = len(frames) if hasattr(frames, "__len__") else None
        for name, per in (("K", K), ("depth", depth)):
            if per is not None and total is not None and hasattr(per, "__len__") and len(per) != total:
                raise ShapeError(f"{name}: expected one entry per frame ({total}), got {len(per)}")
        per_frame = {name: iter(v) for name, v in (("K", K), ("depth", depth)) if v is not None}
        out = []
        for image in tqdm(frames, total=total, desc="track", unit="frame", disable=not progress):
            given = {}
            for name, it in per_frame.items():
                given[name] = next(it, _END)
                if given[name] is _END:
                    raise ShapeError(f"{name}: expected one entry per frame, ran out at frame {self.frame}")
            out.append(self.step(image, **given))
        return out
