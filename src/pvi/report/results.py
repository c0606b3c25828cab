"""Evaluation results read back from MLflow (not from the metrics JSON files).

For every dataset folder of ``reports/metrics`` and every run of params ``runs``, the metrics JSON
(a DVC dep, so the report runs after every evaluation) names the ``data_hash``, ``params_hash``
and ``seeds`` of the current evaluation; for each seed the MLflow run used is the latest FINISHED
run tagged ``stage=evaluate`` with that dataset, run, hashes and seed.  The JSON values (means over
seeds) are only cross-checked against the mean of the MLflow runs (a difference is logged as a
warning).  Folders of ``reports/metrics`` that are not a dataset of params ``datasets`` are not
read here: ``transfer/``, ``joint/`` and ``dose/`` hold the experiments of ``collect_experiments`` (the MLflow
runs are the latest FINISHED evaluate runs tagged ``experiment=<folder>`` with the JSON's hashes,
seed and, when the JSON has them, its ``IDENTITY_FIELDS``).

Two long tables (``RESULT_COLUMNS``): ``collect_*`` give one row per MLflow run (seed) and metric;
``aggregate_seeds`` gives one row per evaluation and metric, ``value`` = the mean over its seeds and
``spread`` = their standard deviation.  Every row names its evaluation by ``group``
(``<experiment>:<train dataset>><dataset>/<run>``) and the per-target parquet the evaluate stage
wrote beside the JSON (``targets``, ``pvi.report.intervals``).
"""
from __future__ import annotations

import json
import logging
import math
from pathlib import Path
from typing import Any, Sequence

import pandas as pd

from pvi.train import tracking

log = logging.getLogger(__name__)

CROSS_CHECK_TOL = 1e-4  # the JSON mean is rounded to 1e-4 after averaging the rounded seeds
RESULT_COLUMNS = ["dataset", "run", "method", "pp", "pv", "visual", "metric", "value", "mlflow_run_id",
                  "experiment", "train_dataset", "protocol", "train_run_id", "data_hash", "seed", "group", "targets",
                  "spread", "n_seeds"]
GROUP_KEYS = ["group", "metric"]
IN_DOMAIN = "in_domain"
EXPERIMENTS = ("transfer", "joint", "dose")  # reports/metrics/<experiment>/*.json (dose: pvi.experiments.dose)
PAPER_PROTOCOL_DIR = "paper_protocol"  # reports/metrics/paper_protocol/<dataset>/*.json: found through MLflow tags
NOT_DATASET_DIRS = (*EXPERIMENTS, PAPER_PROTOCOL_DIR)  # folders of reports/metrics that are not a dataset's
# string fields of an experiment's metrics JSON that, when present, also select its MLflow run by tag
# (two joint evaluations of one run trained on different sets share data and params hashes)
IDENTITY_FIELDS = ("train_dataset", "run")


def identity_from_name(experiment: str, stem: str) -> dict[str, str]:
    """Tags ``train_dataset`` / ``run`` of an experiment metrics file from its name, as dvc.yaml names
    them: ``<experiment>/<train set>-<run>.json`` (set names hold no ``-``); older transfer files
    were ``transfer/<run>.json`` (trained on nuScenes).  Fields the JSON holds take precedence."""
    train_set, sep, run = stem.rpartition("-")
    if sep and train_set and run:
        return {"train_dataset": train_set, "run": run}
    if experiment == "transfer":
        return {"run": stem}
    return {}


def group_key(experiment: str, train_dataset: str, dataset: str, run: str) -> str:
    """The name of one evaluation (all its seeds): ``<experiment>:<train dataset>><dataset>/<run>``."""
    return f"{experiment}:{train_dataset}>{dataset}/{run}"


def read_metrics_json(path: Path) -> dict:
    try:
        data = json.loads(path.read_text())
    except json.JSONDecodeError as exc:
        raise ValueError(f"{path}: not valid JSON ({exc})") from exc
    for key in ("data_hash", "params_hash"):
        if not isinstance(data.get(key), str):
            raise ValueError(f"{path}: field {key!r} missing (re-run the evaluate stage)")
    return data


def _rows(found: Any, dataset: str, run: str, experiment: str, targets: str) -> list[list[Any]]:
    """The long-table rows of one MLflow run (one per metric)."""
    t = found.data.tags
    train_dataset = t.get("train_dataset", dataset)
    meta = [experiment, train_dataset, t.get("protocol", ""), t.get("train_run_id", "unknown"), t.get("data_hash", ""),
            int(t.get("seed", 0)), group_key(experiment, train_dataset, dataset, run), targets, math.nan, 1]
    return [[dataset, run, t.get("method", ""), t.get("pp", ""), t.get("pv", ""), t.get("visual", ""), metric, value,
             found.info.run_id, *meta] for metric, value in sorted(found.data.metrics.items())]


def _seed_runs(experiment_id: str, path: Path, data: dict, tags: dict[str, str]) -> list[Any]:
    """The MLflow evaluate run of every seed the metrics JSON lists (an error naming the file when
    one is missing)."""
    seeds = data.get("seeds")
    if not isinstance(seeds, list) or not seeds:
        raise ValueError(f"{path}: field 'seeds' missing (written before seeds existed: re-run the evaluate stage)")
    found = []
    for seed in seeds:
        want = {**tags, "seed": str(seed)}
        run = tracking.find_latest_run(experiment_id, want)
        if run is None:
            raise LookupError(f"{path}: no finished MLflow evaluate run with tags {want} in {tracking.tracking_uri()} "
                              f"(was the store moved? re-run the evaluate stage)")
        found.append(run)
    _cross_check(path, data, found)
    return found


def _targets_of(path: Path, data: dict) -> str:
    name = data.get("targets")
    return str(path.with_name(name)) if isinstance(name, str) else ""


def collect_results(metrics_dir: str | Path, runs: Sequence[str], datasets: Sequence[str] | None = None) -> pd.DataFrame:
    """Long table (``RESULT_COLUMNS``) of every metric of every (dataset, run) from MLflow; only the
    folders named in ``datasets`` (default: every folder but ``NOT_DATASET_DIRS``)."""
    metrics_dir = Path(metrics_dir)
    if not metrics_dir.is_dir():
        raise FileNotFoundError(f"{metrics_dir}: metrics folder not found (run the evaluate stages)")
    experiment_id = tracking.setup_experiment()
    rows = []
    folders = sorted(p for p in metrics_dir.iterdir() if p.is_dir())
    for ds_dir in [p for p in folders if (p.name in datasets if datasets is not None else p.name not in NOT_DATASET_DIRS)]:
        present = [r for r in runs if (ds_dir / f"{r}.json").exists()]
        if not present:
            log.warning("%s: no metrics of any run in params runs; dataset skipped", ds_dir)
            continue
        missing = [r for r in runs if r not in present]
        if missing:
            raise FileNotFoundError(f"{ds_dir}: metrics of runs {missing} missing (run their evaluate stages)")
        for run in runs:
            path = ds_dir / f"{run}.json"
            data = read_metrics_json(path)
            tags = {"stage": "evaluate", "dataset": ds_dir.name, "run": run,
                    "data_hash": data["data_hash"], "params_hash": data["params_hash"]}
            for found in _seed_runs(experiment_id, path, data, tags):
                rows += _rows(found, ds_dir.name, run, IN_DOMAIN, _targets_of(path, data))
    if not rows:
        raise LookupError(f"{metrics_dir}: no evaluation results of runs {list(runs)}")
    return pd.DataFrame(rows, columns=RESULT_COLUMNS)


def collect_experiments(metrics_dir: str | Path) -> pd.DataFrame:
    """Long table of the transfer / joint / dose evaluations (``reports/metrics/<experiment>/*.json``);
    ``dataset`` = the run's ``eval_dataset`` tag; empty when none exist."""
    metrics_dir = Path(metrics_dir)
    experiment_id = tracking.setup_experiment()
    rows: list[list[Any]] = []
    seen: dict[str, Path] = {}
    for experiment in EXPERIMENTS:
        for path in sorted((metrics_dir / experiment).glob("*.json")):
            data = read_metrics_json(path)
            tags = {"stage": "evaluate", "experiment": experiment,
                    "data_hash": data["data_hash"], "params_hash": data["params_hash"]}
            tags.update(identity_from_name(experiment, path.stem))
            tags.update({k: data[k] for k in IDENTITY_FIELDS if isinstance(data.get(k), str)})
            for found in _seed_runs(experiment_id, path, data, tags):
                if found.info.run_id in seen:
                    log.warning("%s and %s: the same MLflow run %s (their hashes agree; the JSON should name %s): "
                                "the second is left out", seen[found.info.run_id], path, found.info.run_id, IDENTITY_FIELDS)
                    continue
                seen[found.info.run_id] = path
                t = found.data.tags
                rows += _rows(found, t.get("eval_dataset", t.get("dataset", "")), t.get("run", path.stem), experiment,
                              _targets_of(path, data))
    return pd.DataFrame(rows, columns=RESULT_COLUMNS)


def aggregate_seeds(long: pd.DataFrame) -> pd.DataFrame:
    """One row per evaluation (``group``) and metric: ``value`` = mean over the seeds, ``spread`` =
    their sample standard deviation (NaN with one seed), ``n_seeds``; ``mlflow_run_id`` lists the
    seeds' runs (comma separated), ``train_run_id`` / ``seed`` are the first seed's."""
    if long.empty:
        return long.copy()
    ordered = long.sort_values(["group", "metric", "seed"], kind="stable")
    g = ordered.groupby(GROUP_KEYS, sort=False)
    out = g.first().reset_index()
    out["value"] = g["value"].mean().to_numpy()
    out["spread"] = g["value"].std(ddof=1).to_numpy()
    out["n_seeds"] = g["seed"].nunique().to_numpy()
    out["mlflow_run_id"] = g["mlflow_run_id"].agg(lambda ids: ",".join(ids)).to_numpy()
    order = {k: i for i, k in enumerate(dict.fromkeys(long["group"]))}  # first-seen order of the evaluations
    out = out.sort_values("group", key=lambda c: c.map(order), kind="stable").reset_index(drop=True)
    return out[RESULT_COLUMNS]


def collect_other_protocol(long: pd.DataFrame, protocols: Sequence[str]) -> pd.DataFrame:
    """For each in-domain evaluation of ``long`` (either long table), the latest FINISHED evaluate
    runs of its seeds on the same data under each other protocol of ``protocols`` (tag
    ``protocol``); long table (one row per run and metric), maybe empty."""
    experiment_id = tracking.setup_experiment()
    rows: list[list[Any]] = []
    runs = long[long["experiment"] == IN_DOMAIN].drop_duplicates(["dataset", "run", "protocol"])
    for r in runs.itertuples(index=False):
        seeds = sorted(long.loc[long["group"] == r.group, "seed"].unique())
        for other in (p for p in protocols if p != r.protocol):
            for seed in seeds:
                found = tracking.find_latest_run(experiment_id, {
                    "stage": "evaluate", "dataset": r.dataset, "run": r.run, "data_hash": r.data_hash,
                    "protocol": other, "seed": str(seed)})
                if found is not None:
                    rows += _rows(found, r.dataset, r.run, IN_DOMAIN, "")
    return pd.DataFrame(rows, columns=RESULT_COLUMNS)


def _cross_check(path: Path, data: dict, runs: Sequence[Any]) -> None:
    """The JSON's means over seeds against the mean of the seeds' MLflow metrics."""
    numbers = {k: v for k, v in data.items() if isinstance(v, (int, float)) and not isinstance(v, bool)}
    differ = []
    for k, v in numbers.items():
        values = [r.data.metrics.get(k) for r in runs]
        if any(x is None for x in values) or not math.isclose(v, sum(values) / len(values), abs_tol=CROSS_CHECK_TOL):
            differ.append(k)
    if differ:
        log.warning("%s: %d metrics differ from the mean of its MLflow runs (e.g. %s)", path, len(differ), differ[:3])


BUDGET_COLUMNS = ["group", "experiment", "dataset", "train_dataset", "run", "method", "seed", "max_steps", "steps",
                  "selected_step", "selected_value", "plateaued", "wall_time_s", "git_commit", "train_run_id"]


def selected_value(client: Any, run_id: str, data: Any) -> float:
    """A train run's selection metric at its kept weights (``selected_step``): the best validation
    value, read from the metric's MLflow history (its name from the run's protocol and params:
    ``pvi.train.loop.logged_selection_metric``); NaN when a part is not logged."""
    from pvi.train.loop import logged_selection_metric

    step = data.metrics.get("selected_step")
    try:
        key = logged_selection_metric(data.params["protocol"], data.params)
    except (KeyError, ValueError, TypeError, IndexError):
        return math.nan
    if step is None:
        return math.nan
    values = [m.value for m in client.get_metric_history(run_id, key) if m.step == int(step)]
    return float(values[-1]) if values else math.nan


def collect_budget(long: pd.DataFrame) -> pd.DataFrame:
    """What each seed's training did, from its MLflow train run (``long``: the per-seed table):
    ``max_steps`` (param ``train.max_steps``), ``steps``, ``selected_step`` (the validation of the
    kept weights: the last improvement of the best), ``selected_value`` (the selection metric there:
    function ``selected_value``), ``plateaued`` (bool; NaN-free only for
    runs that logged it), ``wall_time_s`` and ``git_commit`` (the code that trained it, tag
    ``git_commit``); one row per (evaluation, seed).  Runs without a known train run get NaN / ""."""
    import mlflow
    from mlflow.exceptions import MlflowException

    client = mlflow.MlflowClient()
    rows = []
    cache: dict[str, Any] = {}
    for r in long.drop_duplicates(["group", "seed"]).itertuples(index=False):
        info: dict[str, Any] = {"max_steps": math.nan, "steps": math.nan, "selected_step": math.nan,
                                "selected_value": math.nan, "plateaued": None, "wall_time_s": math.nan, "git_commit": ""}
        if r.train_run_id not in ("", "unknown"):
            if r.train_run_id not in cache:
                try:
                    data = client.get_run(r.train_run_id).data
                    cache[r.train_run_id] = (data, selected_value(client, r.train_run_id, data))
                except MlflowException as exc:
                    raise LookupError(f"{r.group} seed {r.seed}: train run {r.train_run_id} not readable ({exc})") from exc
            data, value = cache[r.train_run_id]
            m = data.metrics
            info = {"max_steps": float(data.params.get("train.max_steps", math.nan)), "steps": m.get("steps", math.nan),
                    "selected_step": m.get("selected_step", math.nan), "selected_value": value,
                    "plateaued": bool(m["plateaued"]) if "plateaued" in m else None,
                    "wall_time_s": m.get("wall_time_s", math.nan), "git_commit": data.tags.get("git_commit", "unknown")}
        rows.append({"group": r.group, "experiment": r.experiment, "dataset": r.dataset, "train_dataset": r.train_dataset,
                     "run": r.run, "method": r.method, "seed": r.seed, **info, "train_run_id": r.train_run_id})
    return pd.DataFrame(rows, columns=BUDGET_COLUMNS)
