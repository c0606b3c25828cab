"""Training throughput of every run, BEFORE (a base commit) and AFTER (this working tree), in one run.

For each run of params.yaml (``runs`` and ``scene_runs`` on every dataset, ``visual_runs`` on ``visual_datasets``) and
each data set, two worker processes -- one importing the base commit's ``src/`` with its own
params.yaml, one this tree's -- time the same batches in turn (the order alternates per run, so a
drift of the machine's load hits both sides alike):

* training: the loop's own step (the ``training_step`` hook, or loss / backward / Adam) on batches of
  ``train.batch_size`` windows of the train split, after one warm-up step on a small batch; printed
  as s/step, windows/s and agents/s (agent rows per batch / seconds per step), and the process's CPU
  seconds per step (``cpu s``, all threads: with ``--threads 1`` the figure least affected by other
  jobs on a shared machine; with 2 threads it includes OpenMP's spin-waiting);
* ``load ms``: building one ``Batch`` from the memory-mapped windows (what the training loop adds
  per step; not in s/step);
* validation: ``sample`` of ``train.val_n_samples`` futures per agent on batches of the selection
  split (windows/s);
* ``loss0``: the loss of the fresh model (seeded) on the first batch in eval mode with the global
  RNG seeded, so BEFORE and AFTER can be compared (an optimisation that keeps the arithmetic gives
  the same value; a changed model gives another);
* the predicted training time of the run's train stage from the params budget (each side's own
  params): ``seeds x (max_steps x s/step + validations x selection windows / validation windows/s)``
  (``predicted_minutes``; a base commit of the older epoch budget: epochs x (a pass + a validation)).

Data sets (``bench/bench_data.py``, generated once and cached under ``--data-dir``): the default
profile's Euro-PVI and nuScenes windows (simulated without sensor files), and a synthetic crowded
ETH/UCY-like scene (40-80 pedestrians per frame; only runs with ``pv: false`` there, as the ETH/UCY
experiment).  Visual / scene runs get random camera crops / BEV / scene rasters (no render stage here).

    .venv/bin/python bench/train_throughput.py                   # base = merge-base with main
    .venv/bin/python bench/train_throughput.py --base 1219b80 --datasets europvi crowd --runs tpp_pp sgan_pp
    .venv/bin/python bench/train_throughput.py --no-base         # AFTER only
    .venv/bin/python bench/train_throughput.py --also-env OMP_WAIT_POLICY=PASSIVE   # + a third side
    .venv/bin/python bench/train_throughput.py --also-env PVI_BENCH_PRECISION=bf16  # this tree at train.precision bf16

The machine's load average is printed with every row: on a shared machine absolute figures vary
by up to 10x; the before/after ratio of one interleaved run is what counts.
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

REPO = Path(__file__).resolve().parents[1]
MARK = "@@bench "  # worker replies on stdout start with this (library output may share stdout)
CROWD = "crowd"


def load_avg() -> str:
    try:
        return open("/proc/loadavg").read().split()[0]
    except OSError:
        return "?"


def rnn_flops(input_shape, w0_shape, w1_shape, *args, out_shape=None, **kwargs) -> int:
    """One oneDNN RNN layer: 2 x rows x gates x (input + hidden) multiply-adds (rows = steps x batch)."""
    rows = 1
    for n in input_shape[:-1]:
        rows *= n
    return 2 * rows * w0_shape[0] * (w0_shape[1] + w1_shape[1])


def rnn_backward_flops(*shapes, out_shape=None, **kwargs) -> int:
    """Its backward: the gradients of the inputs and of the weights, twice the forward."""
    return 2 * rnn_flops(*shapes[:3])


def flop_mapping() -> dict:
    """FLOP formulas the stock torch.utils.flop_counter lacks: in-place addmm_ (Trajectron++'s
    rollout backward) and the oneDNN LSTM layers (every LSTM of the other methods)."""
    import torch

    def addmm_flops(self_shape, a_shape, b_shape, *args, out_shape=None, **kwargs) -> int:
        return 2 * a_shape[0] * a_shape[1] * b_shape[1]

    aten = torch.ops.aten
    return {aten.addmm_: addmm_flops, aten.mkldnn_rnn_layer: rnn_flops, aten.mkldnn_rnn_layer_backward: rnn_backward_flops}


def matmul_rate(threads: int, dtype: str, n: int = 2048, repeat: int = 5) -> float:
    """GFLOP/s of an n x n x n ``a @ b`` in ``dtype`` at ``threads`` torch threads (best of ``repeat``)."""
    import torch

    torch.set_num_threads(threads)
    dt = getattr(torch, dtype)
    a, b = torch.randn(n, n).to(dt), torch.randn(n, n).to(dt)
    a @ b
    best = float("inf")
    for _ in range(repeat):
        t0 = time.perf_counter()
        a @ b
        best = min(best, time.perf_counter() - t0)
    return 2 * n**3 / best / 1e9


# -- worker: runs inside the tree under test (its src/ first on the path, its params.yaml) ---------
class Worker:
    def __init__(self) -> None:
        import numpy as np
        import torch

        from pvi.params import load_params

        self.np, self.torch = np, torch
        self.params = load_params()
        self.splits: dict[tuple[str, str], Any] = {}

    def split(self, root: str, name: str):
        from pvi.train.runs import load_split

        key = (root, name)
        if key not in self.splits:
            self.splits[key] = load_split(Path(root) / "windows", Path(root) / "splits.parquet", name,
                                          self.params["protocol"])
        return self.splits[key]

    def setup(self, spec: dict[str, Any]) -> dict[str, Any]:
        """The run's seeded fresh model, its optimisers, the loop's step and the batch draws of ``spec``."""
        import dataclasses

        from pvi.data.features import MODALITIES
        from pvi.models import build_model
        from pvi.models.base import Batch
        from pvi.train.loop import SELECTION_SPLIT, make_optimizers, resolve_train_config
        from pvi.train.runs import run_spec

        np, torch = self.np, self.torch
        torch.set_num_threads(spec["threads"])
        protocol = self.params["protocol"]
        run = run_spec(self.params, spec["run"])
        cfg = resolve_train_config(self.params["train"], run.train)
        train = self.split(spec["root"], "train")
        select = self.split(spec["root"], SELECTION_SPLIT[protocol])
        model_cfg = dict(run.model)
        modalities = MODALITIES[run.visual]
        for m, key in (("lidar", "bev_channels"), ("scene", "scene_channels")):
            if m in modalities and model_cfg.get(key) is None:
                model_cfg[key] = spec[key]
        torch.manual_seed(0)
        model = build_model(run.method, model_cfg, run.pp, run.pv, run.visual)
        precision = os.environ.get("PVI_BENCH_PRECISION") or getattr(cfg, "precision", "fp32")
        import pvi.models.base as model_base  # the benched tree's

        if hasattr(model_base, "resolve_precision"):  # bf16 where it is not native: an error saying so, not oneDNN's
            precision = model_base.resolve_precision(precision)
        if hasattr(model, "set_precision"):  # (a base commit before train.precision runs float32)
            model.set_precision(precision)
        opt = make_optimizers(model, cfg)
        rng = np.random.default_rng(0)
        gen = torch.Generator().manual_seed(0)
        load_s: list[float] = []

        def batch(w, ids):
            t0 = time.perf_counter()
            b = Batch.from_windows(w, protocol, ids)
            load_s.append(time.perf_counter() - t0)
            if run.visual == "none":
                return b
            a, tgt = b.n_agents, b.is_target  # random rasters of the configured sizes on the target rows
            sizes = {"camera": (3, model_cfg.get("camera_px", 32)),
                     "lidar": (model_cfg.get("bev_channels"), model_cfg.get("bev_px", 32)),
                     "scene": (model_cfg.get("scene_channels"), model_cfg.get("scene_px", 32))}
            fields = {}
            for m in modalities:
                c, px = sizes[m]
                fields[m], fields[f"{m}_mask"] = torch.rand((a, c, px, px), generator=gen), tgt.clone()
            return dataclasses.replace(b, **fields)

        def draw(w, k):
            size = min(cfg.batch_size, w.n_windows)
            return [batch(w, np.sort(rng.choice(w.n_windows, size=size, replace=False))) for _ in range(k)]

        def step(b, i):
            if hasattr(model, "training_step"):
                model.training_step(b, opt, i)
                return
            terms = model.loss(b)
            if opt is not None:
                opt.zero_grad(set_to_none=True)
                terms["loss"].backward()
                if cfg.grad_clip_norm is not None:
                    torch.nn.utils.clip_grad_norm_(model.parameters(), cfg.grad_clip_norm)
                opt.step()

        return {"model": model, "cfg": cfg, "train": train, "select": select, "rng": rng, "gen": gen, "load_s": load_s,
                "batch": batch, "draw": draw, "step": step}

    def stepper(self, spec: dict[str, Any]):
        """(the loop's step(batch, i), ``spec['steps']`` training batches) of the run (bench/profile_step.py)."""
        s = self.setup(spec)
        s["model"].train()
        return s["step"], s["draw"](s["train"], spec["steps"])

    def job(self, spec: dict[str, Any]) -> dict[str, Any]:
        np, torch = self.np, self.torch
        s = self.setup(spec)
        model, cfg, train, select, rng, gen, load_s = (s[k] for k in ("model", "cfg", "train", "select", "rng", "gen", "load_s"))
        batch, draw, step = s["batch"], s["draw"], s["step"]
        tb = draw(train, spec["steps"])
        vb = draw(select, spec["val_batches"])
        warm = batch(train, np.sort(rng.choice(train.n_windows, size=min(spec["warmup_windows"], train.n_windows),
                                               replace=False)))
        model.eval()
        with torch.no_grad():
            torch.manual_seed(0)
            try:
                loss0 = float(model.loss(tb[0])["loss"])
            except Exception:  # a method whose loss needs training mode
                loss0 = float("nan")
        model.train()
        step(warm, 0)
        t0, c0 = time.perf_counter(), time.process_time()
        for i, b in enumerate(tb):
            step(b, i + 1)
        dt = (time.perf_counter() - t0) / len(tb)
        cpu = (time.process_time() - c0) / len(tb)
        model.eval()
        t0 = time.perf_counter()
        with torch.no_grad():
            for b in vb:
                model.sample(b, cfg.val_n_samples, generator=gen)
        dv = (time.perf_counter() - t0) / len(vb)
        model.train()
        flops = float("nan")
        try:
            from torch.utils.flop_counter import FlopCounterMode

            with FlopCounterMode(display=False, custom_mapping=flop_mapping()) as fc:
                step(tb[0], len(tb) + 1)
            flops = float(fc.get_total_flops())
        except Exception:  # an op the counter cannot follow: no figure rather than a wrong one
            pass
        n_win = float(np.mean([b.n_windows for b in tb]))
        n_rows = float(np.mean([b.n_agents for b in tb]))
        win_s, val_win_s = n_win / dt, float(np.mean([b.n_windows for b in vb])) / dv
        n_val = select.n_windows if cfg.val_max_windows is None else min(cfg.val_max_windows, select.n_windows)
        minutes = predicted_minutes(cfg, train.n_windows, n_val, dt, val_win_s)
        # the machine's product rates right after this row's timing, in this process (a shared host's
        # speed drifts between rows: the fraction is taken against the rate of the same moment)
        rates = {dtype: matmul_rate(spec["threads"], dtype, repeat=3) for dtype in ("float32", "bfloat16")}
        return {"gflop": flops / 1e9, "gflop_s": flops / 1e9 / dt, "rate_fp32": rates["float32"],
                "rate_bf16": rates["bfloat16"], "s_step": dt, "cpu_s_step": cpu, "win_s": win_s, "agents_s": n_rows / dt, "rows": n_rows, "val_win_s": val_win_s,
                "load_ms": 1000 * float(np.mean(load_s)), "loss0": loss0, "minutes": minutes,
                "train_windows": train.n_windows, "select_windows": select.n_windows, "load": load_avg()}


def predicted_minutes(cfg: Any, n_train: int, n_val: int, s_step: float, val_win_s: float) -> float:
    """The train stage's predicted minutes from the budget of ``cfg`` (the worker's own tree: the
    step budget ``seeds x (max_steps steps + a validation every val_every_steps and at the last)``,
    or, for a base commit of the epoch budget, ``epochs x (one pass + a validation)``)."""
    val_s = n_val / val_win_s
    if hasattr(cfg, "max_steps"):
        from pvi.train.loop import validation_steps

        per_seed = cfg.max_steps * s_step + len(validation_steps(cfg)) * val_s
        return len(getattr(cfg, "seeds", [0])) * per_seed / 60
    epochs = max(cfg.epochs, 0)  # the epoch budget of a base commit before the step budget
    per_epoch = n_train if cfg.windows_per_epoch is None else min(n_train, cfg.windows_per_epoch)
    return (epochs * (per_epoch * s_step / cfg.batch_size + val_s) + (val_s if epochs == 0 else 0.0)) / 60


def worker_main() -> None:
    w = Worker()
    print(MARK + json.dumps({"ready": True}), flush=True)
    for line in sys.stdin:
        spec = json.loads(line)
        try:
            out = w.job(spec)
        except Exception as exc:  # reported in the table, the other runs go on
            out = {"error": f"{type(exc).__name__}: {exc}"}
        print(MARK + json.dumps(out), flush=True)


# -- parent -----------------------------------------------------------------------------------------
class WorkerProcess:
    """A worker process answering JSON lines (replies on stdout start with ``mark``)."""

    def __init__(self, name: str, cmd: list[str], cwd: Path, env: dict[str, str], mark: str = MARK) -> None:
        self.name, self.mark = name, mark
        self.proc = subprocess.Popen(cmd, cwd=cwd, env=env, stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
        self.first = self.read()

    def read(self) -> dict[str, Any]:
        assert self.proc.stdout is not None
        for line in self.proc.stdout:
            if line.startswith(self.mark):
                return json.loads(line[len(self.mark):])
        raise SystemExit(f"bench worker {self.name} exited ({self.proc.wait()})")

    def ask(self, spec: dict[str, Any]) -> dict[str, Any]:
        assert self.proc.stdin is not None
        self.proc.stdin.write(json.dumps(spec) + "\n")
        self.proc.stdin.flush()
        return self.read()

    def close(self) -> None:
        if self.proc.stdin:
            self.proc.stdin.close()
        self.proc.wait()


def tree_worker(name: str, tree: Path, env_extra: dict[str, str]) -> WorkerProcess:
    """This script's worker over ``tree`` (its ``src`` first on the path, cwd = the tree for its params.yaml)."""
    env = {**os.environ, **env_extra, "PYTHONPATH": str(tree / "src") + os.pathsep + os.environ.get("PYTHONPATH", "")}
    return WorkerProcess(name, [sys.executable, str(Path(__file__).resolve()), "--worker"], tree, env)


def base_tree(commit: str, root: Path) -> Path:
    """``src/`` and ``params.yaml`` of ``commit`` (git archive, cached under ``root``)."""
    sha = subprocess.run(["git", "rev-parse", commit], cwd=REPO, capture_output=True, text=True, check=True).stdout.strip()
    tree = root / f"code-{sha[:12]}"
    if not (tree / "params.yaml").exists():
        tree.mkdir(parents=True, exist_ok=True)
        archive = subprocess.run(["git", "archive", sha, "src", "params.yaml"], cwd=REPO, capture_output=True, check=True)
        subprocess.run(["tar", "-x", "-C", str(tree)], input=archive.stdout, check=True)
    return tree


def default_base() -> str:
    out = subprocess.run(["git", "merge-base", "HEAD", "main"], cwd=REPO, capture_output=True, text=True)
    return out.stdout.strip() or "HEAD"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--base", default=None, help="commit of BEFORE (default: merge-base of HEAD and main)")
    ap.add_argument("--no-base", action="store_true", help="time AFTER only")
    ap.add_argument("--data-dir", default=None, help="bench data cache (bench/bench_data.py)")
    ap.add_argument("--datasets", nargs="+", default=["europvi", "nuscenes", CROWD])
    ap.add_argument("--runs", nargs="+", default=None, help="default: every run (crowd: those with pv false)")
    ap.add_argument("--steps", type=int, default=3, help="timed training steps per run")
    ap.add_argument("--crowd-steps", type=int, default=1, help="timed training steps per run on the crowd")
    ap.add_argument("--val-batches", type=int, default=2)
    ap.add_argument("--warmup-windows", type=int, default=8, help="windows of the warm-up step")
    ap.add_argument("--threads", type=int, default=2, help="torch threads of both workers")
    ap.add_argument("--bev-channels", type=int, default=4, help="channels of the random BEV rasters")
    ap.add_argument("--scene-channels", type=int, default=3, help="channels of the random scene rasters")
    ap.add_argument("--workers", type=int, default=1, help="simulator processes when the data is generated")
    ap.add_argument("--also-env", nargs="+", default=None, metavar="KEY=VALUE",
                    help="a third side, 'after*': this tree with these environment variables (e.g. OMP_WAIT_POLICY=PASSIVE)")
    args = ap.parse_args()
    if args.worker:
        worker_main()
        return
    sys.path.insert(0, str(Path(__file__).resolve().parent))
    import yaml

    import bench_data

    root = bench_data.data_dir(args.data_dir)
    params = yaml.safe_load((REPO / "params.yaml").read_text())
    data = {}
    for ds in args.datasets:
        data[ds] = bench_data.data_set(ds, root, args.workers) / "processed"
    sides = []
    base = None if args.no_base else (args.base or default_base())
    if base is not None:
        sides.append(tree_worker("before", base_tree(base, root), {}))
    sides.append(tree_worker("after", REPO, {}))
    if args.also_env:
        sides.append(tree_worker("after*", REPO, dict(kv.split("=", 1) for kv in args.also_env)))
        print(f"after*: this tree with {' '.join(args.also_env)}")
    runs = {s: list(params.get(s) or {}) for s in ("runs", "scene_runs", "visual_runs")}
    visual_datasets = params.get("visual_datasets") or ["europvi"]
    head = git_head()
    print(f"before: {base or '-'}   after: {head} (working tree{' + changes' if dirty() else ''})")
    print(f"torch threads: {args.threads}; OMP_WAIT_POLICY={os.environ.get('OMP_WAIT_POLICY', '(unset)')}; "
          f"{os.cpu_count()} CPUs; load average at start {load_avg()}")
    rate = {dt: matmul_rate(args.threads, dt) for dt in ("float32", "bfloat16")}
    print(f"this machine's 2048^3 matrix product at {args.threads} thread(s): float32 {rate['float32']:.0f} GFLOP/s, "
          f"bfloat16 {rate['bfloat16']:.0f} GFLOP/s (GFLOP: matrix products, convolutions and LSTM layers of one "
          f"training step, forward + backward; %fp32 / %bf16: the step's GFLOP/s over the rates measured again by the "
          f"worker right after each row)")
    print(f"{'dataset':<9}{'run':<21}{'side':<7}{'s/step':>8}{'cpu s':>8}{'win/s':>8}{'agents/s':>10}{'rows':>7}{'load ms':>8}"
          f"{'val win/s':>10}{'loss0':>12}{'train min':>10}{'GFLOP':>7}{'GFLOP/s':>8}{'%fp32':>6}{'%bf16':>6}"
          f"{'speedup':>8}{'load':>6}")
    totals: dict[str, float] = {}
    k = 0
    for ds in args.datasets:
        for section, names in runs.items():
            for run in names:
                if args.runs and run not in args.runs:
                    continue
                if section == "visual_runs" and ds not in visual_datasets:
                    continue
                spec_run = params[section][run]
                if ds == CROWD and (spec_run.get("pv") or spec_run.get("visual", "none") != "none"):
                    continue  # ETH/UCY: no ego, no sensors
                spec = {"root": str(data[ds]), "run": run, "threads": args.threads, "val_batches": args.val_batches,
                        "steps": args.crowd_steps if ds == CROWD else args.steps, "warmup_windows": args.warmup_windows,
                        "bev_channels": args.bev_channels, "scene_channels": args.scene_channels}
                order = sides[k % len(sides):] + sides[:k % len(sides)]  # rotate: each side goes first in turn
                k += 1
                res = {s.name: s.ask(spec) for s in order}
                for s in sides:
                    r = res[s.name]
                    if "error" in r:
                        print(f"{ds:<9}{run:<21}{s.name:<7} error: {r['error']}", flush=True)
                        continue
                    speed = ""
                    if s.name != "before" and "before" in res and "win_s" in res["before"]:
                        speed = f"{r['win_s'] / res['before']['win_s']:.2f}x"
                    totals[s.name] = totals.get(s.name, 0.0) + (r["minutes"] if ds != CROWD else 0.0)
                    print(f"{ds:<9}{run:<21}{s.name:<7}{r['s_step']:>8.3f}{r['cpu_s_step']:>8.3f}{r['win_s']:>8.1f}{r['agents_s']:>10.0f}"
                          f"{r['rows']:>7.0f}{r['load_ms']:>8.1f}{r['val_win_s']:>10.1f}{r['loss0']:>12.6g}"
                          f"{(r['minutes'] if ds != CROWD else float('nan')):>10.2f}{r['gflop']:>7.1f}{r['gflop_s']:>8.1f}"
                          f"{r['gflop_s'] / r.get('rate_fp32', rate['float32']):>6.0%}"
                          f"{r['gflop_s'] / r.get('rate_bf16', rate['bfloat16']):>6.0%}{speed:>8}{r['load']:>6}",
                          flush=True)
        print(f"{ds}: {data[ds]}", flush=True)
    for name, minutes in totals.items():
        print(f"predicted training time of the profile's in-domain train stages ({name}, datasets {args.datasets}): "
              f"{minutes:.1f} min")
    print(f"load average at end {load_avg()}")
    for s in sides:
        s.close()


def git_head() -> str:
    return subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=REPO, capture_output=True, text=True).stdout.strip()


def dirty() -> bool:
    return bool(subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], cwd=REPO, capture_output=True,
                               text=True).stdout.strip())


if __name__ == "__main__":
    main()
