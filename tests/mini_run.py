"""Test helper (not a test module): the mini profile run end to end in a temporary copy.

``make_copy`` copies the tracked and untracked-but-not-ignored files of the repository into a
folder, applies the ``mini`` profile to its params.yaml (plus optional extra overrides), makes it a
git repository and returns the environment the stages need (the copy's ``src`` first on
PYTHONPATH, a SQLite MLflow store inside the copy).  ``repro`` runs ``dvc repro`` there.
``tests/conftest.py`` runs this once per pytest session (fixture ``mini_run``);
``tests/regression/make_baseline.py`` runs it for ``make baseline``.
"""
from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path
from typing import Any

import yaml

REPO = Path(__file__).resolve().parents[1]
VENV_BIN = Path(sys.executable).parent
METRICS_DIR = "reports/metrics"
STATS_FILE = "reports/dataset_stats.json"


def run(cmd: list[str], cwd: Path, env: dict[str, str]) -> str:
    proc = subprocess.run(cmd, cwd=cwd, env=env, capture_output=True, text=True)
    if proc.returncode != 0:
        raise AssertionError(f"{' '.join(cmd)} failed ({proc.returncode}):\n{proc.stdout[-4000:]}\n{proc.stderr[-4000:]}")
    return proc.stdout + proc.stderr


def make_copy(work: Path, extra: dict[str, Any] | None = None) -> dict[str, str]:
    """Copy the repository to ``work`` with the mini profile (and ``extra`` top-level params
    merged over it); returns the environment for commands run there."""
    files = subprocess.run(
        ["git", "ls-files", "-co", "--exclude-standard"], cwd=REPO, capture_output=True, text=True, check=True
    ).stdout.split()
    for rel in files:
        src = REPO / rel
        if src.is_file():
            (work / rel).parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(src, work / rel)
    env = dict(os.environ)
    env["PATH"] = f"{VENV_BIN}{os.pathsep}{env['PATH']}"
    env["PYTHONPATH"] = str(work / "src")  # the copy's code, not the editable install's
    env["MLFLOW_TRACKING_URI"] = f"sqlite:///{work / 'mlflow-test.db'}"
    env["GIT_AUTHOR_NAME"] = env["GIT_COMMITTER_NAME"] = "test"
    env["GIT_AUTHOR_EMAIL"] = env["GIT_COMMITTER_EMAIL"] = "test@example.invalid"
    run([sys.executable, "-m", "pvi.profiles", "mini", "--write", "params.yaml"], work, env)
    if extra:
        params_path = work / "params.yaml"
        params = yaml.safe_load(params_path.read_text())
        params.update(extra)
        params_path.write_text(yaml.safe_dump(params, sort_keys=False))
    run(["git", "init", "-q"], work, env)
    run(["git", "add", "-A"], work, env)
    run(["git", "commit", "-qm", "mini"], work, env)
    return env


def repro(work: Path, env: dict[str, str]) -> str:
    return run(["dvc", "repro"], work, env)


def numbers(obj: Any, prefix: str = "") -> dict[str, float]:
    """Flat ``{dotted key: number}`` of a nested JSON object (strings and booleans left out)."""
    out: dict[str, float] = {}
    if isinstance(obj, dict):
        for k, v in obj.items():
            out.update(numbers(v, f"{prefix}{k}."))
    elif isinstance(obj, list):
        for i, v in enumerate(obj):
            out.update(numbers(v, f"{prefix}{i}."))
    elif isinstance(obj, (int, float)) and not isinstance(obj, bool):
        out[prefix.rstrip(".")] = obj
    return out


def snapshot(work: Path) -> dict[str, dict[str, float]]:
    """``{"metrics": {<file>:<key>: value}, "stats": {<dotted key>: value}}`` of a finished run:
    every number of ``reports/metrics/**.json`` and of ``reports/dataset_stats.json``."""
    metrics: dict[str, float] = {}
    for path in sorted((work / METRICS_DIR).rglob("*.json")):
        rel = path.relative_to(work / METRICS_DIR).as_posix()
        for key, value in numbers(json.loads(path.read_text())).items():
            metrics[f"{rel}:{key}"] = value
    stats = numbers(json.loads((work / STATS_FILE).read_text()))
    return {"metrics": metrics, "stats": stats}
