"""The unrolled iterative training loop of DeepIM (paper sections 3.5 and 4.1), single GPU or DDP.

One **step** synthesises a batch of scenes on the training device
(:func:`deepim_warp.training.synth.synthesize`: the observed image, the target's visible mask and its
randomly dilated copy, the scene depth, the ground-truth pose and an initial pose drawn with the paper's
noise) and then runs ``train_iter`` **iterations** on it. Iteration ``i``:

1. *zoom* (no gradient): the zoom box of paper eq. 1 from the bounds of the object at the current pose in
   the full image (its projected vertices clipped to the image, :func:`deepim_warp.refine.projected_bounds`,
   as :func:`deepim_warp.refine.refine` takes them at test time) **and** the observed (visible) mask's, as
   training has both; its crop intrinsics ``K_crop``; the observed image and mask resampled bilinearly in the
   box, the observed depth by its nearest pixel (it only serves the flow target's occlusion test, which wants a
   depth that some surface has, not a blend across an occluder's edge; one sampling pass, not three);
2. *render*: the mesh rendered straight into the crop at the network size with ``K_crop`` (RGB, mask, depth)
   under the default headlight, the light refine() renders with;
3. targets: the flow from the rendered crop to the observed one (:func:`deepim_warp.flow.flow_target`, from
   the rendered depth and the relative pose, occlusion-checked against the observed scene depth) and the
   observed visible mask; for a symmetric object the target pose of this step's flow and pose loss is the
   equivalent pose closest to the rendered one (paper 4.5), one target for the iteration;
4. *forward*: the 8-channel stack (observed RGB, rendered RGB, observed-mask channel, rendered mask; the
   observed-mask channel is set by :attr:`TrainConfig.observed_mask_input`: by default the rendered mask, as
   refine() feeds at test time; the depth variant adds the rendered and the observed depth relative to the
   pose's ``t_z``, :func:`deepim_warp.network.depth_parts`, the observed one, the scene's noise-free depth,
   cropped as refine() crops it), the network with its auxiliary heads under bf16 autocast on CUDA, the
   update applied to the current pose (:func:`deepim_warp.geometry.delta_to_pose`), and
   :func:`deepim_warp.losses.deepim_loss`: point matching on the mesh's sampled points (against that
   target), flow EPE, mask BCE against the visible mask;
5. *backward* and an Adam update;
6. the predicted pose, detached, becomes the pose rendered in iteration ``i + 1`` (a prediction that is not
   finite or not in front of the camera keeps the previous pose).

**Each iteration is one optimizer update.** The paper treats the pose after each iteration as "another
training example", and when it compares train_iter = 1, 2, 4 it trains 32, 16 and 8 epochs "to keep the
total number of updates the same": updates = epochs x train_iter, so every iteration updates the weights.
This also bounds the memory to one iteration. The next iteration's pose comes from the weights before that
update, as in an unrolled graph. An update whose loss or network output is not finite is never applied:
:class:`NonFiniteLossError` is raised (on every rank) with the step and the iteration, and nothing is
written, so the last checkpoint stays the last good state. (On CUDA, with fused Adam, the bad update is
skipped on the device and the error comes when the step's losses are read: no host read per iteration.)

**The host reads a step's losses one step late.** Reading them makes the host wait until the GPU has run
every kernel queued so far, and the GPU then idles while the host draws and launches the next step's first
kernels. So the loop launches step ``s + 1`` before it reads step ``s``'s losses (:class:`_StepLosses`), and
the GPU always has a step queued. A log row, a checkpoint and the end of the run read every pending step
first, so each row, checkpoint and error covers exactly the steps before it; a non-finite step is reported
with its own step number, at most one step late, its updates skipped on the device meanwhile. Under DDP the
ranks agree each step on its time (the slowest rank's) and on a stop (a signal or ``max_minutes`` on any
rank) with an all-reduce that is likewise read one step late (:meth:`DistContext.max_later`), so every rank
stops at the same step, at most one step after the request, and ``train_seconds`` trails by a step between
checkpoints (a checkpoint reads it first).

Logging (rank 0 only): ``log.csv`` gets a row every ``log_interval`` steps with every loss term (averaged
over the interval, the iterations and the ranks), the pose loss of the initial poses (``pose_init``, no
update applied: what the network has to beat) and after each iteration (``pose_it0`` ...), the
learning rate, samples/s (scenes, all ranks) and sample-iterations/s over the interval, and the share of the
step spent in each phase of :data:`PHASES` (synthesis, rendering, zoom and targets, forward with the loss,
backward, optimizer). The share comes from the step that closes the interval, which is timed with a CUDA
synchronisation at each phase boundary (``profiled_step_ms``); the other steps run unsynchronised. A tqdm
bar shows the step, the losses, samples/s and the rendering share. At every checkpoint ``curves.png``
(:func:`deepim_warp.training.curves.plot_curves`) redraws the log as learning curves.

Checkpoints (rank 0 writes, atomically: temporary file, then ``os.replace``) hold the model, the optimizer,
the step, every rank's random-generator states, the resolved config, the step of the warm restart the run
continues (its learning rate re-warms from there) and the log interval in progress (its loss sums, so the row
that closes it averages all its steps); ``resume=True`` continues from ``out_dir/checkpoint.pt`` to the same
step, so the next step's losses and log rows are those of an uninterrupted run (on CPU bit for bit; on CUDA up
to the nondeterminism of cuDNN). ``max_minutes`` (and SIGTERM / SIGINT) checkpoint and stop cleanly after
the current step, so a run can be spread over several commands of a few minutes each. Beside every checkpoint
goes a portable **snapshot** (:data:`SNAPSHOT_NAME`, :data:`SNAPSHOT_AUX_NAME`: all weights in bfloat16, with
the step and the config, about 20 MB for ``h100_20min`` against the checkpoint's 115 MB), for moving a run
where the checkpoint does not fit (a fresh machine reached through a 64 MiB transfer): resuming from it alone
is a warm restart (the weights continue, the optimizer state restarts with a re-warmed learning rate), not an
exact one. Its two files are checked to be of one step (:func:`load_snapshot`). At the end the
weights are exported with :func:`deepim_warp.network.save_model` (auxiliary heads dropped; bfloat16 when
float32 would exceed the size budget).

The training program seeds torch's global generator (``seed``, then ``seed`` and the rank) and turns
``torch.backends.cudnn.benchmark`` on for the duration of :func:`train` on CUDA (restored on return).
"""

from __future__ import annotations

import csv
import dataclasses
import hashlib
import json
import os
import signal
import threading
import time
import typing
import warnings
from collections.abc import Iterator
from contextlib import contextmanager, nullcontext, suppress
from dataclasses import dataclass, field
from pathlib import Path

import torch
from deepim_warp.training.assets import load_assets
from deepim_warp.training.config import TrainConfig, config_from_dict
from deepim_warp.training.curves import CURVES_NAME, plot_curves
from deepim_warp.training.distributed import DistContext, Reduced, init_distributed, shutdown_distributed
from deepim_warp.training.synth import check_objects, synthesize
from safetensors import safe_open
from safetensors.torch import load_file, save_file
from torch.nn.parallel import DistributedDataParallel
from torch.profiler import record_function
from tqdm import tqdm

from deepim_warp.checks import check_int, trusted
from deepim_warp.files import atomic_write
from deepim_warp.flow import flow_target
from deepim_warp.geometry import delta_to_pose, sanitize_delta
from deepim_warp.losses import closest_target, deepim_loss, point_matching_loss
from deepim_warp.mesh import MeshSet
from deepim_warp.network import DeepIMNet, count_parameters, depth_parts, load_model, save_model, weights_config
from deepim_warp.refine import projected_bounds
from deepim_warp.render import render
from deepim_warp.transfer import to_host_later
from deepim_warp.zoom import crop_intrinsics, zoom, zoom_box

__all__ = [
    "CHECKPOINT_NAME",
    "LOG_NAME",
    "MODEL_NAME",
    "PHASES",
    "SNAPSHOT_AUX_NAME",
    "SNAPSHOT_NAME",
    "NonFiniteLossError",
    "TrainResult",
    "export_weights",
    "load_checkpoint",
    "load_snapshot",
    "saved_config",
    "train",
]

CHECKPOINT_NAME = "checkpoint.pt"
"""File name of the (latest) checkpoint inside ``out_dir``."""

LOG_NAME = "log.csv"
"""File name of the CSV log inside ``out_dir``."""

MODEL_NAME = "model.safetensors"
"""File name of the exported weights inside ``out_dir`` (the config goes beside it as ``model.json``)."""

SNAPSHOT_NAME = "snapshot.safetensors"
"""The portable snapshot's pose network inside ``out_dir``: the export format (no aux heads, bfloat16), so
it is also a weights file refine() loads. Written with every checkpoint."""

SNAPSHOT_AUX_NAME = "snapshot_aux.safetensors"
"""The portable snapshot's auxiliary heads (bfloat16), with the step and the run's config in its metadata."""

PHASES: tuple[str, ...] = ("synth", "render", "zoom", "forward", "backward", "optim")
"""Timed phases of a step: scene synthesis, rendering (the crop render), zoom and targets,
network forward + loss, backward, optimizer update."""

_CKPT_FORMAT = "deepim-warp-train-checkpoint"
_SNAPSHOT_FORMAT = "deepim-warp-train-snapshot"
_CKPT_VERSION = 1
_NEAR, _FAR = 0.01, 100.0  # render()'s depth range, shared with refine()
_MIN_Z = 0.05  # a predicted pose closer than this (metres) is not rendered next; the previous one is kept


class NonFiniteLossError(FloatingPointError):
    """A loss term or a network output was NaN or infinite; the update was not applied.

    Attributes:
        step: the 1-based step at which it happened.
        iteration: the unrolled iteration (0-based) within that step.
        terms: the offending values by name (loss terms, or which network output).
    """

    def __init__(self, step: int, iteration: int, terms: dict[str, float]):
        self.step, self.iteration, self.terms = step, iteration, dict(terms)
        shown = ", ".join(f"{k}={v:.6g}" for k, v in terms.items())
        super().__init__(
            f"non-finite loss at step {step}, iteration {iteration}: {shown}; the update was not applied and "
            "no checkpoint was written (resume from the last checkpoint, e.g. with a lower lr or grad_clip)"
        )


@dataclass
class TrainResult:
    """What :func:`train` returns (on every rank).

    Attributes:
        step: steps completed (the run's position).
        finished: the run reached ``total_steps`` (or spent ``time_budget_minutes``).
        stop_reason: None when finished, else ``"max_minutes"``, ``"max_steps"`` or ``"signal"``.
        model: this rank's network (unwrapped from DDP), in train mode, on the training device.
        rows: the CSV rows logged by this call (dicts; rank 0 only, empty elsewhere).
        export_path: the exported weights file when the run finished and rank 0 exported it.
        checkpoint_path: the checkpoint written last (rank 0), or None.
    """

    step: int
    finished: bool
    stop_reason: str | None
    model: DeepIMNet
    rows: list[dict] = field(default_factory=list)
    export_path: Path | None = None
    checkpoint_path: Path | None = None


# --------------------------------------------------------------------------------------------------------------
# timing


class _Timer:
    """Seconds per phase of the profiled steps; on CUDA it synchronises at each phase boundary so the split
    is real. Unprofiled steps run without these synchronisations (``active=False``)."""

    def __init__(self, device: torch.device):
        self.device = device
        self.seconds = dict.fromkeys(PHASES, 0.0)
        self.active = True
        self.steps = 0

    @contextmanager
    def __call__(self, phase: str) -> Iterator[None]:
        with record_function(f"phase:{phase}"):  # names the phase in a torch.profiler trace
            with self._timed(phase):
                yield

    @contextmanager
    def _timed(self, phase: str) -> Iterator[None]:
        if not self.active:
            yield
            return
        if self.device.type == "cuda":
            torch.cuda.synchronize(self.device)
        t = time.perf_counter()
        try:
            yield
        finally:
            if self.device.type == "cuda":
                torch.cuda.synchronize(self.device)
            self.seconds[phase] += time.perf_counter() - t


# --------------------------------------------------------------------------------------------------------------
# the objects


@dataclass
class _Objects:
    """Per-mesh tensors on the device: model points (M, N, 3) and symmetry sets (M, S, 4, 4)."""

    mesh_set: MeshSet
    points: torch.Tensor
    symmetries: torch.Tensor | None


def _objects(assets, device: torch.device) -> _Objects:
    """The bundle's points (the first N of each mesh, N the smallest count) and symmetries on ``device``.

    Rendering uses the bundle's packed mesh set (padded buffers built once, not per call). The bundle's
    ``symmetries`` (one ``(S, 4, 4)`` set or None per mesh), where it has them, are padded with identities.
    """
    meshes = assets.meshes
    n = min(int(m.points.shape[0]) for m in meshes)
    points = torch.stack([m.points[:n].to(torch.float32) for m in meshes]).to(device)
    symmetries = assets.symmetries
    syms = None
    if symmetries is not None and any(s is not None and s.shape[0] > 1 for s in symmetries):
        S = max(1 if s is None else int(s.shape[0]) for s in symmetries)
        syms = torch.eye(4).repeat(len(meshes), S, 1, 1)
        for i, s in enumerate(symmetries):
            if s is not None:
                syms[i, : s.shape[0]] = s.to(torch.float32)
        # Checked here, once: the loss skips this check inside the step (trusted()).
        missing = ~((syms - torch.eye(4)).abs().amax(dim=(-1, -2)) < 1e-4).any(dim=-1)
        if bool(missing.any()):
            names = [meshes[i].name for i in missing.nonzero().flatten().tolist()]
            raise ValueError(f"assets: symmetry sets must contain the identity; these do not: {names}")
        syms = syms.to(device)
    return _Objects(assets.mesh_set, points, syms)


# --------------------------------------------------------------------------------------------------------------
# one step


@dataclass
class _State:
    config: TrainConfig
    ctx: DistContext
    model: DeepIMNet  # unwrapped
    net: torch.nn.Module  # DDP wrapper or the model itself
    optimizer: torch.optim.Optimizer
    assets: object
    objects: _Objects
    generator: torch.Generator
    amp: bool


def _autocast(state: _State):
    if not state.amp:
        return nullcontext()
    return torch.autocast(device_type=state.ctx.device.type, dtype=torch.bfloat16)


def _input_dtype(state: _State) -> torch.dtype | None:
    """The network input's dtype: bfloat16 under autocast (the first convolution would cast it anyway)."""
    return torch.bfloat16 if state.amp else None


def _fused_adam(device: torch.device) -> bool:
    """Adam's fused implementation (on CUDA: a few kernels for all the parameters). Its ``found_inf`` input skips
    the whole update on the device, so with it the step checks its losses without a host read per iteration
    (:func:`_step`)."""
    return device.type == "cuda"


class _ProgressBar:
    """The training bar (rank 0). Without a time budget it counts steps out of ``total_steps``. With one, the run
    ends at the budget long before ``total_steps`` (a cap of a million steps in the presets), so a bar in steps
    would show a remaining time of days: it shows the run's progress instead (:meth:`TrainConfig.progress`, the
    fraction the learning-rate milestones are fractions of) in tenths of a percent, with the step in its
    description and the remaining time estimated from that fraction."""

    def __init__(self, config: TrainConfig, step: int, train_seconds: float, world_size: int):
        self.config = config
        self.desc = f"train x{world_size}"
        if config.time_budget_minutes is None:
            self.bar = tqdm(total=config.total_steps, initial=step, unit="step", dynamic_ncols=True, desc=self.desc)
        else:
            self.bar = tqdm(total=1000, initial=self._permille(step, train_seconds), dynamic_ncols=True,
                            desc=f"{self.desc} step {step}",
                            bar_format="{desc}: {percentage:3.0f}%|{bar}| {elapsed}<{remaining}{postfix}")

    def _permille(self, step: int, train_seconds: float) -> int:
        return min(1000, int(1000 * self.config.progress(step, train_seconds)))

    def advance(self, step: int, train_seconds: float) -> None:
        """After step ``step`` (1-based count of steps done), ``train_seconds`` of training in all."""
        if self.config.time_budget_minutes is None:
            self.bar.update(1)
            return
        self.bar.set_description_str(f"{self.desc} step {step}", refresh=False)
        self.bar.update(self._permille(step, train_seconds) - self.bar.n)

    def set_postfix(self, **kw) -> None:
        self.bar.set_postfix(**kw)

    def close(self) -> None:
        self.bar.close()


@dataclass
class _StepLosses:
    """A step's loss terms, still on the device: :meth:`read` brings them to the host (a wait for the GPU).

    ``values`` is the ``(train_iter, 5 or 8)`` tensor of :func:`_step`: per iteration the total, pose, flow and
    mask terms, with fused Adam its skip flag and non-finite counts of the network's quaternion and
    translation, and last the initial poses' pose loss. On CUDA it is copied, at the end of its step, into
    pinned host memory without a wait, and ``ready`` marks where that copy sits in the stream: reading waits
    for that point only, not for the kernels queued after it (a ``.tolist()`` of the device tensor would wait
    for the next step too, and the GPU would drain again).
    """

    step: int
    values: torch.Tensor
    deferred: bool
    train_iter: int
    ready: torch.cuda.Event | None = None

    @classmethod
    def of(cls, step: int, values: torch.Tensor, deferred: bool, train_iter: int) -> _StepLosses:
        """The step's losses, their copy to the host queued where ``values`` is on CUDA."""
        host, ready = to_host_later(values)
        return cls(step, host, deferred, train_iter, ready)

    def read(self) -> dict[str, float]:
        """The loss terms by name (means over the iterations; ``pose_init``; ``pose_itK`` per iteration), or
        :class:`NonFiniteLossError` for the step's first bad iteration (fused Adam skipped its updates)."""
        if self.ready is not None:
            self.ready.synchronize()  # the host waits for this step's kernels, not for the next step's
        values = self.values.tolist()
        for it, row in enumerate(values if self.deferred else ()):
            if row[4]:
                _raise_nonfinite(self.step, it, row[:4], row[5], row[6])
        sums = {"loss": 0.0, "pose": 0.0, "flow": 0.0, "mask": 0.0, "pose_init": values[0][-1]}
        for it, row in enumerate(values):
            for k, v in zip(("loss", "pose", "flow", "mask"), row[:4], strict=True):
                sums[k] += v / self.train_iter
            sums[f"pose_it{it}"] = row[1]
        return sums


def _zoom_window(mesh_set: MeshSet, T: torch.Tensor, K: torch.Tensor, mesh_ids: torch.Tensor, mask_obs: torch.Tensor,
                 lam: float, image_size: tuple[int, int],
                 crop_size: tuple[int, int]) -> tuple[torch.Tensor, torch.Tensor]:
    """An iteration's zoom window: ``(box (B, 4), K_crop (B, 3, 3))`` around refine()'s own bounds of the rendered
    object (its projected vertices, clipped to the image: no rasterization) and the observed visible mask's, as
    paper eq. 1 takes them in training (``benchmarks/raster_queue.py`` renders the same crops)."""
    h, w = crop_size
    bounds, _ = projected_bounds(mesh_set, T, K, mesh_ids, image_size)
    box = zoom_box(None, T, K, mask_obs=mask_obs, lam=lam, aspect=w / h, rend_bounds=bounds)
    return box, crop_intrinsics(K, box, crop_size)


def _step(state: _State, step: int, timer: _Timer) -> _StepLosses:
    """Synthesise a batch and run ``train_iter`` iterations, each with one update; returns the loss terms,
    still on the device (:class:`_StepLosses`: nothing in the step waits for the GPU on CUDA).

    A non-finite loss or network output is never applied. With fused Adam the iteration's flag goes to the
    optimiser on the device (``found_inf``: the update, moments and step count are left as they were) and
    :meth:`_StepLosses.read` raises :class:`NonFiniteLossError` for the first bad iteration; otherwise each
    iteration reads its flag before its update.
    """
    cfg = state.config
    dev = state.ctx.device
    deferred = state.optimizer.defaults.get("fused") is True
    h, w = cfg.network.input_size
    with timer("synth"):
        batch = synthesize(state.assets, cfg.synth, cfg.batch_size, state.generator, dev)
    image, depth_obs = batch.image, batch.depth
    mask_obs, mask_dilated = batch.mask_visible, batch.mask
    K, T_gt = batch.K.float(), batch.T_gt.float()
    mesh_idx = batch.target.long()
    mesh_ids = mesh_idx[:, None]
    H, W = image.shape[-2:]
    points = state.objects.points[mesh_idx]  # (B, N, 3)
    syms = None if state.objects.symmetries is None else state.objects.symmetries[mesh_idx]
    T = batch.T_init.float()

    pose_init = None
    per_iter, flags = [], []
    for it in range(cfg.train_iter):
        with timer("zoom"), torch.no_grad():
            box, K_crop = _zoom_window(state.objects.mesh_set, T, K, mesh_ids, mask_obs, cfg.zoom_lambda, (H, W),
                                       (h, w))
            crops = {"rgb": image, "mask": mask_obs, "depth": depth_obs}
            if cfg.observed_mask_input == "observed":
                crops["mask_dilated"] = mask_dilated
            if cfg.network.use_depth:  # the network's depth crop as refine() makes it (zoom's "depth" mode);
                crops["depth_input"] = depth_obs  # the flow target's stays nearest-neighbour
            obs = zoom(crops, box, out_size=(h, w), modes={"depth": "nearest"}).crops
        with timer("render"), torch.no_grad():
            rend = render(state.objects.mesh_set, T, K_crop, (h, w), mesh_ids=mesh_ids, near=_NEAR, far=_FAR,
                          outputs=("rgb", "mask", "depth"))
        with timer("zoom"), torch.no_grad():
            # For a symmetric object, the target is the equivalent pose closest to the rendered one (paper 4.5,
            # p* = argmin_Q Theta(p, p_src)), for the flow (the motion the image shows) and the pose loss alike.
            T_tgt = T_gt if syms is None else closest_target(T, T_gt, points, syms)
            if pose_init is None:  # the initial poses' loss, to the same target (point_matching_loss's own pick)
                pose_init = state.ctx.all_reduce_mean(point_matching_loss(T, T_tgt, points).reshape(1))
            flow_tgt, flow_valid = flow_target(rend.depth, K_crop, T, T_tgt, depth_obs_crop=obs["depth"])
            mask_tgt = (obs["mask"] > 0.5).float()
            mask_in = rend.mask if cfg.observed_mask_input == "rendered" else obs["mask_dilated"]
            parts = [obs["rgb"], rend.rgb, mask_in, rend.mask]
            if cfg.network.use_depth:
                parts += depth_parts(rend.depth, obs["depth_input"], T)
            x = state.model.make_input(parts, dtype=_input_dtype(state))

        with timer("forward"):
            with _autocast(state):
                out = state.net(x, aux=cfg.network.aux_heads, centered=True)
            quat, trans = out["quat"].float(), out["trans"].float()
            # A non-finite or zero output: keep delta_to_pose away from it (its value checks are off in the
            # step) and report it below, with the loss, in one host sync.
            quat_ok, trans_ok, sane = sanitize_delta(quat, trans)
            out_ok = sane.all()
            T_pred = delta_to_pose(T, quat_ok, trans_ok, mode=cfg.delta_mode)
            aux = {}
            if cfg.network.aux_heads:
                aux = dict(flow_pred=out["flow"].float(), flow_tgt=flow_tgt, flow_valid=flow_valid,
                           mask_logits=out["mask_logits"].float(), mask_tgt=mask_tgt)
            losses = deepim_loss(T_pred, T_tgt, points, config=cfg.loss, **aux)
            values = torch.stack([losses["total"], losses["pose"], losses["flow"], losses["mask"]]).detach()
            ok = torch.isfinite(values).all() & out_ok
            if deferred:  # no host read: the optimiser skips the update where any rank's flag is set
                bad = state.ctx.any_on_device(~ok)
                state.optimizer.found_inf = bad
                flags.append(torch.stack([bad, (~torch.isfinite(quat)).sum().float(),
                                          (~torch.isfinite(trans)).sum().float()]))
            elif state.ctx.any(not bool(ok)):  # the iteration's one host read
                _raise_nonfinite(step, it, values.tolist(), float((~torch.isfinite(quat)).sum()),
                                 float((~torch.isfinite(trans)).sum()))

        with timer("backward"):
            state.optimizer.zero_grad(set_to_none=True)
            losses["total"].backward()
            if cfg.grad_clip is not None:
                torch.nn.utils.clip_grad_norm_(state.model.parameters(), cfg.grad_clip)
        with timer("optim"):
            state.optimizer.step()

        per_iter.append(state.ctx.all_reduce_mean(values))
        T = _next_pose(T, T_pred.detach())
    rows = torch.stack(per_iter)  # (train_iter, 4)
    if deferred:
        rows = torch.cat([rows, torch.stack(flags)], 1)  # + (bad, quat and trans non-finite counts)
    # + the initial poses' loss in every row
    values = torch.cat([rows, pose_init.reshape(1, 1).to(rows.dtype).expand(len(rows), 1)], 1)
    return _StepLosses.of(step, values, deferred, cfg.train_iter)


def _raise_nonfinite(step: int, it: int, values: list[float], quat_nonfinite: float, trans_nonfinite: float):
    detail = dict(zip(("loss", "pose", "flow", "mask"), values, strict=True))
    detail["quat_nonfinite"], detail["trans_nonfinite"] = quat_nonfinite, trans_nonfinite
    raise NonFiniteLossError(step, it, detail)


def _next_pose(T: torch.Tensor, T_pred: torch.Tensor) -> torch.Tensor:
    """The predicted poses, except where one is not finite or not in front of the camera (keep ``T``)."""
    ok = torch.isfinite(T_pred).flatten(1).all(dim=1) & (T_pred[:, 2, 3] > _MIN_Z) & (T_pred[:, 2, 3] < _FAR / 2)
    return torch.where(ok[:, None, None], T_pred, T)


# --------------------------------------------------------------------------------------------------------------
# checkpoints


def _atomic_torch_save(obj, path: Path) -> None:
    atomic_write(path, lambda tmp: torch.save(obj, tmp))


def _rng_state(state: _State) -> dict:
    dev = state.ctx.device
    return {
        "synth": state.generator.get_state(),
        "torch": torch.get_rng_state(),
        "cuda": torch.cuda.get_rng_state(dev) if dev.type == "cuda" else None,
    }


def _set_rng_state(state: _State, rng: dict) -> None:
    state.generator.set_state(rng["synth"])
    torch.set_rng_state(rng["torch"])
    if rng.get("cuda") is not None and state.ctx.device.type == "cuda":
        torch.cuda.set_rng_state(rng["cuda"], state.ctx.device)


def _init_from_weights(model: DeepIMNet, config: TrainConfig) -> None:
    """Load ``config.init_weights`` into a new run's network (fine-tuning); aux heads the file lacks stay.

    Where the file is a run's portable snapshot (``snapshot.safetensors`` with ``snapshot_aux.safetensors``
    beside it), the auxiliary heads come from the snapshot too, so a fine-tune continues them instead of
    starting them afresh (whose first flow and mask gradients would reach the trained encoder)."""
    path = Path(config.init_weights)
    if not path.is_file():
        raise FileNotFoundError(f"init_weights: no weights file at {path}")
    have, want = weights_config(path), config.network
    differ = [f.name for f in dataclasses.fields(want)
              if f.name != "aux_heads" and getattr(have, f.name) != getattr(want, f.name)]
    if differ:
        shown = ", ".join(f"{k}: file {getattr(have, k)!r}, config {getattr(want, k)!r}" for k in differ)
        raise ValueError(f"init_weights: the network in {path} differs from config.network ({shown}); train with "
                         f"the config it came with (e.g. --config {path.with_suffix('.json')} or its .train.json)"
                         " or override those network fields")
    aux_path = path.parent / SNAPSHOT_AUX_NAME
    if not (path.name == SNAPSHOT_NAME and aux_path.is_file() and want.aux_heads):
        state = load_model(path).state_dict()
    else:
        own = model.state_dict()
        try:  # load_snapshot also checks that the two files are of one step
            state = load_snapshot(path.parent)["model"]  # the same main weights, and the aux heads
        except ValueError as e:
            raise ValueError(f"init_weights: {e}") from None
        wrong = sorted(k for k in {k for k in (*state, *own) if k.startswith("aux.")}
                       if k not in own or k not in state or own[k].shape != state[k].shape)
        if wrong:
            raise ValueError(f"init_weights: the auxiliary heads in {aux_path} do not fit config.network "
                             f"(e.g. {wrong[:3]}); remove that file to start them afresh")
    missing, unexpected = model.load_state_dict(state, strict=False)
    stray = [k for k in missing if not k.startswith("aux.")] + list(unexpected)
    if stray:  # equal configs give equal tensors: this would be a bug, never a user error
        raise RuntimeError(f"init_weights: {path} does not match the network's tensors: {stray[:5]}")


def _no_interval() -> dict:
    """A log interval with no step in it yet (what a checkpoint of an older format reads as)."""
    return {"sums": {}, "steps": 0, "seconds": 0.0}


def _save_checkpoint(state: _State, step: int, elapsed: float, path: Path, restart_step: int | None,
                     interval: dict) -> None:
    """Gather every rank's RNG state; rank 0 writes the checkpoint atomically.

    ``restart_step``: the step of the warm restart this run continues (its learning rate is re-warmed from
    there), or None. ``interval``: the log interval in progress (``{"sums", "steps", "seconds"}``: the loss
    terms summed over its steps so far, their count, its wall-clock seconds), so that a resumed run logs the
    row that closes it over all its steps."""
    rngs = state.ctx.gather_objects({k: (v.cpu() if v is not None else None) for k, v in _rng_state(state).items()})
    if state.ctx.is_main:
        _atomic_torch_save(
            {
                "format": _CKPT_FORMAT,
                "version": _CKPT_VERSION,
                "step": step,
                "config": state.config.to_dict(),
                "model": state.model.state_dict(),
                "optimizer": state.optimizer.state_dict(),
                "rng": rngs,
                "world_size": state.ctx.world_size,
                "train_seconds": elapsed,
                "restart_step": restart_step,
                "interval": interval,
            },
            path,
        )
        _write_snapshot(state.model, state.config, step, elapsed, path.parent)
        _write_curves(path.parent)
    state.ctx.barrier()


def _write_curves(out_dir: Path) -> None:
    """Redraw ``curves.png`` from the log; a picture that cannot be drawn never stops the run."""
    if not (out_dir / LOG_NAME).is_file():
        return
    try:
        plot_curves(out_dir / LOG_NAME, out_dir / CURVES_NAME)
    except ValueError:  # no rows yet (a checkpoint before the first log interval)
        pass
    except Exception as e:
        warnings.warn(f"curves: could not draw {out_dir / CURVES_NAME}: {type(e).__name__}: {e}", stacklevel=2)


def load_checkpoint(path: str | os.PathLike, map_location: str | torch.device = "cpu") -> dict:
    """Read a training checkpoint written by :func:`train` (no arbitrary pickle: ``weights_only=True``).

    Returns:
        A dict with ``step``, ``config`` (a :class:`TrainConfig`), ``model`` and ``optimizer`` state dicts,
        ``rng`` (one entry per rank), ``world_size``, ``train_seconds``, ``restart_step`` (the step of the warm
        restart whose re-warmed learning rate the run continues, or None) and ``interval`` (the log interval in
        progress: ``sums`` of the loss terms over its ``steps``, and its ``seconds``). Checkpoints written before
        the last two were recorded read as None and an empty interval.

    Raises:
        FileNotFoundError: no file at ``path``. ValueError: not a deepim-warp training checkpoint.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"path: no checkpoint at {path}")
    try:
        ckpt = torch.load(path, map_location=map_location, weights_only=True)
    except Exception as e:  # torch raises many types for a foreign or truncated file
        raise ValueError(f"path: {path} is not a readable torch checkpoint ({type(e).__name__}: {e})") from None
    if not isinstance(ckpt, dict) or ckpt.get("format") != _CKPT_FORMAT:
        raise ValueError(f"path: {path} is not a deepim-warp training checkpoint (format {_CKPT_FORMAT!r})")
    ckpt = dict(ckpt)
    ckpt["config"] = config_from_dict(TrainConfig, ckpt["config"])
    ckpt.setdefault("restart_step", None)
    ckpt.setdefault("interval", _no_interval())
    return ckpt


def _pose_network(model: DeepIMNet, config: TrainConfig) -> DeepIMNet:
    """A copy of the trained network as refine() loads it: auxiliary heads dropped, and the pose update
    (``delta_mode``) and zoom (``zoom_lambda``) it was trained with, which refine() must use with it."""
    net = DeepIMNet(dataclasses.replace(model.config, aux_heads=False))
    state = {k: v for k, v in model.state_dict().items() if not k.startswith("aux.")}
    net.load_state_dict(state, strict=True)
    net.delta_mode, net.zoom_lambda = config.delta_mode, config.zoom_lambda
    return net


def _file_sha256(path: Path) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def _write_snapshot(model: DeepIMNet, config: TrainConfig, step: int, train_seconds: float, out_dir: Path) -> None:
    """The portable snapshot: all weights in bfloat16 in two files of about 12 and 6 MiB (h100_20min), small
    enough to travel where the full checkpoint (weights, Adam moments: ~115 MB) cannot.

    The pose network (a weights file, as :func:`export_weights` writes it) goes first, then the aux file, whose
    metadata holds the step and the main file's SHA-256: a run killed between the two writes leaves a main file
    that the aux file does not describe, which :func:`load_snapshot` refuses instead of labelling the newer
    weights with the older step."""
    main_path = save_model(_pose_network(model, config), out_dir / SNAPSHOT_NAME, dtype=torch.bfloat16,
                           train_iter=config.train_iter)
    aux = {k: v.detach().to("cpu", torch.bfloat16).contiguous()
           for k, v in model.state_dict().items() if k.startswith("aux.")}
    meta = {"format": _SNAPSHOT_FORMAT, "step": str(step), "train_seconds": repr(float(train_seconds)),
            "config": json.dumps(config.to_dict(), sort_keys=True), "main_sha256": _file_sha256(main_path)}
    atomic_write(out_dir / SNAPSHOT_AUX_NAME, lambda tmp: save_file(aux, str(tmp), metadata=meta))


def load_snapshot(out_dir: str | os.PathLike) -> dict:
    """Read the portable snapshot of a run folder (both files).

    Returns:
        ``{"step": int, "train_seconds": float, "config": TrainConfig, "model": state dict (float32, aux
        heads included)}``.

    Raises:
        FileNotFoundError: a snapshot file is missing.
        ValueError: not a deepim-warp snapshot, or its two files are not of the same step (a run stopped between
            their writes). Snapshots written before the aux file recorded the main file's digest are not
            checked.
    """
    out_dir = Path(out_dir)
    main_path, aux_path = out_dir / SNAPSHOT_NAME, out_dir / SNAPSHOT_AUX_NAME
    for p in (main_path, aux_path):
        if not p.is_file():
            raise FileNotFoundError(f"out_dir: no snapshot file {p}")
    with safe_open(str(aux_path), framework="pt") as f:
        meta = f.metadata() or {}
    if meta.get("format") != _SNAPSHOT_FORMAT:
        raise ValueError(f"out_dir: {aux_path} is not a deepim-warp training snapshot")
    step = int(meta["step"])
    if "main_sha256" in meta and _file_sha256(main_path) != meta["main_sha256"]:
        # The main file is written first: one the aux file does not describe is of a later step.
        later = "of a later step"
        with suppress(FileNotFoundError, ValueError):  # the checkpoint is written just before the snapshot
            later = f"of step {load_checkpoint(out_dir / CHECKPOINT_NAME)['step']}, that of {CHECKPOINT_NAME}"
        raise ValueError(
            f"out_dir: the snapshot in {out_dir} is not one unit: {aux_path.name} records step {step}, but "
            f"{main_path.name} holds other weights (most likely {later}: the run was stopped between the two "
            f"writes); resume from {CHECKPOINT_NAME} where there is one, or restore both snapshot files of one "
            f"step (e.g. copied together from the run's machine), or remove both to start the run afresh"
        )
    state = {k: v.float() for k, v in load_model(main_path).state_dict().items()}
    state.update({k: v.float() for k, v in load_file(str(aux_path)).items()})
    config = config_from_dict(TrainConfig, json.loads(meta["config"]))
    return {"step": step, "train_seconds": float(meta.get("train_seconds", 0.0)), "config": config,
            "model": state}


def saved_config(out_dir: str | os.PathLike) -> TrainConfig | None:
    """The config of the run in ``out_dir``: its checkpoint's, else its snapshot's, else None."""
    out_dir = Path(out_dir)
    if (out_dir / CHECKPOINT_NAME).is_file():
        return load_checkpoint(out_dir / CHECKPOINT_NAME)["config"]
    if (out_dir / SNAPSHOT_AUX_NAME).is_file() and (out_dir / SNAPSHOT_NAME).is_file():
        return load_snapshot(out_dir)["config"]
    return None


def export_weights(model: DeepIMNet, config: TrainConfig, path: str | os.PathLike) -> Path:
    """Export a trained network for refine(): auxiliary heads dropped, dtype chosen by the size budget.

    With ``config.export_dtype == "auto"`` the weights are stored in float32 if that fits
    ``config.max_export_mb``, else in bfloat16 (:func:`deepim_warp.network.save_model` converts back to a
    float32 model on load).

    Raises:
        ValueError: the written file exceeds ``config.max_export_mb`` (the message gives both sizes).
    """
    export = _pose_network(model, config)
    n = count_parameters(export)
    budget = config.max_export_mb * 1e6
    if config.export_dtype == "float32":
        dtype = torch.float32
    elif config.export_dtype == "bfloat16":
        dtype = torch.bfloat16
    else:
        dtype = torch.float32 if 4 * n + 65536 <= budget else torch.bfloat16
    path = save_model(export, path, dtype=dtype, train_iter=config.train_iter)
    size = path.stat().st_size
    if size > budget:
        raise ValueError(
            f"max_export_mb: the exported weights {path} are {size / 1e6:.1f} MB ({n:,} parameters in "
            f"{str(dtype).removeprefix('torch.')}), over the budget of {config.max_export_mb:g} MB; choose a "
            "smaller network (width_mult, reduce_channels) or raise max_export_mb"
        )
    return path


# --------------------------------------------------------------------------------------------------------------
# the CSV log


def _loss_columns(cfg: TrainConfig) -> list[str]:
    """The loss terms a step reports (:meth:`_StepLosses.read`) and a log row averages."""
    return ["loss", "pose", "flow", "mask", "pose_init"] + [f"pose_it{i}" for i in range(cfg.train_iter)]


def _log_columns(cfg: TrainConfig) -> list[str]:
    return (
        ["step", "lr"] + _loss_columns(cfg)
        + ["samples_per_s", "sample_iters_per_s", "step_ms", "profiled_step_ms"]
        + [f"share_{p}" for p in PHASES]
        + ["train_seconds"]
    )


def _prepare_log(path: Path, columns: list[str], keep_until: int) -> None:
    """Start the CSV, or on resume keep only the rows up to the checkpoint's step (rewritten atomically).

    Where the columns changed (a resume with another ``train_iter`` has other ``pose_itK`` columns), the earlier
    rows are kept under the new header: a new column's cells stay empty, a dropped column's values go, and a
    warning says which."""
    rows = []
    if path.is_file() and keep_until > 0:
        with open(path, newline="") as f:
            reader = csv.DictReader(f)
            old = list(reader.fieldnames or [])
            rows = [{k: r.get(k) or "" for k in columns} for r in reader if int(r["step"]) <= keep_until]
        added = [c for c in columns if c not in old]
        dropped = [c for c in old if c not in columns]
        if rows and (added or dropped):
            warnings.warn(f"log: {path}'s columns change (added {added}, dropped {dropped}); its {len(rows)} earlier "
                          "rows are kept under the new header, empty in the added columns", stacklevel=4)

    def write(tmp: Path) -> None:
        with open(tmp, "w", newline="") as f:
            writer = csv.DictWriter(f, fieldnames=columns)
            writer.writeheader()
            writer.writerows(rows)

    atomic_write(path, write)


def _append_log(path: Path, columns: list[str], row: dict) -> None:
    with open(path, "a", newline="") as f:
        csv.DictWriter(f, fieldnames=columns).writerow({k: row.get(k, "") for k in columns})


# --------------------------------------------------------------------------------------------------------------
# the run


class _StopSignal:
    """SIGTERM / SIGINT set a flag checked after each step (installed only in the main thread)."""

    def __init__(self):
        self.fired = False
        self._old: dict = {}

    def __enter__(self):
        if threading.current_thread() is threading.main_thread():
            for sig in (signal.SIGTERM, signal.SIGINT):
                self._old[sig] = signal.signal(sig, self._handle)
        return self

    def _handle(self, signum, frame):
        if self.fired:  # a second signal: give up at once
            raise KeyboardInterrupt
        self.fired = True

    def __exit__(self, *exc):
        for sig, old in self._old.items():
            signal.signal(sig, old)
        return False


def _resolve_amp(cfg: TrainConfig, device: torch.device) -> bool:
    return cfg.amp == "bf16" or (cfg.amp == "auto" and device.type == "cuda")


def _rank_seed(seed: int, rank: int) -> int:
    return seed * 100_003 + rank + 1


def train(
    config: TrainConfig,
    *,
    device: str | torch.device = "auto",
    resume: bool = False,
    max_minutes: float | None = None,
    max_steps: int | None = None,
    assets_path: str | os.PathLike | None = None,
    progress: bool = True,
    export: bool = True,
    export_path: str | os.PathLike | None = None,
    on_step: typing.Callable[[], None] | None = None,
) -> TrainResult:
    """Train a DeepIM network with on-the-fly synthetic scenes (see the module docstring).

    Under ``torchrun`` every process calls this; they form one DDP job (gloo on CPU, NCCL on CUDA), each
    synthesising its own scenes from ``seed`` and its rank; only rank 0 logs and writes.

    Args:
        config: the run (see :class:`~deepim_warp.training.config.TrainConfig`); its ``out_dir`` receives
            ``config.json``, ``log.csv``, ``checkpoint.pt`` and, at the end, ``model.safetensors``.
        device: ``"auto"`` (CUDA when present), ``"cpu"``, ``"cuda"``; under torchrun each process takes
            ``cuda:LOCAL_RANK``.
        resume: continue the run in ``out_dir``: exactly from ``checkpoint.pt`` when it is there; else, as a
            warm restart, from the portable snapshot (``snapshot.safetensors`` + ``snapshot_aux.safetensors``:
            the weights in bfloat16, no optimizer state) when that is there; else start the run, so the same
            command can be repeated chunk after chunk. Without it, an existing run is an error.
        max_minutes: wall-clock budget of this call; the run checkpoints and returns before it would be
            exceeded (``stop_reason="max_minutes"``).
        max_steps: stop (with a checkpoint) once the run reaches this step, before ``total_steps``.
        assets_path: the asset bundle to train on (``deepim-warp assets pack``); None: the bundled default.
        progress: show a tqdm progress bar (rank 0).
        export: export the weights (:func:`export_weights`) when the run finishes; False: no export, whatever
            ``export_path`` says.
        export_path: where to export them (with ``export=True``); None: ``out_dir/model.safetensors``.
        on_step: called after every step (e.g. a ``torch.profiler.profile``'s ``step``; the loop names its
            phases with ``record_function("phase:NAME")``).

    Returns:
        A :class:`TrainResult`.

    Raises:
        NonFiniteLossError: a loss or network output was not finite (nothing was written for that step).
        FileExistsError: ``out_dir`` holds a checkpoint or a snapshot and ``resume`` is False.
        MissingObjectsError: the bundle has no objects in ``config.synth.split`` or lacks one of its target
            names (:func:`~deepim_warp.training.synth.check_objects`), found before anything is written.
        ValueError: a bad argument (named), or a checkpoint whose network differs from ``config.network``.
    """
    if not isinstance(config, TrainConfig):
        raise TypeError(f"config: expected a TrainConfig, got {type(config).__name__}")
    if max_minutes is not None and not (isinstance(max_minutes, (int, float)) and max_minutes > 0):
        raise ValueError(f"max_minutes: expected None or a number > 0, got {max_minutes!r}")
    if max_steps is not None:
        max_steps = check_int(max_steps, "max_steps")
    t_start = time.perf_counter()
    out_dir = Path(config.out_dir)
    ckpt_path = out_dir / CHECKPOINT_NAME
    ctx = init_distributed(device)
    # Fixed input shapes: let cuDNN pick the fastest convolution algorithms, for this call only.
    cudnn_benchmark = torch.backends.cudnn.benchmark
    torch.backends.cudnn.benchmark = ctx.device.type == "cuda"
    try:
        export_to = None
        if export:  # export_path only says where: export=False never exports
            export_to = Path(export_path) if export_path is not None else out_dir / MODEL_NAME
        return _run(config, ctx, resume, max_minutes, max_steps, assets_path, progress, export_to, t_start,
                    out_dir, ckpt_path, on_step)
    finally:
        torch.backends.cudnn.benchmark = cudnn_benchmark
        shutdown_distributed(ctx)


def _run(config, ctx, resume, max_minutes, max_steps, assets_path, progress, export_to, t_start, out_dir, ckpt_path,
         on_step):
    dev = ctx.device
    ckpt, snap = None, None
    has_snapshot = (out_dir / SNAPSHOT_NAME).is_file() and (out_dir / SNAPSHOT_AUX_NAME).is_file()
    if (ckpt_path.is_file() or has_snapshot) and not resume:
        raise FileExistsError(
            f"resume: {out_dir} holds a run ({CHECKPOINT_NAME} or {SNAPSHOT_NAME}); pass resume=True (--resume) "
            "to continue it, or choose another out_dir"
        )
    if resume and ckpt_path.is_file():
        ckpt = load_checkpoint(ckpt_path, map_location="cpu")
        saved = ckpt["config"]
    elif resume and has_snapshot:
        snap = load_snapshot(out_dir)
        saved = snap["config"]
    if ckpt is not None or snap is not None:
        if saved.network != config.network:
            raise ValueError(
                f"config.network: the run in {out_dir} was trained with {saved.network}, not {config.network}"
            )
        if saved != config and ctx.is_main:
            old, new = saved.to_dict(), config.to_dict()
            changed = sorted(k for k in new if old.get(k) != new[k])
            warnings.warn(f"config: resuming {out_dir} with changed fields {changed}; the new values apply",
                          stacklevel=3)

    torch.manual_seed(config.seed)  # the same initial weights on every rank (DDP also broadcasts them)
    model = DeepIMNet(config.network).to(dev)
    if config.channels_last:
        model = model.to(memory_format=torch.channels_last)
    model.conv1_space_to_depth = config.conv1_space_to_depth
    model.train()
    optimizer = torch.optim.Adam(model.parameters(), lr=config.lr, fused=_fused_adam(dev))
    net: torch.nn.Module = model
    if ctx.distributed:
        net = DistributedDataParallel(model, device_ids=[dev.index] if dev.type == "cuda" else None,
                                      gradient_as_bucket_view=True)

    assets = load_assets(assets_path, dev)
    check_objects(assets, config.synth)  # a bundle without the objects to draw fails here, before out_dir is written
    objects = _objects(assets, dev)
    generator = torch.Generator().manual_seed(_rank_seed(config.seed, ctx.rank))
    torch.manual_seed(_rank_seed(config.seed, ctx.rank))
    state = _State(config, ctx, model, net, optimizer, assets, objects, generator, _resolve_amp(config, dev))

    start_step, train_seconds, restart_step = 0, 0.0, None
    resumed_interval = _no_interval()
    if ckpt is not None:
        model.load_state_dict(ckpt["model"])
        optimizer.load_state_dict(ckpt["optimizer"])
        start_step, train_seconds = int(ckpt["step"]), float(ckpt["train_seconds"])
        # A run that continues a warm restart keeps re-warming its learning rate from that restart's step.
        restart_step = None if ckpt["restart_step"] is None else int(ckpt["restart_step"])
        resumed_interval = ckpt["interval"]
        rngs = ckpt["rng"]
        if ctx.rank < len(rngs):
            _set_rng_state(state, rngs[ctx.rank])
        else:  # more ranks than when saved: a fresh stream for the new ones
            warnings.warn(f"rng: checkpoint has {len(rngs)} ranks' states, rank {ctx.rank} starts fresh",
                          stacklevel=3)
        del ckpt
    elif snap is not None:
        # A warm restart (no checkpoint here, e.g. a fresh machine): the weights continue (rounded to
        # bfloat16), Adam's moments start again, each rank's scenes are drawn from a stream of the step.
        model.load_state_dict(snap["model"], strict=True)
        start_step = restart_step = snap["step"]
        train_seconds = snap["train_seconds"]
        generator.manual_seed(_rank_seed(config.seed, ctx.rank) + 7919 * start_step)
        torch.manual_seed(_rank_seed(config.seed, ctx.rank) + 7919 * start_step)
        if ctx.is_main:
            warnings.warn(f"resume: no {CHECKPOINT_NAME} in {out_dir}; warm restart from the snapshot of step "
                          f"{start_step} (bfloat16 weights, fresh optimizer state, learning rate re-warmed over "
                          f"{max(config.warmup_steps, 1)} steps): not bit-identical to an uninterrupted run",
                          stacklevel=3)
        del snap

    elif config.init_weights is not None:
        _init_from_weights(model, config)

    columns = _log_columns(config)
    log_path = out_dir / LOG_NAME
    if ctx.is_main:
        out_dir.mkdir(parents=True, exist_ok=True)
        config.to_json(out_dir / "config.json")
        _prepare_log(log_path, columns, start_step)
    ctx.barrier()

    done = lambda: config.progress(step, train_seconds) >= 1.0
    step = start_step
    result = TrainResult(step=start_step, finished=done(), stop_reason=None, model=model)
    bar = _ProgressBar(config, start_step, train_seconds, ctx.world_size) if progress and ctx.is_main else None
    # The log interval in progress: the loss terms summed over its steps, as a checkpoint left them (a stop in
    # the middle of an interval), so that its row averages all its steps as an uninterrupted run's does.
    interval: dict[str, float] = {}
    steps_in_interval = 0
    if resumed_interval["steps"] > 0:
        if set(resumed_interval["sums"]) == set(_loss_columns(config)):
            interval = {k: float(v) for k, v in resumed_interval["sums"].items()}
            steps_in_interval = int(resumed_interval["steps"])
        elif ctx.is_main:  # train_iter changed: the saved sums have other pose_itK terms
            warnings.warn(f"log: the {resumed_interval['steps']} steps of the log interval before step {start_step} "
                          "reported other loss terms (train_iter changed); the next row averages the resumed "
                          "steps only", stacklevel=3)
    timer = _Timer(dev)
    t_interval = time.perf_counter() - (float(resumed_interval["seconds"]) if steps_in_interval else 0.0)
    step_times: list[float] = []
    pending: list[_StepLosses] = []  # launched steps whose losses the host has not read yet (at most one)
    # Each step's time and stop requests, agreed over the ranks (max) and read one step late under DDP
    # (:meth:`DistContext.max_later`); a single process reads its own at once.
    agreeing: list[Reduced] = []
    in_flight = 1 if ctx.distributed else 0

    def read_pending() -> None:
        """Read the launched steps' losses into the interval's sums (the host waits for those steps)."""
        while pending:
            for k, v in pending.pop(0).read().items():
                interval[k] = interval.get(k, 0.0) + v

    def save_checkpoint() -> None:
        """Checkpoint the run at ``step`` (every pending step read), with the log interval in progress."""
        progress_so_far = {"sums": dict(interval), "steps": steps_in_interval,
                           "seconds": time.perf_counter() - t_interval}
        _save_checkpoint(state, step, train_seconds, ckpt_path, restart_step=restart_step, interval=progress_so_far)
        result.checkpoint_path = ckpt_path if ctx.is_main else None

    def settle(keep: int) -> str | None:
        """Read the agreed step figures but the last ``keep``: the steps' time into ``train_seconds`` and a stop
        any rank asked for (the reason; ``None`` to go on)."""
        nonlocal train_seconds
        reason = None
        while len(agreeing) > keep:
            dt, signalled, over = agreeing.pop(0).read()
            train_seconds += dt  # every rank counts the same time, so all stop at the same step
            if reason is None and signalled:
                reason = "signal"
            elif reason is None and over:
                reason = "max_minutes"
        return reason

    try:
        with _StopSignal() as stop:
            while not done():
                if max_steps is not None and step >= max_steps:
                    result.stop_reason = "max_steps"
                    break
                t_step = time.perf_counter()
                lr = config.lr_at(step, train_seconds)
                if restart_step is not None and step - restart_step < config.warmup_steps:
                    lr *= (step - restart_step + 1) / config.warmup_steps
                for group in optimizer.param_groups:
                    group["lr"] = lr
                # The step that closes a log interval is profiled (synchronised phase timings); the others
                # run unsynchronised, so samples/s is measured on the real, overlapped pipeline.
                timer.active = (step + 1) % config.log_interval == 0
                timer.steps += int(timer.active)
                with trusted():  # the step checks its own outputs; no value checks that sync per call
                    losses = _step(state, step + 1, timer)
                read_pending()  # the step before: the GPU has this step queued meanwhile
                pending.append(losses)
                step += 1
                steps_in_interval += 1
                if on_step is not None:
                    on_step()
                dt = time.perf_counter() - t_step
                step_times.append(dt)
                over = False
                if max_minutes is not None:
                    # One more step (two where the ranks agree a step late) and the checkpoint, with slack;
                    # the median ignores the first steps' kernel compilation.
                    recent = sorted(step_times[-20:])
                    need = (3.0 + in_flight) * recent[len(recent) // 2] + 15.0
                    over = time.perf_counter() - t_start + need > 60.0 * max_minutes
                agreeing.append(ctx.max_later([dt, stop.fired, over]))
                reason = settle(keep=in_flight)

                if step % config.log_interval == 0 or done():
                    read_pending()
                    wall = time.perf_counter() - t_interval
                    scenes = steps_in_interval * config.batch_size * ctx.world_size
                    row = {"step": step, "lr": lr}
                    row.update({k: v / steps_in_interval for k, v in interval.items()})
                    total_phase = sum(timer.seconds.values())
                    profiled = timer.steps > 0 and total_phase > 0  # the run may end between profiled steps
                    row.update({
                        "samples_per_s": scenes / wall,
                        "sample_iters_per_s": scenes * config.train_iter / wall,
                        "step_ms": 1000.0 * wall / steps_in_interval,
                        "profiled_step_ms": 1000.0 * total_phase / timer.steps if profiled else None,
                        **{f"share_{p}": timer.seconds[p] / total_phase if profiled else None for p in PHASES},
                        "train_seconds": train_seconds,
                    })
                    if ctx.is_main:
                        _append_log(log_path, columns, row)
                        result.rows.append(row)
                        pose = f"{row['pose_init']:.4f} -> {row[f'pose_it{config.train_iter - 1}']:.4f}"
                        if bar is not None:
                            bar.set_postfix(loss=f"{row['loss']:.4f}", pose=pose,
                                            samples_s=f"{row['samples_per_s']:.0f}",
                                            render=f"{row['share_render'] or 0:.0%}")
                        else:  # no bar (a log file, a remote command): one line per log row
                            done_frac = config.progress(step, train_seconds)
                            budget = ("" if config.time_budget_minutes is None else
                                      f" of {config.time_budget_minutes:g} ({done_frac:.0%})")
                            shares = " ".join(f"{p} {row[f'share_{p}']:.0%}" for p in PHASES
                                              if row[f"share_{p}"] is not None)
                            print(f"step {step}/{config.total_steps} loss {row['loss']:.4f} pose {pose} "
                                  f"flow {row['flow']:.3f} mask {row['mask']:.3f} lr {lr:.2g} | "
                                  f"{row['samples_per_s']:.0f} samples/s, {row['sample_iters_per_s']:.0f} "
                                  f"sample-iters/s | {shares} | {train_seconds / 60:.1f} min{budget}", flush=True)
                    interval.clear()
                    timer = _Timer(dev)
                    steps_in_interval = 0
                    t_interval = time.perf_counter()
                if bar is not None:
                    bar.advance(step, train_seconds)

                if step % config.checkpoint_interval == 0:
                    read_pending()  # a checkpoint follows only steps whose losses and time were read
                    reason = settle(keep=0) or reason
                    if not done():
                        save_checkpoint()
                if reason is not None:
                    result.stop_reason = reason
                    break
        read_pending()  # the last step's (the end of the run, or a stop)
        settle(keep=0)  # its time; a stop asked for meanwhile changes nothing now
    finally:
        if bar is not None:
            bar.close()
        for agreed in agreeing:  # an error left an agreement in flight (on every rank: errors are agreed on)
            with suppress(RuntimeError):  # a collective must finish before its group goes; a failure of its
                agreed.read()  # own is not the error to report

    result.step = step
    result.finished = done()
    if step > start_step or not ckpt_path.is_file():
        save_checkpoint()  # with the snapshot
    if result.finished and export_to is not None and ctx.is_main:
        result.export_path = export_weights(model, config, export_to)
    ctx.barrier()
    if ctx.is_main:
        where = f"finished; weights: {result.export_path}" if result.finished else f"stopped ({result.stop_reason})"
        print(f"step {step}/{config.total_steps} {where}; checkpoint: {ckpt_path}", flush=True)
    return result
