"""One training run of the train/evaluate matrix (``train@<dataset>-<run>``), logged to MLflow.

``train_run`` resolves the run's params (``runs.<run>`` -> method, pp, pv, visual, model hparams,
optional ``train`` overrides of params ``train``), loads the windows and splits once, and trains
and selects (``pvi.train.loop.fit``) once per seed of ``train.seeds``: ``train.parallel_seeds``
at a time, each in a spawned worker process with ``train.threads`` torch threads (1, or a run
without optimisation steps: one after the other in this process; seeds are independent, so a seed's weights do not depend on how many
train at once, only on the thread count); seed k writes ``<out>/seed_<k>/model.pt`` and ``<out>/seed_<k>/config.json``
(``seed_dirs`` lists them).  Each seed is one MLflow run ``<dataset>/<method>[+variant]``
(``tracking.run_name``; stage ``train``, tag ``seed``) with the budget it used: metrics ``steps``,
``wall_time_s``, ``plateaued`` (1/0; also a tag) and ``selected_step``.  Everything random in a
seed's training (initial weights, data order, validation subset and samples) is drawn from that
seed; params ``seed`` seeds the data stages.

Resume: seed k checkpoints into ``<checkpoints>/seed_<k>/``; a finished seed keeps its final
checkpoint until every seed is done, so a run killed during seed k+1 (and its output folder
deleted by ``dvc repro``) restores seeds 0..k without training them again and resumes seed k+1;
a resumed seed continues the MLflow run it started (its id is kept in the checkpoint).  Launched
by ``torchrun`` with several processes, every rank trains its shard and only rank 0 logs to MLflow
and writes config.json (``pvi.train.distributed``); the seeds then train one after the other, as
they do under ``stop_after`` (a testing aid counting the steps of the whole stage).
"""
from __future__ import annotations

import json
import logging
import math
import multiprocessing
import os
from concurrent.futures import ProcessPoolExecutor
from concurrent.futures.process import BrokenProcessPool
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import torch

from pvi.data.features import BEV_FILES, SOURCE_ROW, VisualFeatures
from pvi.data.windows import Windows
from pvi.models import build_model
from pvi.models.base import PROTOCOLS, config_from_dict, feature_names
from pvi.params import params_hash
from pvi.train import tracking
from pvi.train.distributed import process_group
from pvi.train.loop import (
    CHECKPOINT, MODEL_FILE, SELECTION_SPLIT, FitResult, TrainConfig, fit, peek_checkpoint, resolve_train_config,
)
from pvi.train.seeding import PURPOSE_INIT, derive_seed, seed_everything

log = logging.getLogger(__name__)

CONFIG_FILE = "config.json"
# What a pipeline script reports as one error line (bad input files, params or MLflow state).
DATA_ERRORS = (FileNotFoundError, ValueError, KeyError, LookupError)

SPLITS = ("train", "val", "test")
# The params keys each stage reads (dvc.yaml); a run's ``params_hash`` tag hashes exactly these.
# (Training draws everything random from the seeds of ``train.seeds``; ``seed`` seeds the data
# stages and the evaluate stage's NLL subset.)
STAGE_PARAMS = {"train": ("protocol", "train"), "evaluate": ("seed", "protocol", "evaluate")}


@dataclass
class RunSpec:
    """params ``runs.<run>``."""

    method: str
    pp: bool
    pv: bool
    visual: str
    model: dict[str, Any] = field(default_factory=dict)
    train: dict[str, Any] = field(default_factory=dict)  # overrides of params ``train``


# params sections holding runs: visual_runs (camera / lidar) on visual_datasets and scene_runs (SoPhie's
# scene raster) on every dataset train / evaluate with the render stage's features (dvc.yaml)
RUN_SECTIONS = ("runs", "visual_runs", "scene_runs")


def run_section(params: dict[str, Any], run: str) -> str:
    """``runs``, ``visual_runs`` or ``scene_runs``: the params section that defines run ``run``."""
    for section in RUN_SECTIONS:
        if run in (params.get(section) or {}):
            return section
    known = sorted(r for section in RUN_SECTIONS for r in (params.get(section) or {}))
    raise ValueError(f"params.yaml: run {run!r} not found in {' or '.join(RUN_SECTIONS)} (known: {', '.join(known)})")


def run_spec(params: dict[str, Any], run: str) -> RunSpec:
    section = run_section(params, run)
    return config_from_dict(RunSpec, params[section][run], owner=f"{section}.{run}")


def stage_params(params: dict[str, Any], stage: str, run: str) -> dict[str, Any]:
    """The params subtree stage ``stage`` of run ``run`` depends on (its ``params_hash``)."""
    out = {k: params[k] for k in STAGE_PARAMS[stage]}
    section = run_section(params, run)
    out[f"{section}.{run}"] = params[section][run]
    return out


def bev_frame_of(spec: RunSpec) -> str:
    """The BEV a visual run reads (its model's ``bev_frame``: ``ego``, the default, or ``north``)."""
    return str(spec.model.get("bev_frame", "ego"))


def load_visual(spec: RunSpec, run: str, features_dir: str | Path | None) -> VisualFeatures | None:
    """The run's visual features (None for ``visual: none``); an error when they are needed and
    not given, or given to a run without visual input."""
    if spec.visual == "none":
        if features_dir is not None:
            raise ValueError(f"runs.{run}: visual none, but a features folder was given ({features_dir})")
        return None
    if features_dir is None:
        raise ValueError(f"runs.{run}: visual {spec.visual!r} needs the render stage's features (--features DIR)")
    feats = VisualFeatures.load(features_dir, spec.visual, bev_frame_of(spec))
    # raster channels the model is built for: taken from the data (and recorded in config.json's cfg)
    for modality, field_name, file, have in (("lidar", "bev_channels", BEV_FILES[bev_frame_of(spec)], feats.bev_channels),
                                             ("scene", "scene_channels", "scene.npy", feats.scene_channels)):
        if modality not in feats.modalities:
            continue
        want = spec.model.get(field_name)
        if want is None:
            spec.model = {**spec.model, field_name: have}
        elif want != have:
            raise ValueError(f"{Path(features_dir) / file}: {have} channels, runs.{run}.model.{field_name} is {want}")
    return feats


def check_protocol(protocol: str) -> str:
    if protocol not in PROTOCOLS:
        raise ValueError(f"params.yaml: protocol {protocol!r} unknown (known: {', '.join(PROTOCOLS)})")
    return protocol


def read_splits(path: str | Path) -> pd.DataFrame:
    """The splits table (sequence, split), checked."""
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"{path}: splits file not found (run the split stage)")
    df = pd.read_parquet(path)
    for col in ("sequence", "split"):
        if col not in df.columns:
            raise ValueError(f"{path}: column {col!r} missing (have: {list(df.columns)})")
    bad = sorted(set(df["split"].astype(str)) - set(SPLITS))
    if bad:
        raise ValueError(f"{path}: field 'split' has unknown values {bad} (known: {', '.join(SPLITS)})")
    dup = df["sequence"][df["sequence"].duplicated()]
    if len(dup):
        raise ValueError(f"{path}: field 'sequence' repeats {sorted(map(str, dup.unique()))[:5]}")
    return df


def load_split(windows_dir: str | Path, splits_path: str | Path, split: str, protocol: str) -> Windows:
    """The windows of ``split``, checked for the protocol's features and finite targets; its
    ``agents`` table gains ``source_row`` (the row in the full windows arrays, which the visual
    features are keyed on)."""
    w = Windows.load(windows_dir, mmap=True)
    w.agents[SOURCE_ROW] = np.arange(w.n_agents, dtype=np.int64)
    missing = [f for f in feature_names(protocol) if f not in w.feats]
    if missing:
        raise ValueError(f"{windows_dir}: features {missing} missing for protocol {protocol!r} (extract.protocols)")
    part = w.split(split, read_splits(splits_path))
    tgt = part.is_target
    for name in ("fut", "hist"):
        if not np.isfinite(getattr(part, name)[tgt]).all():
            raise ValueError(f"{windows_dir}: field {name!r} is not finite for target agents of split {split!r}")
    log.info("%s: split %s: %d windows, %d targets", windows_dir, split, part.n_windows, int(tgt.sum()))
    return part


def write_json(path: Path, obj: Any) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(obj, indent=1, sort_keys=True) + "\n")


SEED_DIR = "seed_{}"


def seed_dirs(model_dir: str | Path) -> list[tuple[int, Path]]:
    """``(seed, folder)`` of every trained seed of a run's model folder, by seed; an error when
    there is none (e.g. a model folder of the layout before seeds)."""
    model_dir = Path(model_dir)
    found = []
    for p in model_dir.glob(SEED_DIR.format("*")):
        tail = p.name.removeprefix(SEED_DIR.format(""))
        if p.is_dir() and tail.lstrip("-").isdigit():
            found.append((int(tail), p))
    if not found:
        raise FileNotFoundError(f"{model_dir}: no {SEED_DIR.format('<k>')}/ folder (run the train stage)")
    return sorted(found)


@dataclass
class SeedJob:
    """What training one seed of a run needs (picklable: the job a worker process gets when seeds
    train in parallel, ``train.parallel_seeds``)."""

    spec: RunSpec
    protocol: str
    cfg: TrainConfig
    base: dict[str, Any]  # the run's config.json without the seed
    windows_dir: str
    splits_path: str
    features_dir: str | None
    out_dir: Path
    ckpt_root: Path


def train_run(
    dataset: str,
    run: str,
    windows_dir: str | Path,
    splits_path: str | Path,
    out_dir: str | Path,
    params: dict[str, Any],
    stop_after: int | None = None,
    checkpoint_dir: str | Path | None = None,
    features_dir: str | Path | None = None,
) -> list[FitResult]:
    """Train run ``run`` on ``dataset`` once per seed of ``train.seeds`` (module docstring); one
    ``FitResult`` per seed trained.  ``stop_after`` simulates a kill at the first validation after
    that many optimiser steps of the whole stage (every seed's steps counted; the results end with
    the unfinished seed; the seeds then train one after the other).
    ``checkpoint_dir`` (default ``out_dir``) holds the resumable checkpoints; ``features_dir``: the
    render stage's folder, for runs whose ``visual`` is not none."""
    out_dir = Path(out_dir)
    ckpt_root = Path(checkpoint_dir) if checkpoint_dir is not None else out_dir
    spec = run_spec(params, run)
    protocol = check_protocol(params["protocol"])
    cfg = resolve_train_config(params["train"], spec.train)
    select_split = SELECTION_SPLIT[protocol]
    train_w = load_split(windows_dir, splits_path, "train", protocol)
    select_w = load_split(windows_dir, splits_path, select_split, protocol)
    visual = load_visual(spec, run, features_dir)
    base = {
        "dataset": dataset, "run": run, "method": spec.method, "cfg": spec.model, "pp": spec.pp, "pv": spec.pv,
        "visual": spec.visual, "protocol": protocol, "dt": train_w.dt,
        "obs_len": train_w.obs_len, "pred_len": train_w.pred_len, "train": asdict(cfg),
        "data_hash": tracking.data_hash(windows_dir, splits_path, features_dir),
        "params_hash": params_hash(stage_params(params, "train", run)),
    }
    job = SeedJob(spec, protocol, cfg, base, str(windows_dir), str(splits_path),
                  None if features_dir is None else str(features_dir), out_dir, ckpt_root)
    results: list[FitResult] = []
    with process_group(cfg.device) as wd:
        # no optimisation (max_steps 0: the CV baselines, validated once per seed): worker start-ups would
        # cost 20x the work (docs/performance.md "Threads and parallel seeds"), so the seeds run here
        parallel = min(cfg.parallel_seeds, len(cfg.seeds)) if cfg.max_steps > 0 else 1
        if parallel > 1 and wd.world_size == 1 and stop_after is None:
            tracking.setup_experiment()  # once, before the workers log to it
            results = _train_parallel(job, parallel)
        else:
            if parallel > 1:
                log.info("train.parallel_seeds %d: the seeds train one after the other (%s)", parallel,
                         "torchrun" if wd.world_size > 1 else "--stop-after-steps")
            threads_before = torch.get_num_threads()
            if cfg.threads is not None:
                torch.set_num_threads(cfg.threads)
            try:
                for seed in cfg.seeds:
                    remaining = None if stop_after is None else stop_after - sum(r.steps_done for r in results)
                    result = train_seed(job, seed, (train_w, select_w, visual), stop_after=remaining, main=wd.is_main)
                    results.append(result)
                    if not result.finished:
                        return results
            finally:
                torch.set_num_threads(threads_before)  # the caller's setting (e.g. a test process) is left alone
        if wd.is_main:  # every seed is done: the finished checkpoints are no longer needed
            for seed in cfg.seeds:
                (ckpt_root / SEED_DIR.format(seed) / CHECKPOINT).unlink(missing_ok=True)
    return results


def train_seed(job: SeedJob, seed: int, data: tuple[Windows, Windows, VisualFeatures | None], *,
               stop_after: int | None = None, main: bool = True) -> FitResult:
    """Train one seed of the run (``main`` False: a torchrun rank > 0, which trains its shard and
    neither logs nor writes config.json)."""
    train_w, select_w, visual = data
    config = {**job.base, "seed": seed}
    seed_out, seed_ckpt = job.out_dir / SEED_DIR.format(seed), job.ckpt_root / SEED_DIR.format(seed)
    # the seed's training does not depend on the other seeds, nor on how many train at once:
    # neither is part of its fingerprint
    fingerprint = params_hash({**config, "train": {k: v for k, v in job.base["train"].items()
                                                   if k not in ("seeds", "parallel_seeds")}})
    seed_everything(derive_seed(seed, PURPOSE_INIT))  # before building: the initial weights are seeded
    model = build_model(job.spec.method, job.spec.model, job.spec.pp, job.spec.pv, job.spec.visual)
    model.set_precision(job.cfg.precision)
    select_split = SELECTION_SPLIT[job.protocol]
    if not main:  # torchrun rank > 0: trains its shard; rank 0 logs and writes (pvi.train.distributed)
        return fit(model, train_w, select_w, job.cfg, protocol=job.protocol, select_split=select_split, seed=seed,
                   out_dir=seed_out, fingerprint=fingerprint, stop_after=stop_after,
                   checkpoint_dir=seed_ckpt, visual=visual, keep_checkpoint=True)
    return _fit_logged(model, train_w, select_w, job.cfg, config, seed_out, fingerprint, stop_after, seed_ckpt, visual)


class SeedProcessDied(RuntimeError):
    """A seed's worker process ended without a Python error (killed from outside, e.g. out of memory)."""


def process_threads(cfg: TrainConfig, parallel: int) -> int:
    """torch threads of each of ``parallel`` training processes: ``train.threads``, else this
    process's CPUs shared out (at least 1)."""
    if cfg.threads is not None:
        return cfg.threads
    cpus = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
    return max(1, cpus // parallel)


def _train_parallel(job: SeedJob, parallel: int) -> list[FitResult]:
    """Every seed of ``job`` in a pool of ``parallel`` worker processes (spawned: a fresh
    interpreter each, no forked OpenMP state); results in the order of ``train.seeds``.  A worker's
    error is raised here (the other seeds already running finish or fail on their own)."""
    threads = process_threads(job.cfg, parallel)
    log.info("training seeds %s, %d at a time (one process each, %d torch thread%s)", job.cfg.seeds, parallel,
             threads, "" if threads == 1 else "s")
    ctx = multiprocessing.get_context("spawn")
    with ProcessPoolExecutor(max_workers=parallel, mp_context=ctx, initializer=_worker_init,
                             initargs=(threads, logging.getLogger().getEffectiveLevel())) as pool:
        futures = [pool.submit(_worker_train_seed, job, seed) for seed in job.cfg.seeds]
        try:
            return [f.result() for f in futures]
        except BrokenProcessPool:
            raise SeedProcessDied(
                f"a training process of seeds {list(job.cfg.seeds)} ({parallel} at a time) ended abruptly, without a "
                "Python error: killed from outside, most often by the system for want of memory (memory grows "
                "with the agents per window: docs/performance.md 'Memory against the density of the data'). Set "
                "train.parallel_seeds to 1 (the same weights per seed) or free memory; run the stage again to "
                "resume from its checkpoints") from None


_WORKER_DATA: tuple[Windows, Windows, VisualFeatures | None] | None = None  # a worker serves one job


def _worker_init(threads: int, level: int) -> None:
    """A seed worker process: its torch threads, logging like pipeline/train.py, and (Linux) a
    SIGTERM when the stage process dies, so no orphan keeps writing checkpoints."""
    torch.set_num_threads(threads)
    logging.basicConfig(level=level, format="%(levelname)s %(name)s[worker]: %(message)s")
    try:
        import ctypes
        import signal

        ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG
    except (OSError, AttributeError):
        pass


def _worker_train_seed(job: SeedJob, seed: int) -> FitResult:
    """One seed in a worker process (of the pool of one ``train_run``: every seed it gets is of the
    same job); the splits (memory-mapped) and visual features are loaded once per worker."""
    global _WORKER_DATA
    if _WORKER_DATA is None:
        train_w = load_split(job.windows_dir, job.splits_path, "train", job.protocol)
        select_w = load_split(job.windows_dir, job.splits_path, SELECTION_SPLIT[job.protocol], job.protocol)
        visual = None if job.spec.visual == "none" else VisualFeatures.load(job.features_dir, job.spec.visual,
                                                                            bev_frame_of(job.spec))
        _WORKER_DATA = (train_w, select_w, visual)
    return train_seed(job, seed, _WORKER_DATA)


def _fit_logged(model: Any, train_w: Windows, select_w: Windows, cfg: Any, config: dict[str, Any],
                out_dir: Path, fingerprint: str, stop_after: int | None, checkpoint_dir: Path,
                visual: VisualFeatures | None) -> FitResult:
    """``fit`` inside the seed's MLflow run (started, or continued after a resume; left alone when
    a finished checkpoint of an already logged run is restored); writes config.json."""
    import mlflow

    protocol, seed = config["protocol"], config["seed"]
    select_split = SELECTION_SPLIT[protocol]
    experiment_id = tracking.setup_experiment()
    resume = peek_checkpoint(checkpoint_dir, fingerprint) or {}
    run_id = resume.get("mlflow_run_id")
    if run_id and not tracking.run_exists(run_id):
        log.warning("checkpoint's MLflow run %s is not in %s; logging to a new run", run_id, tracking.tracking_uri())
        run_id = None
    if run_id and tracking.run_status(run_id) == "FINISHED":  # a finished seed of a killed stage: restore only
        result = fit(model, train_w, select_w, cfg, protocol=protocol, select_split=select_split, seed=seed,
                     out_dir=out_dir, fingerprint=fingerprint, checkpoint_dir=checkpoint_dir, visual=visual,
                     keep_checkpoint=True)
        write_json(out_dir / CONFIG_FILE, finished_config(config, result))
        log.info("seed %d: restored from its finished checkpoint (MLflow run %s)", seed, run_id)
        return result
    active = mlflow.start_run(run_id=run_id, experiment_id=experiment_id, run_name=tracking.run_name(config))
    try:
        mlflow.set_tags(tracking.run_tags(config, stage="train", params_hash=config["params_hash"]))
        mlflow.log_params(tracking.flatten(config))
        mlflow.log_param("n_trainable", model.n_trainable)
        result = fit(
            model, train_w, select_w, cfg, protocol=protocol, select_split=select_split, seed=seed,
            out_dir=out_dir, fingerprint=fingerprint, extra={"mlflow_run_id": active.info.run_id},
            log_fn=lambda metrics, step: mlflow.log_metrics(metrics, step=step), stop_after=stop_after,
            checkpoint_dir=checkpoint_dir, visual=visual, keep_checkpoint=True,
        )
        if result.finished:
            write_json(out_dir / CONFIG_FILE, finished_config(config, result))
            mlflow.log_metrics({"selected_step": result.best_step, "steps": result.steps_done,
                                "wall_time_s": round(result.wall_time_s, 3), "plateaued": float(result.plateaued)})
            mlflow.set_tag("plateaued", str(result.plateaued).lower())
            mlflow.log_artifact(str(out_dir / CONFIG_FILE))
            mlflow.log_artifact(str(out_dir / MODEL_FILE))
            log.info("seed %d: %d steps (%s), wrote %s and %s (MLflow run %s)", seed, result.steps_done,
                     "plateaued" if result.plateaued else "step budget", out_dir / MODEL_FILE, out_dir / CONFIG_FILE,
                     active.info.run_id)
    except BaseException as exc:
        mlflow.end_run(status="FAILED" if isinstance(exc, Exception) else "KILLED")
        raise
    mlflow.end_run(status="FINISHED" if result.finished else "KILLED")
    return result


def finished_config(config: dict[str, Any], result: FitResult) -> dict[str, Any]:
    """config.json of a finished seed: the run's config plus what training did (deterministic:
    no wall time, which is in MLflow only)."""
    value = round(result.best_value, 6) if math.isfinite(result.best_value) else None
    return {**config, "selection": {"metric": result.select_metric, "step": result.best_step, "value": value},
            "steps_done": result.steps_done, "plateaued": result.plateaued}
