"""Session fixtures shared by the integration and regression tests."""
from __future__ import annotations

import sys
from dataclasses import dataclass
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
def mini_run_session(tmp_path_factory: pytest.TempPathFactory) -> MiniRun:
    """ONE `dvc repro` of the mini profile per pytest session (integration + regression tests)."""
    work = tmp_path_factory.mktemp("mini") / "repo"
    env = mini_run.make_copy(work)
    mini_run.repro(work, env)
    return MiniRun(work, env, mini_run.snapshot(work))
