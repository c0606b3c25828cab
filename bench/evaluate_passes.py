"""The evaluate stage's two sampling passes, timed per seed: Best-of-N over the test split and the
KDE NLL pass (``evaluate.nll_n_samples`` samples on ``evaluate.nll_max_windows`` windows), for a
fresh model of each run (the cost does not depend on the weights) at each precision, each pass
drawn in one ``model.sample`` call per batch (``max_sample_rows`` null), in chunks of
``evaluate.max_sample_rows`` with the batch encoded again for every chunk (``per chunk``: the code
before ``Predictor.sample_chunks``) and in chunks with the batch encoded once (``chunked``: the
stage's way).

    .venv/bin/python bench/evaluate_passes.py [--dataset europvi] [--runs tpp_pppv jbcvae_pppv sgan_pp] [--threads 1]

Data: the default-profile windows of ``bench/bench_data.py``. Prints seconds per seed and pass;
the KDE itself (numpy) is timed apart.  ``--flops``: also the GFLOP of each chunked pass (matrix
products and LSTM layers, counted as ``bench/train_throughput.py`` counts a step, in an extra
untimed pass) and its GFLOP/s against this machine's 2048^3 product rate at the precision's dtype
(measured after each run's row), so "at the arithmetic" is a number.
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--dataset", default="europvi")
    ap.add_argument("--runs", nargs="+", default=["tpp_pppv", "jbcvae_pppv", "sgan_pp"])
    ap.add_argument("--precisions", nargs="+", default=None, help="default: fp32, and bf16 where it is native")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--data-dir", default=None)
    ap.add_argument("--flops", action="store_true", help="count each chunked pass's GFLOP (an extra pass per row)")
    args = ap.parse_args()

    import torch

    import bench_data
    from pvi.metrics.summary import per_target_nll
    from pvi.models import build_model, sample_targets
    from pvi.models.base import native_bf16, resolve_precision
    from pvi.params import load_params
    from pvi.train.evaluation import evaluate_config, nll_windows, target_batches
    from pvi.train.runs import load_split, run_spec

    torch.set_num_threads(args.threads)
    params = load_params()
    protocol = params["protocol"]
    root = bench_data.default_data(args.dataset, bench_data.data_dir(args.data_dir), 1) / "processed"
    test_w = load_split(root / "windows", root / "splits.parquet", "test", protocol)
    ecfg = evaluate_config(params)
    nll_ids = nll_windows(test_w, ecfg, int(params["seed"]))
    batches = target_batches(test_w, nll_ids, ecfg.nll_batch_targets)
    print(f"{args.dataset}: {test_w.n_windows} test windows, {int(test_w.is_target.sum())} targets; NLL pass "
          f"{ecfg.nll_n_samples} samples on {len(nll_ids)} windows in {len(batches)} batches; {args.threads} thread(s); "
          f"max_sample_rows {ecfg.max_sample_rows}")
    print(f"{'run':<14}{'precision':<10}{'best-of-N s (one call)':>23}{'(per chunk)':>12}{'(chunked)':>10}"
          f"{'NLL s (one call)':>17}{'(per chunk)':>12}{'(chunked)':>10}{'KDE s':>7}")
    sides = [(None, False), (ecfg.max_sample_rows, True), (ecfg.max_sample_rows, False)]  # (max_rows, encode per chunk)
    n_best = max(ecfg.n_samples)
    for run in args.runs:
        spec = run_spec(params, run)
        for precision in args.precisions or (["fp32", "bf16"] if native_bf16() else ["fp32"]):
            precision = resolve_precision(precision)
            torch.manual_seed(0)
            model = build_model(spec.method, spec.model, spec.pp, spec.pv, spec.visual).set_precision(precision).eval()
            best_s, nll_s, kde_s = {}, {}, 0.0
            for side in sides:
                max_rows, per_chunk = side
                if per_chunk:  # every chunk a sample_chunks call of its own: the batch encoded per chunk
                    model.sample_chunks = lambda b, sizes, gen=None, m=model: (
                        next(type(m).sample_chunks(m, b, [k], gen)) for k in sizes)
                t0 = time.perf_counter()
                sample_targets(model, test_w, protocol, n_best, ecfg.batch_size, 0, max_rows=max_rows)
                best_s[side] = time.perf_counter() - t0
                nll_s[side] = 0.0
                for i, ids in enumerate(batches):
                    sub = test_w.select(ids)
                    t0 = time.perf_counter()
                    s = sample_targets(model, sub, protocol, ecfg.nll_n_samples, len(ids), i, max_rows=max_rows)
                    t1 = time.perf_counter()
                    nll_s[side] += t1 - t0
                    if max_rows is None:
                        per_target_nll(s, sub.fut[sub.is_target], dt=test_w.dt, horizons_s=ecfg.horizons_s,
                                       log_pdf_min=ecfg.nll_log_pdf_min, bandwidth_floor_m=ecfg.nll_bandwidth_floor_m)
                        kde_s += time.perf_counter() - t1
                model.__dict__.pop("sample_chunks", None)
            print(f"{run:<14}{precision:<10}{best_s[sides[0]]:>23.1f}{best_s[sides[1]]:>12.1f}{best_s[sides[2]]:>10.1f}"
                  f"{nll_s[sides[0]]:>17.1f}{nll_s[sides[1]]:>12.1f}{nll_s[sides[2]]:>10.1f}{kde_s:>7.1f}", flush=True)
            if args.flops:
                from torch.utils.flop_counter import FlopCounterMode

                from train_throughput import flop_mapping, matmul_rate

                with FlopCounterMode(display=False, custom_mapping=flop_mapping()) as fc:
                    sample_targets(model, test_w, protocol, n_best, ecfg.batch_size, 0, max_rows=ecfg.max_sample_rows)
                g_best = fc.get_total_flops() / 1e9
                with FlopCounterMode(display=False, custom_mapping=flop_mapping()) as fc:
                    for i, ids in enumerate(batches):
                        sample_targets(model, test_w.select(ids), protocol, ecfg.nll_n_samples, len(ids), i,
                                       max_rows=ecfg.max_sample_rows)
                g_nll = fc.get_total_flops() / 1e9
                rate = matmul_rate(args.threads, "bfloat16" if precision == "bf16" else "float32")
                b_s, n_s = best_s[sides[2]], nll_s[sides[2]]
                print(f"    chunked: Best-of-N {g_best:.0f} GFLOP = {g_best / b_s:.0f} GFLOP/s, NLL pass {g_nll:.0f} GFLOP = "
                      f"{g_nll / n_s:.0f} GFLOP/s; 2048^3 {'bfloat16' if precision == 'bf16' else 'float32'} product "
                      f"{rate:.0f} GFLOP/s at {args.threads} thread(s): {g_best / b_s / rate:.0%} / {g_nll / n_s / rate:.0%}",
                      flush=True)


if __name__ == "__main__":
    main()
