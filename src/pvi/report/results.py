"""Evaluation results read back from MLflow (not from the metrics JSON files).

For every dataset folder of ``reports/metrics`` and every run of params ``runs``, the metrics JSON
(a DVC dep, so the report runs after every evaluation) names the ``data_hash`` and
``params_hash`` of the current evaluation; the MLflow run used is the latest FINISHED run tagged
``stage=evaluate`` with that dataset, run and hashes.  The JSON values are only cross-checked
(a difference is logged as a warning).
"""
from __future__ import annotations

import json
import logging
import math
from pathlib import Path
from typing import Sequence

import pandas as pd

from pvi.train import tracking

log = logging.getLogger(__name__)

CROSS_CHECK_TOL = 1e-9
RESULT_COLUMNS = ["dataset", "run", "method", "pp", "pv", "visual", "metric", "value", "mlflow_run_id"]


def read_metrics_json(path: Path) -> dict:
    try:
        data = json.loads(path.read_text())
    except json.JSONDecodeError as exc:
        raise ValueError(f"{path}: not valid JSON ({exc})") from exc
    for key in ("data_hash", "params_hash"):
        if not isinstance(data.get(key), str):
            raise ValueError(f"{path}: field {key!r} missing (re-run the evaluate stage)")
    return data


def collect_results(metrics_dir: str | Path, runs: Sequence[str]) -> pd.DataFrame:
    """Long table (``RESULT_COLUMNS``) of every metric of every (dataset, run) from MLflow."""
    metrics_dir = Path(metrics_dir)
    if not metrics_dir.is_dir():
        raise FileNotFoundError(f"{metrics_dir}: metrics folder not found (run the evaluate stages)")
    experiment_id = tracking.setup_experiment()
    rows = []
    for ds_dir in sorted(p for p in metrics_dir.iterdir() if p.is_dir()):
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
            t = found.data.tags
            for metric, value in sorted(found.data.metrics.items()):
                rows.append([ds_dir.name, run, t.get("method", ""), t.get("pp", ""), t.get("pv", ""),
                             t.get("visual", ""), metric, value, found.info.run_id])
    if not rows:
        raise LookupError(f"{metrics_dir}: no evaluation results of runs {list(runs)}")
    return pd.DataFrame(rows, columns=RESULT_COLUMNS)


def _cross_check(path: Path, data: dict, mlflow_metrics: dict[str, float]) -> None:
    numbers = {k: v for k, v in data.items() if isinstance(v, (int, float)) and not isinstance(v, bool)}
    differ = [k for k, v in numbers.items()
              if k not in mlflow_metrics or not math.isclose(v, mlflow_metrics[k], abs_tol=CROSS_CHECK_TOL)]
    if differ:
        log.warning("%s: %d metrics differ from the MLflow run (e.g. %s)", path, len(differ), differ[:3])
