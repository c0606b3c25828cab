"""The training loop: a step budget, validation every k steps, the plateau rule, checkpoints, resume.

* Budget (params ``train``; DESIGN.md "What makes a number trustworthy"): at most ``max_steps``
  optimiser steps of ``batch_size`` windows.  Step ``s`` trains on batch ``s mod B`` of the
  permutation of the training windows drawn from ``(seed, s div B)`` (B = floor(windows /
  batch_size) full batches per pass over the data; the last partial batch of a pass is left out,
  a different one every pass), so the data a step sees depends only on (seed, step) -- never on
  how many steps ran before in this process (a resumed run sees the same batches).  Each step
  optimises ``model.loss(batch)["loss"]`` with Adam (skipped for models without trainable
  parameters: their loss terms are still computed and logged).
* Validation every ``val_every_steps`` steps and at the last step: Best-of-``val_n_samples`` ADE /
  FDE at ``val_horizons_s`` on the selection split (``val/fde_3s_n20``; ``test/...`` under the
  ``paper`` protocol, as the official code did), restricted to a fixed seeded subset of
  ``val_max_windows`` windows (drawn once from ``seed``), sampled with the same seed at every
  validation (common random numbers: two validations differ by the weights only).  Logged at the
  step: every validation metric and the mean over the interval's steps of every loss term
  (``train/<term>``).  With ``max_steps`` 0 the initial weights are validated once (step 0) and kept.
* Model selection: the weights of the validation with the lowest FDE at the last of
  ``val_horizons_s`` (if the selection split has no target, the latest weights, with a warning).
* Plateau (``plateau_patience`` P, ``plateau_min_rel_improvement`` r): with b_k the best selection
  metric over validations 1..k, training stops at validation k once k > P, the step is at least
  ``min_steps`` and at least the model's own warm-up (``warmup_steps()``: the step where its
  annealing ramps are done, Trajectron++'s KL weight and logit clip at 99 % of their final values;
  before it the loss itself is still changing, so a flat validation curve is no plateau) and the
  lr warm-up of ``train.lr_schedule: cosine`` (``lr_factor``), and
  b_{k-P} - b_k <= r * |b_{k-P}|: the last P validations improved the best by at
  most r (relative), e.g. "less than 1 % better over the last 5 validations".  ``plateaued`` records
  whether the rule held when training ended (False: the step budget ran out first).  P None: never.
* After every validation a checkpoint (weights, optimizer, RNG states, step, best state, history,
  wall time so far, the caller's ``extra``) is written atomically to ``<checkpoint_dir>/checkpoint.pt``
  (default the output folder; ``pipeline/train.py`` puts it outside the DVC output); a later call
  with the same ``fingerprint`` resumes from it and ends with the same weights as an uninterrupted
  run (the data depends only on (seed, step); validation forks the RNG); one with another
  fingerprint is ignored (started afresh, with a warning).  When training finishes the selected
  weights are written to ``<out>/model.pt`` (a plain state_dict) and the checkpoint is removed, so
  the output folder holds only deterministic files.
* Training hook (for methods whose step is not "one loss, one optimiser", e.g. the GANs' separate
  discriminator updates): a model that defines ``training_step(batch, optimizers, step) -> dict of
  terms`` also defines ``configure_optimizers(cfg: TrainConfig) -> dict[str, Optimizer]``; the loop
  then builds the optimisers with the latter, calls the former once per batch instead of its own
  zero_grad/backward/clip/step (the model does all of that itself, ``train.grad_clip_norm``
  included), logs the returned terms like loss terms, and checkpoints every optimiser.  ``step``
  is the global step index (0-based, the same after a resume), so per-step schedules can be
  computed from it without extra state.  Models without the hook train as before.
* Multi-process training (``torchrun --nproc_per_node=K pipeline/train.py ...``, the process group
  set up by ``pvi.train.distributed.process_group``, gloo on cpu, nccl on cuda): each rank trains on
  a disjoint part of every global batch of ``train.batch_size`` windows, models without the hook
  through ``DistributedDataParallel`` (their loss as ``LossModule.forward``), hook models with
  their gradients all-reduced just before each optimiser step (``GradSync``); rank losses are
  weighted by their share of the batch's target agents so K processes end with the weights of one
  process (tests/unit/test_ddp.py).  Rank 0 validates and broadcasts its metrics (same selection
  and plateau decision on every rank) and alone writes checkpoints and ``model.pt``.  Details and
  departures: ``pvi.train.distributed``.  Without a process group nothing of this runs.
"""
from __future__ import annotations

import copy
import json
import logging
import math
import os
import time
from dataclasses import dataclass, field
from pathlib import Path
from types import SimpleNamespace
from typing import Any, Callable

import numpy as np
import torch
from torch.nn.parallel import DistributedDataParallel

from pvi.data.windows import Windows
from pvi.metrics import summarize
from pvi.models.base import Batch, Predictor, config_from_dict, resolve_precision, sample_targets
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
    max_steps: int  # optimiser steps at most; 0: no optimisation, the initial weights are validated once
    batch_size: int  # windows per step
    lr: float  # Adam learning rate
    grad_clip_norm: float | None  # max L2 norm of the gradients, None: no clipping
    val_n_samples: int  # Best-of-N used for model selection
    val_horizons_s: list[float]  # horizons of the logged selection metrics; selection uses the last
    val_every_steps: int  # validate (select, checkpoint, test the plateau) every this many steps and at the last
    val_max_windows: int | None = None  # selection on a fixed seeded subset of this many windows; None: all
    plateau_patience: int | None = None  # P: stop when the last P validations improved the best by <= r; None: never
    plateau_min_rel_improvement: float = 0.0  # r: relative improvement of the best that still counts as progress
    min_steps: int = 0  # the plateau rule is not applied before this step
    seeds: list[int] = field(default_factory=lambda: [0])  # one training per seed (pvi.train.runs)
    parallel_seeds: int = 1  # seeds trained at the same time, one process each (pvi.train.runs)
    threads: int | None = None  # torch threads per training process; None: torch's default (serial) or cores / parallel
    precision: str = "fp32"  # fp32 | bf16: the forward passes under bfloat16 autocast | auto (pvi.models.base "Precision")
    lr_schedule: str = "release"  # release: each method's own (constant or its exponential decay); cosine: lr_factor
    lr_warmup_steps: int = 0  # cosine: linear warm-up over these first steps
    lr_final_fraction: float = 1.0  # cosine: the lr at the last step (max_steps - 1) as a fraction of train.lr


LR_SCHEDULES = ("release", "cosine")  # train.lr_schedule (lr_factor)


def resolve_train_config(train: dict[str, Any], overrides: dict[str, Any] | None = None) -> TrainConfig:
    cfg = config_from_dict(TrainConfig, {**train, **(overrides or {})}, owner="train")
    for name in ("max_steps", "min_steps"):
        if getattr(cfg, name) < 0:
            raise ValueError(f"train.{name}: must be >= 0, got {getattr(cfg, name)}")
    for name in ("batch_size", "val_every_steps", "parallel_seeds"):
        if getattr(cfg, name) < 1:
            raise ValueError(f"train.{name}: must be >= 1, got {getattr(cfg, name)}")
    for name in ("plateau_patience", "threads"):
        if getattr(cfg, name) is not None and getattr(cfg, name) < 1:
            raise ValueError(f"train.{name}: must be >= 1 or null, got {getattr(cfg, name)}")
    # auto -> the precision this device runs (recorded resolved: config.json, MLflow, the fingerprint)
    cfg.precision = resolve_precision(cfg.precision, cfg.device)
    if cfg.lr_schedule not in LR_SCHEDULES:
        raise ValueError(f"train.lr_schedule: expected one of {', '.join(LR_SCHEDULES)}, got {cfg.lr_schedule!r}")
    if cfg.lr_warmup_steps < 0:
        raise ValueError(f"train.lr_warmup_steps: must be >= 0, got {cfg.lr_warmup_steps}")
    if not 0.0 < cfg.lr_final_fraction <= 1.0:
        raise ValueError(f"train.lr_final_fraction: must be in (0, 1], got {cfg.lr_final_fraction}")
    if not cfg.seeds or len(set(cfg.seeds)) != len(cfg.seeds):
        raise ValueError(f"train.seeds: expected a non-empty list of distinct integers, got {cfg.seeds}")
    return cfg


def lr_factor(cfg: TrainConfig, step: int) -> float:
    """The loop's lr multiplier at optimiser step ``step`` (0-based; ``train.lr_schedule``).

    ``release``: 1 (each method keeps its release's schedule: constant, or the cVAE family's and
    Trajectron++'s exponential decay per step).  ``cosine``, tied to the budget (W =
    ``lr_warmup_steps``, S = ``max_steps``, f = ``lr_final_fraction``): (s + 1) / W for s < W, then
    f + (1 - f) (1 + cos(pi (s - W) / (S - 1 - W))) / 2, so 1 right after the warm-up and f at the last
    step; every optimiser of every method follows it, and the methods' own decays
    (``lr_decay_per_step`` of the cVAE family and Trajectron++) are off (their ``configure_optimizers``)."""
    if cfg.lr_schedule == "release":
        return 1.0
    w, last = cfg.lr_warmup_steps, cfg.max_steps - 1
    if step < w:
        return (step + 1) / w
    if last <= w:
        return 1.0
    t = min(1.0, (step - w) / (last - w))
    return cfg.lr_final_fraction + (1.0 - cfg.lr_final_fraction) * 0.5 * (1.0 + math.cos(math.pi * t))


def _optimizer_list(opt: "Optimizers | None") -> list[torch.optim.Optimizer]:
    return [] if opt is None else list(opt.values()) if isinstance(opt, dict) else [opt]


def apply_lr_schedule(opt: "Optimizers | None", cfg: TrainConfig, step: int) -> None:
    """Sets every parameter group's lr (and ``base_lr``, which the methods' own step hooks read) to
    its initial lr times ``lr_factor(cfg, step)``; nothing under ``release``."""
    if cfg.lr_schedule == "release":
        return
    f = lr_factor(cfg, step)
    for o in _optimizer_list(opt):
        for group in o.param_groups:
            group["lr"] = group["base_lr"] = group["initial_lr"] * f


def resolve_device(name: str, owner: str) -> torch.device:
    device = torch.device(name)
    if device.type == "cuda" and not torch.cuda.is_available():
        raise ValueError(f"{owner}: device {name!r} requested but CUDA is not available")
    return device


@dataclass
class FitResult:
    finished: bool  # False when stopped by ``stop_after`` (a simulated kill)
    steps_done: int  # optimiser steps taken
    best_step: int  # the step of the kept weights (0 = the initial weights)
    best_value: float  # the selection metric of the kept weights (NaN without selection targets)
    select_metric: str
    plateaued: bool  # the plateau rule held when training ended (False: the step budget ran out)
    wall_time_s: float  # training + validation time, summed over resumes
    history: list[dict[str, float]] = field(default_factory=list)  # logged metrics, one dict per validation


def selection_metric(split: str, cfg: TrainConfig) -> str:
    return f"{split}/fde_{cfg.val_horizons_s[-1]:g}s_n{cfg.val_n_samples}"


def logged_selection_metric(protocol: str, params: dict[str, str]) -> str:
    """``selection_metric`` of a logged train run, from its protocol and its MLflow params
    (``train.val_horizons_s``, ``train.val_n_samples``); KeyError / ValueError when they are missing
    or malformed."""
    horizons = json.loads(params["train.val_horizons_s"])
    return selection_metric(SELECTION_SPLIT[protocol], SimpleNamespace(  # type: ignore[arg-type]
        val_horizons_s=[float(h) for h in horizons], val_n_samples=int(params["train.val_n_samples"])))


def model_warmup_steps(model: Any) -> int:
    """The optimiser steps of a model's own warm-up (``Predictor.warmup_steps``), looking through a
    DistributedDataParallel wrapper."""
    return int(getattr(model, "module", model).warmup_steps())


def plateau_reached(values: list[float], patience: int | None, min_rel: float) -> bool:
    """The plateau rule (module docstring) on the selection metric of validations 1..k."""
    if patience is None or len(values) <= patience or not all(math.isfinite(v) for v in values):
        return False
    best = np.minimum.accumulate(np.asarray(values, dtype=np.float64))  # (k,) best so far
    before, now = best[-1 - patience], best[-1]
    return bool(before - now <= min_rel * abs(before))


def progress_line(seed: int, step: int, max_steps: int, metric: str, value: float, best: dict[str, Any],
                  s_per_step: float, val_s: float, elapsed_s: float) -> str:
    """The line ``fit`` logs after each validation: where the seed is, its selection metric now and
    at its best, and the time per step, per validation and so far; the time left is an upper bound
    (every step of the budget; the plateau rule may stop the seed earlier)."""
    left = (max_steps - step) * s_per_step
    return (f"seed {seed}: step {step} of {max_steps}, {metric} {value:.4f} (best {best['value']:.4f} at step "
            f"{best['step']}), {s_per_step:.3f} s/step, validation {val_s:.1f} s, {elapsed_s / 60:.1f} min so far, "
            f"up to ~{left / 60:.0f} min of steps left")


def validation_steps(cfg: TrainConfig) -> list[int]:
    """The steps after which training validates: every ``val_every_steps`` and the last (0 alone
    when ``max_steps`` is 0)."""
    if cfg.max_steps == 0:
        return [0]
    steps = list(range(cfg.val_every_steps, cfg.max_steps + 1, cfg.val_every_steps))
    return steps if steps and steps[-1] == cfg.max_steps else steps + [cfg.max_steps]


def validate(model: Predictor, w: Windows, cfg: TrainConfig, *, protocol: str, split: str, seed: int,
             visual: Any = None) -> dict[str, float]:
    """Best-of-N ADE/FDE (and counts) of ``w``'s targets, sampled with the same seed of ``seed`` at
    every validation."""
    device = resolve_device(cfg.device, "train.device")
    samples = sample_targets(
        model, w, protocol, cfg.val_n_samples, cfg.batch_size, derive_seed(seed, PURPOSE_VALIDATE), device,
        visual=visual,
    )  # (N, T, pred_len, 2)  (no progress bar: fit logs one progress line per validation)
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
        opt = model.configure_optimizers(cfg)
    else:
        params = [p for p in model.parameters() if p.requires_grad]
        opt = torch.optim.Adam(params, lr=cfg.lr) if params else None
    for o in _optimizer_list(opt):  # the schedule's reference (restored with the optimiser state on resume)
        for group in o.param_groups:
            group["initial_lr"] = group["lr"]
    return opt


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


def windows_per_step(n_windows: int, cfg: TrainConfig) -> int:
    """Windows of one step's (global) batch: ``train.batch_size`` capped by the split."""
    return min(n_windows, cfg.batch_size)


def batches_per_pass(n_windows: int, cfg: TrainConfig) -> int:
    """Full batches per pass over the training windows (the partial last one is left out)."""
    per = windows_per_step(n_windows, cfg)
    return n_windows // per if per else 0


def step_windows(n_windows: int, cfg: TrainConfig, seed: int, step: int) -> np.ndarray:
    """The window ids of step ``step``'s batch (module docstring): batch ``step mod B`` of the
    permutation drawn from ``(seed, step div B)``."""
    per, b = windows_per_step(n_windows, cfg), batches_per_pass(n_windows, cfg)
    order = np.random.default_rng((seed, step // b)).permutation(n_windows)
    i = step % b
    return order[i * per:(i + 1) * per]


def selection_subset(w: Windows, cfg: TrainConfig, seed: int) -> np.ndarray | None:
    """The sorted window ids model selection validates on (``train.val_max_windows`` drawn once
    from ``seed``: the same at every validation and after a resume), None for all windows."""
    if cfg.val_max_windows is None or cfg.val_max_windows >= w.n_windows:
        return None
    rng = np.random.default_rng(derive_seed(seed, PURPOSE_VAL_SUBSET))
    return np.sort(rng.choice(w.n_windows, size=cfg.val_max_windows, replace=False))


@dataclass
class _Distributed:
    """What ``train_steps`` needs to train one rank of a process group (``pvi.train.distributed``)."""

    world: World
    loss_module: torch.nn.Module | None  # the DDP-wrapped ``LossModule`` (models without the hook)
    grad_sync: GradSync | None  # hook models: the optimisers' gradient sync


def train_steps(model: Predictor, opt: Optimizers | None, w: Windows, cfg: TrainConfig, *, protocol: str, seed: int,
                first: int, last: int, ddp: _Distributed | None = None, visual: Any = None) -> dict[str, float]:
    """Steps ``first .. last - 1``; returns the mean over them of each loss term as ``train/<term>``
    (under ``ddp``: this rank's shard of every batch, terms combined over the ranks)."""
    device = resolve_device(cfg.device, "train.device")
    model.train()
    sums: dict[str, float] = {}
    counts: dict[str, int] = {}  # steps that returned each term (a hook may return some terms on some steps only)
    hook = getattr(model, "training_step", None)
    for step in range(first, last):
        ids = step_windows(w.n_windows, cfg, seed, step)
        if ddp is not None:
            ids = np.array_split(ids, ddp.world.world_size)[ddp.world.rank]
        batch = Batch.from_windows(w, protocol, ids, visual=visual).to(device)
        weight = 1.0  # this rank's share of the global batch
        apply_lr_schedule(opt, cfg, step)
        if ddp is not None:
            weight = shard_weight(int(batch.is_target.sum()), device)
            if ddp.grad_sync is not None:
                ddp.grad_sync.scale = weight * ddp.world.world_size
        if hook is not None:
            terms = hook(batch, opt, step)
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
            counts[k] = counts.get(k, 0) + 1
    if ddp is not None:
        sums = all_reduce_sums(sums, device)
    return {f"train/{k}": v / counts[k] for k, v in sorted(sums.items())}


def _setup_distributed(model: Predictor, opt: Optimizers | None, train_w: Windows, cfg: TrainConfig) -> _Distributed | None:
    """None in a single process; else the DDP wrapper or the hook models' gradient sync."""
    wd = world()
    if wd.world_size == 1:
        return None
    check_shardable(windows_per_step(train_w.n_windows, cfg), cfg.batch_size, wd.world_size)
    if opt is None:  # nothing to synchronise (e.g. the CV baselines)
        return _Distributed(wd, None, None)
    if hasattr(model, "training_step"):
        return _Distributed(wd, None, GradSync(_optimizer_list(opt)))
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
    keep_checkpoint: bool = False,
) -> FitResult:
    """Train ``model`` (seeded and built by the caller), select, write ``<out_dir>/model.pt``.

    ``stop_after=k`` stops at the first validation at or after step k without finishing (as if
    killed): the checkpoint stays and a later call resumes.  ``extra`` (JSON-able) is stored in the
    checkpoint (e.g. the MLflow run id).  ``checkpoint_dir`` (default ``out_dir``) holds
    ``checkpoint.pt``; under ``dvc repro`` it must be a folder DVC does not delete before the stage
    runs (``pipeline/train.py --checkpoints``).  ``visual``: the run's
    ``pvi.data.features.VisualFeatures`` (None for visual none).  ``keep_checkpoint``: leave the
    final checkpoint (it then holds the finished state: a later call with the same fingerprint only
    rewrites ``model.pt`` from it, without training) for the caller to remove.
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
    if cfg.max_steps > 0 and batches_per_pass(train_w.n_windows, cfg) == 0:
        raise ValueError(f"train: no training window to take {cfg.max_steps} steps on")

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
        done, best, history = int(ckpt["step"]), ckpt["best"], list(ckpt["history"])
        elapsed = float(ckpt["wall_time_s"])
        log.info("%s: resuming after step %d of %d", ckpt_path, done, cfg.max_steps)
    else:
        done, best, history, elapsed = 0, None, [], 0.0
    ddp = _setup_distributed(model, opt, train_w, cfg)
    main = ddp is None or ddp.world.is_main
    t0 = time.perf_counter()

    def validate_all() -> dict[str, float]:  # under DDP: rank 0's metrics on every rank
        metrics = (validate(model, select_w, cfg, protocol=protocol, split=select_split, seed=seed, visual=visual)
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
            best = {"step": step, "value": value, "state": copy.deepcopy(model.state_dict())}

    def record(step: int, metrics: dict[str, float]) -> None:
        history.append({"step": step, **metrics})
        log_fn(metrics, step)

    warm_until = max(cfg.min_steps, model_warmup_steps(model), cfg.lr_warmup_steps if cfg.lr_schedule != "release" else 0)

    def plateaued() -> bool:
        values = [h.get(metric, math.nan) for h in history]
        return done >= warm_until and plateau_reached(values, cfg.plateau_patience, cfg.plateau_min_rel_improvement)

    stopped = plateaued()
    pending = [s for s in validation_steps(cfg) if s > done or not history]
    for step in pending:
        if stopped:
            break
        if stop_after is not None and done >= stop_after and history:
            return FitResult(False, done, best["step"] if best else -1, best["value"] if best else math.nan, metric,
                             False, elapsed + time.perf_counter() - t0, history)
        t_seg, first = time.perf_counter(), done
        metrics = train_steps(model, opt, train_w, cfg, protocol=protocol, seed=seed, first=done, last=step, ddp=ddp,
                              visual=visual) if step > done else {}
        t_val = time.perf_counter()
        done = step
        metrics.update(validate_all())
        record(step, metrics)
        consider(step, metrics)
        stopped = plateaued()
        if main:
            log.info("%s", progress_line(seed, done, cfg.max_steps, metric, metrics.get(metric, math.nan), best,
                                         (t_val - t_seg) / max(done - first, 1), time.perf_counter() - t_val,
                                         elapsed + time.perf_counter() - t0))
        if stopped and done < cfg.max_steps and main:
            log.info("plateau at step %d: %s improved by <= %g over the last %d validations; stopping (budget %d)",
                     done, metric, cfg.plateau_min_rel_improvement, cfg.plateau_patience, cfg.max_steps)
        save({
            "fingerprint": fingerprint, "step": done, "model": model.state_dict(),
            "optimizer": _optimizer_state(opt), "rng": get_rng_state(), "best": best, "history": history,
            "wall_time_s": elapsed + time.perf_counter() - t0, "extra": dict(extra or {}),
        }, ckpt_path)

    assert best is not None
    wall = elapsed + time.perf_counter() - t0
    model.load_state_dict(best["state"])
    save(best["state"], out_dir / MODEL_FILE)
    if main and not keep_checkpoint:
        ckpt_path.unlink(missing_ok=True)
    if ddp is not None:
        if ddp.grad_sync is not None:
            ddp.grad_sync.remove()
        barrier()  # no rank returns before rank 0 wrote model.pt
    if main:
        log.info("selected step %d (%s = %.4f) after %d steps (%s); wrote %s", best["step"], metric, best["value"],
                 done, "plateaued" if stopped else "step budget", out_dir / MODEL_FILE)
    return FitResult(True, done, int(best["step"]), float(best["value"]), metric, bool(stopped), wall, history)
