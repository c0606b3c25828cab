"""Start and stop of `mlflow server` as tests/integration/test_mlflow_server.py runs it: where its time goes.

For each variant, REPEAT times: start the server on a free port with a fresh SQLite store (or a
copy of an already-migrated one), poll ``/health`` until it answers, then sum the CPU seconds of
the whole process tree (psutil, just before the stop) and time the stop (SIGTERM to its process
group until the CLI process exits).  Prints wall / CPU seconds per variant and the load average.

    .venv/bin/python bench/mlflow_server_start.py [--repeat N] [--variants default no-jobs migrated]

Variants: ``default`` (the server as a user's ``mlflow server`` starts it: job execution on, a
fresh database), ``no-jobs`` (``MLFLOW_SERVER_ENABLE_JOB_EXECUTION=false``: no huey job runner),
``migrated`` (no jobs, and a database file the server already migrated once).
"""
from __future__ import annotations

import argparse
import os
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
import urllib.request
from pathlib import Path

import psutil

MLFLOW = Path(sys.executable).with_name("mlflow")
VARIANTS = ("default", "no-jobs", "migrated")


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def tree_cpu(proc: psutil.Process) -> float:
    total = 0.0
    for p in [proc, *proc.children(recursive=True)]:
        try:
            t = p.cpu_times()
            total += t.user + t.system + t.children_user + t.children_system
        except psutil.NoSuchProcess:
            pass
    return total


def start_stop(tmp: Path, env: dict[str, str], db: Path) -> tuple[float, float, float, int]:
    """(start wall s, start CPU s of the tree, stop wall s, processes in the tree) of one server."""
    port = free_port()
    t0 = time.monotonic()
    proc = subprocess.Popen(
        [str(MLFLOW), "server", "--host", "127.0.0.1", "--port", str(port), "--workers", "1",
         "--backend-store-uri", f"sqlite:///{db}", "--artifacts-destination", str(tmp / "artifacts")],
        stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True, env=env)
    while True:
        try:
            with urllib.request.urlopen(f"http://127.0.0.1:{port}/health", timeout=2) as r:
                if r.status == 200:
                    break
        except OSError:
            pass
        if proc.poll() is not None:
            raise SystemExit(f"server exited with {proc.returncode}")
        time.sleep(0.2)
    start_s = time.monotonic() - t0
    ps = psutil.Process(proc.pid)
    n = 1 + len(ps.children(recursive=True))
    cpu = tree_cpu(ps)
    t1 = time.monotonic()
    os.killpg(proc.pid, signal.SIGTERM)
    try:
        proc.wait(timeout=60)
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGKILL)
        proc.wait()
    return start_s, cpu, time.monotonic() - t1, n


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--repeat", type=int, default=2)
    ap.add_argument("--variants", nargs="+", choices=VARIANTS, default=list(VARIANTS))
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as d:
        tmp = Path(d)
        migrated = tmp / "migrated.db"
        if "migrated" in args.variants:  # one start that migrates the template database
            start_stop(tmp, {**os.environ, "MLFLOW_SERVER_ENABLE_JOB_EXECUTION": "false"}, migrated)
        for variant in args.variants:
            env = dict(os.environ)
            if variant != "default":
                env["MLFLOW_SERVER_ENABLE_JOB_EXECUTION"] = "false"
            for i in range(args.repeat):
                db = tmp / f"{variant}-{i}.db"
                if variant == "migrated":
                    shutil.copy(migrated, db)
                start_s, cpu, stop_s, n = start_stop(tmp, env, db)
                print(f"{variant:9s} #{i}: start {start_s:5.1f} s wall, {cpu:5.1f} CPU-s ({n} processes), "
                      f"stop {stop_s:5.1f} s; load {open('/proc/loadavg').read().split()[:3]}", flush=True)


if __name__ == "__main__":
    main()
