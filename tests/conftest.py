"""Session fixtures shared by the integration and regression tests, and the suite's scheduling.

``make test`` runs the suite on pytest-xdist workers (``-n auto --dist loadgroup``: a work unit is
an xdist group or one test, handed out the largest first, then in collection order, at most two
ahead per worker).  ``pytest_collection_modifyitems`` below makes two long mini-run tests
(``BUILDER_TESTS``) the one group, so its worker starts the one mini ``dvc repro`` at once and
runs them right after it; then come the tests that do not need the mini run, then the other
mini-run tests: by the time a worker reaches those, the run is (nearly) done, and every worker
runs them on its own copy of it (``mini_run_session``).  Each process -- a worker, the mini run's
stage commands -- uses one torch / OpenMP thread (``mini_run.ONE_THREAD``): with one worker per
core, more threads only compete for the same cores.  See docs/performance.md#tests-make-test.
"""
from __future__ import annotations

import json
import os
import sys
from dataclasses import dataclass
from typing import Iterator
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent))
import mini_run  # noqa: E402  (tests/mini_run.py)

for _name, _value in mini_run.ONE_THREAD.items():  # before torch is first imported by a test module
    os.environ.setdefault(_name, _value)

MINI_RUN_GROUP = "mini_run"  # the xdist group of the tests that run right after the repro, on its worker
# Seconds below: the last profile of the suite (docs/performance.md#tests-make-test).  Names only order the queue and
# pick the group: every selected test runs either way.
# The group: the worker that builds the mini run runs these two right after it (~80 s each).
BUILDER_TESTS = ("test_data_stages_are_byte_identical_when_forced", "test_paper_profile_smoke_run_end_to_end")
# The first of the other mini-run tests: the MLflow-server test (~150 s) starts its server before it
# waits for the mini run, so a worker that reaches it early spends the wait on that start.
LONG_MINI_TESTS = ("test_pipeline_over_http_and_report_reads_it_back",)


def pytest_configure(config: pytest.Config) -> None:
    # pytest-xdist registers it too; this keeps a run without xdist (``-p no:xdist``) warning-free
    config.addinivalue_line("markers", "xdist_group(name): tests that must run on one xdist worker")
    config.addinivalue_line("markers", "mini_run: uses the session's mini run (fixture mini_run_session)"
                                       " without naming it as an argument")
    config.addinivalue_line("markers", "bf16: runs a model at train.precision bf16; skipped where the CPU has no native"
                                       " bfloat16 kernels (pvi.models.base.native_bf16), where bf16 is refused")


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    """Order the collection for ``--dist loadgroup``, which hands out work units (an xdist group, or
    one test) the largest first, then in this order, each worker holding at most two ahead:
    ``BUILDER_TESTS`` first, as one xdist group, so that one worker starts the mini ``dvc repro``
    at once and then runs them; then every test that does not use the mini run; then the other
    mini-run tests, ``LONG_MINI_TESTS`` first.  A worker that reaches those while the repro still
    runs waits for it (``mini_run_session``); each worker runs them on its own copy of the run."""
    items[:] = mini_run.schedule(items, _uses_mini_run, BUILDER_TESTS, LONG_MINI_TESTS)
    if any(item.get_closest_marker("bf16") for item in items):
        from pvi.models.base import native_bf16

        if not native_bf16():
            skip = pytest.mark.skip(reason="no native bfloat16 kernels on this CPU (AVX-512 BF16 / AMX): oneDNN's bf16 "
                                           "LSTM cannot run, and train.precision auto runs fp32 here")
            for item in items:
                if item.get_closest_marker("bf16"):
                    item.add_marker(skip)
    for item in items:
        if _uses_mini_run(item) and item.originalname in BUILDER_TESTS:
            item.add_marker(pytest.mark.xdist_group(MINI_RUN_GROUP))


def _uses_mini_run(item: pytest.Item) -> bool:
    return "mini_run_session" in getattr(item, "fixturenames", ()) or item.get_closest_marker("mini_run") is not None


@dataclass
class MiniRun:
    work: Path  # this worker's copy of the finished run
    env: dict  # environment for commands run there
    snapshot: dict  # metrics / stats right after the first `dvc repro` (before any test changes it)


@pytest.fixture(scope="session")
def mini_run_session(tmp_path_factory: pytest.TempPathFactory) -> Iterator[MiniRun]:
    """ONE `dvc repro` of the mini profile per pytest session (integration + regression tests).

    Under pytest-xdist the workers share it: the first worker that asks builds it, under a file
    lock in the folder the workers' base temp dirs share, and leaves a pristine copy and the
    snapshot there; a worker that asks later waits for the lock, then works on its own copy of the
    pristine one (``mini_run.clone``), so the tests that change their copy (a forced rerun, an
    edited params.yaml) disturb no other worker's.  The builder works on the run it built.  The
    stages' ``python`` commands go through a fork server per worker (``tests/forkserver.py``: torch,
    MLflow, pandas imported once); ``PVI_TEST_FORKSERVER=0`` turns it off."""
    base = tmp_path_factory.getbasetemp()
    shared = base.parent if os.environ.get("PYTEST_XDIST_WORKER") else base
    shared = shared / "mini-shared"
    shared.mkdir(exist_ok=True)
    pristine, snap_file, failed = shared / "pristine", shared / "snapshot.json", shared / "FAILED.txt"
    server = None
    try:
        with mini_run.file_lock(shared / "lock"):
            if failed.exists():
                pytest.fail(f"the mini run failed on another worker:\n{failed.read_text()}", pytrace=False)
            if not snap_file.exists():  # this worker builds it
                work = tmp_path_factory.mktemp("mini") / "repo"
                try:
                    server = mini_run.start_forkserver(work, mini_run.make_copy(work))
                    mini_run.repro(work, server.env)
                    snapshot = mini_run.snapshot(work)
                    mini_run.clone(work, pristine)  # what the other workers copy
                except BaseException as e:  # the other workers fail at once instead of trying again
                    failed.write_text(f"{type(e).__name__}: {e}")
                    raise
                snap_file.write_text(json.dumps(snapshot))
        if server is None:  # built by another worker: a private copy of it
            work = tmp_path_factory.mktemp("mini") / "repo"
            server = mini_run.start_forkserver(work, mini_run.clone(pristine, work))
            snapshot = json.loads(snap_file.read_text())
        yield MiniRun(work, server.env, snapshot)
    finally:
        if server is not None:
            server.stop()
