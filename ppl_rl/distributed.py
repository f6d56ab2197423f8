"""Data-parallel training across processes: PyTorch's DDP under ``torchrun``.

``torchrun --nproc_per_node=N recipes/ppl_continual.py ...`` starts N processes with the
``RANK``/``WORLD_SIZE``/``LOCAL_RANK`` environment variables; :func:`init_from_env` then joins them
in one process group (``gloo`` on the CPU, ``nccl`` on GPUs, one GPU per process). Without those
variables (a plain ``python`` run) nothing is initialised and every helper here is a no-op, so a
single-process run computes exactly what it computed before.

How a run is split (:class:`~ppl_rl.lifelong.trainer.PhaseTrainer` and
:class:`~ppl_rl.lifelong.loop.LifelongExperiment`):

- **Data.** Every rank draws the same global batch of window indices from the same seeded replay
  buffers, and keeps its contiguous shard of rows (:class:`ShardedSampler`), as PyTorch's
  ``DistributedSampler`` gives each rank its slice of one seeded permutation. The diffusion noise
  and timesteps are drawn the same way, for the global batch, and sharded (:func:`draw_diffusion_noise`).
  A step of N processes therefore averages the very gradients of the one-process step at the same
  global batch (up to floating-point summation order), and the sampler and generator states are the
  same on every rank: a checkpoint written by rank 0 resumes every rank, with any number of processes.
- **Parameters.** Only what a phase trains is handed to DDP (:func:`wrap_trainable`): the frozen
  backbone of a PPL or LoRA stage, and the frozen pool components, stay out of its buckets and of
  every all-reduce.
- **Everything else on rank 0**: evaluation, checkpoints, the journal, ``results.json``, plots,
  logging and progress bars. The other ranks wait at a barrier meanwhile, then load what rank 0
  wrote (the best FWT checkpoint of a stage).
"""

from __future__ import annotations

import datetime
import os
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import torch
import torch.distributed as dist
from torch import nn

from ppl_rl import keys

#: How long a rank waits at a barrier for rank 0 (an evaluation of every skill runs meanwhile).
BARRIER_TIMEOUT = datetime.timedelta(hours=3)


@dataclass(frozen=True)
class DistContext:
    """Where this process stands in the process group.

    Attributes:
        rank: global rank (0 for a single process).
        world_size: number of processes (1: no process group).
        local_rank: rank on this machine (the GPU index with ``nccl``).
        backend: ``"gloo"``, ``"nccl"``, or ``None`` for a single process.
    """

    rank: int = 0
    world_size: int = 1
    local_rank: int = 0
    backend: str | None = None

    @property
    def enabled(self) -> bool:
        """Whether there are several processes."""
        return self.world_size > 1

    @property
    def is_main(self) -> bool:
        """Whether this process writes (checkpoints, journal, results, logs)."""
        return self.rank == 0

    def barrier(self) -> None:
        """Waits for every rank (no-op for one process)."""
        if self.enabled:
            dist.barrier()

    def broadcast(self, obj: Any) -> Any:
        """Rank 0's ``obj`` on every rank (a picklable object; ``obj`` itself for one process).

        Decisions read from the run folder (is a phase finished?) are taken by rank 0 and
        broadcast, so that no rank reads a file while rank 0 is writing it.
        """
        if not self.enabled:
            return obj
        box = [obj]
        dist.broadcast_object_list(box, src=0)
        return box[0]

    def on_main(self, compute: Callable[[], Any]) -> Any:
        """Runs ``compute`` on rank 0 only; returns its result there and ``None`` elsewhere.

        The other ranks wait for it. When it raises, every rank raises: rank 0 the error itself,
        the others a ``RuntimeError`` quoting it (no rank is left waiting at a barrier).
        """
        result, error = None, None
        if self.is_main:
            try:
                result = compute()
            except BaseException as exc:  # re-raised below, on every rank
                error = exc
        message = self.broadcast(None if error is None else f"{type(error).__name__}: {error}")
        if error is not None:
            raise error
        if message is not None:
            raise RuntimeError(f"rank 0 failed: {message}")
        return result

    def mean(self, value: torch.Tensor) -> torch.Tensor:
        """The average over ranks of a tensor (``value`` itself for one process)."""
        if not self.enabled:
            return value
        out = value.detach().clone()
        dist.all_reduce(out, op=dist.ReduceOp.SUM)
        return out / self.world_size

    def shard(self, global_batch: int) -> slice:
        """This rank's rows of a global batch of ``global_batch`` rows.

        Raises:
            ValueError: ``global_batch`` is not a multiple of the number of processes.
        """
        if global_batch % self.world_size:
            raise ValueError(f"train.batch_size={global_batch} must be a multiple of the number of "
                             f"processes ({self.world_size}): each process trains on an equal shard")
        n = global_batch // self.world_size
        return slice(self.rank * n, (self.rank + 1) * n)


_CONTEXT = DistContext()


def context() -> DistContext:
    """This process's :class:`DistContext` (a single process until :func:`init_from_env`)."""
    return _CONTEXT


def init_from_env(device: str = "cpu") -> DistContext:
    """Joins the process group that ``torchrun`` describes in the environment, if any.

    Args:
        device: the run's ``device`` setting: ``cpu`` selects ``gloo``; ``cuda`` selects
            ``nccl`` and makes this process's GPU (``LOCAL_RANK``) the current device, which
            ``cuda`` then names in every module, buffer and batch of the run.

    Returns:
        The context (also returned by :func:`context` from now on). A single process (no
        ``WORLD_SIZE`` above 1 in the environment) initialises nothing.

    Raises:
        RuntimeError: ``cuda`` asked for with fewer GPUs than processes on this machine.
    """
    global _CONTEXT
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world <= 1:
        _CONTEXT = DistContext()
        return _CONTEXT
    if dist.is_initialized():
        return _CONTEXT
    rank, local = int(os.environ["RANK"]), int(os.environ.get("LOCAL_RANK", "0"))
    if str(device).startswith("cuda"):
        if torch.cuda.device_count() <= local:
            raise RuntimeError(f"device={device} with LOCAL_RANK={local}: this machine has "
                               f"{torch.cuda.device_count()} GPU(s); start at most that many processes per node")
        torch.cuda.set_device(local)
        backend = "nccl"
    else:
        backend = "gloo"
    dist.init_process_group(backend=backend, timeout=BARRIER_TIMEOUT)
    _CONTEXT = DistContext(rank=rank, world_size=world, local_rank=local, backend=backend)
    return _CONTEXT


def shutdown() -> None:
    """Leaves the process group (no-op for a single process)."""
    global _CONTEXT
    if dist.is_initialized():
        dist.destroy_process_group()
    _CONTEXT = DistContext()


class ShardedSampler:
    """This rank's shard of the batches of a sampler (a replay-buffer dataset or a mix of them).

    ``sample(B)`` draws the global batch of ``B`` windows from ``sampler`` (every rank draws the
    same: same seeds, same generator states) and returns this rank's ``B / world_size`` rows. The
    sampling state is the wrapped sampler's, the same on every rank, so a checkpoint of rank 0
    resumes all of them.

    Args:
        sampler: anything with ``sample(batch_size)``, ``state_dict()`` and ``load_state_dict()``.
        ctx: the process group's context.
    """

    def __init__(self, sampler: Any, ctx: DistContext) -> None:
        self.sampler = sampler
        self.ctx = ctx

    def sample(self, batch_size: int):
        return self.sampler.sample(batch_size)[self.ctx.shard(batch_size)]

    def state_dict(self) -> dict:
        return self.sampler.state_dict()

    def load_state_dict(self, state: dict) -> None:
        self.sampler.load_state_dict(state)


def draw_diffusion_noise(batch, horizon: int, action_dim: int, num_train_timesteps: int, global_batch: int,
                         ctx: DistContext):
    """Adds this rank's rows of the global batch's diffusion noise and timesteps to ``batch``.

    They are drawn from torch's global generator (the same state on every rank) by the very draw
    of the one-process loss (:func:`~ppl_rl.modules.actor.draw_training_noise`) for
    ``global_batch`` rows, so rank r trains on the rows of noise a single process gives those windows.
    """
    from ppl_rl.modules.actor import draw_training_noise

    rows = ctx.shard(global_batch)
    noise, t = draw_training_noise(global_batch, horizon, action_dim, num_train_timesteps)
    batch.set(keys.DIFFUSION_NOISE, noise[rows].to(batch.device or "cpu"))
    batch.set(keys.DIFFUSION_TIMESTEP, t[rows].to(batch.device or "cpu"))
    return batch


class _LossModule(nn.Module):
    """The strategy's loss as a module, so that DDP sees the forward pass it synchronises."""

    def __init__(self, modules: nn.Module, loss) -> None:
        super().__init__()
        self.modules_ = modules
        self._loss = loss

    def forward(self, batch):
        out = self._loss(batch)
        # DDP looks for the output's tensors in plain containers (a TensorDict is not one).
        return {k: v for k, v in out.items()}


def wrap_trainable(modules: nn.Module, loss, trainable: list[nn.Parameter], ctx: DistContext, device: str,
                   find_unused: bool = False):
    """A DDP module computing ``loss(batch)``, synchronising only the parameters in ``trainable``.

    Every other parameter and every buffer of ``modules`` is left out of DDP (no bucket, no
    all-reduce, no broadcast): they are equal on every rank already (the same seeded
    construction, the same checkpoints).

    Args:
        modules: the strategy's modules (whose parameters the loss uses).
        loss: ``batch -> TensorDict`` of loss terms.
        trainable: the parameters the phase's optimiser updates.
        ctx: the process group's context.
        device: the run's device (``cpu`` or ``cuda``).
        find_unused: let DDP look for parameters without a gradient in a step (a mixture of
            experts may route no token to an expert); an extra graph traversal per step.

    Returns:
        The DDP module; its ``reduced_parameter_names`` attribute lists what it synchronises.
    """
    from torch.nn.parallel import DistributedDataParallel as DDP

    wrapper = _LossModule(modules, loss)
    ids = {id(p) for p in trainable}
    ignore = [n for n, p in wrapper.named_parameters() if id(p) not in ids]
    ignore += [n for n, _ in wrapper.named_buffers()]
    DDP._set_params_and_buffers_to_ignore_for_model(wrapper, ignore)
    on_gpu = str(device).startswith("cuda")
    # On a GPU, ``cuda`` is this rank's own (init_from_env set it as the current device). Buffers
    # are all ignored above: nothing to broadcast.
    ddp = DDP(wrapper, device_ids=[torch.cuda.current_device()] if on_gpu else None,
              find_unused_parameters=find_unused)
    ddp.reduced_parameter_names = sorted(n for n, p in wrapper.named_parameters()
                                         if id(p) in ids and p.requires_grad)
    return ddp
