"""Evaluation results read back from MLflow (not from the metrics JSON files).

For every dataset folder of ``reports/metrics`` and every run of params ``runs``, the metrics JSON
(a DVC dep, so the report runs after every evaluation) names the ``data_hash`` and
``params_hash`` of the current evaluation; the MLflow run used is the latest FINISHED run tagged
``stage=evaluate`` with that dataset, run and hashes.  The JSON values are only cross-checked
(a difference is logged as a warning).  Folders of ``reports/metrics`` that are not a dataset of
params ``datasets`` are not read here: ``transfer/`` and ``joint/`` hold the experiments of
``collect_experiments`` (any JSON file name; the MLflow run is the latest FINISHED evaluate run
tagged ``experiment=<folder>`` with the JSON's hashes and, when the JSON has them, its
``IDENTITY_FIELDS``, see NOTES-REPORT.md).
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

CROSS_CHECK_TOL = 1e-9
RESULT_COLUMNS = ["dataset", "run", "method", "pp", "pv", "visual", "metric", "value", "mlflow_run_id",
                  "experiment", "train_dataset", "protocol", "train_run_id", "data_hash"]
IN_DOMAIN = "in_domain"
EXPERIMENTS = ("transfer", "joint")  # reports/metrics/<experiment>/*.json
# string fields of an experiment's metrics JSON that, when present, also select its MLflow run by tag
# (two joint evaluations of one run trained on different sets share data and params hashes)
IDENTITY_FIELDS = ("train_dataset", "run")


def identity_from_name(experiment: str, stem: str) -> dict[str, str]:
    """Tags ``train_dataset`` / ``run`` of an experiment metrics file from its name, as dvc.yaml names
    them: ``joint/<train set>-<run>.json`` (set names hold no ``-``), ``transfer/<run>.json`` (trained
    on nuScenes).  The evaluate stage does not write these fields into the JSON yet; fields the JSON
    does hold take precedence."""
    if experiment == "joint":
        train_set, sep, run = stem.rpartition("-")
        return {"train_dataset": train_set, "run": run} if sep and train_set and run else {}
    if experiment == "transfer":
        return {"run": stem}
    return {}


def read_metrics_json(path: Path) -> dict:
    try:
        data = json.loads(path.read_text())
    except json.JSONDecodeError as exc:
        raise ValueError(f"{path}: not valid JSON ({exc})") from exc
    for key in ("data_hash", "params_hash"):
        if not isinstance(data.get(key), str):
            raise ValueError(f"{path}: field {key!r} missing (re-run the evaluate stage)")
    return data


def _rows(found: Any, dataset: str, run: str, experiment: str) -> list[list[Any]]:
    """The long-table rows of one MLflow run (one per metric)."""
    t = found.data.tags
    meta = [experiment, t.get("train_dataset", dataset), t.get("protocol", ""), t.get("train_run_id", "unknown"),
            t.get("data_hash", "")]
    return [[dataset, run, t.get("method", ""), t.get("pp", ""), t.get("pv", ""), t.get("visual", ""), metric, value,
             found.info.run_id, *meta] for metric, value in sorted(found.data.metrics.items())]


def collect_results(metrics_dir: str | Path, runs: Sequence[str], datasets: Sequence[str] | None = None) -> pd.DataFrame:
    """Long table (``RESULT_COLUMNS``) of every metric of every (dataset, run) from MLflow; only the
    folders named in ``datasets`` (default: every folder but ``EXPERIMENTS``)."""
    metrics_dir = Path(metrics_dir)
    if not metrics_dir.is_dir():
        raise FileNotFoundError(f"{metrics_dir}: metrics folder not found (run the evaluate stages)")
    experiment_id = tracking.setup_experiment()
    rows = []
    folders = sorted(p for p in metrics_dir.iterdir() if p.is_dir())
    for ds_dir in [p for p in folders if (p.name in datasets if datasets is not None else p.name not in EXPERIMENTS)]:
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
            found = tracking.find_latest_run(experiment_id, tags)
            if found is None:
                raise LookupError(
                    f"{path}: no finished MLflow evaluate run with tags {tags} in {tracking.tracking_uri()} "
                    f"(was the store moved? re-run `dvc repro -f evaluate@{ds_dir.name}-{run}`)"
                )
            _cross_check(path, data, found.data.metrics)
            rows += _rows(found, ds_dir.name, run, IN_DOMAIN)
    if not rows:
        raise LookupError(f"{metrics_dir}: no evaluation results of runs {list(runs)}")
    return pd.DataFrame(rows, columns=RESULT_COLUMNS)


def collect_experiments(metrics_dir: str | Path) -> pd.DataFrame:
    """Long table of the transfer / joint evaluations (``reports/metrics/<experiment>/*.json``);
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
            found = tracking.find_latest_run(experiment_id, tags)
            if found is None:
                raise LookupError(f"{path}: no finished MLflow evaluate run with tags {tags} in {tracking.tracking_uri()}")
            if found.info.run_id in seen:
                log.warning("%s and %s: the same MLflow run %s (their hashes agree; the JSON should name %s): "
                            "the second is left out", seen[found.info.run_id], path, found.info.run_id, IDENTITY_FIELDS)
                continue
            seen[found.info.run_id] = path
            _cross_check(path, data, found.data.metrics)
            t = found.data.tags
            rows += _rows(found, t.get("eval_dataset", t.get("dataset", "")), t.get("run", path.stem), experiment)
    return pd.DataFrame(rows, columns=RESULT_COLUMNS)


def collect_other_protocol(long: pd.DataFrame, protocols: Sequence[str]) -> pd.DataFrame:
    """For each in-domain (dataset, run) of ``long``, the latest FINISHED evaluate run on the same
    data under each other protocol of ``protocols`` (tag ``protocol``); long table, maybe empty."""
    experiment_id = tracking.setup_experiment()
    rows: list[list[Any]] = []
    runs = long[long["experiment"] == IN_DOMAIN].drop_duplicates(["dataset", "run"])
    for r in runs.itertuples(index=False):
        for other in (p for p in protocols if p != r.protocol):
            found = tracking.find_latest_run(experiment_id, {"stage": "evaluate", "dataset": r.dataset, "run": r.run,
                                                             "data_hash": r.data_hash, "protocol": other})
            if found is not None:
                rows += _rows(found, r.dataset, r.run, IN_DOMAIN)
    return pd.DataFrame(rows, columns=RESULT_COLUMNS)


def _cross_check(path: Path, data: dict, mlflow_metrics: dict[str, float]) -> None:
    numbers = {k: v for k, v in data.items() if isinstance(v, (int, float)) and not isinstance(v, bool)}
    differ = [k for k, v in numbers.items()
              if k not in mlflow_metrics or not math.isclose(v, mlflow_metrics[k], abs_tol=CROSS_CHECK_TOL)]
    if differ:
        log.warning("%s: %d metrics differ from the MLflow run (e.g. %s)", path, len(differ), differ[:3])
