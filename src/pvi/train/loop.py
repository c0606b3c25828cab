"""The training loop: epochs, model selection, checkpoints and resume.

* Each epoch visits the training windows in an order drawn from ``(seed, epoch)`` only, and
  optimises ``model.loss(batch)["loss"]`` with Adam (skipped for models without trainable
  parameters: their loss terms are still computed and logged).  Logged per epoch: the mean over
  batches of every loss term (``train/<term>``) and the selection split's Best-of-N ADE/FDE at
  ``val_horizons_s`` (``val/fde_3s_n20``; ``test/...`` under the ``paper`` protocol).
* Model selection: the epoch with the lowest Best-of-``val_n_samples`` FDE at the last of
  ``val_horizons_s`` on the validation split (``leak_free``) or the test split (``paper``, as the
  official code did).  With 0 epochs the initial weights are validated once (step 0) and kept.
  If the selection split has no target, the last epoch is kept (with a warning).
* After every epoch a checkpoint (weights, optimizer, RNG states, epoch, best state, history,
  the caller's ``extra``) is written atomically to ``<checkpoint_dir>/checkpoint.pt`` (default the
  output folder; ``pipeline/train.py`` puts it outside the DVC output); a later call with the
  same ``fingerprint`` resumes from it and ends with the same weights as an uninterrupted run
  (the data order depends only on (seed, epoch); validation forks the RNG).  A checkpoint with
  another fingerprint is ignored (started afresh, with a warning).  When training finishes the
  selected weights are written to ``<out>/model.pt`` (a plain state_dict) and the checkpoint is
  removed, so the output folder holds only deterministic files.
* Budget (``train.windows_per_epoch``, ``train.val_max_windows``, ``train.patience``): an epoch
  may visit only the first ``windows_per_epoch`` windows of its (seed, epoch) permutation (a
  different seeded subsample each epoch, so a resumed run sees the same ones); model selection
  may validate on a fixed seeded subset of ``val_max_windows`` selection windows (drawn once from
  ``seed``); training stops early when the selection metric has not improved for ``patience``
  epochs (decided from the checkpointed best epoch, so a resumed run stops at the same epoch).
  None for any of them: the whole split / every epoch.
* Training hook (for methods whose step is not "one loss, one optimiser", e.g. the GANs' separate
  discriminator updates): a model that defines ``training_step(batch, optimizers, step) -> dict of
  terms`` also defines ``configure_optimizers(cfg: TrainConfig) -> dict[str, Optimizer]``; the loop
  then builds the optimisers with the latter, calls the former once per batch instead of its own
  zero_grad/backward/clip/step (the model does all of that itself, ``train.grad_clip_norm``
  included), logs the returned terms like loss terms, and checkpoints every optimiser.  ``step``
  is the global batch index ``epoch * batches_per_epoch + i`` (the same after a resume), so
  per-step schedules can be computed from it without extra state.  Models without the hook train
  exactly as before.
* Multi-process training (``torchrun --nproc_per_node=K pipeline/train.py ...``, the process group
  set up by ``pvi.train.distributed.process_group``, gloo on cpu, nccl on cuda): each rank trains on
  a disjoint part of every global batch of ``train.batch_size`` windows, models without the hook
  through ``DistributedDataParallel`` (their loss as ``LossModule.forward``), hook models with
  their gradients all-reduced just before each optimiser step (``GradSync``); rank losses are
  weighted by their share of the batch's target agents so K processes end with the weights of one
  process (tests/unit/test_ddp.py).  Rank 0 validates and broadcasts its metrics (same selection
  on every rank) and alone writes checkpoints and ``model.pt``.  Details and departures:
  ``pvi.train.distributed``.  Without a process group nothing of this runs.
"""
from __future__ import annotations

import copy
import logging
import math
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

import numpy as np
import torch
from torch.nn.parallel import DistributedDataParallel

from pvi.data.windows import Windows
from pvi.metrics import summarize
from pvi.models.base import Predictor, config_from_dict, iter_batches, sample_targets
from pvi.train.distributed import (
    GradSync, LossModule, World, all_reduce_sums, barrier, broadcast_from_main, check_shardable, shard_weight, world,
)
from pvi.train.seeding import PURPOSE_VALIDATE, PURPOSE_VAL_SUBSET, derive_seed, get_rng_state, set_rng_state

log = logging.getLogger(__name__)

Optimizers = torch.optim.Optimizer | dict[str, torch.optim.Optimizer]

CHECKPOINT = "checkpoint.pt"
MODEL_FILE = "model.pt"
SELECTION_SPLIT = {"leak_free": "val", "paper": "test"}  # DESIGN.md, "Evaluation protocol"

LogFn = Callable[[dict[str, float], int], None]


@dataclass
class TrainConfig:
    """params ``train`` merged with ``runs.<run>.train``."""

    device: str  # cpu | cuda
    epochs: int  # 0: no optimisation, one validation pass
    batch_size: int  # windows per batch
    lr: float  # Adam learning rate
    grad_clip_norm: float | None  # max L2 norm of the gradients, None: no clipping
    val_n_samples: int  # Best-of-N used for model selection
    val_horizons_s: list[float]  # horizons of the logged selection metrics; selection uses the last
    windows_per_epoch: int | None = None  # an epoch visits this many windows drawn from (seed, epoch); None: all
    val_max_windows: int | None = None  # selection on a fixed seeded subset of this many windows; None: all
    patience: int | None = None  # stop after this many epochs without a better selection metric; None: never


def resolve_train_config(train: dict[str, Any], overrides: dict[str, Any] | None = None) -> TrainConfig:
    return config_from_dict(TrainConfig, {**train, **(overrides or {})}, owner="train")


def resolve_device(name: str, owner: str) -> torch.device:
    device = torch.device(name)
    if device.type == "cuda" and not torch.cuda.is_available():
        raise ValueError(f"{owner}: device {name!r} requested but CUDA is not available")
    return device


@dataclass
class FitResult:
    finished: bool  # False when stopped by ``stop_after`` (a simulated kill)
    epochs_done: int
    best_epoch: int  # 0 = the initial weights
    best_value: float  # the selection metric of the kept weights (NaN without selection targets)
    select_metric: str
    history: list[dict[str, float]] = field(default_factory=list)  # logged metrics, one dict per step


def selection_metric(split: str, cfg: TrainConfig) -> str:
    return f"{split}/fde_{cfg.val_horizons_s[-1]:g}s_n{cfg.val_n_samples}"


def validate(model: Predictor, w: Windows, cfg: TrainConfig, *, protocol: str, split: str, seed: int, step: int,
             visual: Any = None) -> dict[str, float]:
    """Best-of-N ADE/FDE (and counts) of ``w``'s targets, sampled with a seed of (seed, step)."""
    device = resolve_device(cfg.device, "train.device")
    samples = sample_targets(
        model, w, protocol, cfg.val_n_samples, cfg.batch_size, derive_seed(seed, PURPOSE_VALIDATE, step), device,
        desc=f"validate ({split})", visual=visual,
    )  # (N, T, pred_len, 2)
    tgt = w.is_target
    return summarize(
        samples, w.fut[tgt], w.cls[tgt], w.agents["window"].to_numpy()[tgt],
        dt=w.dt, n_samples=[cfg.val_n_samples], horizons_s=cfg.val_horizons_s, prefix=split,
        clock_tolerance_steps=w.clock_tolerance_steps,
    )


def peek_checkpoint(out_dir: str | Path, fingerprint: str) -> dict[str, Any] | None:
    """The ``extra`` of a resumable checkpoint in ``out_dir`` (None if absent or of other params)."""
    ckpt = _load_checkpoint(Path(out_dir) / CHECKPOINT, fingerprint)
    return None if ckpt is None else ckpt["extra"]


def _load_checkpoint(path: Path, fingerprint: str) -> dict[str, Any] | None:
    if not path.exists():
        return None
    try:
        ckpt = torch.load(path, weights_only=True, map_location="cpu")
    except Exception as exc:  # a truncated or foreign file: start afresh, say so
        log.warning("%s: unreadable checkpoint (%s); starting afresh", path, exc)
        return None
    if ckpt.get("fingerprint") != fingerprint:
        log.warning("%s: checkpoint of other params/data (fingerprint %s != %s); starting afresh",
                    path, ckpt.get("fingerprint"), fingerprint)
        return None
    return ckpt


def _atomic_save(obj: Any, path: Path) -> None:
    tmp = path.with_name(path.name + ".tmp")
    torch.save(obj, tmp)
    os.replace(tmp, path)


def make_optimizers(model: Predictor, cfg: TrainConfig) -> Optimizers | None:
    """The model's own optimisers when it has the training hook (module docstring), else Adam over
    the trainable parameters (None when there are none)."""
    if hasattr(model, "training_step"):
        return model.configure_optimizers(cfg)
    params = [p for p in model.parameters() if p.requires_grad]
    return torch.optim.Adam(params, lr=cfg.lr) if params else None


def _optimizer_state(opt: Optimizers | None) -> Any:
    if isinstance(opt, dict):
        return {name: o.state_dict() for name, o in sorted(opt.items())}
    return opt.state_dict() if opt is not None else None


def _load_optimizer_state(opt: Optimizers | None, state: Any) -> None:
    if isinstance(opt, dict):
        for name, o in opt.items():
            o.load_state_dict(state[name])
    elif opt is not None:
        opt.load_state_dict(state)


def windows_per_epoch(w: Windows, cfg: TrainConfig) -> int:
    """How many training windows one epoch visits (``train.windows_per_epoch`` capped by the split)."""
    return w.n_windows if cfg.windows_per_epoch is None else min(w.n_windows, cfg.windows_per_epoch)


def batches_per_epoch(w: Windows, cfg: TrainConfig) -> int:
    return math.ceil(windows_per_epoch(w, cfg) / cfg.batch_size)


def selection_subset(w: Windows, cfg: TrainConfig, seed: int) -> np.ndarray | None:
    """The sorted window ids model selection validates on (``train.val_max_windows`` drawn once
    from ``seed``: the same every epoch and after a resume), None for all windows."""
    if cfg.val_max_windows is None or cfg.val_max_windows >= w.n_windows:
        return None
    rng = np.random.default_rng(derive_seed(seed, PURPOSE_VAL_SUBSET))
    return np.sort(rng.choice(w.n_windows, size=cfg.val_max_windows, replace=False))


@dataclass
class _Distributed:
    """What ``train_epoch`` needs to train one rank of a process group (``pvi.train.distributed``)."""

    world: World
    loss_module: torch.nn.Module | None  # the DDP-wrapped ``LossModule`` (models without the hook)
    grad_sync: GradSync | None  # hook models: the optimisers' gradient sync


def train_epoch(model: Predictor, opt: Optimizers | None, w: Windows, cfg: TrainConfig, *,
                protocol: str, seed: int, epoch: int, ddp: _Distributed | None = None, visual: Any = None) -> dict[str, float]:
    """One pass over ``w``; returns the mean over batches of each loss term as ``train/<term>``
    (under ``ddp``: this rank's shard of every batch, terms combined over the ranks)."""
    device = resolve_device(cfg.device, "train.device")
    model.train()
    sums: dict[str, float] = {}
    n_batches = 0
    shard = None if ddp is None else (ddp.world.rank, ddp.world.world_size)
    batches = iter_batches(w, protocol, cfg.batch_size, shuffle=True, seed=(seed, epoch),
                           desc=f"epoch {epoch + 1}/{cfg.epochs}", shard=shard,
                           max_windows=windows_per_epoch(w, cfg), visual=visual)
    hook = getattr(model, "training_step", None)
    step0 = epoch * batches_per_epoch(w, cfg)
    for i, batch in enumerate(batches):
        batch = batch.to(device)
        weight = 1.0  # this rank's share of the global batch
        if ddp is not None:
            weight = shard_weight(int(batch.is_target.sum()), device)
            if ddp.grad_sync is not None:
                ddp.grad_sync.scale = weight * ddp.world.world_size
        if hook is not None:
            terms = hook(batch, opt, step0 + i)
        elif ddp is not None and ddp.loss_module is not None:
            terms = ddp.loss_module(batch)
        else:
            terms = model.loss(batch)
        if hook is None and opt is not None:
            opt.zero_grad(set_to_none=True)
            loss = terms["loss"] if ddp is None else terms["loss"] * (weight * ddp.world.world_size)
            loss.backward()
            if cfg.grad_clip_norm is not None:
                torch.nn.utils.clip_grad_norm_(model.parameters(), cfg.grad_clip_norm)
            opt.step()
        for k, v in terms.items():
            sums[k] = sums.get(k, 0.0) + (float(v.detach()) if ddp is None else float(v.detach()) * weight)
        n_batches += 1
    if ddp is not None:
        sums = all_reduce_sums(sums, device)
    return {f"train/{k}": v / max(n_batches, 1) for k, v in sorted(sums.items())}


def _setup_distributed(model: Predictor, opt: Optimizers | None, train_w: Windows, cfg: TrainConfig) -> _Distributed | None:
    """None in a single process; else the DDP wrapper or the hook models' gradient sync."""
    wd = world()
    if wd.world_size == 1:
        return None
    check_shardable(windows_per_epoch(train_w, cfg), cfg.batch_size, wd.world_size)
    if opt is None:  # nothing to synchronise (e.g. the CV baselines)
        return _Distributed(wd, None, None)
    if hasattr(model, "training_step"):
        return _Distributed(wd, None, GradSync(list(opt.values()) if isinstance(opt, dict) else [opt]))
    device = resolve_device(cfg.device, "train.device")
    ids = [device.index if device.index is not None else torch.cuda.current_device()] if device.type == "cuda" else None
    wrapped = DistributedDataParallel(LossModule(model), device_ids=ids, find_unused_parameters=True)
    return _Distributed(wd, wrapped, None)


def fit(
    model: Predictor,
    train_w: Windows,
    select_w: Windows,
    cfg: TrainConfig,
    *,
    protocol: str,
    select_split: str,
    seed: int,
    out_dir: str | Path,
    fingerprint: str,
    log_fn: LogFn | None = None,
    extra: dict[str, Any] | None = None,
    stop_after: int | None = None,
    checkpoint_dir: str | Path | None = None,
    visual: Any = None,
) -> FitResult:
    """Train ``model`` (seeded and built by the caller), select, write ``<out_dir>/model.pt``.

    ``stop_after=k`` stops after epoch k without finishing (as if killed): the checkpoint stays and
    a later call resumes.  ``extra`` (JSON-able) is stored in the checkpoint (e.g. the MLflow run id).
    ``checkpoint_dir`` (default ``out_dir``) holds ``checkpoint.pt``; under ``dvc repro`` it must
    be a folder DVC does not delete before the stage runs (``pipeline/train.py --checkpoints``).
    ``visual``: the run's ``pvi.data.features.VisualFeatures`` (None for visual none).
    """
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    ckpt_dir = Path(checkpoint_dir) if checkpoint_dir is not None else out_dir
    ckpt_dir.mkdir(parents=True, exist_ok=True)
    device = resolve_device(cfg.device, "train.device")
    model.to(device)
    opt = make_optimizers(model, cfg)
    metric = selection_metric(select_split, cfg)
    log_fn = log_fn or (lambda metrics, step: None)

    ckpt_path = ckpt_dir / CHECKPOINT
    subset = selection_subset(select_w, cfg, seed)
    if subset is not None:
        log.info("model selection on %d of %d %s windows (train.val_max_windows)", len(subset), select_w.n_windows, select_split)
        select_w = select_w.select(subset)
    ckpt = _load_checkpoint(ckpt_path, fingerprint)
    if ckpt is not None:
        model.load_state_dict(ckpt["model"])
        _load_optimizer_state(opt, ckpt["optimizer"])
        set_rng_state(ckpt["rng"])
        start, best, history = int(ckpt["epoch"]), ckpt["best"], list(ckpt["history"])
        log.info("%s: resuming after epoch %d of %d", ckpt_path, start, cfg.epochs)
    else:
        start, best, history = 0, None, []
    ddp = _setup_distributed(model, opt, train_w, cfg)
    main = ddp is None or ddp.world.is_main

    def validate_all(step: int) -> dict[str, float]:  # under DDP: rank 0's metrics on every rank
        metrics = (validate(model, select_w, cfg, protocol=protocol, split=select_split, seed=seed, step=step, visual=visual)
                   if main else None)
        return metrics if ddp is None else broadcast_from_main(metrics)

    def save(obj: Any, path: Path) -> None:
        if main:
            _atomic_save(obj, path)

    def consider(step: int, metrics: dict[str, float]) -> None:
        nonlocal best
        value = metrics.get(metric, math.nan)
        if not math.isfinite(value):
            log.warning("selection split %r has no target: keeping the latest weights (step %d)", select_split, step)
        if best is None or not math.isfinite(value) or value < best["value"]:
            best = {"epoch": step, "value": value, "state": copy.deepcopy(model.state_dict())}

    def record(step: int, metrics: dict[str, float]) -> None:
        history.append({"step": step, **metrics})
        log_fn(metrics, step)

    for epoch in range(start, cfg.epochs):
        if stop_after is not None and epoch >= stop_after:
            return FitResult(False, epoch, best["epoch"] if best else -1, best["value"] if best else math.nan, metric, history)
        if cfg.patience is not None and best is not None and epoch - int(best["epoch"]) >= cfg.patience:
            log.info("early stop before epoch %d: no better %s for %d epochs (train.patience)", epoch + 1, metric, cfg.patience)
            break
        metrics = train_epoch(model, opt, train_w, cfg, protocol=protocol, seed=seed, epoch=epoch, ddp=ddp, visual=visual)
        metrics.update(validate_all(epoch + 1))
        record(epoch + 1, metrics)
        consider(epoch + 1, metrics)
        save({
            "fingerprint": fingerprint, "epoch": epoch + 1, "model": model.state_dict(),
            "optimizer": _optimizer_state(opt), "rng": get_rng_state(),
            "best": best, "history": history, "extra": dict(extra or {}),
        }, ckpt_path)

    if cfg.epochs == 0:
        metrics = validate_all(0)
        record(0, metrics)
        consider(0, metrics)
    assert best is not None
    model.load_state_dict(best["state"])
    save(best["state"], out_dir / MODEL_FILE)
    if main:
        ckpt_path.unlink(missing_ok=True)
    if ddp is not None:
        if ddp.grad_sync is not None:
            ddp.grad_sync.remove()
        barrier()  # no rank returns before rank 0 wrote model.pt
    if main:
        log.info("selected epoch %d (%s = %.4f); wrote %s", best["epoch"], metric, best["value"], out_dir / MODEL_FILE)
    return FitResult(True, len([h for h in history if h["step"] > 0]), int(best["epoch"]), float(best["value"]), metric, history)
