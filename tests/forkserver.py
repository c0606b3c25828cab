"""Test helper (not a test module): a fork server for the ``python`` commands of the mini run's stages.

Every train / evaluate stage of the mini ``dvc repro`` is a new interpreter that spends seconds of
CPU importing torch, MLflow, pandas and scipy before it does a fraction of a second of work; with
some 60 such stages plus the MLflow-server test's commands, imports were about half of ``make test``.
This server imports those third-party packages once, then forks a child per command: the child
gets the command's stdin / stdout / stderr (passed over a Unix socket), argv, working directory
and environment, runs the script as ``__main__`` (``runpy``, so the script and every ``pvi`` module
are executed afresh from the copy's ``src``, exactly as a new interpreter would), runs the
``atexit`` handlers and reports its exit status.  DVC, the stage commands, their arguments and
outputs are unchanged; only the interpreter start is shortcut.  What a fresh interpreter would
do differently: the third-party modules above are already imported (at server start, in the same
environment), and a script whose command line is not ``python <file>.py [args]`` -- or whose
``PYTHONPATH`` / interpreter flags differ from the server's -- is run by the real interpreter
(the client ``exec``s it).  ``PVI_TEST_FORKSERVER=0`` switches the server off.

    server:  python tests/forkserver.py SOCKET [MODULE ...]   (``mini_run.start_forkserver``;
             the modules to import first, default ``PRELOAD``)
    client:  the ``python`` shim ``mini_run`` puts first on PATH (``CLIENT`` below)
"""
from __future__ import annotations

import array
import atexit
import json
import os
import runpy
import signal
import socket
import sys
import threading
import time
import traceback

# imported before forking: what every train / evaluate / report stage imports anyway
PRELOAD = ("torch", "mlflow", "mlflow.tracking", "mlflow.store.tracking.sqlalchemy_store", "pandas",
           "pyarrow.parquet", "scipy.special", "scipy.stats", "matplotlib", "numpy", "yaml", "orjson", "tqdm")
ENV_SOCKET = "PVI_FORKSERVER"
MAX_MSG = 1 << 20
# where the server appends one JSON line per command (argv, start, wall and CPU seconds, exit
# status): set in the server's environment by ``mini_run.start_forkserver`` (``times.jsonl`` beside
# the socket); read by ``mini_run.command_times`` for the per-stage breakdown of the mini run
ENV_TIMES = "PVI_FORKSERVER_TIMES"
_TIMES_PATH: str | None = None

# The client: the ``python`` first on PATH in the mini run's environment (written by mini_run with
# the real interpreter's path).  ``-S``: no site import, so it starts in a few milliseconds.
CLIENT = r'''#!{python} -S
import array, json, os, socket, sys
real = {python!r}
sock_path = os.environ.get("{env}")
args = sys.argv[1:]
plain = bool(args) and args[0].endswith(".py") and not args[0].startswith("-")
if sock_path and plain and os.environ.get("PYTHONPATH") == os.environ.get("PVI_FORKSERVER_PYTHONPATH"):
    try:
        s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        s.connect(sock_path)
    except OSError:
        s = None
    if s is not None:
        msg = json.dumps({{"argv": args, "cwd": os.getcwd(), "env": dict(os.environ)}}).encode()
        s.sendmsg([len(msg).to_bytes(8, "little") + msg],
                  [(socket.SOL_SOCKET, socket.SCM_RIGHTS, array.array("i", [0, 1, 2]))])
        reply = b""
        while True:
            chunk = s.recv(64)
            if not chunk:
                break
            reply += chunk
        if reply:
            sys.exit(int(reply))
        sys.stderr.write("forkserver: the command died without an exit status\n")
        sys.exit(1)
os.execv(real, [real] + args)
'''


def _recv_request(conn: socket.socket) -> tuple[dict, list[int]]:
    fds = array.array("i")
    data, ancdata, _, _ = conn.recvmsg(MAX_MSG, socket.CMSG_SPACE(3 * fds.itemsize))
    for level, kind, payload in ancdata:
        if level == socket.SOL_SOCKET and kind == socket.SCM_RIGHTS:
            fds.frombytes(payload[: len(payload) - len(payload) % fds.itemsize])
    size = int.from_bytes(data[:8], "little")
    body = data[8:]
    while len(body) < size:
        chunk = conn.recv(size - len(body))
        if not chunk:
            raise ConnectionError("short request")
        body += chunk
    return json.loads(body), list(fds)


def _child(conn: socket.socket, listener: socket.socket) -> None:
    """In the forked child: become the command, run it, report the exit status, never return."""
    code = 1
    start_wall, start_mono, argv = time.time(), time.monotonic(), None
    try:
        signal.signal(signal.SIGCHLD, signal.SIG_DFL)
        signal.signal(signal.SIGTERM, signal.SIG_DFL)
        listener.close()
        req, fds = _recv_request(conn)
        for target, fd in zip((0, 1, 2), fds):
            os.dup2(fd, target)
            os.close(fd)
        os.chdir(req["cwd"])
        os.environ.clear()
        os.environ.update(req["env"])
        argv = list(req["argv"])
        script = argv[0]
        sys.argv = list(argv)
        sys.path[0] = os.path.dirname(os.path.abspath(script))
        if os.environ.get("COVERAGE_PROCESS_START"):  # what the coverage .pth does in a new interpreter
            import coverage

            coverage.process_startup()
        try:
            runpy.run_path(script, run_name="__main__")
            code = 0
        except SystemExit as e:
            code = e.code if isinstance(e.code, int) else (0 if e.code is None else 1)
            if e.code is not None and not isinstance(e.code, int):
                print(e.code, file=sys.stderr)
        except BaseException:  # noqa: BLE001 -- as the interpreter: traceback on stderr, status 1
            traceback.print_exc()
            code = 1
        try:
            atexit._run_exitfuncs()
        except BaseException:  # noqa: BLE001
            traceback.print_exc()
        for stream in (sys.stdout, sys.stderr):
            try:
                stream.flush()
            except (OSError, ValueError):
                pass
        _log_times(argv, req["cwd"], start_wall, time.monotonic() - start_mono, code)
        conn.sendall(str(code).encode())
    finally:
        os._exit(code if isinstance(code, int) else 1)


def _log_times(argv: list[str] | None, cwd: str, start: float, wall_s: float, code: object) -> None:
    """Append the command's line to the times file (if any): its CPU is this child's and its
    waited-for children's (a forked child's counters start at zero)."""
    if _TIMES_PATH is None:
        return
    t = os.times()
    line = {"argv": argv, "cwd": cwd, "start": round(start, 3), "wall_s": round(wall_s, 3),
            "cpu_s": round(t.user + t.system + t.children_user + t.children_system, 3), "rc": code}
    try:
        with open(_TIMES_PATH, "a") as f:  # one short write per line: O_APPEND keeps lines whole
            f.write(json.dumps(line) + "\n")
    except OSError:
        pass


def serve(sock_path: str, preload: tuple[str, ...] = PRELOAD) -> None:
    global _TIMES_PATH
    _TIMES_PATH = os.environ.get(ENV_TIMES) or None
    for name in preload:
        __import__(name)
    if threading.active_count() != 1:  # forking a process with threads is unsafe: refuse to serve
        print(f"forkserver: {threading.active_count()} threads after the imports; not serving", file=sys.stderr)
        return
    listener = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    listener.bind(sock_path)
    listener.listen(16)
    stop = []
    signal.signal(signal.SIGTERM, lambda *_: stop.append(1))
    listener.settimeout(0.5)
    sys.stdout.flush()
    sys.stderr.flush()
    while not stop:
        try:
            while os.waitpid(-1, os.WNOHANG)[0]:  # reap finished children
                pass
        except ChildProcessError:
            pass
        try:
            conn, _ = listener.accept()
        except (TimeoutError, socket.timeout):
            continue
        except InterruptedError:
            continue
        conn.settimeout(None)
        if os.fork() == 0:
            _child(conn, listener)
        conn.close()
    listener.close()
    os.unlink(sock_path)


if __name__ == "__main__":
    serve(sys.argv[1], tuple(sys.argv[2:]) or PRELOAD)
