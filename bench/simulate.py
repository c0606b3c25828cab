"""Benchmark of the simulator: time per dataset, sizes, and the interaction statistics the
profiles must show (closest approach, acceleration vs distance, ego braking), measured with
``pvi.data.interaction`` on the in-memory tables (``pvi.sim.generate.simulate_tables``).

    .venv/bin/python bench/simulate.py                       # both datasets, default sizes
    .venv/bin/python bench/simulate.py --dataset europvi --n 150 --set simulate.europvi.peds.hurry_factor=1.8
    .venv/bin/python bench/simulate.py --write /tmp/sim      # also time the file writers (and du)
    # nuScenes at the v1.0-trainval annotation count (~1.2 M sample_annotation rows), for readers:
    .venv/bin/python bench/simulate.py --dataset nuscenes --set "simulate.nuscenes.world.static_objects_per_seq=[75,95]" --write /tmp/sim

Targets (issue acceptance): europvi closest-approach median <= 8 m and >= 50 % within 8 m,
accel(<5 m) / accel(12-20 m) >= 1.2, ego braking in > 30 % of the sequences; nuscenes median
15..25 m, <= 25 % within 8 m, accel ratio <= 1.05.
"""
from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import yaml

from pvi.data import interaction
from pvi.params import load_params
from pvi.sim.generate import simulate_dataset, simulate_tables


def _set(params: dict, dotted: str) -> None:
    key, _, value = dotted.partition("=")
    node = params
    parts = key.split(".")
    for p in parts[:-1]:
        node = node[p]
    if parts[-1] not in node:
        raise KeyError(f"--set {key}: no such key")
    node[parts[-1]] = yaml.safe_load(value)


def measure(dataset: str, params: dict, n: int | None, workers: int | None) -> dict:
    st = params["stats"]
    t0 = time.perf_counter()
    seqs, agents = simulate_tables(dataset, params, n_sequences=n, workers=workers)
    t_sim = time.perf_counter() - t0
    tgt = agents[agents["cls"].isin(["ped", "bike"])]
    tracks = tgt.groupby(["sequence", "instance"])["cls"].first()
    ca = interaction.closest_approach(agents)["closest_approach_m"].to_numpy()
    av = interaction.accel_vs_distance(agents, seqs, st["accel_smooth_s"])
    ped = av[av["cls"] == "ped"]
    b = interaction.binned(ped, "accel", "dist", [0, 5, 8, 12, 20, 30, 50])
    mean = dict(zip(b["lo"], b["mean"]))
    brake = interaction.ego_braking_fraction(agents, seqs, st["accel_smooth_s"], st["brake_decel_mps2"],
                                             st["brake_radius_m"])
    dur = float((seqs["n_frames"] * seqs["dt"]).sum())
    return {
        "dataset": dataset, "sequences": len(seqs), "simulate_tables_s": round(t_sim, 2),
        "ped_tracks": int((tracks == "ped").sum()), "bike_tracks": int((tracks == "bike").sum()),
        "duration_h": round(dur / 3600, 3), "annotation_rows": int(len(agents)),
        "closest_median_m": round(float(np.nanmedian(ca)), 2),
        "closest_within_8m": round(float(np.nanmean(ca <= 8.0)), 3),
        "closest_within_20m": round(float(np.nanmean(ca <= 20.0)), 3),
        "ped_accel_mean_by_bin": {f"{lo:g}-{hi:g}": (round(float(m), 3), int(c))
                                  for lo, hi, m, c in zip(b["lo"], b["hi"], b["mean"], b["count"])},
        "accel_ratio_lt5_vs_12_20": round(float(mean[0.0] / mean[12.0]), 3),
        "ego_braking_fraction": round(float(brake), 3),
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--dataset", choices=["europvi", "nuscenes", "both"], default="both")
    ap.add_argument("--n", type=int, default=None, help="first N sequences only (default: all)")
    ap.add_argument("--workers", type=int, default=None)
    ap.add_argument("--params", default="params.yaml")
    ap.add_argument("--set", action="append", default=[], help="override, e.g. simulate.europvi.peds.per_seq=[2,8]")
    ap.add_argument("--write", default=None, help="also write the files under this folder, time it and report du")
    args = ap.parse_args()
    params = load_params(args.params)
    for s in args.set:
        _set(params, s)
    datasets = ["europvi", "nuscenes"] if args.dataset == "both" else [args.dataset]
    for d in datasets:
        res = measure(d, params, args.n, args.workers)
        if args.write:
            if args.n is not None:
                key = {"europvi": ("n_train", "n_valtest"), "nuscenes": ("n_train", "n_val")}[d]
                params["simulate"][d][key[0]] = min(args.n, params["simulate"][d][key[0]])
                params["simulate"][d][key[1]] = 0
            out = Path(args.write) / d
            t0 = time.perf_counter()
            simulate_dataset(d, params, out, workers=args.workers)
            res["simulate_dataset_s"] = round(time.perf_counter() - t0, 2)
            du = subprocess.run(["du", "-sb", str(out)], capture_output=True, text=True).stdout.split()[0]
            res["disk_mb"] = round(int(du) / 1e6, 1)
        print(json.dumps(res, indent=1), flush=True)


if __name__ == "__main__":
    sys.exit(main())
