"""Data sets of the training benches, generated once and cached outside git (not a benchmark itself).

* ``default_data(dataset)``: the default profile's windows + splits of ``europvi`` / ``nuscenes``
  (the simulator without sensor files, then ingest, extract and split), made by the stage scripts
  exactly as dvc.yaml runs them, in a scratch copy of params.yaml with ``--set`` overrides applied.
* ``crowded_europvi()``: a crowded Euro-PVI-format folder (``train.json`` / ``valtest.json``) for
  the released Joint-beta-cVAE comparison: the simulator with 28-36 pedestrians per sequence, so a
  window holds about 30 agents; and its windows + splits.
* ``crowd_ethucy()``: a synthetic ETH/UCY-like crowd (``frame ped_id x y`` text files at 0.4 s, 40-80
  pedestrians per frame on a plaza, like ``univ`` / ``zara2``), read with the pipeline's ETH/UCY
  reader and cut into windows with ``extract.ethucy``.  SYNTHETIC: straight walks to a goal with
  heading noise and a short-range repulsion, not a calibrated crowd model.

Everything lands under ``--data-dir`` (default ``$PVI_BENCH_DATA`` or ``~/.cache/pvi-bench``) in a
folder named by a hash of the params that shaped it, so a changed param makes a new folder and an
unchanged one is reused (delete the folder to regenerate).

    .venv/bin/python bench/bench_data.py [--data-dir DIR] [--which europvi nuscenes crowd europvi_crowded]
"""
from __future__ import annotations

import argparse
import copy
import json
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import yaml

REPO = Path(__file__).resolve().parents[1]
DONE = "DONE.json"
# Crowded Euro-PVI for the released Joint-beta-cVAE comparison (issue 12: ~30-36 agents per window)
CROWDED_EUROPVI = {
    "simulate.europvi.n_train": 60,
    "simulate.europvi.n_valtest": 20,
    "simulate.europvi.peds.per_seq": [28, 36],
    "simulate.europvi.bikes.per_seq": [1, 4],
    "split.europvi_require_all_val_ids": False,
}
NO_SENSORS = {"europvi": {"simulate.europvi.sensors.enabled": False},
              "nuscenes": {"simulate.nuscenes.sensors.enabled": False}}


def data_dir(arg: str | None = None) -> Path:
    return Path(arg or os.environ.get("PVI_BENCH_DATA") or Path.home() / ".cache" / "pvi-bench")


def apply_overrides(params: dict[str, Any], overrides: dict[str, Any]) -> dict[str, Any]:
    """A copy of ``params`` with each dotted key of ``overrides`` set (the parents must exist)."""
    out = copy.deepcopy(params)
    for dotted, value in overrides.items():
        node = out
        *parents, leaf = dotted.split(".")
        for key in parents:
            if not isinstance(node, dict) or key not in node:
                raise KeyError(f"override {dotted!r}: {key!r} is not in params.yaml")
            node = node[key]
        if leaf not in node:
            raise KeyError(f"override {dotted!r}: {leaf!r} is not in params.yaml")
        node[leaf] = value
    return out


def _hash(obj: Any) -> str:
    import hashlib

    return hashlib.sha256(json.dumps(obj, sort_keys=True, default=str).encode()).hexdigest()[:12]


def _params() -> dict[str, Any]:
    return yaml.safe_load((REPO / "params.yaml").read_text())


def _relevant(params: dict[str, Any], dataset: str) -> dict[str, Any]:
    """The params that shape a dataset's windows and splits."""
    return {"seed": params["seed"], "simulate": params["simulate"][dataset], "datasets": params["datasets"][dataset],
            "ingest": params["ingest"], "extract": params["extract"], "split": params["split"]}


def _stages(dataset: str, params: dict[str, Any], out: Path, workers: int) -> None:
    """simulate -> ingest -> extract -> split of ``dataset`` into ``out`` with the stage scripts,
    run in a scratch folder whose params.yaml is ``params`` (data/europvi_val_ids.json linked)."""
    work = out / "work"
    work.mkdir(parents=True, exist_ok=True)
    (work / "params.yaml").write_text(yaml.safe_dump(params, sort_keys=False))
    (work / "data").mkdir(exist_ok=True)
    ids = work / "data" / "europvi_val_ids.json"
    if not ids.exists():
        ids.symlink_to(REPO / "data" / "europvi_val_ids.json")
    raw, interim, proc = out / "raw", out / "interim", out / "processed"
    py = sys.executable
    env = {**os.environ, "PYTHONPATH": str(REPO / "src") + os.pathsep + os.environ.get("PYTHONPATH", "")}
    steps = [
        ("simulate", ["pipeline/simulate.py", "--dataset", dataset, "--out", str(raw), "--workers", str(workers)]),
        ("ingest", ["pipeline/ingest.py", "--dataset", dataset, "--raw", str(raw), "--out", str(interim)]),
        ("extract", ["pipeline/extract.py", "--dataset", dataset, "--interim", str(interim), "--out", str(proc / "windows")]),
        ("split", ["pipeline/split.py", "--dataset", dataset, "--interim", str(interim), "--out", str(proc / "splits.parquet")]),
    ]
    for name, cmd in steps:
        t0 = time.perf_counter()
        proc_ = subprocess.run([py, str(REPO / cmd[0]), *cmd[1:]], cwd=work, env=env, capture_output=True, text=True)
        if proc_.returncode:
            print(proc_.stdout[-2000:], proc_.stderr[-4000:], file=sys.stderr)
            raise SystemExit(f"bench data: {name}@{dataset} failed (folder {out})")
        print(f"bench data: {name}@{dataset} {time.perf_counter() - t0:.0f} s", file=sys.stderr, flush=True)


def _cached(folder: Path, make) -> Path:
    if (folder / DONE).exists():
        return folder
    if folder.exists():
        shutil.rmtree(folder)  # an interrupted earlier attempt
    folder.mkdir(parents=True)
    info = make(folder)
    (folder / DONE).write_text(json.dumps(info, indent=1, default=str) + "\n")
    return folder


def simulated_data(dataset: str, overrides: dict[str, Any], root: Path, tag: str, workers: int = 1) -> Path:
    """The folder (with processed/windows, processed/splits.parquet, raw/) of ``dataset`` simulated
    with the params.yaml of this tree plus ``overrides``."""
    params = apply_overrides(_params(), {**NO_SENSORS[dataset], **overrides})
    folder = root / f"{tag}-{_hash(_relevant(params, dataset))}"

    def make(out: Path) -> dict:
        _stages(dataset, params, out, workers)
        return {"dataset": dataset, "overrides": overrides}

    return _cached(folder, make)


def default_data(dataset: str, root: Path, workers: int = 1) -> Path:
    """The default profile of ``dataset`` (no sensor files)."""
    return simulated_data(dataset, {}, root, f"{dataset}-default", workers)


def crowded_europvi(root: Path, workers: int = 1) -> Path:
    """Crowded simulated Euro-PVI (``CROWDED_EUROPVI``); ``<folder>/raw`` is the Euro-PVI-format folder."""
    return simulated_data("europvi", CROWDED_EUROPVI, root, "europvi-crowded", workers)


# -- the synthetic ETH/UCY crowd -------------------------------------------------------------------
CROWD = {
    "seed": 12,
    "plaza_m": [30.0, 20.0],       # width, height of the walkable area (univ is about 25 x 20 m)
    "count": [40, 80],             # wanted pedestrians on the plaza: a slow sine between these
    "count_period_s": 120.0,
    "speed_mps": [0.6, 1.6],
    "standing_frac": 0.15,         # pedestrians who stay (talking groups, waiting)
    "heading_noise_rad_per_sqrt_s": 0.3,
    "repulsion_m": 0.8,            # neighbours nearer than this push apart
    "repulsion_gain": 1.0,         # m/s of push at zero distance
    "sim_dt_s": 0.1,
    "frame_step_s": 0.4,           # ETH/UCY annotation (frame ids step 10 at 25 fps)
    "frames": {"train": 400, "val": 120, "test": 60},
}


def simulate_crowd(n_frames: int, rng: np.random.Generator, cfg: dict[str, Any]) -> np.ndarray:
    """(rows, 4) [frame_id, ped_id, x, y] of a synthetic crowd over ``n_frames`` annotated frames."""
    w, h = cfg["plaza_m"]
    lo, hi = cfg["count"]
    sub = int(round(cfg["frame_step_s"] / cfg["sim_dt_s"]))
    dt = cfg["sim_dt_s"]
    pos = np.zeros((0, 2))
    goal = np.zeros((0, 2))
    speed = np.zeros(0)
    heading_noise = np.zeros(0)
    ids = np.zeros(0, dtype=np.int64)
    next_id = 0
    rows = []

    def edge_points(k: int) -> np.ndarray:
        side = rng.integers(0, 4, k)
        u = rng.uniform(0, 1, k)
        return np.stack([np.where(side == 0, 0.0, np.where(side == 1, w, u * w)),
                         np.where(side == 2, 0.0, np.where(side == 3, h, u * h))], -1)

    def spawn(k: int, inside: bool) -> None:
        nonlocal pos, goal, speed, heading_noise, ids, next_id
        start = rng.uniform([0, 0], [w, h], (k, 2)) if inside else edge_points(k)
        stand = rng.uniform(0, 1, k) < cfg["standing_frac"]
        pos = np.concatenate([pos, start])
        goal = np.concatenate([goal, np.where(stand[:, None], start, edge_points(k))])
        speed = np.concatenate([speed, np.where(stand, 0.0, rng.uniform(*cfg["speed_mps"], k))])
        heading_noise = np.concatenate([heading_noise, np.zeros(k)])
        ids = np.concatenate([ids, np.arange(next_id, next_id + k)])
        next_id += k

    spawn((lo + hi) // 2, inside=True)
    for f in range(n_frames * sub):
        t = f * dt
        want = int(round((lo + hi) / 2 + (hi - lo) / 2 * np.sin(2 * np.pi * t / cfg["count_period_s"])))
        if len(pos) < want:
            spawn(min(want - len(pos), 2), inside=False)
        to_goal = goal - pos
        dist = np.linalg.norm(to_goal, axis=1)
        heading_noise += rng.normal(0, cfg["heading_noise_rad_per_sqrt_s"] * np.sqrt(dt), len(pos))
        heading_noise *= 0.95
        ang = np.arctan2(to_goal[:, 1], to_goal[:, 0]) + heading_noise
        vel = speed[:, None] * np.stack([np.cos(ang), np.sin(ang)], -1) * (dist > 0.3)[:, None]
        d = pos[:, None] - pos[None]  # (N, N, 2)
        r = np.linalg.norm(d, axis=-1) + np.eye(len(pos)) * 1e9
        push = np.clip(1 - r / cfg["repulsion_m"], 0, None)[..., None] * d / r[..., None]
        vel = vel + cfg["repulsion_gain"] * push.sum(1)
        pos = pos + vel * dt
        if f % sub == 0:
            frame_id = (f // sub) * 10
            rows.append(np.column_stack([np.full(len(pos), frame_id), ids, pos]))
        arrived = (speed > 0) & (dist < 0.5)
        outside = (pos[:, 0] < -1) | (pos[:, 0] > w + 1) | (pos[:, 1] < -1) | (pos[:, 1] > h + 1)
        keep = ~(arrived | outside)
        pos, goal, speed, heading_noise, ids = pos[keep], goal[keep], speed[keep], heading_noise[keep], ids[keep]
    return np.concatenate(rows)


def crowd_ethucy(root: Path, params: dict[str, Any] | None = None) -> Path:
    """The folder with ``ethucy/crowd/{train,val,test}/crowd.txt`` and processed/{windows,splits.parquet}."""
    params = params or _params()
    folder = root / f"ethucy-crowd-{_hash({'crowd': CROWD, 'ingest': params['ingest']['ethucy'], 'extract': params['extract']})}"

    def make(out: Path) -> dict:
        from pvi.data.extract import ExtractConfig, extract_windows
        from pvi.data.splits import split_ethucy
        from pvi.formats import build_reader
        from pvi.formats.ingest import reader_options

        rng = np.random.default_rng(CROWD["seed"])
        counts = {}
        for split, n in CROWD["frames"].items():
            rows = simulate_crowd(n, rng, CROWD)
            path = out / "ethucy" / "crowd" / split / f"crowd_{split}.txt"
            path.parent.mkdir(parents=True, exist_ok=True)
            with open(path, "w") as f:
                for fr, pid, x, y in rows:
                    f.write(f"{fr:.1f}\t{pid:.1f}\t{x:.2f}\t{y:.2f}\n")
            counts[split] = float(np.mean(np.unique(rows[:, 0], return_counts=True)[1]))
        tables = build_reader("ethucy", **reader_options(params, "ethucy")).read(out / "ethucy")
        windows, summary = extract_windows(tables.sequences, tables.frames, tables.agents,
                                           ExtractConfig.from_params(params, "ethucy"), source=str(out / "ethucy"))
        splits, _ = split_ethucy(tables.sequences, "crowd", source=str(out / "ethucy"))
        windows.save(out / "processed" / "windows")
        splits.to_parquet(out / "processed" / "splits.parquet", index=False)
        return {"mean_peds_per_frame": counts, "windows": summary["n_windows"], "targets": summary["n_targets"]}

    return _cached(folder, make)


DATA_SETS = ("europvi", "nuscenes", "crowd", "europvi_crowded")  # the names ``data_set`` knows


def data_set(name: str, root: Path, workers: int = 1) -> Path:
    """The folder of bench data set ``name`` (``DATA_SETS``), generated once under ``root``."""
    if name == "crowd":
        return crowd_ethucy(root)
    if name == "europvi_crowded":
        return crowded_europvi(root, workers)
    if name in ("europvi", "nuscenes"):
        return default_data(name, root, workers)
    raise ValueError(f"unknown bench data set {name!r} (known: {', '.join(DATA_SETS)})")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data-dir", default=None)
    ap.add_argument("--which", nargs="+", default=list(DATA_SETS), choices=DATA_SETS)
    ap.add_argument("--workers", type=int, default=1, help="simulator processes")
    args = ap.parse_args()
    root = data_dir(args.data_dir)
    for name in args.which:
        t0 = time.perf_counter()
        folder = data_set(name, root, args.workers)
        print(f"{name}: {folder} ({time.perf_counter() - t0:.0f} s) {(folder / DONE).read_text().strip()}")


if __name__ == "__main__":
    main()
