"""A real `mlflow server` on 127.0.0.1 (free port): the mini pipeline's training and evaluation log
to it over HTTP, and the report reads the same numbers back as the metrics JSON.

Reuses the session's mini run (tests/conftest.py) for the data: the train / evaluate stage
commands of ``HTTP_RUNS`` on every dataset are run again against the server (two (dataset, run)
pairs at a time, through the session's fork server), writing their models and metrics JSON under
a temporary folder (the session copy is not changed).  ``HTTP_RUNS`` are a deterministic run, a
sampled single-agent run and the joint model with both seeds: the logging path is the same for
every run (the mini run itself trains and evaluates every run against the local store).  The server is a
subprocess in its own process group, killed at the end.
"""
from __future__ import annotations

import json
import math
import os
import signal
import socket
import subprocess
import time
from concurrent.futures import ThreadPoolExecutor
import urllib.request
from pathlib import Path

import pytest
import yaml
from mini_run import VENV_BIN, run

pytestmark = pytest.mark.slow

START_TIMEOUT_S = 120  # the server's first start creates its database
PARALLEL_RUNS = 2  # train + evaluate commands at a time (the machines have 2 cores)
HTTP_RUNS = ("cv", "beta_cvae", "jbcvae_pppv")  # runs sent through the server (module docstring)


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Server:
    """A started ``mlflow server``; ``url()`` waits until it answers ``/health``."""

    def __init__(self, proc: subprocess.Popen, port: int, log_path: Path) -> None:
        self.proc, self.log_path = proc, log_path
        self.base = f"http://127.0.0.1:{port}"

    def url(self) -> str:
        deadline = time.monotonic() + START_TIMEOUT_S
        while True:
            try:
                with urllib.request.urlopen(f"{self.base}/health", timeout=2) as r:
                    if r.status == 200:
                        return self.base
            except OSError:
                pass
            if self.proc.poll() is not None or time.monotonic() > deadline:
                raise AssertionError(f"mlflow server did not answer on {self.base}:\n{self.log_path.read_text()[-3000:]}")
            time.sleep(0.5)


@pytest.fixture
def mlflow_server(tmp_path):
    """The server, started (not yet waited for: the test first gets the mini run, so that the
    server comes up while the mini run may still be running on another worker).  Its job runner
    (``MLFLOW_SERVER_ENABLE_JOB_EXECUTION``, huey consumers for MLflow's GenAI jobs) is switched
    off: nothing here submits a job, and it doubled the server's start (bench/mlflow_server_start.py:
    33.8 against 18.9 CPU-s, 11 against 2 processes); the tracking and artifact endpoints the
    pipeline uses are the same."""
    port = free_port()
    log_path = tmp_path / "server.log"
    log = open(log_path, "w")
    proc = subprocess.Popen(
        [str(VENV_BIN / "mlflow"), "server", "--host", "127.0.0.1", "--port", str(port), "--workers", "1",
         "--backend-store-uri", f"sqlite:///{tmp_path / 'server.db'}",
         "--artifacts-destination", str(tmp_path / "server-artifacts")],
        stdout=log, stderr=subprocess.STDOUT, start_new_session=True,
        env={**os.environ, "MLFLOW_SERVER_ENABLE_JOB_EXECUTION": "false"},
    )
    try:
        yield Server(proc, port, log_path)
    finally:
        os.killpg(proc.pid, signal.SIGTERM)  # the server and its workers (own process group)
        try:
            proc.wait(timeout=30)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)
        log.close()


@pytest.mark.mini_run  # gets mini_run_session after the server started (tests/conftest.py)
def test_pipeline_over_http_and_report_reads_it_back(mlflow_server, request, tmp_path, monkeypatch):
    mini_run_session = request.getfixturevalue("mini_run_session")
    work = mini_run_session.work
    server_url = mlflow_server.url()
    env = {**mini_run_session.env, "MLFLOW_TRACKING_URI": server_url}
    params = yaml.safe_load((work / "params.yaml").read_text())
    datasets, runs = list(params["datasets"]), [r for r in params["runs"] if r in HTTP_RUNS]
    assert len(runs) == len(HTTP_RUNS), f"params runs lack some of {HTTP_RUNS}"
    metrics_dir = tmp_path / "metrics"

    def train_and_evaluate(ds: str, r: str) -> None:
        data = ["--windows", f"data/processed/{ds}/windows", "--splits", f"data/processed/{ds}/splits.parquet"]
        model = tmp_path / "models" / ds / r
        run(["python", "pipeline/train.py", "--dataset", ds, "--run", r, *data, "--out", str(model)], work, env)
        run(["python", "pipeline/evaluate.py", "--dataset", ds, "--run", r, "--model", str(model), *data,
             "--out", str(metrics_dir / ds / f"{r}.json")], work, env)

    # (dataset, run) pairs are independent: two at a time (each is one process, mostly one core)
    with ThreadPoolExecutor(max_workers=PARALLEL_RUNS) as pool:
        for f in [pool.submit(train_and_evaluate, ds, r) for ds in datasets for r in runs]:
            f.result()

    from pvi.report.results import aggregate_seeds, collect_results
    from pvi.train.evaluation import ROUND_DIGITS

    monkeypatch.setenv("MLFLOW_TRACKING_URI", server_url)
    monkeypatch.chdir(work)
    per_seed = collect_results(metrics_dir, runs)  # one row per seed's MLflow evaluate run and metric
    table = aggregate_seeds(per_seed)
    assert set(table["dataset"]) == set(datasets) and set(table["run"]) == set(runs)
    n_seed_runs = 0
    for ds in datasets:
        for r in runs:
            data = json.loads((metrics_dir / ds / f"{r}.json").read_text())
            numbers = {k: v for k, v in data.items() if isinstance(v, (int, float))}
            rows = per_seed[(per_seed["dataset"] == ds) & (per_seed["run"] == r)]
            assert sorted(rows["seed"].astype(int).unique()) == data["seeds"], (ds, r)
            n_seed_runs += len(data["seeds"])
            got = table[(table["dataset"] == ds) & (table["run"] == r)].set_index("metric")["value"]
            # MLflow also holds each seed's evaluation wall time (not a deterministic number: not in the JSON)
            assert set(got.index) == set(numbers) | {"eval_wall_time_s"}, (ds, r)
            # the JSON's means are of the per-seed values MLflow holds, rounded once more
            bad = [k for k, v in numbers.items() if not math.isclose(got[k], v, abs_tol=10.0 ** -ROUND_DIGITS)]
            assert not bad, f"{ds}/{r}: the report read other numbers than the JSON for {bad[:5]}"
            # the same numbers as the session's DVC run against the local SQLite store (deterministic)
            dvc_run = json.loads((work / "reports/metrics" / ds / f"{r}.json").read_text())
            assert {k: dvc_run[k] for k in numbers} == numbers, (ds, r)
    # the runs are on the server (not in a local store) with the names and tags the UI filters on
    import mlflow

    client = mlflow.MlflowClient(tracking_uri=server_url)
    exp = client.get_experiment_by_name("pvi")
    found = client.search_runs([exp.experiment_id], "tags.stage = 'evaluate' and tags.experiment = 'in_domain'")
    assert len(found) == n_seed_runs  # one evaluate run per seed
    assert all(f.info.run_name.split("/")[0] == f.data.tags["dataset"] for f in found)
    artifacts = {a.path for a in client.list_artifacts(found[0].info.run_id)}
    assert any(p.endswith(".json") for p in artifacts), artifacts
    assert not Path(work / "mlruns").exists()
