"""Training throughput of every method on this machine, on the pipeline's own windows.

For each method of ``pvi.models.MODELS`` at its params.yaml config (``models.<method>``), times
training steps (the loop's own step: ``training_step`` hook or loss/backward/Adam) on batches of
``train.batch_size`` windows of the extracted train split, and prints windows/s, agent-steps/s
(agent rows x (obs_len + pred_len) per second) and the projected time of one epoch of the
dataset's train split.  Needs the extract + split stages' outputs (``dvc repro split``).

    .venv/bin/python bench/train_throughput.py [--datasets europvi nuscenes] [--steps 5] [--threads 2]
"""
from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np
import torch

from pvi.models import MODELS, build_model
from pvi.models.base import Batch
from pvi.params import load_params
from pvi.train.loop import TrainConfig, make_optimizers, resolve_train_config
from pvi.train.runs import load_split


def one_step(model, opt, batch: Batch, step: int, cfg: TrainConfig) -> None:
    if hasattr(model, "training_step"):
        model.training_step(batch, opt, step)
        return
    terms = model.loss(batch)
    if opt is not None:
        opt.zero_grad(set_to_none=True)
        terms["loss"].backward()
        opt.step()


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--datasets", nargs="+", default=["europvi", "nuscenes"])
    ap.add_argument("--methods", nargs="+", default=sorted(MODELS))
    ap.add_argument("--steps", type=int, default=5, help="timed steps per method (after 1 warm-up)")
    ap.add_argument("--threads", type=int, default=torch.get_num_threads())
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    params = load_params()
    models_params = params.get("models", {})
    print(f"torch threads: {args.threads}")
    print(f"{'dataset':<10}{'method':<18}{'s/step':>8}{'windows/s':>11}{'agent-steps/s':>15}{'epoch (min)':>13}")
    for ds in args.datasets:
        root = Path("data/processed") / ds
        train = load_split(root / "windows", root / "splits.parquet", "train", params["protocol"])
        for method in args.methods:
            cfg_dict = dict(models_params.get(method, {}) or {})
            pp, pv = method not in ("cv", "cv_sampled", "cvae", "beta_cvae"), True
            pv = pv and pp
            model = build_model(method, cfg_dict, pp=pp, pv=pv)
            tcfg = resolve_train_config(params["train"])
            opt = make_optimizers(model, tcfg)
            rng = np.random.default_rng(0)
            ids = [rng.choice(train.n_windows, size=min(tcfg.batch_size, train.n_windows), replace=False)
                   for _ in range(args.steps + 1)]
            batches = [Batch.from_windows(train, params["protocol"], np.sort(i)) for i in ids]
            model.train()
            one_step(model, opt, batches[0], 0, tcfg)
            t0 = time.perf_counter()
            for k, b in enumerate(batches[1:], start=1):
                one_step(model, opt, b, k, tcfg)
            dt = (time.perf_counter() - t0) / args.steps
            n_win = np.mean([b.n_windows for b in batches[1:]])
            n_rows = np.mean([b.n_agents for b in batches[1:]])
            steps_per_row = train.obs_len + train.pred_len
            epoch_min = train.n_windows / (n_win / dt) / 60
            print(f"{ds:<10}{method:<18}{dt:>8.3f}{n_win / dt:>11.1f}{n_rows * steps_per_row / dt:>15.0f}{epoch_min:>13.2f}")
        print(f"{ds}: {train.n_windows} train windows")


if __name__ == "__main__":
    main()
