"""A train stage's wall time with its seeds one after the other vs in parallel processes.

For each run and data set, ``pvi.train.runs.train_run`` (the train stage's library call) trains
the run's seeds with a small step budget on the bench data (``bench/bench_data.py``: the default
profile's windows), twice, into a temporary MLflow store:

* serial: ``train.parallel_seeds 1``, ``train.threads`` --serial-threads (default 2: one process
  on both cores, as before the parallel_seeds param);
* parallel: ``train.parallel_seeds`` --parallel (default: the number of seeds), ``train.threads``
  1 (one process per seed, spawned; more processes than cores time-share them);

and prints the wall seconds of each (start-up of the spawned workers included), the speed-up and
the load average.  The budget: ``--steps`` optimiser steps, validation at the last only.

    .venv/bin/python bench/parallel_seeds.py [--runs cvae sgan_pp tpp_pp] [--datasets europvi nuscenes]
"""
from __future__ import annotations

import argparse
import copy
import logging
import os
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "src"))
sys.path.insert(0, str(REPO / "bench"))

import bench_data  # noqa: E402
from pvi.params import load_params  # noqa: E402
from pvi.train.runs import train_run  # noqa: E402
from train_throughput import load_avg  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--runs", nargs="+", default=["cvae", "jbcvae_pppv", "sgan_pp", "tpp_pp"])
    ap.add_argument("--datasets", nargs="+", default=["europvi", "nuscenes"])
    ap.add_argument("--seeds", type=int, default=2)
    ap.add_argument("--steps", type=int, default=20)
    ap.add_argument("--parallel", type=int, default=None, help="train.parallel_seeds of the parallel side (default: --seeds)")
    ap.add_argument("--serial-threads", type=int, default=2)
    ap.add_argument("--data-dir", default=None)
    args = ap.parse_args()
    logging.basicConfig(level=logging.WARNING)
    params = load_params(REPO / "params.yaml")
    root = bench_data.data_dir(args.data_dir)
    parallel = args.parallel or args.seeds
    print(f"{os.cpu_count()} CPUs; seeds {args.seeds}, {args.steps} steps each; serial: {args.serial_threads} threads, "
          f"parallel: {parallel} processes x 1 thread; load average at start {load_avg()}")
    print(f"{'dataset':9s}{'run':14s}{'serial s':>10s}{'parallel s':>12s}{'speed-up':>10s}{'load':>6s}")
    with tempfile.TemporaryDirectory() as tmp:
        os.environ["MLFLOW_TRACKING_URI"] = f"sqlite:///{tmp}/mlflow.db"
        for ds in args.datasets:
            data = bench_data.default_data(ds, root) / "processed"
            for run in args.runs:
                wall = {}
                for side, parallel, threads in (("serial", 1, args.serial_threads), ("parallel", parallel, 1)):
                    p = copy.deepcopy(params)
                    p["train"].update(max_steps=args.steps, val_every_steps=args.steps, plateau_patience=None,
                                      seeds=list(range(args.seeds)), parallel_seeds=parallel, threads=threads)
                    section = "scene_runs" if run in (p.get("scene_runs") or {}) else "runs"
                    p[section][run]["train"] = {k: v for k, v in (p[section][run].get("train") or {}).items()
                                                if k not in ("max_steps", "seeds")}
                    t0 = time.perf_counter()
                    train_run(ds, run, data / "windows", data / "splits.parquet", Path(tmp) / side / ds / run, p)
                    wall[side] = time.perf_counter() - t0
                print(f"{ds:9s}{run:14s}{wall['serial']:10.1f}{wall['parallel']:12.1f}"
                      f"{wall['serial'] / wall['parallel']:10.2f}{load_avg():>6s}", flush=True)


if __name__ == "__main__":
    main()
