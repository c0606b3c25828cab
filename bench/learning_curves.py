"""Learning curves: train each learned run until its validation Best-of-20 FDE@3s plateaus.

    python bench/learning_curves.py --data data/processed [--datasets europvi nuscenes] [--runs R ...]
        [--max-steps 5000] [--val-every 50] [--patience 5] [--min-rel 0.01] [--reference-step 200]
        [--seed 0] [--threads 2] [--csv FILE]

For every run of params ``runs`` with a trained method (not ``cv`` / ``cv_sampled``; or ``--runs``)
on every dataset, trains with the training loop of the pipeline (``pvi.train.loop.fit``: the run's
own method, hparams and train overrides; the budget from the flags, which default to params
``train``) on ``<data>/<dataset>/windows`` + ``splits.parquet`` (the extract and split stages'
outputs: ``dvc repro split`` for the profile in params.yaml), validating every ``--val-every``
steps, until the plateau rule stops it (``pvi.train.loop.plateau_reached``: the best val FDE
improved by at most ``--min-rel`` over the last ``--patience`` validations) or ``--max-steps``.
Printed per run and dataset: optimiser steps and wall time to the stop, whether it plateaued, the
plateau value (best val FDE), the best val FDE within the first ``--reference-step`` steps (what a
``max_steps: 200`` budget selects: the budget before this issue) and its gap to the plateau, and
the whole curve when ``--csv`` is given (one row per validation).  The load average is printed
with the figures: on a shared machine the wall times vary; the steps and values do not.
"""
from __future__ import annotations

import argparse
import math
import os
import sys
import tempfile
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "src"))
from pvi.models import build_model  # noqa: E402
from pvi.params import load_params  # noqa: E402
from pvi.train.loop import SELECTION_SPLIT, fit, resolve_train_config  # noqa: E402
from pvi.train.runs import load_split, load_visual, run_spec  # noqa: E402
from pvi.train.seeding import PURPOSE_INIT, derive_seed, seed_everything  # noqa: E402

BASELINES = ("cv", "cv_sampled")


def curve(params: dict, dataset: str, run: str, data: Path, args: argparse.Namespace, out: Path) -> dict:
    spec = run_spec(params, run)
    protocol = params["protocol"]
    budget = {"max_steps": args.max_steps, "val_every_steps": args.val_every, "plateau_patience": args.patience,
              "plateau_min_rel_improvement": args.min_rel, "min_steps": 0, "seeds": [args.seed]}
    cfg = resolve_train_config(params["train"], {**spec.train, **{k: v for k, v in budget.items() if v is not None}})
    windows, splits = data / dataset / "windows", data / dataset / "splits.parquet"
    train_w = load_split(windows, splits, "train", protocol)
    select_split = SELECTION_SPLIT[protocol]
    select_w = load_split(windows, splits, select_split, protocol)
    visual = load_visual(spec, run, args.features / dataset if args.features and spec.visual != "none" else None)
    seed_everything(derive_seed(args.seed, PURPOSE_INIT))
    model = build_model(spec.method, spec.model, spec.pp, spec.pv, spec.visual)
    t0 = time.perf_counter()
    times: dict[int, float] = {}

    def log_fn(metrics: dict, step: int) -> None:
        times[step] = time.perf_counter() - t0

    res = fit(model, train_w, select_w, cfg, protocol=protocol, select_split=select_split, seed=args.seed,
              out_dir=out / dataset / run, fingerprint=f"bench-{dataset}-{run}", log_fn=log_fn, visual=visual)
    values = [(h["step"], h[res.select_metric]) for h in res.history]
    early = [v for s, v in values if s <= args.reference_step]
    return {"dataset": dataset, "run": run, "method": spec.method, "steps": res.steps_done,
            "wall_s": res.wall_time_s, "plateaued": res.plateaued, "plateau": res.best_value,
            "best_step": res.best_step, "at_reference": min(early) if early else math.nan,
            "curve": [(s, v, times.get(s, math.nan)) for s, v in values], "metric": res.select_metric}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", type=Path, default=Path("data/processed"), help="folder of <dataset>/windows, splits.parquet")
    ap.add_argument("--features", type=Path, help="folder of <dataset>/ render features (visual runs only)")
    ap.add_argument("--datasets", nargs="+", default=["europvi", "nuscenes"])
    ap.add_argument("--runs", nargs="+", help="keys of params runs (default: every trained run)")
    ap.add_argument("--max-steps", type=int, default=5000)
    ap.add_argument("--val-every", type=int, default=None, help="default: params train.val_every_steps")
    ap.add_argument("--patience", type=int, default=None, help="default: params train.plateau_patience")
    ap.add_argument("--min-rel", type=float, default=None, help="default: params train.plateau_min_rel_improvement")
    ap.add_argument("--reference-step", type=int, default=200, help="the budget to compare with (steps)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--csv", type=Path, help="write every validation of every curve here")
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)
    params = load_params()
    runs = args.runs or [r for r, spec in params["runs"].items() if spec["method"] not in BASELINES]
    load0 = os.getloadavg()
    print(f"load average at start {load0[0]:.2f} {load0[1]:.2f} on {os.cpu_count()} cores; torch threads {args.threads}")
    rows = []
    with tempfile.TemporaryDirectory(prefix="pvi-curves-") as tmp:
        for ds in args.datasets:
            for run in runs:
                r = curve(params, ds, run, args.data, args, Path(tmp))
                rows.append(r)
                print(f"{ds:<9}{run:<14}{r['steps']:>7} steps {r['wall_s']:>8.1f} s  plateaued {str(r['plateaued']):<5}"
                      f"  plateau {r['plateau']:.4f} (step {r['best_step']})  best by step {args.reference_step}: "
                      f"{r['at_reference']:.4f} ({100 * (r['at_reference'] / r['plateau'] - 1):+.1f} %)  "
                      f"load {os.getloadavg()[0]:.1f}", flush=True)
    metric = rows[0]["metric"] if rows else "val FDE"
    print(f"\n| dataset | run | steps to stop | wall time (s) | plateaued | plateau {metric} | "
          f"best within {args.reference_step} steps | gap |")
    print("|---|---|---|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['dataset']} | {r['run']} | {r['steps']} | {r['wall_s']:.0f} | {'yes' if r['plateaued'] else 'no'} | "
              f"{r['plateau']:.3f} | {r['at_reference']:.3f} | {100 * (r['at_reference'] / r['plateau'] - 1):+.1f} % |")
    load1 = os.getloadavg()
    print(f"\nload average at end {load1[0]:.2f} {load1[1]:.2f} (machine shared: wall times are upper bounds)")
    if args.csv:
        import pandas as pd

        pd.DataFrame([{"dataset": r["dataset"], "run": r["run"], "step": s, "value": v, "elapsed_s": t}
                      for r in rows for s, v, t in r["curve"]]).to_csv(args.csv, index=False)
        print(f"wrote {args.csv}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
