"""One evaluation run (``evaluate@<dataset>-<run>``): test-split metrics of every seed, to JSON,
a per-target parquet and MLflow.

For every seed of the model folder (``<model>/seed_<k>/config.json`` + ``model.pt``, loaded with
``weights_only=True``; ``pvi.train.runs.seed_dirs``):

* Best-of-N: max(``evaluate.n_samples``) samples per test target, drawn with a seed derived from
  the training seed (the smaller N use the first samples);
* KDE NLL: a separate pass of ``evaluate.nll_n_samples`` samples (Trajectron++ publishes 2000) on
  the test windows of ``evaluate.nll_max_windows`` (a seeded subset drawn from params ``seed``, the
  same for every run and seed on the same test data; None: every window), sampled in batches of at
  most ``evaluate.nll_batch_targets`` targets (whole windows), so memory stays bounded at
  N = 2000; targets outside the subset have no NLL;
* every metric of ``pvi.metrics.aggregate`` (prefix ``test``), per seed.

Written: the metrics JSON (DVC metrics; sorted keys, floats rounded to 1e-4): every ``test/...``
metric as the MEAN over seeds, ``seed_std`` (the sample standard deviation over seeds of every
metric, with two or more seeds), ``seeds``, the ``data_hash`` / ``params_hash`` the report uses to
find the MLflow runs, and the identity fields ``run``, ``train_dataset``, ``eval_dataset``,
``experiment``, ``targets`` (the parquet's file name).  The per-target parquet
(``<json stem>.targets.parquet`` beside the JSON; ``TARGET_KEYS`` identify a target, so two runs
evaluated on the same windows join exactly): one row per (seed, test target) with its Best-of-N
ADE / FDE and KDE NLL; its metadata holds the same hashes.  One MLflow run per seed,
``<dataset>/<method>[+variant]`` (``tracking.run_name``, stage ``evaluate``, tag ``seed``), with
that seed's metrics, the train run's tags plus ``train_run_id`` (the latest finished train run of
that seed with the same data and train params, or ``unknown``) and the experiment tags
``experiment`` / ``train_dataset`` / ``eval_dataset``.

Experiments (issue 5, section 2; README "Experiments"): ``experiment="in_domain"`` (the
evaluate matrix) requires the test windows to be the data the model was trained on (same
``data_hash``).  ``transfer`` / ``joint`` evaluate a model on another dataset's windows
(``eval_dataset``): the data check is then that the windows have the model's frame step ``dt``
and ``pred_len`` (horizons are in seconds, so in-domain and transfer numbers compare); the
evaluation's ``params_hash`` also covers the experiment's params section.  ``ethucy`` (the
ETH/UCY leave-one-out, ``pvi.experiments.ethucy``) and ``dose`` (the dose-response simulations,
``pvi.experiments.dose``) test on the model's own data like ``in_domain``.
"""
from __future__ import annotations

import json
import logging
import math
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.parquet as pq
import torch

from pvi.data.features import SOURCE_ROW
from pvi.data.windows import Windows
from pvi.metrics import aggregate, per_target_errors, per_target_nll
from pvi.models import build_model, sample_targets
from pvi.models.base import config_from_dict, resolve_precision
from pvi.params import params_hash
from pvi.train import tracking
from pvi.train.loop import MODEL_FILE, resolve_device
from pvi.train.runs import (
    CONFIG_FILE, check_protocol, load_split, load_visual, run_spec, seed_dirs, stage_params, write_json,
)
from pvi.train.seeding import PURPOSE_EVALUATE, PURPOSE_NLL, PURPOSE_NLL_SUBSET, derive_seed

log = logging.getLogger(__name__)

ROUND_DIGITS = 4  # metrics JSON precision (1e-4 m): stable across platforms
IN_DOMAIN = "in_domain"
EXPERIMENTS = (IN_DOMAIN, "transfer", "joint", "ethucy", "dose")  # MLflow tag ``experiment``
SAME_DATA = (IN_DOMAIN, "ethucy", "dose")  # experiments that test on the data the model was trained on
PARAMS_SECTION = {"transfer": "transfer", "joint": "joint", "ethucy": "ethucy_experiment"}
TARGETS_SUFFIX = ".targets.parquet"
# columns of the per-target parquet that identify a target (with ``seed``, a row)
TARGET_KEYS = ("sequence", "frame", "instance")
TARGET_INFO = ("window", SOURCE_ROW, "cls", "closest_approach")
SPREAD_KEY = "seed_std"  # metrics JSON: {metric: std over seeds}
NLL_COUNT = "nll_n_targets"  # targets with a KDE NLL (the NLL subset)
TEST_HASH = "test_data_hash"  # per-target parquet metadata: data_hash of the test windows + splits only


@dataclass
class EvaluateConfig:
    """params ``evaluate``."""

    n_samples: list[int]  # Best-of-N sample counts; max(n_samples) are drawn
    horizons_s: list[float]  # seconds after the last observed frame
    best_of: str  # agent (per-agent minimum) | scene (Social-GAN's scene-joint minimum)
    nll_n_samples: int  # samples the KDE NLL is fitted on (Trajectron++: 2000), a pass of their own
    nll_max_windows: int | None  # KDE NLL on a seeded subset of this many test windows; None: all
    nll_batch_targets: int  # at most this many targets per sampling batch of the NLL pass (memory bound)
    nll_log_pdf_min: float  # KDE log-density clip (Trajectron++: -20)
    distance_bins_m: list[float]  # closest-approach bin edges for the error-vs-distance breakdown
    batch_size: int  # windows per batch
    device: str  # cpu | cuda
    max_sample_rows: int | None = None  # (sample, agent) rows per model.sample call (models.base.sample_targets); None: no bound
    nll_bandwidth_floor_m: float = 0.0  # the KDE kernel's smallest standard deviation (pvi.metrics.kde; 0: none)


def evaluate_config(params: dict[str, Any]) -> EvaluateConfig:
    ecfg = config_from_dict(EvaluateConfig, params["evaluate"], owner="evaluate")
    if ecfg.nll_n_samples < 2:
        raise ValueError(f"evaluate.nll_n_samples: the KDE needs at least 2 samples, got {ecfg.nll_n_samples}")
    if not (ecfg.nll_bandwidth_floor_m >= 0 and math.isfinite(ecfg.nll_bandwidth_floor_m)):
        raise ValueError(f"evaluate.nll_bandwidth_floor_m: a finite number >= 0, got {ecfg.nll_bandwidth_floor_m}")
    if ecfg.max_sample_rows is not None and ecfg.max_sample_rows < 1:
        raise ValueError(f"evaluate.max_sample_rows: must be >= 1 or null, got {ecfg.max_sample_rows}")
    if ecfg.nll_batch_targets < 1 or (ecfg.nll_max_windows is not None and ecfg.nll_max_windows < 1):
        raise ValueError("evaluate.nll_batch_targets / nll_max_windows: must be >= 1 (nll_max_windows: or null)")
    return ecfg


def load_model(model_dir: str | Path, device: torch.device) -> tuple[Any, dict[str, Any]]:
    """The trained model of ``model_dir`` (one seed's folder) and its config.json."""
    model_dir = Path(model_dir)
    cfg_path, weights = model_dir / CONFIG_FILE, model_dir / MODEL_FILE
    for path in (cfg_path, weights):
        if not path.exists():
            raise FileNotFoundError(f"{path}: missing (run the train stage)")
    try:
        config = json.loads(cfg_path.read_text())
    except json.JSONDecodeError as exc:
        raise ValueError(f"{cfg_path}: not valid JSON ({exc})") from exc
    for key in ("method", "cfg", "pp", "pv", "visual", "protocol", "dataset", "run", "seed", "params_hash", "data_hash"):
        if key not in config:
            raise ValueError(f"{cfg_path}: field {key!r} missing")
    model = build_model(config["method"], config["cfg"], config["pp"], config["pv"], config["visual"])
    # evaluated as trained (a bf16 model on a device without native bf16: an error naming the file)
    model.set_precision(resolve_precision(config.get("train", {}).get("precision", "fp32"), device, f"{cfg_path}: train.precision"))
    model.load_state_dict(torch.load(weights, weights_only=True, map_location=device))
    return model.to(device), config


def rounded(metrics: dict[str, float]) -> dict[str, float | int]:
    return {k: (v if isinstance(v, int) else round(float(v), ROUND_DIGITS)) for k, v in metrics.items()}


def targets_path(out_json: str | Path) -> Path:
    """The per-target parquet written beside a metrics JSON."""
    out_json = Path(out_json)
    return out_json.with_name(out_json.stem + TARGETS_SUFFIX)


def nll_windows(w: Windows, ecfg: EvaluateConfig, seed: int) -> np.ndarray:
    """The sorted test windows the KDE NLL is computed on (module docstring)."""
    if ecfg.nll_max_windows is None or ecfg.nll_max_windows >= w.n_windows:
        return np.arange(w.n_windows, dtype=np.int64)
    rng = np.random.default_rng(derive_seed(seed, PURPOSE_NLL_SUBSET))
    return np.sort(rng.choice(w.n_windows, size=ecfg.nll_max_windows, replace=False))


def target_batches(w: Windows, window_ids: np.ndarray, max_targets: int) -> list[np.ndarray]:
    """Consecutive runs of ``window_ids`` with at most ``max_targets`` targets each (a window with
    more is a batch of its own; windows without targets are left out)."""
    cum = np.concatenate([[0], np.cumsum(np.asarray(w.is_target, dtype=np.int64))])
    per_window = np.diff(cum[np.asarray(w.window_start)])  # (W,) targets per window
    batches, current, count = [], [], 0
    for wid in np.asarray(window_ids, dtype=np.int64):
        n = int(per_window[wid])
        if n == 0:
            continue
        if current and count + n > max_targets:
            batches.append(np.array(current, dtype=np.int64))
            current, count = [], 0
        current.append(int(wid))
        count += n
    if current:
        batches.append(np.array(current, dtype=np.int64))
    return batches


def evaluate_targets(model: Any, w: Windows, protocol: str, ecfg: EvaluateConfig, seed: int, device: torch.device,
                     nll_ids: np.ndarray, visual: Any = None, desc: str = "evaluate") -> dict[str, np.ndarray]:
    """Per-target metrics of one trained seed: ``{name: (T,)}`` over the T targets of ``w`` in row
    order (Best-of-N ADE / FDE of every target; KDE NLL of the targets in ``nll_ids``' windows,
    NaN elsewhere).  ``w`` comes from ``pvi.train.runs.load_split`` (its agents carry ``source_row``)."""
    tgt = np.asarray(w.is_target)
    window = w.agents["window"].to_numpy()
    samples = sample_targets(model, w, protocol, max(ecfg.n_samples), ecfg.batch_size,
                             derive_seed(seed, PURPOSE_EVALUATE), device, desc=desc, visual=visual,
                             max_rows=ecfg.max_sample_rows)  # (N, T, pred_len, 2)
    out = per_target_errors(samples, w.fut[tgt], window[tgt], dt=w.dt, n_samples=ecfg.n_samples,
                            horizons_s=ecfg.horizons_s, best_of=ecfg.best_of,
                            clock_tolerance_steps=w.clock_tolerance_steps)
    del samples
    position = pd.Series(np.arange(int(tgt.sum())), index=w.agents[SOURCE_ROW].to_numpy()[tgt])  # source row -> target
    nll = {f"nll_{h:g}s": np.full(int(tgt.sum()), np.nan) for h in ecfg.horizons_s}
    for i, ids in enumerate(target_batches(w, nll_ids, ecfg.nll_batch_targets)):
        sub = w.select(ids)
        s = sample_targets(model, sub, protocol, ecfg.nll_n_samples, len(ids), derive_seed(seed, PURPOSE_NLL, i), device,
                           visual=visual, max_rows=ecfg.max_sample_rows)  # (nll_n, t, pred_len, 2)
        values = per_target_nll(s, sub.fut[sub.is_target], dt=w.dt, horizons_s=ecfg.horizons_s,
                                log_pdf_min=ecfg.nll_log_pdf_min, clock_tolerance_steps=w.clock_tolerance_steps,
                                bandwidth_floor_m=ecfg.nll_bandwidth_floor_m)
        where = position.loc[sub.agents[SOURCE_ROW].to_numpy()[sub.is_target]].to_numpy()
        for name, v in values.items():
            nll[name][where] = v
    out.update(nll)
    return out


def target_table(w: Windows) -> pd.DataFrame:
    """The identity columns (``TARGET_KEYS`` + ``TARGET_INFO``) of the targets of ``w``, row order."""
    tgt = np.asarray(w.is_target)
    agents = w.agents[tgt].reset_index(drop=True)
    win = w.windows.set_index("window")
    table = pd.DataFrame({
        "sequence": win["sequence"].reindex(agents["window"]).astype(str).to_numpy(),
        "frame": win["frame"].reindex(agents["window"]).to_numpy(dtype=np.int64),
        "instance": agents["instance"].astype(str).to_numpy(),  # nuScenes instances are tokens
        "window": agents["window"].to_numpy(dtype=np.int64),
        SOURCE_ROW: agents[SOURCE_ROW].to_numpy(dtype=np.int64),
        "cls": np.asarray(w.cls)[tgt].astype(np.int64),
        "closest_approach": agents["closest_approach"].to_numpy(dtype=np.float64),
    })
    if table.duplicated(list(TARGET_KEYS)).any():
        raise ValueError(f"test targets are not unique by {TARGET_KEYS}: cannot join per-target errors")
    return table


def combine_seeds(per_seed: dict[int, dict[str, float | int]]) -> dict[str, Any]:
    """The metrics JSON numbers: every metric's mean over seeds (counts must agree) and, with two or
    more seeds, ``seed_std`` (ddof 1)."""
    seeds = sorted(per_seed)
    keys = sorted(set().union(*(m.keys() for m in per_seed.values())))
    out: dict[str, Any] = {}
    spread: dict[str, float] = {}
    for key in keys:
        values = [per_seed[s].get(key) for s in seeds]
        if key.endswith("n_targets"):
            if len(set(values)) != 1:
                raise ValueError(f"{key}: differs between seeds {seeds}: {values}")
            out[key] = values[0]
            continue
        finite = [float(v) for v in values if v is not None and math.isfinite(float(v))]
        if len(finite) != len(seeds):
            continue  # a metric some seed lacks (e.g. a group without NLL targets) is left out
        out[key] = float(np.mean(finite))
        if len(seeds) > 1:
            spread[key] = float(np.std(finite, ddof=1))
    out = rounded(out)
    if spread:
        out[SPREAD_KEY] = rounded(spread)
    return out


def write_targets(path: Path, table: pd.DataFrame, meta: dict[str, str]) -> None:
    """The per-target parquet, its identity fields (hashes, run) in the file's key-value metadata."""
    path.parent.mkdir(parents=True, exist_ok=True)
    t = pa.Table.from_pandas(table, preserve_index=False)
    t = t.replace_schema_metadata({**(t.schema.metadata or {}), b"pvi": json.dumps(meta, sort_keys=True).encode()})
    pq.write_table(t, path)


def read_targets(path: str | Path) -> tuple[pd.DataFrame, dict[str, str]]:
    """A per-target parquet and its identity metadata (errors name the file)."""
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"{path}: per-target errors missing (re-run the evaluate stage)")
    t = pq.read_table(path)
    raw = (t.schema.metadata or {}).get(b"pvi")
    if raw is None:
        raise ValueError(f"{path}: no pvi metadata (not written by the evaluate stage)")
    df = t.to_pandas()
    missing = [c for c in ("seed", *TARGET_KEYS) if c not in df.columns]
    if missing:
        raise ValueError(f"{path}: columns {missing} missing")
    return df, json.loads(raw)


def evaluate_run(
    dataset: str,
    run: str,
    model_dir: str | Path,
    windows_dir: str | Path,
    splits_path: str | Path,
    out_json: str | Path,
    params: dict[str, Any],
    experiment: str = IN_DOMAIN,
    eval_dataset: str | None = None,
    features_dir: str | Path | None = None,
) -> dict[str, Any]:
    """Evaluate every seed of run ``run`` trained on ``dataset`` on the test split of
    ``windows_dir`` (dataset ``eval_dataset``, default ``dataset``); returns what was written to
    ``out_json``.  ``features_dir``: the render stage's folder, for runs whose ``visual`` is not none."""
    import mlflow

    out_json = Path(out_json)
    if experiment not in EXPERIMENTS:
        raise ValueError(f"experiment {experiment!r} unknown (known: {', '.join(EXPERIMENTS)})")
    eval_dataset = eval_dataset or dataset
    spec = run_spec(params, run)  # checks the run exists in params
    protocol = check_protocol(params["protocol"])
    ecfg = evaluate_config(params)
    device = resolve_device(ecfg.device, "evaluate.device")
    seeds = seed_dirs(model_dir)
    models = {seed: load_model(folder, device) for seed, folder in seeds}
    visual = load_visual(spec, run, features_dir)
    # test_hash: the test targets' identity (windows + splits, without the features a visual run
    # also saw), what the report's paired comparisons check
    test_hash, data_hash = tracking.data_hashes(windows_dir, splits_path, features_dir)
    for seed, folder in seeds:  # the model is the one asked for, trained on this data
        _check_model(models[seed][1], folder, dataset, run, protocol, seed, experiment, data_hash)
    test_w = load_split(windows_dir, splits_path, "test", protocol)
    if experiment not in SAME_DATA:
        for seed, folder in seeds:
            check_transfer_data(models[seed][1], test_w, folder / CONFIG_FILE, windows_dir)
    tgt = test_w.is_target
    if not tgt.any():
        raise ValueError(f"{windows_dir}: the test split of {splits_path} has no target agent")
    if "closest_approach" not in test_w.agents.columns:
        raise ValueError(f"{windows_dir}/agents.parquet: column 'closest_approach' missing")
    nll_ids = nll_windows(test_w, ecfg, int(params["seed"]))
    ids = target_table(test_w)
    closest = ids["closest_approach"].to_numpy()

    hashed = stage_params(params, "evaluate", run)
    if experiment in PARAMS_SECTION:
        section = PARAMS_SECTION[experiment]
        if section not in params:
            raise KeyError(f"params.yaml: section {section!r} missing (experiment {experiment})")
        hashed[section] = params[section]
    eval_hash = params_hash(hashed)

    per_seed: dict[int, dict[str, float | int]] = {}
    tables, configs, times = [], {}, {}
    for seed, _ in seeds:
        t0 = time.perf_counter()
        model, config = models.pop(seed)
        values = evaluate_targets(model, test_w, protocol, ecfg, int(config["seed"]), device, nll_ids, visual=visual,
                                  desc=f"evaluate {dataset}/{run} seed {seed}")
        metrics = aggregate(values, ids["cls"].to_numpy(), prefix="test", closest_approach=closest,
                            distance_bins_m=ecfg.distance_bins_m)
        metrics[f"test/{NLL_COUNT}"] = int(np.isfinite(values[f"nll_{ecfg.horizons_s[-1]:g}s"]).sum())
        per_seed[seed] = rounded(metrics)
        tables.append(pd.concat([pd.DataFrame({"seed": np.full(len(ids), seed, dtype=np.int64)}), ids,
                                 pd.DataFrame({k: v.astype(np.float32) for k, v in values.items()})], axis=1))
        configs[seed], times[seed] = config, time.perf_counter() - t0

    identity = {"run": run, "train_dataset": dataset, "eval_dataset": eval_dataset, "experiment": experiment,
                "data_hash": data_hash, "params_hash": eval_hash}
    result: dict[str, Any] = {**combine_seeds(per_seed), **identity, "seeds": [s for s, _ in seeds],
                              "targets": targets_path(out_json).name}
    write_json(out_json, result)
    write_targets(targets_path(out_json), pd.concat(tables, ignore_index=True), {**identity, TEST_HASH: test_hash})
    log.info("wrote %s and %s (%d seeds, %d targets, KDE NLL on %d of %d test windows with %d samples)", out_json,
             targets_path(out_json).name, len(seeds), int(tgt.sum()), len(nll_ids), test_w.n_windows,
             ecfg.nll_n_samples)

    experiment_id = tracking.setup_experiment()
    for seed, config in configs.items():
        train_run = tracking.find_latest_run(experiment_id, {
            "stage": "train", "dataset": dataset, "run": run, "seed": str(seed), "data_hash": config["data_hash"],
            "params_hash": config["params_hash"],
        })
        tags = tracking.run_tags({**config, "dataset": eval_dataset, "data_hash": data_hash},
                                 stage="evaluate", params_hash=eval_hash)
        tags.update(experiment=experiment, train_dataset=dataset, eval_dataset=eval_dataset)
        tags["train_run_id"] = train_run.info.run_id if train_run else "unknown"
        if train_run is None:
            log.warning("no finished MLflow train run for %s/%s seed %s with data %s: train_run_id=unknown",
                        dataset, run, seed, config["data_hash"])
        name = tracking.run_name(config, dataset=eval_dataset, trained_on=None if experiment in SAME_DATA else dataset)
        with mlflow.start_run(experiment_id=experiment_id, run_name=name, tags=tags) as active:
            mlflow.log_params(tracking.flatten({"evaluate": asdict(ecfg), "cfg": config["cfg"], "seed": seed}))
            mlflow.log_metrics({k: float(v) for k, v in per_seed[seed].items()})
            mlflow.log_metric("eval_wall_time_s", round(times[seed], 3))
            mlflow.log_artifact(str(out_json))
            log.info("MLflow evaluate run %s (seed %s)", active.info.run_id, seed)
    return result


def _check_model(config: dict[str, Any], folder: Path, dataset: str, run: str, protocol: str, seed: int,
                 experiment: str, data_hash: str) -> None:
    """The seed's model is the one asked for, trained on the right data."""
    cfg_path = folder / CONFIG_FILE
    if (config["dataset"], config["run"], config["protocol"]) != (dataset, run, protocol):
        raise ValueError(
            f"{cfg_path}: model of {config['dataset']}/{config['run']} ({config['protocol']}), "
            f"asked to evaluate {dataset}/{run} ({protocol})"
        )
    if int(config["seed"]) != seed:
        raise ValueError(f"{cfg_path}: field 'seed' is {config['seed']}, the folder says {seed}")
    if experiment in SAME_DATA and data_hash != config["data_hash"]:
        raise ValueError(f"{cfg_path}: trained on data {config['data_hash']}, "
                         f"windows/splits now hash to {data_hash} (re-run the train stage)")


def check_transfer_data(config: dict[str, Any], test_w: Any, cfg_path: Path, windows_dir: str | Path) -> None:
    """A model evaluated on other data needs windows at its frame step, observation length and
    prediction length: like with like (a model trained on 10 observed positions and tested on 2
    would be judged on a change of observation, not of data).

    Both frame steps are measured (real clocks drift): they are the same step when over the whole
    predicted horizon they differ by at most the windows' clock tolerance (a fraction of a step)."""
    from pvi.data.windows import same_frame_step

    for key in ("dt", "obs_len", "pred_len"):
        if config.get(key) is None:
            raise ValueError(f"{cfg_path}: field {key!r} missing")
    if int(config["obs_len"]) != int(test_w.obs_len):
        raise ValueError(f"{windows_dir}: windows have obs_len={test_w.obs_len} observed positions, the model of "
                         f"{cfg_path} was trained on obs_len={config['obs_len']} (train it on windows with the test "
                         "windows' observation: dvc.yaml train_transfer_nuscenes, params transfer.extract)")
    if int(config["pred_len"]) != int(test_w.pred_len):
        raise ValueError(f"{windows_dir}: windows have pred_len={test_w.pred_len}, the model of {cfg_path} was "
                         f"trained with pred_len={config['pred_len']} (extract the evaluation data to match)")
    if not same_frame_step(float(config["dt"]), float(test_w.dt), int(test_w.pred_len), test_w.clock_tolerance_steps):
        raise ValueError(f"{windows_dir}: windows have dt={test_w.dt}, the model of {cfg_path} was trained with "
                         f"dt={config['dt']}: more than the clock tolerance of "
                         f"{test_w.clock_tolerance_steps} of a step apart over {test_w.pred_len} steps "
                         f"(resample / extract the evaluation data to match)")
