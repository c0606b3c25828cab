"""Session fixtures shared by the integration and regression tests, and the suite's scheduling.

``make test`` runs the suite on pytest-xdist workers (``-n auto --dist loadgroup``): every test that
uses the ``mini_run_session`` fixture is put in ONE xdist group (``pytest_collection_modifyitems``
below), so the one mini ``dvc repro`` runs once, on one worker, while the other workers run the
rest.  Each process -- a worker, the mini run's stage commands -- uses one torch / OpenMP thread
(``mini_run.ONE_THREAD``): with one worker per core, more threads only compete for the same cores.
"""
from __future__ import annotations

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

MINI_RUN_GROUP = "mini_run"  # the xdist group of the tests that share the mini dvc repro


def pytest_configure(config: pytest.Config) -> None:
    # pytest-xdist registers it too; this keeps a run without xdist (``-p no:xdist``) warning-free
    config.addinivalue_line("markers", "xdist_group(name): tests that must run on one xdist worker")


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    """The tests that use the mini run go into one xdist group (one worker, one ``dvc repro``) and
    first in the collection, so that under ``--dist loadgroup`` their worker starts the repro at
    once (xdist hands out its work units in collection order, the largest group first)."""
    for item in items:
        if _uses_mini_run(item):
            item.add_marker(pytest.mark.xdist_group(MINI_RUN_GROUP))
    items.sort(key=lambda item: not _uses_mini_run(item))  # stable


def _uses_mini_run(item: pytest.Item) -> bool:
    return "mini_run_session" in getattr(item, "fixturenames", ())


@dataclass
class MiniRun:
    work: Path  # the temporary copy
    env: dict  # environment for commands run there
    snapshot: dict  # metrics / stats right after the first `dvc repro` (before any test changes it)


@pytest.fixture(scope="session")
def mini_run_session(tmp_path_factory: pytest.TempPathFactory) -> Iterator[MiniRun]:
    """ONE `dvc repro` of the mini profile per pytest session (integration + regression tests).

    The stages' ``python`` commands go through a fork server (``tests/forkserver.py``: torch,
    MLflow, pandas imported once) for the whole session; ``PVI_TEST_FORKSERVER=0`` turns it off."""
    work = tmp_path_factory.mktemp("mini") / "repo"
    server = mini_run.start_forkserver(work, mini_run.make_copy(work))
    try:
        mini_run.repro(work, server.env)
        yield MiniRun(work, server.env, mini_run.snapshot(work))
    finally:
        server.stop()
