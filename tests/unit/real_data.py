"""Test helper (not a test module): small raw releases in the real formats with the properties of
real recordings the simulator does not have: clocks that drift and jitter, a keyframe period that
is not exactly the nominal one (the real nuScenes scene-0061 measures 0.499896 s), UTM-scale world
coordinates.  Agents walk straight lines (constant velocity is exact on them), so a test can tell a
precision loss from a model error.

``europvi_release`` writes ``train.json`` / ``valtest.json``; ``nuscenes_release`` writes the 13
v1.0 tables (no sensor files: ingest lists them as info rows).  Both return what they wrote
(sequence ids and the true world positions) for known-answer checks.
"""
from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[2]
US = 1_000_000
T0_US = 1_557_730_800_000_000  # 2019-05-13T07:00Z


@dataclass
class Clock:
    """Timestamps of a real recorder: ``period_s * (1 + drift)`` per frame plus uniform jitter."""

    period_s: float
    drift: float = 0.0  # relative (real logs: 1e-4 .. 4e-4)
    jitter_us: int = 0  # +- this, uniform (real: a few hundred microseconds)

    def stamps(self, n: int, start_us: int, rng: np.random.Generator) -> np.ndarray:
        ideal = start_us + np.arange(n) * self.period_s * (1 + self.drift) * US
        jitter = rng.integers(-self.jitter_us, self.jitter_us + 1, n) if self.jitter_us else 0
        return np.rint(ideal + jitter).astype(np.int64)


@dataclass
class Written:
    """What a release holds: {sequence: {instance: (timestamps_us (F,), xy (F, 2) world)}}."""

    root: Path
    tracks: dict[str, dict[str, tuple[np.ndarray, np.ndarray]]] = field(default_factory=dict)

    def n_tracks(self, cls_prefix: str = "") -> int:
        return sum(1 for s in self.tracks.values() for i in s if i != "ego" and i.startswith(cls_prefix))


def _walk(rng: np.random.Generator, n: int, t_s: np.ndarray, origin: np.ndarray, speed: float,
          spread_m: float) -> np.ndarray:
    """(n, F, 2) straight lines at ``speed`` m/s from random starts within ``spread_m`` of ``origin``."""
    start = origin + rng.uniform(-spread_m, spread_m, (n, 2))
    ang = rng.uniform(0, 2 * math.pi, n)
    vel = speed * np.stack([np.cos(ang), np.sin(ang)], axis=1)  # (n, 2)
    return start[:, None] + vel[:, None] * t_s[None, :, None]


def _scene(rng: np.random.Generator, clock: Clock, n: int, start_us: int, origin, ego_speed: float,
           ped_offset: tuple[float, float], spread_m: float, n_peds: int
           ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """One recording: timestamps (F,), the ego driving +x (F, 2), pedestrians (n_peds, F, 2)."""
    ts = clock.stamps(n, start_us, rng)
    t_s = (ts - ts[0]) / US
    o = np.asarray(origin, np.float64) + rng.uniform(-500, 500, 2)
    ego = o + np.stack([ego_speed * t_s, np.zeros_like(t_s)], axis=1)
    return ts, ego, _walk(rng, n_peds, t_s, o + np.asarray(ped_offset), 1.3, spread_m)


def val_ids() -> list[int]:
    return json.loads((REPO / "data" / "europvi_val_ids.json").read_text())["val_seq_ids"]


def europvi_release(root: Path, clock: Clock, n_train: int = 6, n_val: int = 2, n_test: int = 2,
                    n_frames: int = 50, n_peds: int = 3, origin=(0.0, 0.0), seed: int = 0) -> Written:
    """Euro-PVI JSON: ego driving +x at 4 m/s, pedestrians walking straight at 1.3 m/s around it;
    valtest ids: ``n_val`` official validation ids, then ``n_test`` other ids."""
    rng = np.random.default_rng(seed)
    out = Written(root)
    vids = val_ids()
    others = [i for i in range(1000) if i not in set(vids)]
    start = T0_US
    for stem, ids in (("train", list(range(n_train))), ("valtest", vids[:n_val] + others[:n_test])):
        seq_ts, ts_anno = {}, {}
        for idx in ids:
            ts, ego, peds = _scene(rng, clock, n_frames, start, origin, 4.0, (20.0, 0.0), 8.0, n_peds)
            start = int(ts[-1]) + 60 * US
            seq = f"{stem}/{idx}"
            out.tracks[seq] = {"ego": (ts, ego), **{str(k + 1): (ts, peds[k]) for k in range(n_peds)}}
            seq_ts[str(idx)] = [str(t) for t in ts]
            for f, t in enumerate(ts):
                ann = [{"inst_id": 0, "pos": [float(ego[f, 0]), float(ego[f, 1]), 0.0], "class": "ego"}]
                ann += [{"inst_id": k + 1, "pos": [float(peds[k, f, 0]), float(peds[k, f, 1]), 0.9], "class": "ped"}
                        for k in range(n_peds)]
                ts_anno[str(t)] = {"annotations": ann}
        root.mkdir(parents=True, exist_ok=True)
        (root / f"{stem}.json").write_text(json.dumps({"seq_ts_dict": seq_ts, "ts_anno_dict": ts_anno}))
    return out


def _quat(yaw: float) -> list[float]:
    return [math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2)]


def nuscenes_release(root: Path, clock: Clock, train_scenes=(1, 2, 4, 5), val_scenes=(3, 12),
                     n_samples: int = 16, n_peds: int = 3, origin=(0.0, 0.0), seed: int = 0,
                     category: str = "human.pedestrian.adult", version: str = "v1.0-trainval") -> Written:
    """nuScenes v1.0 tables: per scene ``n_samples`` keyframes on ``clock``, a LIDAR_TOP key-frame
    sample_data + ego_pose each, ``n_peds`` pedestrians of ``category`` on every sample.  Scene
    numbers are official names (the defaults: 4 official train, 2 official val scenes)."""
    rng = np.random.default_rng(seed)
    out = Written(root)
    t = {n: [] for n in ("attribute", "calibrated_sensor", "category", "ego_pose", "instance", "log", "map",
                         "sample", "sample_annotation", "sample_data", "scene", "sensor", "visibility")}
    t["log"] = [{"token": "log0", "logfile": "n000", "vehicle": "n000", "date_captured": "2018-01-01",
                 "location": "boston-seaport"}]
    t["map"] = [{"category": "semantic_prior", "token": "map0", "filename": "maps/m.png", "log_tokens": ["log0"]}]
    t["visibility"] = [{"token": "4", "level": "v80-100", "description": ""}]
    t["attribute"] = [{"token": "at_pm", "name": "pedestrian.moving", "description": ""}]
    t["category"] = [{"token": "c_ped", "name": category, "description": ""}]
    t["sensor"] = [{"token": "sn_lid", "channel": "LIDAR_TOP", "modality": "lidar"}]
    t["calibrated_sensor"] = [{"token": "cs_lid", "sensor_token": "sn_lid", "translation": [0.94, 0.0, 1.84],
                               "rotation": _quat(-math.pi / 2), "camera_intrinsic": []}]
    start = T0_US
    for num in list(train_scenes) + list(val_scenes):
        name = f"scene-{num:04d}"
        ts, ego, peds = _scene(rng, clock, n_samples, start, origin, 6.0, (25.0, 5.0), 10.0, n_peds)
        start = int(ts[-1]) + 30 * US
        toks = [f"{name}_s{k}" for k in range(n_samples)]
        t["scene"].append({"token": f"{name}_tok", "log_token": "log0", "nbr_samples": n_samples,
                           "first_sample_token": toks[0], "last_sample_token": toks[-1], "name": name,
                           "description": ""})
        out.tracks[name] = {"ego": (ts, ego)}
        for k in range(n_peds):
            inst = f"{name}_i{k}"
            t["instance"].append({"token": inst, "category_token": "c_ped", "nbr_annotations": n_samples,
                                  "first_annotation_token": f"{inst}_a0",
                                  "last_annotation_token": f"{inst}_a{n_samples - 1}"})
            out.tracks[name][inst] = (ts, peds[k])
        for f, tok in enumerate(toks):
            t["sample"].append({"token": tok, "timestamp": int(ts[f]), "prev": toks[f - 1] if f else "",
                                "next": toks[f + 1] if f < n_samples - 1 else "", "scene_token": f"{name}_tok"})
            sd = f"{tok}_lidar"
            t["sample_data"].append({"token": sd, "sample_token": tok, "ego_pose_token": sd,
                                     "calibrated_sensor_token": "cs_lid", "timestamp": int(ts[f]),
                                     "fileformat": "pcd", "is_key_frame": True, "height": 0, "width": 0,
                                     "filename": f"samples/LIDAR_TOP/{sd}.pcd.bin", "prev": "", "next": ""})
            t["ego_pose"].append({"token": sd, "timestamp": int(ts[f]), "rotation": _quat(0.0),
                                  "translation": [float(ego[f, 0]), float(ego[f, 1]), 0.0]})
            for k in range(n_peds):
                inst = f"{name}_i{k}"
                t["sample_annotation"].append({
                    "token": f"{inst}_a{f}", "sample_token": tok, "instance_token": inst, "visibility_token": "4",
                    "attribute_tokens": ["at_pm"], "translation": [float(peds[k, f, 0]), float(peds[k, f, 1]), 0.9],
                    "size": [0.6, 0.7, 1.8], "rotation": _quat(0.3), "prev": f"{inst}_a{f - 1}" if f else "",
                    "next": f"{inst}_a{f + 1}" if f < n_samples - 1 else "", "num_lidar_pts": 5, "num_radar_pts": 0})
    d = root / version
    d.mkdir(parents=True, exist_ok=True)
    for name, recs in t.items():
        (d / f"{name}.json").write_text(json.dumps(recs))
    return out
