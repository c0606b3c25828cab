"""Multi-process (multi-GPU, multi-node) training through ``torchrun`` and torch DDP.

Launch: ``torchrun --nproc_per_node=K pipeline/train.py <the stage's usual arguments>`` (add
``--nnodes``/``--rdzv-*`` for several nodes).  ``process_group`` initialises the process group from
torchrun's environment (``WORLD_SIZE``, ``RANK``, ``LOCAL_RANK``, ``MASTER_ADDR``/``PORT``) with the
backend of the training device (nccl on cuda, gloo on cpu); a plain ``python pipeline/train.py``
(no ``WORLD_SIZE`` or ``WORLD_SIZE=1``) trains in one process exactly as before.

How a global batch is split and how the result matches one process (``pvi.train.loop``):

* every rank draws the same window order from (seed, epoch) and takes a disjoint contiguous part
  of each global batch of ``train.batch_size`` windows (``iter_batches(shard=...)``);
* rank r's loss is weighted by ``W * n_r / N`` (n_r its target agents, N those of the global
  batch, W the world size), so the gradient averaged over the ranks is the gradient of the
  target-weighted mean of the rank losses: exactly the single-process gradient for losses that are
  means over target agents; for other normalisations (e.g. means over windows) it is the usual DDP
  approximation.  Logged loss terms are combined with the same weights;
* models without the training hook go through ``DistributedDataParallel`` (gradients all-reduced
  during backward, then clipped, as in one process);
* hook models (``training_step``, which call backward/clip/step themselves) keep calling their own
  method on the unwrapped module; every optimiser gets a step pre-hook that all-reduces (weighted
  averages) the gradients of its parameters just before ``step``.  Departure: a clip applied inside
  ``training_step`` acts on the rank's own gradient before that sync, so hook models match a single
  process exactly only while their clip is inactive (weights stay identical on every rank anyway);
* every rank seeds its RNG identically, so a stochastic loss draws the same noise stream on every
  rank (correlated across shards, not equal to one process's draws); checkpoints hold rank 0's
  RNG state and every rank restores it on resume (the checkpoint folder must be shared by the
  ranks, i.e. one node or a shared file system);
* validation runs on rank 0 only and its metrics are broadcast, so model selection takes the same
  decision on every rank; only rank 0 writes checkpoints, ``model.pt``, ``config.json`` and logs
  to MLflow.
"""
from __future__ import annotations

import os
from contextlib import contextmanager
from dataclasses import dataclass
from typing import Any, Iterator

import torch
import torch.distributed as dist


@dataclass(frozen=True)
class World:
    rank: int
    world_size: int

    @property
    def is_main(self) -> bool:
        return self.rank == 0


def world() -> World:
    """This process's rank and the world size (0 and 1 without a process group)."""
    if dist.is_available() and dist.is_initialized():
        return World(dist.get_rank(), dist.get_world_size())
    return World(0, 1)


def backend_for(device: str) -> str:
    return "nccl" if torch.device(device).type == "cuda" else "gloo"


@contextmanager
def process_group(device: str) -> Iterator[World]:
    """Initialise the process group when launched by torchrun with several processes (and destroy
    it on exit); a no-op for a single process or when the caller already initialised one."""
    n = int(os.environ.get("WORLD_SIZE", "1"))
    if n <= 1 or dist.is_initialized():
        yield world()
        return
    if torch.device(device).type == "cuda":
        torch.cuda.set_device(int(os.environ.get("LOCAL_RANK", "0")))  # "cuda" then means this rank's GPU
    dist.init_process_group(backend_for(device))
    try:
        yield world()
    finally:
        dist.destroy_process_group()


def check_shardable(n_windows: int, batch_size: int, world_size: int) -> None:
    """Every global batch must give every rank at least one window."""
    sizes = {min(batch_size, n_windows)} | ({n_windows % batch_size} - {0})
    small = min(sizes) if n_windows else 0
    if small < world_size:
        raise ValueError(
            f"train.batch_size = {batch_size} with {n_windows} training windows gives a batch of {small} "
            f"window(s), fewer than the {world_size} processes: choose a batch size whose batches "
            f"(the last one included) have at least {world_size} windows"
        )


def shard_weight(n_local: int, device: torch.device) -> float:
    """n_r / N: this rank's share of the global batch's target agents (1 / W when N = 0)."""
    t = torch.tensor([float(n_local)], dtype=torch.float64, device=device)
    dist.all_reduce(t)
    total = float(t.item())
    return n_local / total if total > 0 else 1.0 / dist.get_world_size()


def all_reduce_sums(sums: dict[str, float], device: torch.device) -> dict[str, float]:
    """Sum every value over the ranks (the keys must be the same on every rank)."""
    keys = sorted(sums)
    if not keys:
        return {}
    t = torch.tensor([sums[k] for k in keys], dtype=torch.float64, device=device)
    dist.all_reduce(t)
    return dict(zip(keys, t.tolist()))


class GradSync:
    """For hook models: before each optimiser step, replace every gradient by the ranks' weighted
    average ``sum_r w_r g_r`` (``scale = W * w_r`` set per batch by the loop)."""

    def __init__(self, optimizers: list[torch.optim.Optimizer]) -> None:
        self.scale = 1.0
        self.handles = [opt.register_step_pre_hook(self._sync) for opt in optimizers]

    def _sync(self, opt: torch.optim.Optimizer, args: Any, kwargs: Any) -> None:
        grads = [p.grad for group in opt.param_groups for p in group["params"] if p.grad is not None]
        if not grads:
            return
        flat = torch.cat([g.reshape(-1) for g in grads]) * self.scale  # (n_params,)
        dist.all_reduce(flat)
        flat /= dist.get_world_size()
        offset = 0
        for g in grads:
            g.copy_(flat[offset : offset + g.numel()].view_as(g))
            offset += g.numel()

    def remove(self) -> None:
        for h in self.handles:
            h.remove()


class LossModule(torch.nn.Module):
    """``forward(batch) = model.loss(batch)``: what DistributedDataParallel wraps (a Predictor has
    no ``forward``)."""

    def __init__(self, model: torch.nn.Module) -> None:
        super().__init__()
        self.model = model

    def forward(self, batch: Any) -> dict[str, torch.Tensor]:
        return self.model.loss(batch)


def broadcast_from_main(obj: Any) -> Any:
    """Rank 0's ``obj`` on every rank."""
    box = [obj]
    dist.broadcast_object_list(box, src=0)
    return box[0]


def barrier() -> None:
    dist.barrier()
