"""Planning, running and writing a whole simulated dataset.

Determinism: every sequence draws from its own generators, children of
``SeedSequence(seed, spawn_key=(dataset code, file code, sequence index))`` (one stream each for
the meta draws, the world, the agents and the annotation), so sequences are independent, can run
in any process, and the bytes written do not depend on the number of workers.  Timestamps come
from the plan (a fixed start time plus the sequences' durations and idle gaps), never from the
clock.

* ``plan_jobs``: the list of sequences (ids, splits, locations, durations, start times; nuScenes
  logs) from the params;
* ``simulate_job``: one sequence -> ``SeqLog``;
* ``simulate_tables``: sequences in memory as the normalised SEQUENCES / AGENTS tables (tuning,
  tests, benchmarks: what ingest would read back from the files);
* ``simulate_dataset``: the files of ``pvi.sim.europvi`` / ``pvi.sim.nuscenes`` under ``out``.
"""
from __future__ import annotations

import logging
import multiprocessing as mp
import shutil
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterator

import numpy as np
import orjson
import pandas as pd
from tqdm import tqdm

from pvi.data import schema
from pvi.data.splits import load_val_ids  # the one loader of the official val id file
from pvi.sim import europvi as eu
from pvi.sim import nuscenes as nu
from pvi.sim.annotate import POS_DECIMALS, SeqLog, annotate
from pvi.sim.config import SimConfig, load_config
from pvi.sim.engine import simulate
from pvi.sim.scenario import Scenario, draw_stop, make_ego, spawn_scenario
from pvi.sim.sensors import write_nuscenes_sensors
from pvi.sim.world import StreetFrame, draw, dump_world, generate_world, world_to_json

log = logging.getLogger(__name__)

DATASET_CODE = {"europvi": 1, "nuscenes": 2}
FILE_CODE = {"train": 0, "valtest": 1, "val": 2, "log": 9}
STREAMS = ("meta", "world", "agents", "annotation", "sensors")  # append only: earlier streams keep their bytes
NOT_SIMULATED = "NOT_SIMULATED.txt"
SUMMARY = "sim/summary.json"
# what simulate_dataset owns under --out (removed before writing so no stale file survives)
OWNED = {"europvi": ("train.json", "valtest.json", "sensors", "sim", NOT_SIMULATED),
         "nuscenes": (nu.VERSION, "maps", "samples", "sim", NOT_SIMULATED)}
MAP_MARGIN_M = 50.0  # a scene keeps this clearance to the map border
MAX_CHUNK, CHUNKS_PER_WORKER = 16, 8  # sequences per pool task (does not change any result)


@dataclass(frozen=True)
class SeqJob:
    dataset: str
    split: str
    seq_id: str  # europvi "<idx>"; nuScenes scene name
    index: int  # seed key: europvi id, nuScenes scene number
    location: str
    duration_s: float
    start_us: int
    seed: int
    cfg: SimConfig
    log: dict[str, Any] | None = None  # nuScenes: logfile, vehicle, date_captured, location, utc_offset_h
    sensors: bool = True  # write this sequence's camera / lidar files (when sensors are enabled)


def rngs(seed: int, dataset: str, split: str, index: int) -> dict[str, np.random.Generator]:
    """The independent generators of one sequence (or log, split ``"log"``)."""
    ss = np.random.SeedSequence(seed, spawn_key=(DATASET_CODE[dataset], FILE_CODE[split], int(index)))
    return {name: np.random.default_rng(child) for name, child in zip(STREAMS, ss.spawn(len(STREAMS)))}


def _pick_location(cfg: SimConfig, rng: np.random.Generator) -> str:
    names = sorted(cfg.locations)
    w = np.array([cfg.locations[n].weight for n in names], dtype=np.float64)
    return names[int(rng.choice(len(names), p=w / w.sum()))]


def _duration(cfg: SimConfig, rng: np.random.Generator) -> float:
    frames = max(2, int(round(draw(rng, cfg.duration_s) / cfg.frame_step_s)))
    return frames * cfg.frame_step_s


def nuscenes_scene_names(n_train: int, n_val: int) -> dict[str, list[str]]:
    """The first ``n_train`` / ``n_val`` official v1.0-trainval scene names of each split."""
    from pvi.formats.nuscenes import official_scene_lists

    lists = official_scene_lists()
    out = {}
    for split, n in (("train", n_train), ("val", n_val)):
        if n > len(lists[split]):
            raise ValueError(f"simulate.nuscenes.n_{split}: {n} > {len(lists[split])} official {split} scenes")
        out[split] = lists[split][:n]
    return out


def plan_jobs(dataset: str, cfg: SimConfig, seed: int, val_ids: list[int] | None = None) -> list[SeqJob]:
    """Every sequence of the dataset, in file order (train first)."""
    if dataset == "europvi":
        if val_ids is None:
            raise ValueError("europvi needs the official validation ids (datasets.europvi.val_ids)")
        ids = {"train": list(range(cfg.n_files["train"])), "valtest": eu.valtest_ids(cfg.n_files["valtest"], val_ids)}
        jobs, t = [], cfg.start_time_us
        for split in eu.FILES:
            for idx in ids[split]:
                meta = rngs(seed, dataset, split, idx)["meta"]
                duration = _duration(cfg, meta)
                loc = _pick_location(cfg, meta)
                gap = draw(meta, cfg.gap_s)
                jobs.append(SeqJob(dataset, split, str(idx), idx, loc, duration, t, seed, cfg))
                t += int(round((duration + gap) * 1e6 / 1e5)) * 100_000  # keep the 100 ms grid
        return jobs
    nus = cfg.nuscenes
    assert nus is not None
    names = nuscenes_scene_names(cfg.n_files["train"], cfg.n_files["val"])
    split_of = {n: s for s, ns in names.items() for n in ns}
    ordered = sorted(split_of, key=lambda n: int(n.split("-")[1]))
    jobs, t = [], cfg.start_time_us
    for li in range(0, len(ordered), nus.scenes_per_log):
        meta = rngs(seed, dataset, "log", li // nus.scenes_per_log)["meta"]
        loc = _pick_location(cfg, meta)
        lc = cfg.locations[loc]
        logfile, date = nu.logfile_name(lc.vehicle, t, lc.utc_offset_h)
        logd = {"logfile": logfile, "vehicle": lc.vehicle, "date_captured": date, "location": loc,
                "utc_offset_h": lc.utc_offset_h}
        for name in ordered[li: li + nus.scenes_per_log]:
            number = int(name.split("-")[1])
            m = rngs(seed, dataset, split_of[name], number)["meta"]
            duration = _duration(cfg, m)
            k = cfg.sensors.scenes_per_split
            with_files = k is None or names[split_of[name]].index(name) < k
            jobs.append(SeqJob(dataset, split_of[name], name, number, loc, duration, t, seed, cfg, logd, with_files))
            t += int(round((duration + draw(m, nus.scene_gap_s)) * 1e6))
        t += int(round(draw(meta, nus.log_gap_s) * 1e6))
    return jobs


# ------------------------------------------------------------------------------ one sequence

def build_scenario(job: SeqJob) -> tuple[Scenario, dict[str, np.random.Generator]]:
    """The world and scenario of a job (its generators, for the annotation step)."""
    cfg = job.cfg
    g = rngs(job.seed, job.dataset, job.split, job.index)
    wr = g["world"]
    v_des = draw(wr, cfg.ego.speed_mps)
    travel = v_des * (cfg.burn_in_s + job.duration_s)
    kappa = 0.0
    if wr.random() < cfg.world.curved_prob:
        kappa = float(wr.choice([-1.0, 1.0]) * draw(wr, cfg.world.curvature_per_m))
    yaw = float(wr.uniform(-np.pi, np.pi))
    if cfg.nuscenes is not None:
        lo = cfg.world.margin_m + travel + MAP_MARGIN_M
        hi = cfg.nuscenes.map_extent_m - lo
        origin = tuple(wr.uniform(lo, hi, size=2)) if hi > lo else (cfg.nuscenes.map_extent_m / 2,) * 2
    else:
        origin = tuple(wr.uniform(-cfg.origin_range_m, cfg.origin_range_m, size=2))
    frame = StreetFrame(kappa=kappa, yaw=yaw, origin=(float(origin[0]), float(origin[1])))
    drive_side = cfg.locations[job.location].drive_side
    stop = draw_stop(cfg, wr)
    world = generate_world(cfg, wr, travel, job.location, drive_side, frame, None if stop is None else stop[0])
    ar = g["agents"]
    ego = make_ego(cfg, world, ar, v_des, stop)
    scn = spawn_scenario(cfg, world, ar, ego, job.duration_s)
    return scn, g


def describe(scn: Scenario) -> str:
    """A nuScenes-style one-line scene description."""
    w = scn.world
    parts = []
    n_ped = sum(a.cls == "ped" for a in scn.agents)
    if n_ped:
        parts.append("peds" if n_ped > 1 else "ped")
    if any(a.intent == "cross" for a in scn.agents):
        parts.append("peds crossing")
    if any(a.cls == "bike" for a in scn.agents):
        parts.append("bicycle")
    if w.crosswalks:
        parts.append("crosswalk")
    if w.side_street is not None:
        parts.append("intersection")
    if w.parking.any():
        parts.append("parked cars")
    if np.isfinite(scn.vehicles[0].stop_s):
        parts.append("wait at red light")
    if len(scn.vehicles) > 1:
        parts.append("traffic")
    return ", ".join(p.capitalize() if i == 0 else p for i, p in enumerate(parts)) or "Empty street"


def simulate_job(job: SeqJob) -> SeqLog:
    """Simulate and annotate one sequence."""
    scn, g = build_scenario(job)
    roll = simulate(scn, job.cfg)
    world_json = world_to_json(scn.world, job.dataset, job.seq_id)
    out = annotate(scn, roll, job.cfg, g["annotation"], dataset=job.dataset, split=job.split, seq_id=job.seq_id,
                   start_us=job.start_us, world_json=world_json)
    out.description = describe(scn)
    if job.cfg.nuscenes is not None:
        lo, hi = job.cfg.nuscenes.cam_offset_us
        out.meta["cam_offset_us"] = g["annotation"].integers(lo, hi + 1, size=out.n_frames)
    return out


# ------------------------------------------------------------------------------------ tables

def logs_to_tables(logs: list[SeqLog]) -> tuple[pd.DataFrame, pd.DataFrame]:
    """SEQUENCES and AGENTS tables (``pvi.data.schema``) of simulated sequences, as the readers
    name things: Euro-PVI sequence ``"<file>/<seq_idx>"``, instance ``str(inst_id)``, no yaw or
    size (the format has none), location "unknown"; nuScenes sequence = scene name, instance =
    instance token, category name, yaw and size of the box."""
    from pvi.formats.nuscenes import category_class  # the reader's mapping, not a copy of it

    seq_rows, parts = [], []
    for lg in logs:
        eu_fmt = lg.dataset == "europvi"
        seq = f"{lg.split}/{lg.seq_id}" if eu_fmt else lg.seq_id
        nf = lg.n_frames
        seq_rows.append({"dataset": lg.dataset, "sequence": seq, "source_split": lg.split,
                         "location": "unknown" if eu_fmt else lg.location,
                         "dt": float(np.median(np.diff(lg.timestamps)) / 1e6) if nf > 1 else np.nan,
                         "n_frames": nf, "has_ego": True})
        frames = np.arange(nf)
        xyz = np.round(lg.ann_xyz, POS_DECIMALS)  # as written to the files
        ego_xyz = np.round(lg.ego_xyz, POS_DECIMALS)
        ego = pd.DataFrame({"frame": frames, "timestamp": lg.timestamps, "instance": "ego", "cls": "ego",
                            "category": "ego", "x": ego_xyz[:, 0], "y": ego_xyz[:, 1], "z": ego_xyz[:, 2],
                            "yaw": np.nan if eu_fmt else lg.ego_yaw, "width": np.nan, "length": np.nan,
                            "height": np.nan})
        j = lg.ann_inst
        if eu_fmt:
            inst = np.array([str(k + 1) for k in range(len(lg.inst_cls))], dtype=object)
            cls = np.array(lg.inst_cls, dtype=object)
            cat = cls
        else:
            inst = np.array([nu.token(f"instance/{lg.seq_id}/{k}") for k in range(len(lg.inst_cls))], dtype=object)
            cat = np.array(lg.inst_category, dtype=object)
            cls = np.array([category_class(c) for c in lg.inst_category], dtype=object)
        size = lg.inst_size[j] if len(j) else np.zeros((0, 3))
        ann = pd.DataFrame({"frame": lg.ann_frame, "timestamp": lg.timestamps[lg.ann_frame], "instance": inst[j],
                            "cls": cls[j], "category": cat[j], "x": xyz[:, 0], "y": xyz[:, 1], "z": xyz[:, 2], "yaw": np.nan if eu_fmt else lg.ann_yaw,
                            "width": np.nan if eu_fmt else size[:, 0], "length": np.nan if eu_fmt else size[:, 1],
                            "height": np.nan if eu_fmt else size[:, 2]})
        both = pd.concat([ego, ann], ignore_index=True)
        both.insert(0, "sequence", seq)
        parts.append(both)
    seqs = schema.conform(pd.DataFrame(seq_rows), "sequences") if seq_rows else schema.empty("sequences")
    agents = schema.conform(pd.concat(parts, ignore_index=True), "agents") if parts else schema.empty("agents")
    return seqs, agents


def _run(jobs: list[Any], fn: Any, workers: int, desc: str) -> Iterator[Any]:
    """``fn`` over ``jobs`` in order (a process pool when ``workers`` > 1), with a progress bar.

    The results come back in job order whatever the number of workers (``imap``); the pool is
    forked before the progress bar starts its monitor thread.
    """
    if workers <= 1 or len(jobs) <= 1:
        with tqdm(total=len(jobs), desc=desc, unit="seq", leave=False) as bar:
            for j in jobs:
                yield fn(j)
                bar.update()
        return
    chunk = max(1, min(MAX_CHUNK, len(jobs) // (CHUNKS_PER_WORKER * workers)))
    with mp.get_context("fork").Pool(workers) as pool:
        with tqdm(total=len(jobs), desc=desc, unit="seq", leave=False) as bar:
            for r in pool.imap(fn, jobs, chunksize=chunk):
                yield r
                bar.update()


def jobs_from_params(dataset: str, params: dict[str, Any]) -> list[SeqJob]:
    """``plan_jobs`` from the whole params dict (reads the Euro-PVI validation id file)."""
    cfg = load_config(dataset, params)
    val_ids = None
    if dataset == "europvi":
        path = params.get("datasets", {}).get("europvi", {}).get("val_ids")
        if not path:
            raise ValueError("params.yaml: missing key datasets.europvi.val_ids (validation id file)")
        val_ids = load_val_ids(path)
    if "seed" not in params:
        raise ValueError("params.yaml: missing key seed")
    return plan_jobs(dataset, cfg, int(params["seed"]), val_ids)


def default_workers(params: dict[str, Any]) -> int:
    return int(params.get("simulate", {}).get("workers", 1))


def simulate_tables(dataset: str, params: dict[str, Any], n_sequences: int | None = None,
                    workers: int | None = None) -> tuple[pd.DataFrame, pd.DataFrame]:
    """The first ``n_sequences`` sequences (all when None, plan order) as (SEQUENCES, AGENTS)."""
    jobs = jobs_from_params(dataset, params)
    if n_sequences is not None:
        jobs = jobs[:n_sequences]
    w = default_workers(params) if workers is None else workers
    logs = list(_run(jobs, simulate_job, w, f"simulate {dataset}"))
    return logs_to_tables(logs)


# ------------------------------------------------------------------------------------ writing

@dataclass
class _Written:
    split: str
    seq_id: str
    fragments: dict[str, bytes]
    polygons: list[np.ndarray] = field(default_factory=list)
    counts: dict[str, int] = field(default_factory=dict)
    location: str = ""
    log: dict[str, Any] | None = None


def _counts(lg: SeqLog) -> dict[str, int]:
    kinds = np.array(lg.inst_kind, dtype=object)
    cls = np.array(lg.inst_cls, dtype=object)
    agent = kinds == "agent"
    return {"frames": lg.n_frames, "ped_tracks": int(np.sum(agent & (cls == "ped"))),
            "bike_tracks": int(np.sum(agent & (cls == "bike"))), "instances": len(lg.inst_cls),
            "annotations": len(lg.ann_frame)}


def _write_job(args: tuple[SeqJob, str]) -> _Written:
    job, out = args
    lg = simulate_job(job)
    root = Path(out)
    sensors = job.cfg.sensors if job.sensors else None
    sensor_rng = rngs(job.seed, job.dataset, job.split, job.index)["sensors"]
    if job.dataset == "europvi":
        eu.write_sequence_files(root, lg, sensors, sensor_rng)
        seq, anno = eu.fragments(lg)
        return _Written(job.split, job.seq_id, {"seq": seq, "anno": anno}, counts=_counts(lg))
    path = root / "sim" / "world" / f"{job.seq_id}.json"
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(dump_world(lg.world))
    recs = nu.scene_records(lg, job.log["logfile"], lg.meta["cam_offset_us"], job.cfg.annotation.moving_speed_mps)
    if sensors is not None:
        write_nuscenes_sensors(root, lg, recs, sensors, sensor_rng)
    return _Written(job.split, job.seq_id, nu.scene_fragments(recs), nu.drivable_polygons(lg.world),
                    _counts(lg), job.location, job.log)


def _clean(out: Path, dataset: str) -> None:
    for name in OWNED[dataset]:
        p = out / name
        if p.is_dir():
            shutil.rmtree(p)
        elif p.exists():
            p.unlink()


def simulate_dataset(dataset: str, params: dict[str, Any], out: str | Path, workers: int | None = None) -> dict[str, Any]:
    """Write the simulated raw logs of ``dataset`` under ``out``; returns a summary dict.

    When ``datasets.<dataset>.source`` is not ``simulated`` only ``<out>/NOT_SIMULATED.txt`` is
    written (the data come from a real copy).
    """
    out = Path(out)
    source = params.get("datasets", {}).get(dataset, {}).get("source")
    if source is None:
        raise ValueError(f"params.yaml: missing key datasets.{dataset}.source")
    load_config(dataset, params)  # check the section even when not simulating
    out.mkdir(parents=True, exist_ok=True)
    _clean(out, dataset)
    if source != "simulated":
        (out / NOT_SIMULATED).write_text(
            f"datasets.{dataset}.source is {source!r}: the raw logs come from a real copy "
            f"(datasets.{dataset}.raw); nothing was simulated.\n")
        log.info("%s: source %r, wrote %s only", dataset, source, out / NOT_SIMULATED)
        return {"dataset": dataset, "simulated": False}
    jobs = jobs_from_params(dataset, params)
    w = default_workers(params) if workers is None else workers
    results = list(_run([(j, str(out)) for j in jobs], _write_job, w, f"simulate {dataset}"))
    totals: dict[str, int] = {}
    for r in results:
        for k, v in r.counts.items():
            totals[k] = totals.get(k, 0) + v
    cfg = jobs[0].cfg if jobs else load_config(dataset, params)
    summary: dict[str, Any] = {"dataset": dataset, "simulated": True, "sequences": len(results),
                               "per_split": {s: sum(r.split == s for r in results) for s in sorted({r.split for r in results})},
                               "duration_s": round(totals.get("frames", 0) * cfg.frame_step_s, 3), **totals}
    if dataset == "europvi":
        for split in eu.FILES:
            parts = [(r.fragments["seq"], r.fragments["anno"]) for r in results if r.split == split]
            eu.write_trajectory_file(out / f"{split}.json", parts)
    else:
        nus = cfg.nuscenes
        logs, seen, polys = [], set(), {}
        for r in results:
            if r.log["logfile"] not in seen:
                seen.add(r.log["logfile"])
                logs.append(r.log)
            polys.setdefault(r.location, []).extend(r.polygons)
        maps = {loc: nu.write_map(out, loc, nu.rasterize(p, nus.map_extent_m, nus.map_resolution_m))
                for loc, p in sorted(polys.items())}
        frags: dict[str, list[bytes]] = {}
        for r in results:
            for t, b in r.fragments.items():
                frags.setdefault(t, []).append(b)
        summary["table_bytes"] = nu.write_tables(out, frags, nu.global_records(logs, maps))
        summary["logs"] = len(logs)
    (out / SUMMARY).parent.mkdir(parents=True, exist_ok=True)
    (out / SUMMARY).write_bytes(orjson.dumps(summary, option=orjson.OPT_INDENT_2 | orjson.OPT_SORT_KEYS) + b"\n")
    log.info("%s: wrote %d sequences (%s) to %s: %s ped / %s bike tracks, %.1f h", dataset, len(results),
             summary["per_split"], out, totals.get("ped_tracks"), totals.get("bike_tracks"),
             summary["duration_s"] / 3600)
    return summary
