"""Test helper (not a test module): the mini profile run end to end in a temporary copy.

``make_copy`` copies the tracked and untracked-but-not-ignored files of the repository into a
folder, applies the ``mini`` profile to its params.yaml (plus optional extra overrides), makes it a
git repository and returns the environment the stages need (the copy's ``src`` first on
PYTHONPATH, a SQLite MLflow store inside the copy).  ``repro`` runs ``dvc repro`` there.
``tests/conftest.py`` runs this once per pytest session (fixture ``mini_run_session``; ``clone`` and
``file_lock`` share the finished run between the pytest-xdist workers);
``tests/regression/make_baseline.py`` runs it for ``make baseline``.
"""
from __future__ import annotations

import contextlib
import fcntl
import json
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path
from typing import Any, Iterator

import yaml

REPO = Path(__file__).resolve().parents[1]
VENV_BIN = Path(sys.executable).parent
# One torch / OpenMP / BLAS thread per process for the mini run's commands (and, through
# tests/conftest.py, the pytest workers): the suite runs one worker per core, and at batch 8 a
# train stage took 2.5x the wall time with 2 threads on a loaded 2-core machine (82 s against
# 32 s, docs/performance.md#tests-make-test).  Already-set values are kept.
ONE_THREAD = {"OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}
METRICS_DIR = "reports/metrics"
STATS_FILE = "reports/dataset_stats.json"
CLAIMS_FILE = "reports/tables/claims.json"
DOSE_FILE = "reports/tables/dose_response.json"


def run(cmd: list[str], cwd: Path, env: dict[str, str]) -> str:
    proc = subprocess.run(cmd, cwd=cwd, env=env, capture_output=True, text=True)
    if proc.returncode != 0:
        raise AssertionError(f"{' '.join(cmd)} failed ({proc.returncode}):\n{proc.stdout[-4000:]}\n{proc.stderr[-4000:]}")
    return proc.stdout + proc.stderr


def make_copy(work: Path, extra: dict[str, Any] | None = None, profile: str = "mini",
              overrides: dict[str, Any] | None = None, keep_lock: bool = False) -> dict[str, str]:
    """Copy the repository to ``work`` with ``profile`` (``default``: params.yaml as it is), then
    ``overrides`` (dotted keys, as a profile file) and ``extra`` (top-level params) merged over it;
    returns the environment for commands run there.

    The committed ``dvc.lock`` (the default profile's, ~80 stages, 200 KB) is left out unless
    ``keep_lock``: none of its entries matches another profile's params, so every stage runs either
    way, but DVC loads and rewrites the whole lock with its pure-Python round-trip YAML after every
    stage (a ruamel round-trip load + dump of the committed lock: 4.6 CPU-s here, at load 13)."""
    files = subprocess.run(
        ["git", "ls-files", "-co", "--exclude-standard"], cwd=REPO, capture_output=True, text=True, check=True
    ).stdout.split()
    for rel in files:
        src = REPO / rel
        if rel == "dvc.lock" and not keep_lock:
            continue
        if src.is_file():
            (work / rel).parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(src, work / rel)
    env = copy_env(work)
    if profile != "default":
        run([sys.executable, "-m", "pvi.profiles", profile, "--write", "params.yaml"], work, env)
    if extra or overrides:
        from pvi.profiles import apply  # the profiles' own dotted-key merge

        params_path = work / "params.yaml"
        params = apply(yaml.safe_load(params_path.read_text()), overrides or {})
        params.update(extra or {})
        params_path.write_text(yaml.safe_dump(params, sort_keys=False))
    run(["git", "init", "-q"], work, env)
    run(["git", "add", "-A"], work, env)
    run(["git", "commit", "-qm", "mini"], work, env)
    return env


def copy_env(work: Path) -> dict[str, str]:
    """The environment for commands run in the copy at ``work``: its ``src`` first, its own SQLite
    MLflow store, one thread per process, a git identity for the copy's commits."""
    env = {**ONE_THREAD, **os.environ}
    env["PATH"] = f"{VENV_BIN}{os.pathsep}{env['PATH']}"
    env["PYTHONPATH"] = str(work / "src")  # the copy's code, not the editable install's
    env["MLFLOW_TRACKING_URI"] = f"sqlite:///{work / 'mlflow-test.db'}"
    env["GIT_AUTHOR_NAME"] = env["GIT_COMMITTER_NAME"] = "test"
    env["GIT_AUTHOR_EMAIL"] = env["GIT_COMMITTER_EMAIL"] = "test@example.invalid"
    return env


def clone(src: Path, dst: Path) -> dict[str, str]:
    """A private copy at ``dst`` of the finished copy at ``src`` (every file copied, symlinks kept as
    links: a few MB for the mini run), and the environment for commands run there.  Paths inside a
    DVC + git repository are relative, so ``dst`` is the same repository: the same ``dvc.lock``, DVC
    cache, git history and MLflow store (``copy_env`` points at ``dst``'s); DVC rehashes the files
    once (new paths).  The tests that change their copy (a forced rerun, a temporarily edited
    params.yaml) can then not disturb those of another worker."""
    shutil.copytree(src, dst, symlinks=True)
    return copy_env(dst)


class ForkServer:
    """A running ``tests/forkserver.py`` for the commands of one copy (``start_forkserver``)."""

    def __init__(self, proc: subprocess.Popen | None, env: dict[str, str]) -> None:
        self.proc, self.env = proc, env

    def stop(self) -> None:
        if self.proc is not None and self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(timeout=30)
            except subprocess.TimeoutExpired:
                self.proc.kill()


def start_forkserver(work: Path, env: dict[str, str], timeout_s: float = 300.0,
                     preload: tuple[str, ...] = ()) -> ForkServer:
    """Start the fork server for the copy at ``work`` (its socket and ``python`` shim beside the
    copy, not in it) and return it with the environment that routes the stages' ``python`` through
    it.  ``PVI_TEST_FORKSERVER=0`` (or a server that does not come up) gives the plain environment."""
    if os.environ.get("PVI_TEST_FORKSERVER", "1") == "0":
        return ForkServer(None, env)
    import forkserver  # tests/forkserver.py (tests/ is on sys.path for every user of this module)

    side = forkserver_dir(work)
    (side / "bin").mkdir(parents=True, exist_ok=True)
    shim = side / "bin" / "python"
    shim.write_text(forkserver.CLIENT.format(python=sys.executable, env=forkserver.ENV_SOCKET))
    shim.chmod(0o755)
    sock = side / "sock"
    log = open(side / "server.log", "wb")
    # the server itself is not measured by coverage: each forked command starts its own (as the
    # coverage .pth would in a new interpreter), else all of them would share one data file
    server_env = {k: v for k, v in env.items() if k != "COVERAGE_PROCESS_START"}
    server_env[forkserver.ENV_TIMES] = str(side / "times.jsonl")
    proc = subprocess.Popen([sys.executable, forkserver.__file__, str(sock), *preload], cwd=work, env=server_env,
                            stdout=log, stderr=subprocess.STDOUT, start_new_session=True)
    deadline = time.monotonic() + timeout_s
    while not sock.exists():
        if proc.poll() is not None or time.monotonic() > deadline:
            proc.kill()
            return ForkServer(None, env)  # the plain interpreter: slower, same results
        time.sleep(0.2)
    routed = {**env, "PATH": f"{shim.parent}{os.pathsep}{env['PATH']}", forkserver.ENV_SOCKET: str(sock),
              "PVI_FORKSERVER_PYTHONPATH": env.get("PYTHONPATH", "")}
    return ForkServer(proc, routed)


@contextlib.contextmanager
def file_lock(path: Path) -> Iterator[None]:
    """An exclusive lock on the file ``path`` (created if missing) across processes, e.g. the
    pytest-xdist workers of one session: waits until the holder releases it or exits."""
    with open(path, "a") as f:
        fcntl.flock(f, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(f, fcntl.LOCK_UN)


def schedule(items: list, uses_mini_run, first: tuple[str, ...], long: tuple[str, ...]) -> list:
    """The suite's order (``tests/conftest.py``): the mini-run items (``uses_mini_run``) whose
    ``originalname`` is in ``first`` -- or, when none is, the first mini-run item -- then every item
    that does not use the mini run, then the other mini-run items, those named in ``long`` first
    (in that order), the rest in their order."""
    mini = [item for item in items if uses_mini_run(item)]
    head = [item for item in mini if item.originalname in first] or mini[:1]
    rank = {name: i for i, name in enumerate(long)}
    rest = sorted((item for item in mini if item not in head), key=lambda item: rank.get(item.originalname, len(rank)))
    return head + [item for item in items if not uses_mini_run(item)] + rest


def forkserver_dir(work: Path) -> Path:
    """The fork server's folder (socket, log, times.jsonl) beside the copy at ``work``."""
    return work.parent / f"{work.name}-forkserver"


def command_times(work: Path) -> list[dict[str, Any]]:
    """The fork server's log of the commands it ran for the copy at ``work``, one dict per command
    in the order they finished: ``argv``, ``cwd``, ``start`` (epoch seconds), ``wall_s``, ``cpu_s``
    (the command and the processes it waited for), ``rc``.  Empty without a fork server."""
    path = forkserver_dir(work) / "times.jsonl"
    if not path.exists():
        return []
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]


def repro(work: Path, env: dict[str, str]) -> str:
    return run(["dvc", "repro"], work, env)


def numbers(obj: Any, prefix: str = "") -> dict[str, float]:
    """Flat ``{dotted key: number}`` of a nested JSON object (``values`` without the strings,
    booleans and nulls)."""
    return {k: v for k, v in values(obj, prefix).items() if isinstance(v, (int, float)) and not isinstance(v, bool)}


def values(obj: Any, prefix: str = "") -> dict[str, Any]:
    """Flat ``{dotted key: value}`` of a nested JSON object, every leaf (strings, booleans and null too)."""
    if isinstance(obj, dict):
        return {k: v for key, item in obj.items() for k, v in values(item, f"{prefix}{key}.").items()}
    if isinstance(obj, list):
        return {k: v for i, item in enumerate(obj) for k, v in values(item, f"{prefix}{i}.").items()}
    return {prefix.rstrip("."): obj}


def snapshot(work: Path) -> dict[str, dict[str, Any]]:
    """``{"metrics": {<file>:<key>: value}, "stats": {<dotted key>: value}, "report": {<dotted key>:
    value}}`` of a finished run: every number of ``reports/metrics/**.json`` and of
    ``reports/dataset_stats.json``, and every verdict, estimate and bound of the report stage's
    ``reports/tables/claims.json`` and ``reports/tables/dose_response.json`` (keys ``dose_response.*``)."""
    metrics: dict[str, float] = {}
    for path in sorted((work / METRICS_DIR).rglob("*.json")):
        rel = path.relative_to(work / METRICS_DIR).as_posix()
        for key, value in numbers(json.loads(path.read_text())).items():
            metrics[f"{rel}:{key}"] = value
    stats = numbers(json.loads((work / STATS_FILE).read_text()))
    report = values(json.loads((work / CLAIMS_FILE).read_text()))
    dose = work / DOSE_FILE
    if dose.exists():  # the dose-response section's numbers and verdicts (pvi.report.dose)
        report.update(values(json.loads(dose.read_text()), "dose_response."))
    return {"metrics": metrics, "stats": stats, "report": report}
