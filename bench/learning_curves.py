"""Learning curves: train each learned run until its validation Best-of-20 FDE@3s plateaus.

    python bench/learning_curves.py --data data/processed [--datasets europvi nuscenes] [--runs R ...]
        [--max-steps 5000] [--val-every 50] [--patience 5] [--min-rel 0.01] [--reference-step 200]
        [--seed 0] [--threads 2] [--precision auto|fp32|bf16] [--csv FILE] [--set KEY=VALUE ...]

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
the whole curve when ``--csv`` is given (one row per validation).  ``--set runs.beta_cvae.model.sigma_param=exp``
(repeatable; dotted keys into params.yaml, values read as YAML) trains a variant: an A/B of one
option is two invocations on the same data and seed, one with ``--set``.  The load average is printed
with the figures: on a shared machine the wall times vary; the steps and values do not.

    python bench/learning_curves.py --from-mlflow sqlite:///mlflow.db [--git-commit SHA] [--reference-step 200] [--csv FILE]

trains nothing: the same table (one row per run, dataset and seed) from the finished train runs of
an MLflow store (e.g. a ``dvc repro`` of the default profile: its budget, its plateau rule), from
each run's logged validation history, ``steps``, ``plateaued`` and ``wall_time_s``.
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
from pvi.train.loop import SELECTION_SPLIT, fit, logged_selection_metric, resolve_train_config  # noqa: E402
from pvi.train.runs import load_split, load_visual, run_spec  # noqa: E402
from pvi.train.seeding import PURPOSE_INIT, derive_seed, seed_everything  # noqa: E402

BASELINES = ("cv", "cv_sampled")


def curve(params: dict, dataset: str, run: str, data: Path, args: argparse.Namespace, out: Path) -> dict:
    spec = run_spec(params, run)
    protocol = params["protocol"]
    budget = {"max_steps": args.max_steps, "val_every_steps": args.val_every, "plateau_patience": args.patience,
              "plateau_min_rel_improvement": args.min_rel, "min_steps": 0, "seeds": [args.seed],
              "precision": args.precision}
    cfg = resolve_train_config(params["train"], {**spec.train, **{k: v for k, v in budget.items() if v is not None}})
    windows, splits = data / dataset / "windows", data / dataset / "splits.parquet"
    train_w = load_split(windows, splits, "train", protocol)
    select_split = SELECTION_SPLIT[protocol]
    select_w = load_split(windows, splits, select_split, protocol)
    visual = load_visual(spec, run, args.features / dataset if args.features and spec.visual != "none" else None)
    seed_everything(derive_seed(args.seed, PURPOSE_INIT))
    model = build_model(spec.method, spec.model, spec.pp, spec.pv, spec.visual).set_precision(cfg.precision)
    t0 = time.perf_counter()
    times: dict[int, float] = {}

    def log_fn(metrics: dict, step: int) -> None:
        times[step] = time.perf_counter() - t0

    res = fit(model, train_w, select_w, cfg, protocol=protocol, select_split=select_split, seed=args.seed,
              out_dir=out / dataset / run, fingerprint=f"bench-{dataset}-{run}", log_fn=log_fn, visual=visual)
    values = [(h["step"], h[res.select_metric]) for h in res.history]
    early = [v for s, v in values if s <= args.reference_step]
    return {"dataset": dataset, "run": run, "seed": args.seed, "method": spec.method, "steps": res.steps_done,
            "wall_s": res.wall_time_s, "plateaued": res.plateaued, "plateau": res.best_value,
            "best_step": res.best_step, "at_reference": min(early) if early else math.nan,
            "curve": [(s, v, times.get(s, math.nan)) for s, v in values], "metric": res.select_metric}


def from_mlflow(uri: str, reference_step: int, commit: str | None = None) -> list[dict]:
    """The ``curve`` rows of every finished train run of learned methods in the MLflow store ``uri``
    (of the git commit starting with ``commit`` only, when given)."""
    import mlflow
    from mlflow.tracking import MlflowClient

    mlflow.set_tracking_uri(uri)
    client = MlflowClient()
    experiments = [e.experiment_id for e in client.search_experiments()]
    runs = client.search_runs(experiments, "tags.stage = 'train' and attributes.status = 'FINISHED'",
                              max_results=50_000, order_by=["attributes.start_time ASC"])
    rows = []
    for r in runs:
        tags, metrics = r.data.tags, r.data.metrics
        if tags.get("method") in BASELINES or (commit and not tags.get("git_commit", "").startswith(commit)):
            continue
        params = r.data.params
        if tags.get("protocol") not in SELECTION_SPLIT or not {"train.val_horizons_s", "train.val_n_samples"} <= set(params):
            continue
        # the metric model selection used, named as the training loop names it (leak_free: val/fde_3s_n20)
        metric = logged_selection_metric(tags["protocol"], params)
        if metric not in metrics:
            continue
        values = sorted((m.step, m.value) for m in client.get_metric_history(r.info.run_id, metric))
        best_step, best = min(values, key=lambda sv: (sv[1], sv[0]))
        early = [v for st, v in values if st <= reference_step]
        rows.append({"dataset": tags.get("dataset", "?"), "run": tags.get("run", r.info.run_name),
                     "seed": tags.get("seed", "?"), "method": tags.get("method"),
                     "steps": int(metrics.get("steps", values[-1][0])), "wall_s": metrics.get("wall_time_s", math.nan),
                     "plateaued": tags.get("plateaued") == "true", "plateau": best, "best_step": best_step,
                     "at_reference": min(early) if early else math.nan,
                     "curve": [(st, v, math.nan) for st, v in values], "metric": metric})
    return rows


def set_param(params: dict, item: str) -> None:
    """Apply one ``KEY=VALUE`` override (dotted key into ``params``, VALUE parsed as YAML) in place;
    every key but the last must name an existing mapping.  The mappings on the key's path are copied
    first: params.yaml's anchors make several runs share one ``model`` mapping (``*trajectron_pp``),
    and the override is for the run it names only."""
    import yaml

    key, sep, value = item.partition("=")
    if not sep or not key:
        raise SystemExit(f"--set {item!r}: expected KEY=VALUE (e.g. runs.cvae.model.class_merge=after)")
    *path, last = key.split(".")
    node = params
    for i, k in enumerate(path):
        child = node.get(k) if isinstance(node, dict) else None
        if not isinstance(child, dict):
            raise SystemExit(f"--set {item!r}: {'.'.join(path[: i + 1])} is not a mapping in params.yaml")
        node[k] = dict(child)
        node = node[k]
    node[last] = yaml.safe_load(value)


def print_table(rows: list[dict], reference_step: int) -> None:
    metric = rows[0]["metric"] if rows else "val FDE"
    seeded = any("seed" in r for r in rows)
    print(f"\n| dataset | run |{' seed |' if seeded else ''} steps to stop | wall time (s) | plateaued | "
          f"plateau {metric} | best within {reference_step} steps | gap |")
    print("|---|---|" + ("---|" if seeded else "") + "---|---|---|---|---|---|")
    for r in rows:
        seed = f" {r.get('seed')} |" if seeded else ""
        print(f"| {r['dataset']} | {r['run']} |{seed} {r['steps']} | {r['wall_s']:.0f} | "
              f"{'yes' if r['plateaued'] else 'no'} | {r['plateau']:.3f} | {r['at_reference']:.3f} | "
              f"{100 * (r['at_reference'] / r['plateau'] - 1):+.1f} % |")


def write_csv(rows: list[dict], path: Path) -> None:
    import pandas as pd

    pd.DataFrame([{"dataset": r["dataset"], "run": r["run"], "seed": r.get("seed"), "step": st, "value": v,
                   "elapsed_s": t} for r in rows for st, v, t in r["curve"]]).to_csv(path, index=False)
    print(f"wrote {path}")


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
    ap.add_argument("--precision", default=None, help="auto | fp32 | bf16 (default: params train.precision)")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--csv", type=Path, help="write every validation of every curve here")
    ap.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                    help="override one params entry (dotted key, YAML value), e.g. runs.cvae.model.class_merge=after")
    ap.add_argument("--from-mlflow", metavar="URI", help="train nothing: the table of the finished train runs "
                                                          "of this MLflow store (e.g. sqlite:///mlflow.db)")
    ap.add_argument("--git-commit", metavar="SHA", help="with --from-mlflow: only the runs of this commit (tag git_commit)")
    args = ap.parse_args(argv)
    if args.from_mlflow:
        rows = from_mlflow(args.from_mlflow, args.reference_step, args.git_commit)
        if not rows:
            print(f"{args.from_mlflow}: no finished train runs of learned methods", file=sys.stderr)
            return 1
        print_table(rows, args.reference_step)
        if args.csv:
            write_csv(rows, args.csv)
        return 0
    torch.set_num_threads(args.threads)
    params = load_params()
    for item in args.overrides:
        set_param(params, item)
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
    print_table(rows, args.reference_step)
    load1 = os.getloadavg()
    print(f"\nload average at end {load1[0]:.2f} {load1[1]:.2f} (machine shared: wall times are upper bounds)")
    if args.csv:
        write_csv(rows, args.csv)
    return 0


if __name__ == "__main__":
    sys.exit(main())
