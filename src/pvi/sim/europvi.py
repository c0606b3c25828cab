"""Writer of the Euro-PVI trajectory release format (and our ego pose files).

Layout under ``<out>/``::

    train.json, valtest.json     {"seq_ts_dict": {"<seq_idx>": ["<ts>", ...]},
                                  "ts_anno_dict": {"<ts>": {"annotations": [
                                      {"inst_id": int, "pos": [x, y, z], "class": "ego"|"ped"|"bike"}]}}}
    sensors/<file>/<seq_idx>/pose.json
                                 {"frame": "world", "poses": {"<ts>": {"translation": [x, y, z],
                                                                       "rotation": [w, x, y, z]}}}
    sensors/<file>/<seq_idx>/calibration.json, camera/<ts>.jpg, lidar/<ts>.pcd
                                 the simulated sensors (layout and fields: ``pvi.sim.sensors``)
    sensors/<file>/<seq_idx>/map.png, map.json
                                 a drivable-area mask of the sequence's static world (NOT in the real
                                 release, which has no map): 255 = carriageway or side street (the
                                 surfaces of the simulated nuScenes maps, ``pvi.sim.nuscenes``), at
                                 ``MAP_RESOLUTION_M``; map.json = {"layer": "drivable", "frame": "world",
                                 "resolution_m": r, "origin": [x0, y0]}: pixel (col, row) =
                                 ((x - x0) / r, n_rows - (y - y0) / r), the nuScenes MapMask convention
                                 with an origin (each sequence has its own world offset)
    sim/world/<file>/<seq_idx>.json   the world description (``pvi.sim.world``)

* timestamps: integer strings, microseconds since the epoch, exact 100000 us steps; sequences of a
  file never overlap in time, so a timestamp is unique within its file;
* ``inst_id`` 0 is the ego in every frame (its ``pos`` = the reference point, rear axle at ground
  level, equal to the pose translation); other ids 1.. are unique within a sequence;
* ``pos`` of a pedestrian / bicyclist is its box centre; positions are rounded to 0.1 mm;
* the pose is vehicle-to-world (vehicle frame x forward, y left, z up), yaw-only.

Sequence ids: train.json uses 0..n_train-1; valtest.json uses ``valtest_ids`` (below).
"""
from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import orjson

from pvi.sim.annotate import POS_DECIMALS, SeqLog, yaw_quaternions
from pvi.sim.config import SensorsConfig
from pvi.sim.nuscenes import drivable_polygons, rasterize
from pvi.sim.sensors import write_europvi_sensors
from pvi.sim.world import dump_world

FILES = ("train", "valtest")
MAP_RESOLUTION_M = 0.25  # metres per pixel of the static-world maps (real nuScenes maps: 0.1)
MAP_MARGIN_M = 20.0  # the map extends this far beyond the drivable surfaces (a scene raster's side)


def valtest_ids(n_valtest: int, val_ids: list[int] | tuple[int, ...]) -> list[int]:
    """Sequence ids of valtest.json, sorted.

    Rule: when ``n_valtest`` >= the number of official validation ids, all of them plus the
    ``n_valtest - len(val_ids)`` smallest non-negative integers that are not validation ids
    (the official val ids then select exactly the validation sequences and the rest is the test
    split: 100 + 185 for the real sizes).  Smaller profiles take ``0 .. n_valtest - 1``, which
    mixes validation ids (1, 3, 4, ...) and test ids, so both splits stay non-empty.
    """
    if n_valtest < 0:
        raise ValueError(f"n_valtest must be >= 0, got {n_valtest}")
    val = sorted({int(v) for v in val_ids})
    if any(v < 0 for v in val):
        raise ValueError("validation ids must be non-negative")
    if n_valtest < len(val):
        return list(range(n_valtest))
    val_set = set(val)
    extra, k = [], 0
    while len(extra) < n_valtest - len(val):
        if k not in val_set:
            extra.append(k)
        k += 1
    return sorted(val + extra)


def _strip(blob: bytes) -> bytes:
    """The inside of a JSON object / array (its braces removed)."""
    return blob[1:-1]


def fragments(log: SeqLog) -> tuple[bytes, bytes]:
    """(``seq_ts_dict`` entry, ``ts_anno_dict`` entries) of one sequence, as JSON fragments."""
    ts = [str(int(t)) for t in log.timestamps]
    seq_part = _strip(orjson.dumps({log.seq_id: ts}))
    ego = np.round(log.ego_xyz, POS_DECIMALS).tolist()
    pos = np.round(log.ann_xyz, POS_DECIMALS).tolist()
    frames: list[list[dict]] = [[{"inst_id": 0, "pos": ego[f], "class": "ego"}] for f in range(log.n_frames)]
    for k in range(len(log.ann_frame)):
        j = int(log.ann_inst[k])
        frames[int(log.ann_frame[k])].append({"inst_id": j + 1, "pos": pos[k], "class": log.inst_cls[j]})
    anno = {t: {"annotations": a} for t, a in zip(ts, frames)}
    return seq_part, _strip(orjson.dumps(anno))


def pose_json(log: SeqLog) -> bytes:
    """The ego pose file of one sequence (vehicle-to-world, yaw-only quaternion)."""
    quats = yaw_quaternions(log.ego_yaw)
    trans = np.round(log.ego_xyz, POS_DECIMALS).tolist()
    poses = {str(int(t)): {"translation": trans[f], "rotation": quats[f]} for f, t in enumerate(log.timestamps)}
    return orjson.dumps({"frame": "world", "poses": poses})


def static_map(world: dict, res_m: float = MAP_RESOLUTION_M, margin_m: float = MAP_MARGIN_M) -> tuple[np.ndarray, dict]:
    """(uint8 mask (rows, cols), map.json record) of a world JSON's drivable surfaces: a square
    over their bounding box plus ``margin_m``, its origin (south-west corner) on the pixel grid."""
    polys = drivable_polygons(world)
    pts = np.concatenate(polys) if polys else np.zeros((1, 2))
    lo = np.floor((pts.min(axis=0) - margin_m) / res_m) * res_m  # (2,) south-west corner
    extent = float(np.ceil((pts.max(axis=0) + margin_m - lo).max() / res_m) * res_m)
    mask = rasterize([p - lo for p in polys], extent, res_m)
    return mask, {"layer": "drivable", "frame": "world", "resolution_m": res_m, "origin": [float(lo[0]), float(lo[1])]}


def write_static_map(seq_dir: Path, world: dict) -> list[Path]:
    """``<seq_dir>/map.png`` and ``map.json`` (module docstring) of the sequence's static world."""
    mask, meta = static_map(world)
    ok, buf = cv2.imencode(".png", mask, [cv2.IMWRITE_PNG_COMPRESSION, 9])
    if not ok:
        raise RuntimeError(f"{seq_dir / 'map.png'}: PNG encoding failed")
    seq_dir.mkdir(parents=True, exist_ok=True)
    (seq_dir / "map.png").write_bytes(buf.tobytes())
    (seq_dir / "map.json").write_bytes(orjson.dumps(meta))
    return [seq_dir / "map.png", seq_dir / "map.json"]


def write_sequence_files(out: Path, log: SeqLog, sensors: SensorsConfig | None = None,
                         rng: np.random.Generator | None = None) -> list[Path]:
    """Per-sequence files: the pose, the world JSON, the static-world map (``write_static_map``) and
    (with ``sensors`` enabled) the camera / lidar files and calibration (``pvi.sim.sensors``, drawing
    its noise from ``rng``)."""
    seq_dir = out / "sensors" / log.split / log.seq_id
    pose = seq_dir / "pose.json"
    world = out / "sim" / "world" / log.split / f"{log.seq_id}.json"
    pose_blob = pose_json(log)
    for path, blob in ((pose, pose_blob), (world, dump_world(log.world))):
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_bytes(blob)
    written = [pose, world, *write_static_map(seq_dir, log.world)]
    if sensors is not None and sensors.enabled:
        if rng is None:
            raise ValueError("write_sequence_files: sensors need an rng")
        written += write_europvi_sensors(seq_dir, log, orjson.loads(pose_blob), sensors, rng)
    return written


def write_trajectory_file(path: Path, parts: list[tuple[bytes, bytes]]) -> None:
    """``train.json`` / ``valtest.json`` from the sequences' fragments, in the given order."""
    seq = b",".join(p[0] for p in parts)
    anno = b",".join(p[1] for p in parts if p[1])
    path.write_bytes(b'{"seq_ts_dict":{' + seq + b'},"ts_anno_dict":{' + anno + b"}}")
