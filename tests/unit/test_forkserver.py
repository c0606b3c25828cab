"""The test suite's fork server (tests/forkserver.py): a command run through it behaves as the same
command run by a new interpreter -- argv, working directory, environment, stdin / stdout / stderr,
exit status, atexit handlers, an uncaught exception -- and anything else goes to the real one."""
from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
import mini_run  # noqa: E402

SCRIPT = """
import atexit, os, sys
atexit.register(lambda: print("atexit ran"))
print("argv", sys.argv[1:], "cwd", os.getcwd(), "X", os.environ.get("X"), "main", __name__, "path0", sys.path[0])
print("to stderr", file=sys.stderr)
print("stdin", sys.stdin.readline().strip())
if sys.argv[1] == "raise":
    raise ValueError("boom")
sys.exit(int(sys.argv[1]))
"""


@pytest.fixture
def server(tmp_path):
    work = tmp_path / "repo"
    work.mkdir()
    env = {**os.environ, "PYTHONPATH": os.environ.get("PYTHONPATH", "")}
    env.pop("PVI_TEST_FORKSERVER", None)
    srv = mini_run.start_forkserver(work, env, preload=("json",))
    assert srv.proc is not None, "the fork server did not start"
    yield srv
    srv.stop()
    assert srv.proc.wait(timeout=30) is not None


def test_a_command_through_the_server_is_the_command(server, tmp_path):
    script = tmp_path / "scripts" / "s.py"
    script.parent.mkdir()
    script.write_text(SCRIPT)
    run = lambda *args: subprocess.run(["python", str(script), *args], cwd=tmp_path, env={**server.env, "X": "y"},  # noqa: E731
                                       input="hello\n", capture_output=True, text=True)
    ok = run("0", "b")
    assert ok.returncode == 0, ok.stderr
    assert ok.stdout.splitlines() == [
        f"argv ['0', 'b'] cwd {tmp_path} X y main __main__ path0 {script.parent}", "stdin hello", "atexit ran"]
    assert ok.stderr == "to stderr\n"
    assert run("3").returncode == 3
    bad = run("raise")
    assert bad.returncode == 1 and "ValueError: boom" in bad.stderr and "atexit ran" in bad.stdout
    # a forked child, not a new interpreter: its parent is the server
    probe = tmp_path / "ppid.py"
    probe.write_text("import os; print(os.getppid())")
    out = subprocess.run(["python", str(probe)], env=server.env, capture_output=True, text=True, check=True)
    assert int(out.stdout) == server.proc.pid


def test_the_server_logs_each_command_it_ran(server, tmp_path):
    """One line per command, in order: argv, cwd and exit status (the per-stage breakdown of the
    mini run); a command given to the real interpreter is not logged."""
    script = tmp_path / "s.py"
    script.write_text("import sys; sys.exit(int(sys.argv[1]))")
    for code in ("0", "4"):
        subprocess.run(["python", str(script), code], cwd=tmp_path, env=server.env, check=False)
    subprocess.run(["python", "-c", "pass"], env=server.env, check=True)
    times = mini_run.command_times(tmp_path / "repo")
    assert [(t["argv"], t["cwd"], t["rc"]) for t in times] == [
        ([str(script), "0"], str(tmp_path), 0), ([str(script), "4"], str(tmp_path), 4)]
    assert all(t["wall_s"] >= 0 and t["cpu_s"] >= 0 and t["start"] > 0 for t in times)


def test_other_command_lines_go_to_the_real_interpreter(server, tmp_path):
    out = subprocess.run(["python", "-c", "import os, sys; print(os.getppid() == {}, sys.executable)".format(server.proc.pid)],
                         env=server.env, capture_output=True, text=True, check=True)
    assert out.stdout.split() == ["False", sys.executable]
    # a script, but another PYTHONPATH than the server's: the real interpreter too
    probe = tmp_path / "ppid.py"
    probe.write_text("import os; print(os.getppid())")
    through = subprocess.run(["python", str(probe)], env=server.env, capture_output=True, text=True, check=True)
    real = subprocess.run(["python", str(probe)], env={**server.env, "PYTHONPATH": "/elsewhere"}, capture_output=True,
                          text=True, check=True)
    assert int(through.stdout) == server.proc.pid and int(real.stdout) != server.proc.pid


def test_switched_off(tmp_path, monkeypatch):
    monkeypatch.setenv("PVI_TEST_FORKSERVER", "0")
    env = {"PATH": os.environ["PATH"]}
    srv = mini_run.start_forkserver(tmp_path / "repo", env)
    assert srv.proc is None and srv.env == env
