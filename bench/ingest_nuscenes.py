"""Benchmark: the nuScenes reader at v1.0-trainval size; prints seconds and peak memory.

    .venv/bin/python bench/ingest_nuscenes.py [--layout real|sim] [--data DIR] [--write]

It writes synthetic nuScenes v1.0-trainval tables of the real dataset's size once (cached under
--data; a marker file records the size arguments), then runs the reader in a fresh child process
and prints the child's wall-clock and CPU seconds (CPU time is the figure to compare when
other jobs share the machine) and peak RSS (``resource.getrusage``, max resident set).

Sizes (v1.0-trainval): 850 scenes (the official train+val names), 34,149 samples (40 per scene here:
34,000), 64,386 instances, 1,166,187 sample_annotation records.  ``--layout real`` also writes what
the real sample_data/ego_pose tables hold: key frames of 6 cameras + LIDAR_TOP + 5 radars per
sample and the sweeps between them (2.63 M sample_data and ego_pose records in the real set);
``--layout sim`` writes only LIDAR_TOP + CAM_FRONT key frames, like the built-in simulator.  No
sensor file is written, so every key-frame sensor row is a ``missing_file`` quarantine row (the
worst case: a user with only the metadata download).  The trajectories are random walks: the
content is synthetic, only the sizes and the format are realistic.
"""
from __future__ import annotations

import argparse
import hashlib
import json
import math
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import orjson

from pvi.formats.nuscenes import TABLES, official_splits

REPO = Path(__file__).resolve().parents[1]
VERSION = "v1.0-trainval"
SCENES = 850
SAMPLES_PER_SCENE = 40
INSTANCES = 64_386
ANNOTATIONS = 1_166_187
SEED = 0
KEY_CHANNELS = {"sim": ["LIDAR_TOP", "CAM_FRONT"],
                "real": ["LIDAR_TOP", "CAM_FRONT", "CAM_FRONT_LEFT", "CAM_FRONT_RIGHT", "CAM_BACK",
                         "CAM_BACK_LEFT", "CAM_BACK_RIGHT", "RADAR_FRONT", "RADAR_FRONT_LEFT",
                         "RADAR_FRONT_RIGHT", "RADAR_BACK_LEFT", "RADAR_BACK_RIGHT"]}
# sweeps per keyframe interval (0.5 s) in the real set: lidar 20 Hz, cameras 12 Hz, radars 13 Hz
SWEEPS = {"LIDAR": 9, "CAM": 5, "RADAR": 5}
CATEGORIES = {"vehicle.car": 0.42, "human.pedestrian.adult": 0.18, "movable_object.barrier": 0.13,
              "movable_object.trafficcone": 0.08, "vehicle.truck": 0.06, "vehicle.bicycle": 0.02,
              "vehicle.motorcycle": 0.02, "human.pedestrian.child": 0.01, "vehicle.bus.rigid": 0.02,
              "vehicle.trailer": 0.02, "vehicle.construction": 0.02, "movable_object.pushable_pullable": 0.01,
              "static_object.bicycle_rack": 0.01}
OPT = orjson.OPT_INDENT_2  # the real tables are pretty-printed too (one field per line)


def token(kind: str, i: int | str) -> str:
    return hashlib.md5(f"bench/{kind}/{i}".encode()).hexdigest()


def quat(yaw: float) -> list[float]:
    return [math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2)]


class ArrayWriter:
    """Streams records of one JSON array to disk (bounded memory while generating)."""

    def __init__(self, path: Path, flush_every: int = 50_000):
        self.f = open(path, "wb")
        self.f.write(b"[\n")
        self.buf: list[dict] = []
        self.first = True
        self.flush_every = flush_every
        self.n = 0

    def add(self, rec: dict) -> None:
        self.buf.append(rec)
        if len(self.buf) >= self.flush_every:
            self.flush()

    def flush(self) -> None:
        if self.buf:
            body = orjson.dumps(self.buf, option=OPT)[1:-1].strip()  # drop the list brackets
            self.f.write((b"" if self.first else b",\n") + body)
            self.first = False
            self.n += len(self.buf)
            self.buf = []

    def close(self) -> int:
        self.flush()
        self.f.write(b"\n]\n")
        self.f.close()
        return self.n


def generate(root: Path, layout: str) -> dict[str, int]:
    """Write the 13 tables under root/VERSION; returns record counts."""
    rng = np.random.default_rng(SEED)
    d = root / VERSION
    d.mkdir(parents=True, exist_ok=True)
    w = {t: ArrayWriter(d / f"{t}.json") for t in TABLES}
    names = sorted(official_splits(VERSION))[:SCENES]
    w["log"].add({"token": token("log", 0), "logfile": "n000-bench", "vehicle": "n000",
                  "date_captured": "2018-08-01", "location": "boston-seaport"})
    w["map"].add({"category": "semantic_prior", "token": token("map", 0), "filename": "maps/bench.png",
                  "log_tokens": [token("log", 0)]})
    for i in range(1, 5):
        w["visibility"].add({"token": str(i), "level": f"v{i}", "description": ""})
    for a in ("vehicle.moving", "vehicle.parked", "cycle.with_rider", "cycle.without_rider",
              "pedestrian.moving", "pedestrian.standing"):
        w["attribute"].add({"token": token("attr", a), "name": a, "description": ""})
    cats = list(CATEGORIES)
    for c in cats:
        w["category"].add({"token": token("cat", c), "name": c, "description": ""})
    channels = KEY_CHANNELS[layout]
    K = [[1266.4, 0, 816.3], [0, 1266.4, 491.5], [0, 0, 1]]  # the fixture's CAM_FRONT, about
    for ch in channels:
        mod = ch.split("_")[0].lower().replace("cam", "camera")
        w["sensor"].add({"token": token("sensor", ch), "channel": ch, "modality": mod})
        w["calibrated_sensor"].add({
            "token": token("cs", ch), "sensor_token": token("sensor", ch), "translation": [1.0, 0.0, 1.5],
            "rotation": quat(0.0),
            "camera_intrinsic": K if ch.startswith("CAM") else []})
    ann_per_scene = ANNOTATIONS // SCENES
    inst_per_scene = INSTANCES // SCENES
    extra_ann = ANNOTATIONS - ann_per_scene * SCENES
    extra_inst = INSTANCES - inst_per_scene * SCENES
    for si, name in enumerate(names):
        t0 = 1_533_000_000_000_000 + si * 30_000_000
        w["scene"].add({"token": token("scene", si), "log_token": token("log", 0),
                        "nbr_samples": SAMPLES_PER_SCENE, "first_sample_token": token("sample", (si, 0)),
                        "last_sample_token": token("sample", (si, SAMPLES_PER_SCENE - 1)),
                        "name": name, "description": "bench scene"})
        ego_x = float(rng.uniform(0, 2000))
        for k in range(SAMPLES_PER_SCENE):
            ts = t0 + k * 500_000 + int(rng.integers(-2_000, 2_000))
            stok = token("sample", (si, k))
            w["sample"].add({"token": stok, "timestamp": ts,
                             "prev": token("sample", (si, k - 1)) if k else "",
                             "next": token("sample", (si, k + 1)) if k < SAMPLES_PER_SCENE - 1 else "",
                             "scene_token": token("scene", si)})
            for ch in channels:
                cam = ch.startswith("CAM")
                sweeps = SWEEPS[ch.split("_")[0]] if layout == "real" else 0
                for j in range(sweeps + 1):  # j == 0: the key frame
                    sts = ts + j * (500_000 // (sweeps + 1))
                    sd = token("sd", (si, k, ch, j))
                    folder = "samples" if j == 0 else "sweeps"
                    ext = "jpg" if ch.startswith("CAM") else "pcd.bin" if ch.startswith("LIDAR") else "pcd"
                    w["sample_data"].add({
                        "token": sd, "sample_token": stok, "ego_pose_token": sd,
                        "calibrated_sensor_token": token("cs", ch), "timestamp": sts,
                        "fileformat": ext.split(".")[0], "is_key_frame": j == 0,
                        "height": 900 if cam else 0, "width": 1600 if cam else 0,
                        "filename": f"{folder}/{ch}/n000-bench__{ch}__{sts}.{ext}", "prev": "", "next": ""})
                    w["ego_pose"].add({"token": sd, "timestamp": sts, "rotation": quat(0.01 * k),
                                       "translation": [ego_x + 4.0 * k + 8e-6 * (sts - ts), 500.0, 0.0]})
        # instances over contiguous sample ranges, sized to hit the annotation total
        n_i = inst_per_scene + (1 if si < extra_inst else 0)
        target = ann_per_scene + (1 if si < extra_ann else 0)
        lens = np.minimum(rng.multinomial(target - n_i, np.ones(n_i) / n_i) + 1, SAMPLES_PER_SCENE)
        room = SAMPLES_PER_SCENE - lens
        lens += np.minimum(room, np.maximum(0, target - lens.sum() - (np.cumsum(room) - room)))
        probs = np.array(list(CATEGORIES.values()))
        cat_idx = rng.choice(len(cats), size=n_i, p=probs / probs.sum())
        for ii in range(n_i):
            itok = token("inst", (si, ii))
            L = int(lens[ii])
            start = int(rng.integers(0, SAMPLES_PER_SCENE - L + 1))
            w["instance"].add({"token": itok, "category_token": token("cat", cats[cat_idx[ii]]),
                               "nbr_annotations": L, "first_annotation_token": token("ann", (itok, 0)),
                               "last_annotation_token": token("ann", (itok, L - 1))})
            x, y = (float(v) for v in rng.uniform(-50, 50, 2))
            for j in range(L):
                x += float(rng.normal(0, 0.3))
                w["sample_annotation"].add({
                    "token": token("ann", (itok, j)), "sample_token": token("sample", (si, start + j)),
                    "instance_token": itok, "visibility_token": "4", "attribute_tokens": [],
                    "translation": [ego_x + x, 500.0 + y, 1.0], "size": [0.7, 0.8, 1.7],
                    "rotation": quat(0.3), "prev": token("ann", (itok, j - 1)) if j else "",
                    "next": token("ann", (itok, j + 1)) if j < L - 1 else "",
                    "num_lidar_pts": 5, "num_radar_pts": 0})
        if si % 50 == 0:
            print(f"  generating: scene {si}/{SCENES}", file=sys.stderr)
    return {t: wr.close() for t, wr in w.items()}


def child(root: Path, chunk_mb: float, write: bool) -> None:
    """Run in a fresh process: read (and optionally write) and print one JSON line."""
    from pvi.formats import build_reader, write_tables
    from pvi.formats.ingest import reader_options
    from pvi.params import load_params

    opts = reader_options(load_params(REPO / "params.yaml"), "nuscenes") | {"version": VERSION}
    if chunk_mb is not None:
        opts["json_chunk_mb"] = chunk_mb
    t0, c0 = time.perf_counter(), time.process_time()
    tables = build_reader("nuscenes", **opts).read(root)
    t_read, c_read = time.perf_counter() - t0, time.process_time() - c0
    t_write = None
    if write:
        with tempfile.TemporaryDirectory() as out:
            t1 = time.perf_counter()
            write_tables(tables, out)
            t_write = time.perf_counter() - t1
    peak = peak_rss_bytes()
    print(json.dumps({"chunk_mb": opts["json_chunk_mb"], "read_s": t_read, "read_cpu_s": c_read,
                      "write_s": t_write, "peak_rss_bytes": peak,
                      "agents": len(tables.agents), "frames": len(tables.frames),
                      "sequences": len(tables.sequences), "sensors": len(tables.sensors),
                      "quarantine": len(tables.quarantine)}))


SIM_STATIC_OBJECTS = (75, 95)  # barriers/cones per scene that bring the simulator to ~1.2 M annotations


def simulate_trainval(root: Path) -> dict[str, int]:
    """The simulator's nuScenes profile with enough static objects for v1.0-trainval's annotation
    count, written under ``root``; returns the record counts of the three big tables."""
    from pvi.params import load_params
    from pvi.sim.generate import simulate_dataset

    params = load_params(REPO / "params.yaml")
    params["datasets"]["nuscenes"]["source"] = "simulated"
    params["datasets"]["europvi"]["val_ids"] = str(REPO / params["datasets"]["europvi"]["val_ids"])
    params["simulate"]["nuscenes"]["world"]["static_objects_per_seq"] = list(SIM_STATIC_OBJECTS)
    simulate_dataset("nuscenes", params, root)
    return {t: len(orjson.loads((root / VERSION / f"{t}.json").read_bytes()))
            for t in ("sample_annotation", "sample_data", "ego_pose")}


def peak_rss_bytes() -> int:
    """This process's peak resident set size.  VmHWM from /proc (Linux) is reset by exec; the
    ``ru_maxrss`` of getrusage is not (it would count the parent's memory before the exec)."""
    status = Path("/proc/self/status")
    if status.exists():
        for line in status.read_text().splitlines():
            if line.startswith("VmHWM:"):
                return int(line.split()[1]) * 1024
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024  # Linux: KiB


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--layout", choices=sorted(KEY_CHANNELS) + ["simulator"], default="real",
                   help="simulator: let the built-in simulator write trainval-size tables "
                        f"(simulate.nuscenes.world.static_objects_per_seq={list(SIM_STATIC_OBJECTS)})")
    p.add_argument("--data", default=None, help="cache folder (default /tmp/pvi_bench_nuscenes_<layout>)")
    p.add_argument("--chunk-mb", type=float, default=None,
                   help="datasets.nuscenes.json_chunk_mb (default: the value in params.yaml)")
    p.add_argument("--write", action="store_true", help="also time write_tables")
    p.add_argument("--regenerate", action="store_true")
    p.add_argument("--child", default=None, help=argparse.SUPPRESS)
    a = p.parse_args()
    if a.child:
        child(Path(a.child), a.chunk_mb, a.write)
        return
    root = Path(a.data or f"/tmp/pvi_bench_nuscenes_{a.layout}")
    marker = root / "BENCH.json"
    spec = {"layout": a.layout, "scenes": SCENES, "samples": SAMPLES_PER_SCENE, "instances": INSTANCES,
            "annotations": ANNOTATIONS, "seed": SEED}
    if a.regenerate or not marker.exists() or json.loads(marker.read_text()).get("spec") != spec:
        print(f"generating {root} ({a.layout} layout) ...", file=sys.stderr)
        t0 = time.perf_counter()
        counts = simulate_trainval(root) if a.layout == "simulator" else generate(root, a.layout)
        marker.write_text(json.dumps({"spec": spec, "counts": counts}))
        print(f"generated in {time.perf_counter() - t0:.1f} s", file=sys.stderr)
    counts = json.loads(marker.read_text())["counts"]
    size = sum(f.stat().st_size for f in (root / VERSION).glob("*.json"))
    cmd = [sys.executable, __file__, "--child", str(root)] + (
        ["--chunk-mb", str(a.chunk_mb)] if a.chunk_mb is not None else [])
    r = subprocess.run(cmd + (["--write"] if a.write else []), capture_output=True, text=True)
    if r.returncode:
        sys.exit(r.stderr)
    res = json.loads(r.stdout.strip().splitlines()[-1])
    print(f"nuScenes reader, {VERSION} size, layout {a.layout}: "
          f"{counts['sample_annotation']:,} sample_annotation, {counts['sample_data']:,} sample_data, "
          f"{counts['ego_pose']:,} ego_pose records, {size / 1e6:.0f} MB of JSON")
    wrote = f"   write_tables: {res['write_s']:.1f} s" if a.write else ""
    print(f"  read:  {res['read_s']:.1f} s wall, {res['read_cpu_s']:.1f} s CPU{wrote}")
    print(f"  peak RSS: {res['peak_rss_bytes'] / 2**30:.2f} GiB (json_chunk_mb {res['chunk_mb']})")
    print(f"  tables: {res['sequences']} sequences, {res['frames']:,} frames, {res['agents']:,} agent rows, "
          f"{res['sensors']:,} sensor rows, {res['quarantine']:,} quarantine rows")


if __name__ == "__main__":
    main()
