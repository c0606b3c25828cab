"""Benchmark of the simulator: time per dataset, sizes, and the interaction statistics the
profiles must show (closest approach, acceleration vs distance, ego braking), measured with
``pvi.data.interaction`` on the in-memory tables (``pvi.sim.generate.simulate_tables``).

    .venv/bin/python bench/simulate.py                       # both datasets, default sizes
    .venv/bin/python bench/simulate.py --dataset europvi --n 150 --set simulate.europvi.peds.hurry_factor=1.8
    .venv/bin/python bench/simulate.py --write /tmp/sim      # also time the file writers (and du)
    # simulated sensors: ms per camera image / lidar sweep, bytes per file, and the default
    # profile's sensor frames and disk extrapolated from the first N sequences:
    .venv/bin/python bench/simulate.py --dataset europvi --sensors 20
    # the same, before / after in one run: the code of another checkout (its src/) measured first
    # in a subprocess, then this one; "digest" (sha256 of every file written) says whether the
    # bytes are the same
    .venv/bin/python bench/simulate.py --dataset both --sensors 10 --compare-src /tmp/base/src
    # nuScenes at the v1.0-trainval annotation count (~1.2 M sample_annotation rows), for readers:
    .venv/bin/python bench/simulate.py --dataset nuscenes --set "simulate.nuscenes.world.static_objects_per_seq=[75,95]" --write /tmp/sim

Targets (issue acceptance): europvi closest-approach median <= 8 m and >= 50 % within 8 m,
accel(<5 m) / accel(12-20 m) >= 1.2, ego braking in > 30 % of the sequences; nuscenes median
15..25 m, <= 25 % within 8 m, accel ratio <= 1.05.
"""
from __future__ import annotations

import argparse
import hashlib
import json
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import yaml

from pvi.data import interaction
from pvi.params import load_params
from pvi.sim import nuscenes as nu
from pvi.sim.camera import encode_jpeg, render_camera
from pvi.sim.generate import jobs_from_params, rngs, simulate_dataset, simulate_job, simulate_tables
from pvi.sim.lidar import LidarSpec, cast_lidar, nuscenes_bin, write_pcd
from pvi.sim.rig import Camera, Lidar, pose_matrix
from pvi.sim.scene import scene_from_world
from pvi.sim.sensors import europvi_rig, scene_at, sensor_frames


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


def _rig(dataset: str, cfg) -> tuple[Camera, Lidar]:
    if dataset == "europvi":
        return europvi_rig(cfg.sensors)
    cc, lc = nu.CALIBRATION["CAM_FRONT"], nu.CALIBRATION["LIDAR_TOP"]
    return (Camera(cc["width"], cc["height"], np.asarray(cc["camera_intrinsic"]), tuple(cc["translation"]),
                   tuple(cc["rotation"])), Lidar(tuple(lc["translation"]), tuple(lc["rotation"])))


def measure_sensors(dataset: str, params: dict, n: int, out: Path) -> dict:
    """Time and size of the sensor files of the first ``n`` sequences that get them, and the
    default plan's frame count and disk extrapolated from them (one camera image and one lidar
    sweep per frame; the nuScenes camera is rendered here at the lidar's pose)."""
    jobs = jobs_from_params(dataset, params)
    cfg = jobs[0].cfg

    def n_sensor_frames(job) -> int:
        frames = int(round(job.duration_s / cfg.frame_step_s))
        return len(sensor_frames(frames, cfg.sensors)) if job.sensors else 0

    total = sum(n_sensor_frames(j) for j in jobs)
    import open3d  # noqa: F401  (the lidar imports it on its first sweep, ~1 s once per process: not a frame's cost)

    cam, lidar = _rig(dataset, cfg)
    spec = LidarSpec.from_config(cfg.sensors.lidar)
    c = cfg.sensors.camera
    t = {"render_ms": [], "jpeg_ms": [], "lidar_ms": [], "write_lidar_ms": []}
    size = {"jpg": [], "lidar": [], "points": []}
    digest = hashlib.sha256()
    cpu = 0.0
    out.mkdir(parents=True, exist_ok=True)
    for job in [j for j in jobs if j.sensors][:n]:
        lg = simulate_job(job)
        rng = rngs(job.seed, job.dataset, job.split, job.index)["sensors"]
        static = scene_from_world(lg.world)
        for f in sensor_frames(lg.n_frames, cfg.sensors):
            yaw = float(lg.ego_yaw[f])
            pose = pose_matrix(lg.ego_xyz[f], [np.cos(yaw / 2), 0, 0, np.sin(yaw / 2)])
            scene = scene_at(static, lg, int(f))
            c0 = time.process_time()
            t0 = time.perf_counter()
            img = render_camera(scene, pose, cam, near_m=c.near_m, tile_m=c.tile_m, max_range_m=c.max_range_m,
                                noise_sigma=c.noise_sigma, rng=rng)
            t1 = time.perf_counter()
            jpg = encode_jpeg(img, c.jpeg_quality)
            t2 = time.perf_counter()
            pts = cast_lidar(scene, pose, lidar, spec, rng)
            t3 = time.perf_counter()
            path = out / f"{job.split}_{job.seq_id}_{f}.{'pcd' if dataset == 'europvi' else 'pcd.bin'}"
            if dataset == "europvi":
                write_pcd(path, pts)
            else:
                path.write_bytes(nuscenes_bin(pts))
            t4 = time.perf_counter()
            cpu += time.process_time() - c0
            for k, v in zip(t, (t1 - t0, t2 - t1, t3 - t2, t4 - t3)):
                t[k].append(v * 1e3)
            size["jpg"].append(len(jpg))
            size["lidar"].append(path.stat().st_size)
            digest.update(jpg)
            digest.update(path.read_bytes())
            size["points"].append(len(pts))
    frames = len(size["jpg"])
    per_frame = (np.mean(size["jpg"]) + np.mean(size["lidar"])) if frames else 0.0
    ms = sum(np.mean(v) for v in t.values()) if frames else 0.0
    return {"dataset": dataset, "frames_measured": frames, "image": [cam.width, cam.height],
            "lidar_rays": spec.beams * len(np.arange(0.0, 360.0, spec.azimuth_step_deg)),
            **{k: round(float(np.mean(v)), 1) for k, v in t.items()},
            "jpg_kb": round(float(np.mean(size["jpg"])) / 1e3, 1), "lidar_kb": round(float(np.mean(size["lidar"])) / 1e3, 1),
            "points_per_sweep": int(np.mean(size["points"])),
            "plan_sensor_frames": total, "plan_files": 2 * total,
            "plan_sensor_gb": round(total * per_frame / 1e9, 2),
            "ms_per_frame": round(float(ms), 1), "cpu_ms_per_frame": round(cpu / max(frames, 1) * 1e3, 1),
            "plan_cpu_min": round(total * ms / 1e3 / 60, 1),
            "digest": digest.hexdigest()[:16]}


def compare(datasets: list[str], args: argparse.Namespace) -> None:
    """Sensor figures of the code under ``--compare-src`` (a subprocess running this script with
    that ``src`` first on the path) and of this checkout, in one run, with the speed-up per frame."""
    out = Path(args.write or "/tmp/pvi-bench-sensors")
    print(f"load average before: {os.getloadavg()}", flush=True)
    for d in datasets:
        cmd = [sys.executable, __file__, "--dataset", d, "--sensors", str(args.sensors), "--params", args.params,
               "--write", str(out / "before"), *sum((["--set", x] for x in args.set), [])]
        env = {**os.environ, "PYTHONPATH": str(Path(args.compare_src).resolve())}
        before = json.loads(subprocess.run(cmd, env=env, capture_output=True, text=True, check=True).stdout)
        params = load_params(args.params)
        for x in args.set:
            _set(params, x)
        after = measure_sensors(d, params, args.sensors, out / "after" / d)
        keys = ["render_ms", "jpeg_ms", "lidar_ms", "write_lidar_ms", "ms_per_frame", "cpu_ms_per_frame", "plan_cpu_min", "jpg_kb",
                "lidar_kb", "points_per_sweep", "digest"]
        print(f"{d}: {after['frames_measured']} frames, {args.compare_src} (before) vs this checkout (after)")
        for k in keys:
            print(f"  {k:17s} {before[k]!s:>18} {after[k]!s:>18}")
        print(f"  speed-up per frame {before['ms_per_frame'] / after['ms_per_frame']:.2f}x; "
              f"same bytes: {before['digest'] == after['digest']}", flush=True)
    print(f"load average after: {os.getloadavg()} (machine shared: compare the two columns, not runs)")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--dataset", choices=["europvi", "nuscenes", "both"], default="both")
    ap.add_argument("--n", type=int, default=None, help="first N sequences only (default: all)")
    ap.add_argument("--workers", type=int, default=None)
    ap.add_argument("--params", default="params.yaml")
    ap.add_argument("--set", action="append", default=[], help="override, e.g. simulate.europvi.peds.per_seq=[2,8]")
    ap.add_argument("--write", default=None, help="also write the files under this folder, time it and report du")
    ap.add_argument("--sensors", type=int, default=None,
                    help="benchmark the sensor files of the first N sequences (written under --write or /tmp)")
    ap.add_argument("--compare-src", default=None,
                    help="with --sensors: also measure the src/ folder of another checkout (before / after)")
    args = ap.parse_args()
    params = load_params(args.params)
    for s in args.set:
        _set(params, s)
    datasets = ["europvi", "nuscenes"] if args.dataset == "both" else [args.dataset]
    if args.sensors is not None and args.compare_src:
        return compare(datasets, args)
    if args.sensors is not None:
        for d in datasets:
            res = measure_sensors(d, params, args.sensors, Path(args.write or "/tmp/pvi-bench-sensors") / d)
            print(json.dumps(res, indent=1), flush=True)
        return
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
