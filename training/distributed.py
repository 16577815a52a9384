"""torch.distributed for the training loop: one process per GPU under ``torchrun``, or a single process.

``torchrun --nproc_per_node=N`` sets ``RANK``, ``LOCAL_RANK``, ``WORLD_SIZE``, ``MASTER_ADDR`` and
``MASTER_PORT``; :func:`init_distributed` reads them, picks the backend (NCCL on CUDA, gloo on CPU) and
binds each process to ``cuda:LOCAL_RANK``. Without those variables it returns a single-process context and
no process group is created, so ``deepim-warp train`` and ``torchrun ... -m deepim_warp.cli train`` run the
same code.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from dataclasses import dataclass, field

import torch
import torch.distributed as dist

from deepim_warp.transfer import to_device, to_host_later

__all__ = ["DistContext", "Reduced", "init_distributed", "shutdown_distributed"]


class Reduced:
    """Host values reduced over the ranks by :meth:`DistContext.max_later`, read with :meth:`read`.

    The all-reduce is queued when this is made; :meth:`read` waits for it to finish and nothing more (on CUDA
    it sits in the stream behind the work queued before it, not behind what was queued after).
    """

    def __init__(self, values: torch.Tensor, work=None, ready: torch.cuda.Event | None = None):
        self._values, self._work, self._ready = values, work, ready

    def read(self) -> list[float]:
        """The reduced values (the host waits for the all-reduce)."""
        if self._work is not None:
            self._work.wait()
        if self._ready is not None:
            self._ready.synchronize()
        return self._values.tolist()


@dataclass(frozen=True)
class DistContext:
    """Where this process sits in the job.

    Attributes:
        rank: global rank, 0 .. world_size - 1.
        local_rank: rank on this host (the GPU index under torchrun).
        world_size: number of processes.
        device: the device this process trains on.
        initialized: True when a process group was created here (and must be destroyed).
    """

    rank: int = 0
    local_rank: int = 0
    world_size: int = 1
    device: torch.device = field(default_factory=lambda: torch.device("cpu"))
    initialized: bool = False

    @property
    def is_main(self) -> bool:
        """Rank 0: the only process that logs, prints and writes files."""
        return self.rank == 0

    @property
    def distributed(self) -> bool:
        """More than one process takes part."""
        return self.world_size > 1

    def all_reduce_mean(self, values: torch.Tensor) -> torch.Tensor:
        """The mean of ``values`` over all ranks (the tensor itself when single-process)."""
        if not self.distributed:
            return values
        out = values.detach().clone().to(self.device)
        dist.all_reduce(out, op=dist.ReduceOp.SUM)
        return out / self.world_size

    def any(self, flag: bool) -> bool:
        """True on every rank if ``flag`` is True on any rank (so all ranks take the same branch)."""
        if not self.distributed:
            return bool(flag)
        t = torch.tensor([1.0 if flag else 0.0], device=self.device)
        dist.all_reduce(t, op=dist.ReduceOp.MAX)
        return bool(t.item() > 0)

    def any_on_device(self, flag: torch.Tensor) -> torch.Tensor:
        """A 0-d float32 tensor on this rank's device: 1 where the bool ``flag`` is True on any rank, else 0; no
        host read (an all-reduce on the device stream when distributed)."""
        out = flag.to(device=self.device, dtype=torch.float32).reshape(())
        if self.distributed:
            dist.all_reduce(out, op=dist.ReduceOp.MAX)
        return out

    def max_later(self, values: Sequence[float]) -> Reduced:
        """The elementwise largest of the host ``values`` over all ranks, read later with :meth:`Reduced.read`
        (float64). The all-reduce is queued without waiting: a training step's host figures (its time, a stop
        request) are agreed on while the GPU still runs the step's kernels, and read one step later (on CUDA the
        values travel through pinned memory, so neither copy waits for the GPU)."""
        host = torch.tensor([float(v) for v in values], dtype=torch.float64)
        if not self.distributed:
            return Reduced(host)
        if self.device.type != "cuda":
            return Reduced(host, work=dist.all_reduce(host, op=dist.ReduceOp.MAX, async_op=True))
        dev = to_device(host, self.device)
        dist.all_reduce(dev, op=dist.ReduceOp.MAX)  # the stream waits for it on the device; the host does not
        out, ready = to_host_later(dev)
        return Reduced(out, ready=ready)

    def gather_objects(self, obj) -> list:
        """Every rank's ``obj`` (picklable), in rank order, on every rank."""
        if not self.distributed:
            return [obj]
        out: list = [None] * self.world_size
        dist.all_gather_object(out, obj)
        return out

    def barrier(self) -> None:
        """Wait for all ranks."""
        if self.distributed:
            if self.device.type == "cuda":
                dist.barrier(device_ids=[self.device.index])
            else:
                dist.barrier()


def _env_int(name: str) -> int | None:
    value = os.environ.get(name)
    if value is None or value == "":
        return None
    try:
        return int(value)
    except ValueError:
        raise ValueError(f"{name}: expected an integer environment variable (set by torchrun), got {value!r}") from None


def _check_ranks(world: int | None, rank: int | None, local: int | None) -> None:
    """Refuse a WORLD_SIZE / RANK / LOCAL_RANK that no job has (one set by hand or by another launcher):
    without RANK each process would train alone as rank 0 into the same folder, and a rank outside the world
    waits for ranks that never come."""
    if world is None:
        return
    if world < 1:
        raise ValueError(f"WORLD_SIZE: expected an integer >= 1, got {world}")
    if world == 1:
        return
    if rank is None:
        raise ValueError(f"RANK: WORLD_SIZE is {world} but RANK is not set (torchrun sets both; without RANK every "
                         "process would run alone as rank 0)")
    if not 0 <= rank < world:
        raise ValueError(f"RANK: expected 0 .. {world - 1} (WORLD_SIZE {world}), got {rank}")
    if local is not None and local < 0:
        raise ValueError(f"LOCAL_RANK: expected an integer >= 0, got {local}")


def init_distributed(device: str | torch.device = "auto") -> DistContext:
    """Join the torchrun job described by the environment, or run as a single process.

    Args:
        device: ``"auto"`` (CUDA when available, else CPU), ``"cpu"``, ``"cuda"`` or ``"cuda:N"``. Under
            torchrun with CUDA, each process takes ``cuda:LOCAL_RANK`` (an explicit index is ignored there,
            one process per GPU); NCCL is the backend on CUDA, gloo on CPU.

    Returns:
        A :class:`DistContext`. Call :func:`shutdown_distributed` with it at the end.

    Raises:
        ValueError: ``device`` names CUDA but none is available, LOCAL_RANK exceeds the GPU count, or the
            variables cannot describe a job (WORLD_SIZE > 1 without RANK, RANK outside 0 .. WORLD_SIZE - 1).
    """
    name = str(device)
    if name == "auto":
        dev = torch.device("cuda" if torch.cuda.is_available() else "cpu")
    else:
        try:
            dev = torch.device(name)
        except (RuntimeError, TypeError) as e:
            raise ValueError(f"device: expected 'auto', 'cpu', 'cuda' or 'cuda:N', got {device!r} ({e})") from None
    if dev.type == "cuda" and not torch.cuda.is_available():
        raise ValueError(f"device: {name} was asked for, but torch sees no CUDA device")

    world = _env_int("WORLD_SIZE")
    rank = _env_int("RANK")
    local = _env_int("LOCAL_RANK")
    _check_ranks(world, rank, local)
    if world is None or world == 1:
        if dev.type == "cuda" and dev.index is None:
            dev = torch.device("cuda", torch.cuda.current_device())
        return DistContext(device=dev)

    local = rank if local is None else local
    if dev.type == "cuda":
        if local >= torch.cuda.device_count():
            raise ValueError(
                f"LOCAL_RANK: {local} but only {torch.cuda.device_count()} CUDA devices are visible "
                "(one process per GPU: --nproc_per_node must not exceed the GPU count)"
            )
        dev = torch.device("cuda", local)
        torch.cuda.set_device(dev)
        backend = "nccl"
    else:
        backend = "gloo"
    initialized = False
    if not dist.is_initialized():
        if dev.type == "cuda":
            dist.init_process_group(backend=backend, rank=rank, world_size=world, device_id=dev)
        else:
            dist.init_process_group(backend=backend, rank=rank, world_size=world)
        initialized = True
    return DistContext(rank=rank, local_rank=local, world_size=world, device=dev, initialized=initialized)


def shutdown_distributed(ctx: DistContext) -> None:
    """Destroy the process group :func:`init_distributed` created (nothing for a single process)."""
    if ctx.initialized and dist.is_initialized():
        dist.destroy_process_group()
