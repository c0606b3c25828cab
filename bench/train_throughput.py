"""Training throughput of every run on this machine, and the predicted training time of the profile.

For each run of params.yaml (``runs`` and ``scene_runs`` on every dataset, ``visual_runs`` on
``visual_datasets`` or the datasets given), at its own config (method, pp/pv, model hparams, train overrides), times
training steps (the loop's own step: ``training_step`` hook or loss/backward/Adam) on batches of
``train.batch_size`` windows of the extracted train split, and the validation draw
(``sample`` of ``train.val_n_samples`` futures) on batches of the selection split.  Prints
windows/s, agent-steps/s (agent rows x (obs_len + pred_len) per second), and the predicted time of
the run's training stage from the params budget:

    epochs x (windows_per_epoch / train windows/s + selection windows / validation windows/s)

(the whole split when ``windows_per_epoch`` / ``val_max_windows`` is null), then the total over
all runs.  Visual / scene runs without the render stage's ``data/features/<dataset>`` are timed on
random crops / BEV / scene rasters of the configured sizes (``--bev-channels``, ``--scene-channels``).  Needs the extract + split
stages' outputs (``dvc repro split``).

    .venv/bin/python bench/train_throughput.py [--datasets europvi nuscenes] [--runs R ...] [--steps 3] [--threads 2]
"""
from __future__ import annotations

import argparse
import dataclasses
import time
from pathlib import Path

import numpy as np
import torch

from pvi.data.features import MODALITIES, VisualFeatures
from pvi.models import build_model
from pvi.models.base import Batch
from pvi.params import load_params
from pvi.train.loop import SELECTION_SPLIT, TrainConfig, make_optimizers, resolve_train_config, windows_per_epoch
from pvi.train.runs import RUN_SECTIONS, load_split, run_spec


def one_step(model, opt, batch: Batch, step: int, cfg: TrainConfig) -> None:
    if hasattr(model, "training_step"):
        model.training_step(batch, opt, step)
        return
    terms = model.loss(batch)
    if opt is not None:
        opt.zero_grad(set_to_none=True)
        terms["loss"].backward()
        opt.step()


def random_visual(batch: Batch, visual: str, model_cfg: dict, gen: torch.Generator) -> Batch:
    """The batch with random camera crops / BEV / scene rasters (those of ``visual``) on its target
    rows (no features folder)."""
    a, tgt = batch.n_agents, batch.is_target
    sizes = {"camera": (3, model_cfg.get("camera_px", 32)), "lidar": (model_cfg.get("bev_channels"), model_cfg.get("bev_px", 32)),
             "scene": (model_cfg.get("scene_channels"), model_cfg.get("scene_px", 32))}
    fields = {}
    for m in MODALITIES[visual]:
        c, px = sizes[m]
        fields[m], fields[f"{m}_mask"] = torch.rand((a, c, px, px), generator=gen), tgt.clone()
    return dataclasses.replace(batch, **fields)


def timed(fn, items) -> float:
    t0 = time.perf_counter()
    for k, item in enumerate(items):
        fn(k, item)
    return (time.perf_counter() - t0) / max(len(items), 1)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--datasets", nargs="+", default=None, help="default: params datasets")
    ap.add_argument("--runs", nargs="+", default=None, help="default: every run of runs, visual_runs and scene_runs")
    ap.add_argument("--steps", type=int, default=3, help="timed steps per run (after 1 warm-up)")
    ap.add_argument("--threads", type=int, default=torch.get_num_threads())
    ap.add_argument("--bev-channels", type=int, default=4, help="BEV channels of the random rasters (no features folder)")
    ap.add_argument("--scene-channels", type=int, default=3, help="scene raster channels of the random rasters (no features folder)")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    params = load_params()
    protocol = params["protocol"]
    datasets = args.datasets or list(params["datasets"])
    visual_datasets = params.get("visual_datasets") or ["europvi"]
    runs = [(section, r) for section in RUN_SECTIONS for r in (params.get(section) or {})]
    if args.runs:
        runs = [(s, r) for s, r in runs if r in args.runs]
    print(f"torch threads: {args.threads}")
    head = f"{'dataset':<10}{'run':<22}{'s/step':>8}{'win/s':>8}{'agent-steps/s':>15}{'val win/s':>10}{'epochs':>7}{'train (min)':>12}"
    print(head)
    total = 0.0
    per_run: dict[str, float] = {}
    for ds in datasets:
        root = Path("data/processed") / ds
        train = load_split(root / "windows", root / "splits.parquet", "train", protocol)
        select = load_split(root / "windows", root / "splits.parquet", SELECTION_SPLIT[protocol], protocol)
        features_dir = Path("data/features") / ds
        for section, run in runs:
            if section == "visual_runs" and ds not in visual_datasets:
                continue
            spec = run_spec(params, run)
            cfg = resolve_train_config(params["train"], spec.train)
            vis = None
            model_cfg = dict(spec.model)
            if spec.visual != "none":
                vis = VisualFeatures.load(features_dir, spec.visual) if features_dir.is_dir() else None
                for m, key, default in (("lidar", "bev_channels", args.bev_channels), ("scene", "scene_channels", args.scene_channels)):
                    if m in MODALITIES[spec.visual] and model_cfg.get(key) is None:
                        model_cfg[key] = default if vis is None else (vis.bev_channels if m == "lidar" else vis.scene_channels)
            torch.manual_seed(0)
            model = build_model(spec.method, model_cfg, spec.pp, spec.pv, spec.visual)
            opt = make_optimizers(model, cfg)
            rng = np.random.default_rng(0)
            gen = torch.Generator().manual_seed(0)

            def batches(w, k):
                out = []
                for _ in range(k):
                    ids = np.sort(rng.choice(w.n_windows, size=min(cfg.batch_size, w.n_windows), replace=False))
                    b = Batch.from_windows(w, protocol, ids, visual=vis)
                    out.append(random_visual(b, spec.visual, model_cfg, gen)
                               if spec.visual != "none" and vis is None else b)
                return out

            tb, vb = batches(train, args.steps + 1), batches(select, 2)
            model.train()
            one_step(model, opt, tb[0], 0, cfg)
            dt = timed(lambda k, b: one_step(model, opt, b, k + 1, cfg), tb[1:])
            model.eval()
            with torch.no_grad():
                dv = timed(lambda k, b: model.sample(b, cfg.val_n_samples, generator=gen), vb)
            n_win = np.mean([b.n_windows for b in tb[1:]])
            n_rows = np.mean([b.n_agents for b in tb[1:]])
            win_s, val_win_s = n_win / dt, np.mean([b.n_windows for b in vb]) / dv
            n_val = select.n_windows if cfg.val_max_windows is None else min(cfg.val_max_windows, select.n_windows)
            epochs = max(cfg.epochs, 0)
            minutes = (epochs * (windows_per_epoch(train, cfg) / win_s + n_val / val_win_s)
                       + (n_val / val_win_s if epochs == 0 else 0.0)) / 60
            total += minutes
            per_run[run] = per_run.get(run, 0.0) + minutes
            steps_per_row = train.obs_len + train.pred_len
            print(f"{ds:<10}{run:<22}{dt:>8.3f}{win_s:>8.1f}{n_rows * steps_per_row / dt:>15.0f}{val_win_s:>10.1f}"
                  f"{epochs:>7}{minutes:>12.2f}", flush=True)
        print(f"{ds}: {train.n_windows} train windows, {select.n_windows} selection windows")
    print(f"predicted training time of the profile (all train stages, sequential): {total:.1f} min")
    for run, minutes in sorted(per_run.items(), key=lambda kv: -kv[1]):
        print(f"  {run:<22}{minutes:>7.1f} min ({100 * minutes / max(total, 1e-9):.0f} %)")


if __name__ == "__main__":
    main()
