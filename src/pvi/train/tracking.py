"""MLflow tracking: where the store is, the experiment, run tags, and the hashes that tie runs to data.

* Tracking URI: env ``MLFLOW_TRACKING_URI`` if set, else ``sqlite:///<repo root>/mlflow.db``.
* Artifacts: ``<repo root>/mlartifacts`` for the default store; for a ``sqlite:`` URI from the
  environment, ``mlartifacts/`` beside the database file; for any other URI (a tracking server)
  the server's default.  Set when the experiment ``pvi`` is created.
* Repo root: the nearest folder at or above the working directory holding ``dvc.yaml``.

MLflow is imported inside the functions (importing it takes seconds), so importing this module is
cheap.  DVC owns caching and lineage; MLflow records.
"""
from __future__ import annotations

import hashlib
import json
import logging
import os
import subprocess
from pathlib import Path
from typing import Any, Mapping

log = logging.getLogger(__name__)

EXPERIMENT = "pvi"
DB_FILE = "mlflow.db"
ARTIFACT_DIR = "mlartifacts"
SQLITE_PREFIX = "sqlite:///"
HASH_CHARS = 16
_CHUNK = 1 << 20  # bytes read at a time when hashing
GIT_TIMEOUT_S = 30


def repo_root(start: str | Path | None = None) -> Path:
    """The nearest folder at or above ``start`` (default: the cwd) that holds ``dvc.yaml``."""
    here = Path(start or Path.cwd()).resolve()
    for folder in (here, *here.parents):
        if (folder / "dvc.yaml").is_file():
            return folder
    raise FileNotFoundError(f"{here}: no dvc.yaml here or above (run from inside the repository)")


def tracking_uri(root: Path | None = None) -> str:
    env = os.environ.get("MLFLOW_TRACKING_URI")
    if env:
        return env
    return f"{SQLITE_PREFIX}{(root or repo_root()) / DB_FILE}"


def artifact_location(uri: str, root: Path | None = None) -> str | None:
    """Where the experiment's artifacts go for the store ``uri`` (None: the server decides)."""
    if not uri.startswith(SQLITE_PREFIX):
        return None
    db = Path(uri[len(SQLITE_PREFIX):])
    if os.environ.get("MLFLOW_TRACKING_URI"):
        return (db.resolve().parent / ARTIFACT_DIR).as_uri()
    return ((root or repo_root()) / ARTIFACT_DIR).resolve().as_uri()


def setup_experiment(root: Path | None = None) -> str:
    """Point MLflow at the store and return the id of experiment ``pvi`` (created if missing)."""
    import mlflow
    from mlflow.exceptions import MlflowException

    uri = tracking_uri(root)
    mlflow.set_tracking_uri(uri)
    client = mlflow.MlflowClient()
    exp = client.get_experiment_by_name(EXPERIMENT)
    if exp is not None:
        return exp.experiment_id
    try:
        return client.create_experiment(EXPERIMENT, artifact_location=artifact_location(uri, root))
    except MlflowException:  # created meanwhile by a concurrent stage
        exp = client.get_experiment_by_name(EXPERIMENT)
        if exp is None:
            raise
        return exp.experiment_id


def git_commit(root: Path | None = None) -> str:
    """``git rev-parse HEAD`` of the repository, or ``"unknown"``."""
    try:
        proc = subprocess.run(
            ["git", "rev-parse", "HEAD"], cwd=root or repo_root(), capture_output=True, text=True, timeout=GIT_TIMEOUT_S
        )
    except (OSError, subprocess.SubprocessError):
        return "unknown"
    return proc.stdout.strip() if proc.returncode == 0 and proc.stdout.strip() else "unknown"


def data_hashes(windows_dir: str | Path, splits_path: str | Path,
                features_dir: str | Path | None = None) -> tuple[str, str]:
    """``(test data hash, data_hash)`` in one pass over the files: the first covers the windows and
    splits only (the test targets' identity), the second continues it over ``features_dir`` when
    given (``data_hash``); without features the two are equal."""
    windows_dir, splits_path = Path(windows_dir), Path(splits_path)
    files = sorted(p for p in windows_dir.rglob("*") if p.is_file())
    if not files:
        raise FileNotFoundError(f"{windows_dir}: empty or missing windows folder")
    feats: list[tuple[str, Path]] = []
    if features_dir is not None:
        features_dir = Path(features_dir)
        found = sorted(p for p in features_dir.rglob("*") if p.is_file())
        if not found:
            raise FileNotFoundError(f"{features_dir}: empty or missing features folder")
        feats = [("features/" + p.relative_to(features_dir).as_posix(), p) for p in found]
    h = hashlib.sha256()

    def add(named: list[tuple[str, Path]]) -> None:
        for name, path in named:
            h.update(name.encode() + b"\0")
            with open(path, "rb") as f:
                while chunk := f.read(_CHUNK):
                    h.update(chunk)
            h.update(b"\0")

    add([(p.relative_to(windows_dir).as_posix(), p) for p in files] + [("splits", splits_path)])
    test = h.hexdigest()[:HASH_CHARS]
    add(feats)
    return test, h.hexdigest()[:HASH_CHARS]


def data_hash(windows_dir: str | Path, splits_path: str | Path, features_dir: str | Path | None = None) -> str:
    """A short sha256 of every file of the windows folder (sorted relative names and bytes), of
    the splits parquet and, for visual runs, of every file of the features folder: the identity of
    the data a run saw (without ``features_dir`` the value is the same as before it existed).

    Departs from hashing only ``meta.json``: that file holds the format version, dt and feature
    names, which would not change when the data does.
    """
    return data_hashes(windows_dir, splits_path, features_dir)[1]


def flatten(obj: Mapping[str, Any], prefix: str = "") -> dict[str, str]:
    """Nested mapping -> ``{"a.b": "value"}`` for ``mlflow.log_params`` (lists as JSON)."""
    out: dict[str, str] = {}
    for key in sorted(obj):
        value = obj[key]
        name = f"{prefix}{key}"
        if isinstance(value, Mapping):
            out.update(flatten(value, f"{name}."))
        elif isinstance(value, (list, tuple)):
            out[name] = json.dumps(list(value))
        else:
            out[name] = str(value)
    return out


def run_tags(config: Mapping[str, Any], *, stage: str, params_hash: str, root: Path | None = None) -> dict[str, str]:
    """The tags of a train/evaluate run (README, "MLflow")."""
    keys = ("dataset", "method", "run", "pp", "pv", "visual", "protocol", "seed", "data_hash")
    tags = {k: str(config[k]).lower() if isinstance(config[k], bool) else str(config[k]) for k in keys}
    tags.update(stage=stage, params_hash=params_hash, git_commit=git_commit(root))
    return tags


def run_name(config: Mapping[str, Any], dataset: str | None = None, trained_on: str | None = None) -> str:
    """``<dataset>/<method>[+pp][+pv][+<visual>]`` (README, "MLflow"), e.g.
    ``europvi/joint_beta_cvae+pp+pv``; with ``trained_on`` (a transfer / joint evaluation)
    `` <- <training dataset>`` is appended.  The run key is the tag ``run``."""
    variant = "".join(f"+{k}" for k in ("pp", "pv") if config[k])
    if str(config["visual"]) != "none":
        variant += f"+{config['visual']}"
    name = f"{dataset or config['dataset']}/{config['method']}{variant}"
    return f"{name} <- {trained_on}" if trained_on else name


def find_latest_run(experiment_id: str, tags: Mapping[str, str]) -> Any | None:
    """The most recently started FINISHED run of the experiment with all ``tags``, or None."""
    import mlflow

    for value in tags.values():
        if "'" in value:
            raise ValueError(f"tag value {value!r} contains a quote")
    clauses = [f"tags.{k} = '{v}'" for k, v in sorted(tags.items())] + ["attributes.status = 'FINISHED'"]
    runs = mlflow.MlflowClient().search_runs(
        [experiment_id], filter_string=" and ".join(clauses), order_by=["attributes.start_time DESC"], max_results=1
    )
    return runs[0] if runs else None


def run_status(run_id: str) -> str:
    """The MLflow status of run ``run_id`` (``FINISHED``, ``KILLED``, ...)."""
    import mlflow

    return str(mlflow.MlflowClient().get_run(run_id).info.status)


def run_exists(run_id: str) -> bool:
    import mlflow
    from mlflow.exceptions import MlflowException

    try:
        mlflow.MlflowClient().get_run(run_id)
    except MlflowException:
        return False
    return True
