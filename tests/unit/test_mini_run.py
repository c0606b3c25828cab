"""The test helpers that share the session's mini run between pytest-xdist workers
(tests/mini_run.py: ``clone``, ``file_lock``, ``schedule``; used by tests/conftest.py)."""
from __future__ import annotations

import subprocess
import sys
from pathlib import Path
from types import SimpleNamespace

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
import mini_run  # noqa: E402


def test_clone_is_an_independent_copy_with_its_own_environment(tmp_path):
    src = tmp_path / "repo"
    (src / "data/processed").mkdir(parents=True)
    (src / "params.yaml").write_text("a: 1\n")
    (src / "data/processed/w.bin").write_bytes(bytes(range(256)))
    (src / "data/link").symlink_to("processed/w.bin")  # relative link: stays a link
    dst = tmp_path / "clone" / "repo"
    dst.parent.mkdir()
    env = mini_run.clone(src, dst)
    assert sorted(p.relative_to(dst).as_posix() for p in dst.rglob("*")) == \
        ["data", "data/link", "data/processed", "data/processed/w.bin", "params.yaml"]
    assert (dst / "data/link").is_symlink() and (dst / "data/link").readlink() == Path("processed/w.bin")
    assert (dst / "data/processed/w.bin").read_bytes() == bytes(range(256))
    # changing the clone in place (as a test that edits params.yaml does) leaves the source alone
    (dst / "params.yaml").write_text("a: 2\n")
    with open(dst / "data/processed/w.bin", "r+b") as f:
        f.write(b"\xff")
    assert (src / "params.yaml").read_text() == "a: 1\n"
    assert (src / "data/processed/w.bin").read_bytes()[:1] == b"\x00"
    assert env["PYTHONPATH"] == str(dst / "src")
    assert env["MLFLOW_TRACKING_URI"] == f"sqlite:///{dst / 'mlflow-test.db'}"


LOCK_PROBE = """
import fcntl, sys
with open(sys.argv[1], "a") as f:
    try:
        fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        print("held")
    else:
        print("free")
"""


def test_file_lock_excludes_another_process_until_released(tmp_path):
    lock = tmp_path / "lock"

    def probe() -> str:
        return subprocess.run([sys.executable, "-c", LOCK_PROBE, str(lock)], capture_output=True, text=True,
                              check=True).stdout.strip()

    with mini_run.file_lock(lock):
        assert probe() == "held"
    assert probe() == "free"
    with mini_run.file_lock(lock):  # can be taken again by the same process
        assert probe() == "held"


def test_schedule_puts_the_first_mini_run_tests_first_then_the_others_then_the_long_ones():
    def item(name: str, mini: bool) -> SimpleNamespace:
        return SimpleNamespace(originalname=name, mini=mini)

    a, m1, b, f2, m2, long2, c, f1, long1 = (
        item("a", False), item("m1", True), item("b", False), item("f2", True), item("m2", True),
        item("long2", True), item("c", False), item("f1", True), item("long1", True))
    items = [a, m1, b, f2, m2, long2, c, f1, long1]
    order = mini_run.schedule(items, lambda i: i.mini, ("f1", "f2"), ("long1", "long2"))
    assert [i.originalname for i in order] == ["f2", "f1", "a", "b", "c", "long1", "long2", "m1", "m2"]
    # none of ``first`` selected (``-k``): the first mini-run test leads
    order = mini_run.schedule([a, m1, long1, b], lambda i: i.mini, ("f1",), ("long1",))
    assert [i.originalname for i in order] == ["m1", "a", "b", "long1"]
    assert mini_run.schedule([a, b], lambda i: i.mini, ("f1",), ("long1",)) == [a, b]  # no mini-run test
