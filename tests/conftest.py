"""Session fixtures shared by the integration and regression tests."""
from __future__ import annotations

import sys
from dataclasses import dataclass
from typing import Iterator
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent))
import mini_run  # noqa: E402  (tests/mini_run.py)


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
