"""Peak memory and time of one training step and one Best-of-20 draw per run, against the number of
agents per window: what a dense real recording costs where the simulator's scenes hold ~7.

A batch is ``train.batch_size`` windows (params.yaml), whatever they hold, so the agent rows of a
step grow with the density of the data.  For each run and each ``--agents`` count, a fresh process
builds ``batch_size`` synthetic windows (``tests/unit/synth_windows.py``: one ego + A targets on
straight lines, Euro-PVI shape: 5 observed + 30 predicted steps at 10 Hz), the run's model from
params.yaml, and times

* ``train``: one step of the training loop itself (``pvi.train.loop.train_steps``: the model's
  ``training_step`` hook, or loss / backward / Adam), one torch thread;
* ``draw``: ``sample`` of 20 futures per agent on the same windows (the validation pass' unit);

and prints the process's peak resident memory above what it held before that call (``ru_maxrss``;
each phase in its own process, so the figures do not mask each other).  A train stage runs
``train.parallel_seeds`` such processes at once.  SoPhie (scene raster inputs) is not measured here.

    .venv/bin/python bench/train_memory.py                          # A = 7, 20, 40, 80
    .venv/bin/python bench/train_memory.py --runs tpp_pppv --agents 10 30
"""
from __future__ import annotations

import argparse
import json
import resource
import subprocess
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
RUNS = ("sgan_pppv", "tpp_pppv", "cvae", "beta_cvae", "jbcvae_pppv")


def measure(run: str, agents: int, phase: str) -> dict:
    """One phase of one run at ``agents`` per window, in this process."""
    sys.path[:0] = [str(REPO / "src"), str(REPO / "tests" / "unit")]
    import torch
    from synth_windows import straight_windows

    from pvi.models import build_model
    from pvi.models.base import Batch
    from pvi.params import load_params
    from pvi.train.loop import make_optimizers, resolve_train_config, train_steps
    from pvi.train.runs import run_spec

    torch.set_num_threads(1)
    params = load_params(REPO / "params.yaml")
    spec = run_spec(params, run)
    cfg = resolve_train_config(params["train"], spec.train)
    w = straight_windows(n_windows=cfg.batch_size, agents_per_window=agents, obs_len=5, pred_len=30, dt=0.1)
    torch.manual_seed(0)
    model = build_model(spec.method, dict(spec.model), spec.pp, spec.pv, spec.visual)
    opt = make_optimizers(model, cfg)
    before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    t0 = time.perf_counter()
    if phase == "train":
        train_steps(model, opt, w, cfg, protocol=params["protocol"], seed=0, first=0, last=1)
    else:
        model.eval()
        with torch.no_grad():
            model.sample(Batch.from_windows(w, params["protocol"]), 20, torch.Generator().manual_seed(0))
    seconds = time.perf_counter() - t0
    peak_mb = (resource.getrusage(resource.RUSAGE_SELF).ru_maxrss - before) / 1024
    return {"seconds": seconds, "peak_mb": peak_mb, "rows": int(w.n_agents)}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--runs", nargs="+", default=list(RUNS))
    ap.add_argument("--agents", type=int, nargs="+", default=[7, 20, 40, 80], help="target agents per window")
    ap.add_argument("--worker", nargs=3, metavar=("RUN", "AGENTS", "PHASE"), help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.worker:
        run, agents, phase = args.worker
        print(json.dumps(measure(run, int(agents), phase)))
        return 0
    print("| run | agents / window | agent rows / batch | train step s | train peak MB | draw-20 s | draw-20 peak MB |")
    print("|---|---|---|---|---|---|---|")
    for run in args.runs:
        for a in args.agents:
            res = {}
            for phase in ("train", "draw"):
                out = subprocess.run([sys.executable, __file__, "--worker", run, str(a), phase],
                                     capture_output=True, text=True)
                if out.returncode:
                    print(f"| {run} | {a} | failed: {out.stderr.strip().splitlines()[-1]} |||||", flush=True)
                    break
                res[phase] = json.loads(out.stdout.strip().splitlines()[-1])
            else:
                t, d = res["train"], res["draw"]
                print(f"| {run} | {a} | {t['rows']} | {t['seconds']:.2f} | {t['peak_mb']:.0f} | {d['seconds']:.2f} | "
                      f"{d['peak_mb']:.0f} |", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
