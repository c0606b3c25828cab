"""Per-stage breakdown of a `dvc repro`: wall and CPU seconds per DVC stage and per stage family.

    .venv/bin/python bench/repro_stages.py                          # the mini profile, every stage
    .venv/bin/python bench/repro_stages.py --profile default --set simulate.europvi.sensors.enabled=false \
        --targets train@europvi-sgan_pp --cprofile 'train@europvi-sgan_pp'
    .venv/bin/python bench/repro_stages.py --startup                # import cost of each pipeline script only

The repository is copied into a temporary folder (``tests/mini_run.make_copy``: tracked and
untracked-but-not-ignored files, the profile applied, its own git repository and SQLite MLflow
store), then ``dvc repro [targets]`` runs there with a ``python`` shim first on ``PATH``: every
stage command's ``python`` is timed as a child process (wall, user + system CPU of it and of the
processes it waited for, peak RSS) and tagged with ``DVC_STAGE``.  A stage's *dvc* time is the
wall time from its ``Running stage`` line to the next one (the command plus DVC's own hashing,
caching and lock writing); *overhead* is that minus the command's wall time.

``--startup`` times ``python pipeline/<script>.py --help`` for every script: what a stage pays
before it does any work (imports; MLflow is imported later, when a run is logged, and is timed
as ``import mlflow`` on its own line).

``--cprofile REGEX``: the stages whose name matches run under cProfile; for each, the seconds
spent in imports, loading the windows / splits, the training epochs, validation, checkpoints,
MLflow (calls from pvi code into mlflow, the store set-up included) and the rest -- how a train
stage's wall time splits beyond what ``bench/train_throughput.py`` predicts (it times the
optimiser steps and validation only).  cProfile slows Python-heavy code: read the shares.

Prints the load average before and after: on a shared machine compare stages within one run.
"""
from __future__ import annotations

import argparse
import json
import os
import pstats
import re
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import yaml

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "tests"))
import mini_run  # noqa: E402  (tests/mini_run.py: the copy the test suite runs in)

SHIM = '''#!{python} -S
# bench/repro_stages.py: time one python command of a dvc stage (wall, CPU of it and its children)
import json, os, sys, time
log, real = os.environ["PVI_BENCH_LOG"], {python!r}
stage = os.environ.get("DVC_STAGE", "")
args = sys.argv[1:]
pattern = os.environ.get("PVI_BENCH_CPROFILE")
t0 = time.time()
name = os.path.join(log, "%d-%d" % (time.time_ns(), os.getpid()))
if pattern and stage and __import__("re").search(pattern, stage):
    args = ["-m", "cProfile", "-o", name + ".prof"] + args
pid = os.posix_spawn(real, [real] + args, os.environ)
_, status, ru = os.wait4(pid, 0)
with open(name + ".json", "w") as f:
    json.dump({{"stage": stage, "argv": " ".join(sys.argv[1:]), "start": t0, "wall": time.time() - t0,
               "user": ru.ru_utime, "sys": ru.ru_stime, "maxrss_kb": ru.ru_maxrss}}, f)
sys.exit(os.waitstatus_to_exitcode(status))
'''
RUNNING = re.compile(r"^Running stage '([^']+)'")
# cProfile attribution: (label, how to find the function in the stats key (file, line, name))
PHASES = [
    ("imports", lambda f, n: f.startswith("<frozen importlib._bootstrap") and n == "_find_and_load"),
    ("load windows/splits", lambda f, n: f.endswith("pvi/train/runs.py") and n in ("load_split", "load_visual")),
    ("train epochs", lambda f, n: f.endswith("pvi/train/loop.py") and n == "train_epoch"),
    ("validation", lambda f, n: f.endswith("pvi/train/loop.py") and n == "validate"),
    ("checkpoints", lambda f, n: f.endswith("pvi/train/loop.py") and n == "_atomic_save"),
    ("evaluation (sampling + metrics)", lambda f, n: f.endswith("pvi/train/evaluation.py") and n == "evaluate_run"),
]


def write_shim(folder: Path) -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    shim = folder / "python"
    shim.write_text(SHIM.format(python=sys.executable))
    shim.chmod(0o755)
    return folder


def run_repro(work: Path, env: dict[str, str], targets: list[str]) -> tuple[list[tuple[str, float]], float, int, float]:
    """``dvc repro`` streamed: the (stage, time of its 'Running stage' line) list, the end time, rc
    and the CPU seconds of dvc and everything it waited for."""
    marks: list[tuple[str, float]] = []
    proc = subprocess.Popen(["dvc", "repro", *targets], cwd=work, env=env, stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True, bufsize=1)
    tail: list[str] = []
    assert proc.stdout is not None
    for line in proc.stdout:
        m = RUNNING.match(line)
        if m:
            marks.append((m.group(1), time.time()))
            print(f"  [{time.strftime('%H:%M:%S')}] {m.group(1)}", flush=True)
        tail = (tail + [line])[-30:]
    _, status, ru = os.wait4(proc.pid, 0)
    proc.returncode = rc = os.waitstatus_to_exitcode(status)
    if rc:
        print("".join(tail), file=sys.stderr)
    return marks, time.time(), rc, ru.ru_utime + ru.ru_stime


def profile_breakdown(prof: Path) -> dict[str, float]:
    st = pstats.Stats(str(prof)).stats  # {(file, line, name): (cc, nc, tt, ct, callers)}
    out = {label: 0.0 for label, _ in PHASES}
    for (f, _, n), (_, _, _, ct, _) in st.items():
        for label, match in PHASES:
            if match(f, n):
                out[label] += ct
    mlflow = 0.0
    for (f, _, n), (_, _, _, _, callers) in st.items():
        if "/mlflow/" in f:
            mlflow += sum(v[3] for (cf, _, _), v in callers.items() if "/pvi/" in cf)
    out["mlflow calls from pvi"] = mlflow
    total = max(v[3] for v in st.values())
    out["other"] = total - sum(out.values())
    out["total (profiled)"] = total
    return out


def startup(env: dict[str, str], cwd: Path) -> list[dict]:
    """Wall / CPU of each pipeline script's ``--help`` (and of ``import mlflow``) in a child."""
    rows = []
    cmds = [[f"pipeline/{p.name}", "--help"] for p in sorted((cwd / "pipeline").glob("*.py"))]
    cmds += [["-c", "import mlflow, mlflow.tracking"], ["-c", "import torch"], ["-c", "pass"]]
    for cmd in cmds:
        t0 = time.time()
        pid = os.posix_spawn(sys.executable, [sys.executable, *cmd], env)
        _, status, ru = os.wait4(pid, 0)
        rows.append({"cmd": " ".join(cmd), "wall": time.time() - t0, "cpu": ru.ru_utime + ru.ru_stime,
                     "ok": os.waitstatus_to_exitcode(status) == 0})
    return rows


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--profile", default="mini", help="profiles/<name>.yaml, or default (params.yaml)")
    ap.add_argument("--set", action="append", default=[], help="dotted override on top, e.g. train.epochs=1")
    ap.add_argument("--targets", nargs="*", default=[], help="dvc repro targets (default: every stage)")
    ap.add_argument("--work", type=Path, help="run in this (new) folder and keep it")
    ap.add_argument("--cprofile", help="regex of stage names to run under cProfile")
    ap.add_argument("--startup", action="store_true", help="only time each pipeline script's start-up")
    ap.add_argument("--json", type=Path, help="also write every figure here")
    args = ap.parse_args(argv)
    overrides = {k: yaml.safe_load(v) for k, _, v in (s.partition("=") for s in args.set)}
    print(f"{os.cpu_count()} CPUs; load average before: {os.getloadavg()}", flush=True)
    with tempfile.TemporaryDirectory(prefix="pvi-repro-bench-") as tmp:
        work = args.work or Path(tmp) / "repo"
        t0 = time.time()
        env = mini_run.make_copy(work, profile=args.profile, overrides=overrides, keep_lock=True)  # as a user's
        if args.startup:
            rows = startup(env, work)
            print(f"{'command':55s} {'wall s':>7s} {'cpu s':>7s}")
            for r in rows:
                print(f"{r['cmd'][:55]:55s} {r['wall']:7.2f} {r['cpu']:7.2f}{'' if r['ok'] else '  FAILED'}")
            print(f"load average after: {os.getloadavg()}")
            if args.json:
                args.json.write_text(json.dumps({"startup": rows}, indent=1))
            return 0
        log = work / ".bench" / "log"
        log.mkdir(parents=True)
        env = {**env, "PATH": f"{write_shim(work / '.bench' / 'bin')}{os.pathsep}{env['PATH']}",
               "PVI_BENCH_LOG": str(log)}
        if args.cprofile:
            env["PVI_BENCH_CPROFILE"] = args.cprofile
        print(f"copy ready in {time.time() - t0:.1f} s: {work}; dvc repro {' '.join(args.targets)}", flush=True)
        t_start = time.time()
        marks, t_end, rc, cpu_all = run_repro(work, env, args.targets)
        cmds = sorted((json.loads(p.read_text()) for p in log.glob("*.json")), key=lambda r: r["start"])
        ends = [t for _, t in marks[1:]] + [t_end]
        rows = []
        for (stage, t), t_next in zip(marks, ends):
            mine = [c for c in cmds if c["stage"] == stage]
            cmd_wall = sum(c["wall"] for c in mine)
            rows.append({"stage": stage, "family": stage.split("@")[0], "dvc_wall": t_next - t,
                         "cmd_wall": cmd_wall, "cpu": sum(c["user"] + c["sys"] for c in mine),
                         "maxrss_mb": max((c["maxrss_kb"] for c in mine), default=0) / 1024,
                         "overhead": t_next - t - cmd_wall})
        print(f"\n{'stage':42s} {'dvc s':>7s} {'cmd s':>7s} {'cpu s':>7s} {'ovh s':>6s} {'rss MB':>7s}")
        for r in rows:
            print(f"{r['stage'][:42]:42s} {r['dvc_wall']:7.1f} {r['cmd_wall']:7.1f} {r['cpu']:7.1f} "
                  f"{r['overhead']:6.1f} {r['maxrss_mb']:7.0f}")
        fams: dict[str, dict[str, float]] = {}
        for r in rows:
            f = fams.setdefault(r["family"], {"n": 0, "dvc_wall": 0.0, "cmd_wall": 0.0, "cpu": 0.0, "overhead": 0.0})
            f["n"] += 1
            for k in ("dvc_wall", "cmd_wall", "cpu", "overhead"):
                f[k] += r[k]
        total = t_end - t_start
        print(f"\n{'family':24s} {'stages':>6s} {'dvc s':>8s} {'share':>6s} {'cmd s':>8s} {'cpu s':>8s} {'ovh s':>7s} {'s/stage':>8s}")
        for name, f in sorted(fams.items(), key=lambda kv: -kv[1]["dvc_wall"]):
            print(f"{name:24s} {f['n']:6d} {f['dvc_wall']:8.1f} {f['dvc_wall'] / total:6.1%} {f['cmd_wall']:8.1f} "
                  f"{f['cpu']:8.1f} {f['overhead']:7.1f} {f['dvc_wall'] / f['n']:8.1f}")
        before_first = marks[0][1] - t_start if marks else total
        print(f"\ndvc repro: {total:.1f} s wall for {len(rows)} stages (rc {rc}); dvc before the first stage "
              f"{before_first:.1f} s; commands {sum(r['cmd_wall'] for r in rows):.1f} s wall, "
              f"{sum(r['cpu'] for r in rows):.1f} s CPU; DVC overhead {sum(r['overhead'] for r in rows):.1f} s wall, "
              f"dvc's own CPU {cpu_all - sum(r['cpu'] for r in rows):.1f} s")
        profiles = {}
        for prof in sorted(log.glob("*.prof")):
            rec = json.loads(prof.with_suffix(".json").read_text())
            profiles[rec["stage"]] = b = profile_breakdown(prof)
            print(f"\ncProfile of {rec['stage']} ({rec['wall']:.1f} s wall under the profiler):")
            for k, v in b.items():
                print(f"  {k:34s} {v:8.2f} s")
        print(f"load average after: {os.getloadavg()} (a shared machine: compare within one run)")
        if args.json:
            args.json.write_text(json.dumps({"stages": rows, "families": fams, "total_s": total, "cpu_s": cpu_all,
                                             "profiles": profiles}, indent=1))
        return rc


if __name__ == "__main__":
    sys.exit(main())
