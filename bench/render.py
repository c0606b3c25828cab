"""Speed of the render stage: crops per second and BEVs per second on this machine, and the whole
stage's wall time.

Camera and lidar paths are timed apart (one process, the stage's own functions: the other sensor
is switched off by naming a sensor that does not exist), on the targets of the first --sequences
sequences that have sensor files; --stage then runs the stage itself (params render.workers
processes) on all targets into a temporary folder and prints its wall time and output size.
Usage (defaults: the default-profile Euro-PVI paths of dvc.yaml):

    .venv/bin/python bench/render.py [--dataset europvi] [--sequences 20] [--stage]
"""
from __future__ import annotations

import argparse
import dataclasses
import shutil
import tempfile
import time
from pathlib import Path

import pandas as pd

from pvi.params import load_params
from pvi.sensors.render import RenderConfig, render_dataset, render_targets, targets_table

OFF = "<off>"  # a sensor name no record has


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--dataset", default="europvi")
    ap.add_argument("--sequences", type=int, default=20, help="sequences timed per sensor path")
    ap.add_argument("--stage", action="store_true", help="also run the whole stage (all targets)")
    args = ap.parse_args()
    params = load_params()
    ds = args.dataset
    windows, interim = Path(f"data/processed/{ds}/windows"), Path(f"data/interim/{ds}")
    raw = Path(params["datasets"][ds]["raw"])
    cfg = dataclasses.replace(RenderConfig.from_params(params, ds), workers=1)
    tabs = {t: pd.read_parquet(interim / f"{t}.parquet") for t in ("agents", "sensors", "calibrations")}
    targets = targets_table(windows, tabs["agents"])
    with_files = set(tabs["sensors"].loc[tabs["sensors"]["exists"], "sequence"])
    seqs = sorted(s for s in targets["sequence"].unique() if s in with_files)[: args.sequences]
    sub = targets[targets["sequence"].isin(seqs)]
    n_frames = sub[["sequence", "frame"]].drop_duplicates().shape[0]
    print(f"{ds}: {len(sub)} targets over {n_frames} frames of {len(seqs)} sequences (1 process)")
    for label, c in (("camera", dataclasses.replace(cfg, lidar_sensor=OFF)),
                     ("lidar", dataclasses.replace(cfg, camera_sensor=OFF))):
        t0 = time.perf_counter()
        idx, _, _, q = render_targets(sub, tabs["sensors"], tabs["calibrations"], raw, c)
        dt = time.perf_counter() - t0
        made = int((idx["has_camera"] & idx["in_view"]).sum()) if label == "camera" else int(idx["has_lidar"].sum())
        unit = "crops" if label == "camera" else "BEVs"
        print(f"  {label:<7} {made:>6} {unit:<5} in {dt:6.2f} s: {made / dt:8.1f} {unit}/s, "
              f"{n_frames / dt:6.1f} frames/s ({len(q)} quarantined)")
    if args.stage:
        out = Path(tempfile.mkdtemp(prefix="pvi-bench-render-"))
        try:
            t0 = time.perf_counter()
            s = render_dataset(windows, interim, raw, out / "features", RenderConfig.from_params(params, ds))
            dt = time.perf_counter() - t0
            size = sum(p.stat().st_size for p in (out / "features").iterdir())
            disk = sum(p.stat().st_blocks * 512 for p in (out / "features").iterdir())
            print(f"stage render@{ds}: {s['n_targets']} targets, {s['n_frames_with_sensor_records']} frames in "
                  f"{dt:.1f} s with {params['render']['workers']} workers (target: < 600 s on 2 cores); "
                  f"output {size / 2**20:.0f} MiB apparent, {disk / 2**20:.0f} MiB on disk (sparse zeros)")
        finally:
            shutil.rmtree(out)


if __name__ == "__main__":
    main()
