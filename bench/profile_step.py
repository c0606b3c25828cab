"""Where a training step's time goes: torch.profiler over a few steps of one run, one table per run.

Builds the run's model exactly as ``bench/train_throughput.py`` does (params.yaml, the bench data
of ``bench/bench_data.py``), trains ``--warmup`` steps, then profiles ``--steps`` steps (the loop's
``training_step`` hook, or loss / backward / Adam) and prints the operators with the most self CPU
time, their share of the step, the count per step, and the step's FLOPs
(``torch.utils.flop_counter`` with the LSTM layers and in-place products added: matrix products, convolutions, LSTMs) against its time.

    .venv/bin/python bench/profile_step.py --dataset europvi --runs cvae tpp_pp --threads 1
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(Path(__file__).resolve().parent))


def main() -> None:
    import bench_data

    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--dataset", default="europvi", choices=bench_data.DATA_SETS,
                    help="the bench data set (bench/bench_data.py); europvi_crowded: the dense Euro-PVI-format crowd")
    ap.add_argument("--runs", nargs="+", required=True)
    ap.add_argument("--steps", type=int, default=3)
    ap.add_argument("--warmup", type=int, default=1)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--top", type=int, default=25)
    ap.add_argument("--data-dir", default=None)
    ap.add_argument("--precision", default=None, help="fp32 | bf16 (default: params train.precision)")
    args = ap.parse_args()

    import torch
    from torch.profiler import ProfilerActivity, profile
    from torch.utils.flop_counter import FlopCounterMode

    from train_throughput import Worker, flop_mapping

    torch.set_num_threads(args.threads)
    if args.precision:
        import os

        os.environ["PVI_BENCH_PRECISION"] = args.precision
    root = bench_data.data_set(args.dataset, bench_data.data_dir(args.data_dir)) / "processed"
    w = Worker()
    for run in args.runs:
        step, batches = w.stepper({"root": str(root), "run": run, "threads": args.threads,
                                   "steps": args.warmup + args.steps + 1, "bev_channels": 4, "scene_channels": 3})
        for i in range(args.warmup):
            step(batches[i], i)
        with FlopCounterMode(display=False, custom_mapping=flop_mapping()) as fc:
            step(batches[args.warmup], args.warmup)
        flops = fc.get_total_flops()
        t0 = time.perf_counter()
        with profile(activities=[ProfilerActivity.CPU]) as prof:
            for i in range(args.warmup + 1, args.warmup + 1 + args.steps):
                step(batches[i], i)
        dt = (time.perf_counter() - t0) / args.steps
        rows = sum(b.n_agents for b in batches) / len(batches)
        print(f"\n== {args.dataset} {run}: {dt:.3f} s/step under the profiler, {rows:.0f} agent rows per batch, "
              f"{flops / 1e9:.2f} GFLOP per step (matrix products, convolutions, LSTMs) = {flops / dt / 1e9:.1f} GFLOP/s")
        ev = sorted(prof.key_averages(), key=lambda e: -e.self_cpu_time_total)
        total = sum(e.self_cpu_time_total for e in ev)
        print(f"{'operator':<48}{'self ms/step':>13}{'share':>8}{'calls/step':>11}")
        for e in ev[: args.top]:
            print(f"{e.key[:47]:<48}{e.self_cpu_time_total / 1e3 / args.steps:>13.1f}{e.self_cpu_time_total / total:>8.1%}"
                  f"{e.count / args.steps:>11.0f}")


if __name__ == "__main__":
    main()
