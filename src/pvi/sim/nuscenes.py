"""Writer of nuScenes v1.0 tables (``<out>/v1.0-trainval/*.json``) and map masks (``<out>/maps/``).

Field names and value conventions follow the official schema (and the real fixture
``nuscenes-keyframe``): tokens are 32-hex md5 digests of a deterministic key
(``"<table>/<scene>/..."``), timestamps int microseconds, rotations quaternions [w, x, y, z]
(yaw-only: annotations, ego poses), sizes [w, l, h], annotation translations the box centre in
the global frame, ego_pose z = 0, prev/next chains per scene (samples, sample_data per channel)
and per instance (annotations), visibility tokens "1".."4".

What is ours, not nuScenes':
* only the LIDAR_TOP and CAM_FRONT key frames are listed (no sweeps, no radar sample_data, no
  other cameras); each scene has its own calibrated_sensor records with the real fixture's
  LIDAR_TOP / CAM_FRONT calibration; the sensor files themselves are NOT written (a later issue
  renders them);
* the ego pose hangs off the LIDAR_TOP sample_data (as in nuScenes); CAM_FRONT's ego pose is at
  its own timestamp a few ms earlier (``cam_offset_us``), moved back along the ego's heading;
* maps: one ``semantic_prior`` PNG per location, a drivable-area mask (255 = carriageway) at
  ``map_resolution_m`` metres per pixel (the real ones use 0.1 m); pixel (col, row) =
  (x / res, n_rows - y / res), the devkit's MapMask convention;
* the records are written compactly (no indentation), which every JSON reader accepts.
"""
from __future__ import annotations

import datetime as dt
import hashlib
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import orjson

from pvi.sim.annotate import POS_DECIMALS, SeqLog, yaw_quaternions
from pvi.sim.engine import STOPPED_MPS

VERSION = "v1.0-trainval"  # the simulator writes a trainval-like release (official scene names)
TABLES = ("attribute", "calibrated_sensor", "category", "ego_pose", "instance", "log", "map", "sample",
          "sample_annotation", "sample_data", "scene", "sensor", "visibility")

# Real calibration of nuScenes vehicle n015 (the fixture's scene-0061): sensor -> ego.
CALIBRATION = {
    "LIDAR_TOP": {"modality": "lidar", "translation": [0.9437130093574524, 0.0, 1.8402299880981445],
                  "rotation": [0.707795511916431, -0.006492241857679686, 0.010646214602139482, -0.7063073142912113],
                  "camera_intrinsic": [], "fileformat": "pcd", "width": 0, "height": 0, "ext": "pcd.bin"},
    "CAM_FRONT": {"modality": "camera", "translation": [1.7007912397384644, 0.01594563201069832, 1.5109575986862183],
                  "rotation": [0.4998015430554756, -0.5030316162514282, 0.4997798114411506, -0.497370838194892],
                  "camera_intrinsic": [[1266.417203046554, 0.0, 816.2670197447984],
                                       [0.0, 1266.417203046554, 491.50706579294757], [0.0, 0.0, 1.0]],
                  "fileformat": "jpg", "width": 1600, "height": 900, "ext": "jpg"},
}
CHANNELS = ("LIDAR_TOP", "CAM_FRONT")

CATEGORIES = {
    "human.pedestrian.adult": "Adult subcategory.",
    "human.pedestrian.child": "Child subcategory.",
    "vehicle.bicycle": "Human or electric powered 2-wheeled vehicle designed to travel at lower speeds.",
    "vehicle.car": "Vehicle designed primarily for personal use, e.g. sedans, hatch-backs, wagons, vans, "
                   "mini-vans, SUVs and jeeps.",
    "vehicle.truck": "Vehicles primarily designed to haul cargo including pick-ups, lorrys, trucks and "
                     "semi-tractors.",
    "movable_object.barrier": "Temporary road barrier placed in the scene in order to redirect traffic.",
    "movable_object.trafficcone": "All types of traffic cone.",
}
ATTRIBUTES = {
    "vehicle.moving": "Vehicle is moving.",
    "vehicle.stopped": "Vehicle, with a driver/rider in/on it, is currently stationary but has an intent to move.",
    "vehicle.parked": "Vehicle is stationary (usually for longer duration) with no immediate intent to move.",
    "cycle.with_rider": "There is a rider on the bicycle or motorcycle.",
    "cycle.without_rider": "There is NO rider on the bicycle or motorcycle.",
    "pedestrian.sitting_lying_down": "The human is sitting or lying down.",
    "pedestrian.standing": "The human is standing.",
    "pedestrian.moving": "The human is moving.",
}
VISIBILITY = [("1", "v0-40", "visibility of whole object is between 0 and 40%"),
              ("2", "v40-60", "visibility of whole object is between 40 and 60%"),
              ("3", "v60-80", "visibility of whole object is between 60 and 80%"),
              ("4", "v80-100", "visibility of whole object is between 80 and 100%")]
DRIVABLE_SURFACES = ("carriageway", "side_street")


def token(key: str) -> str:
    """The 32-hex token of a deterministic key."""
    return hashlib.md5(f"pvi-sim/nuscenes/{key}".encode()).hexdigest()


def logfile_name(vehicle: str, start_us: int, utc_offset_h: int) -> tuple[str, str]:
    """(logfile, date_captured) in nuScenes style, e.g. ("n015-2018-07-24-11-22-45+0800", "2018-07-24")."""
    local = dt.datetime.fromtimestamp(start_us / 1e6, tz=dt.timezone(dt.timedelta(hours=utc_offset_h)))
    sign = "+" if utc_offset_h >= 0 else "-"
    tz = f"{sign}{abs(utc_offset_h):02d}00"
    return f"{vehicle}-{local:%Y-%m-%d-%H-%M-%S}{tz}", f"{local:%Y-%m-%d}"


def _attribute(log: SeqLog, k: int, moving_mps: float) -> list[str]:
    j = int(log.ann_inst[k])
    cat, kind = log.inst_category[j], log.inst_kind[j]
    if cat.startswith("human.pedestrian."):
        return ["pedestrian.moving" if log.ann_speed[k] > moving_mps else "pedestrian.standing"]
    if cat == "vehicle.bicycle":
        return ["cycle.with_rider"]
    if kind == "parked":
        return ["vehicle.parked"]
    if cat.startswith("vehicle."):
        return ["vehicle.moving" if log.ann_speed[k] > STOPPED_MPS else "vehicle.stopped"]
    return []


def scene_records(log: SeqLog, logfile: str, cam_offset_us: np.ndarray, moving_mps: float) -> dict[str, list[dict]]:
    """The scene-level records of one scene: scene, sample, sample_data, ego_pose,
    calibrated_sensor, instance, sample_annotation."""
    name, nf = log.seq_id, log.n_frames
    scene_tok = token(f"scene/{name}")
    sample_tok = [token(f"sample/{name}/{k}") for k in range(nf)]
    ts = [int(t) for t in log.timestamps]
    recs: dict[str, list[dict]] = {t: [] for t in ("scene", "sample", "sample_data", "ego_pose",
                                                  "calibrated_sensor", "instance", "sample_annotation")}
    recs["scene"].append({"token": scene_tok, "log_token": token(f"log/{logfile}"), "nbr_samples": nf,
                          "first_sample_token": sample_tok[0] if nf else "",
                          "last_sample_token": sample_tok[-1] if nf else "",
                          "name": name, "description": log.description})
    for k in range(nf):
        recs["sample"].append({"token": sample_tok[k], "timestamp": ts[k],
                               "prev": sample_tok[k - 1] if k > 0 else "",
                               "next": sample_tok[k + 1] if k + 1 < nf else "", "scene_token": scene_tok})
    ego_xy = log.ego_xyz[:, :2]
    ego_q = yaw_quaternions(log.ego_yaw)
    heading = np.column_stack([np.cos(log.ego_yaw), np.sin(log.ego_yaw)])
    for ch in CHANNELS:
        cal = CALIBRATION[ch]
        cs_tok = token(f"calibrated_sensor/{name}/{ch}")
        recs["calibrated_sensor"].append({"token": cs_tok, "sensor_token": token(f"sensor/{ch}"),
                                          "translation": cal["translation"], "rotation": cal["rotation"],
                                          "camera_intrinsic": cal["camera_intrinsic"]})
        if ch == "LIDAR_TOP":
            t_ch = np.array(ts, dtype=np.int64)
            xy = ego_xy
        else:
            t_ch = np.array(ts, dtype=np.int64) - cam_offset_us
            xy = ego_xy - heading * (log.ego_speed * cam_offset_us / 1e6)[:, None]
        xy = np.round(xy, POS_DECIMALS).tolist()
        sd_tok = [token(f"sample_data/{name}/{ch}/{k}") for k in range(nf)]
        for k in range(nf):
            tk = int(t_ch[k])
            recs["sample_data"].append({
                "token": sd_tok[k], "sample_token": sample_tok[k], "ego_pose_token": sd_tok[k],
                "calibrated_sensor_token": cs_tok, "timestamp": tk, "fileformat": cal["fileformat"],
                "is_key_frame": True, "height": cal["height"], "width": cal["width"],
                "filename": f"samples/{ch}/{logfile}__{ch}__{tk}.{cal['ext']}",
                "prev": sd_tok[k - 1] if k > 0 else "", "next": sd_tok[k + 1] if k + 1 < nf else ""})
            recs["ego_pose"].append({"token": sd_tok[k], "timestamp": tk, "rotation": ego_q[k],
                                     "translation": [xy[k][0], xy[k][1], 0.0]})

    # annotations, linked per instance in time
    n_inst = len(log.inst_category)
    ann_tok = [token(f"sample_annotation/{name}/{int(j)}/{int(f)}") for j, f in zip(log.ann_inst, log.ann_frame)]
    inst_tok = [token(f"instance/{name}/{j}") for j in range(n_inst)]
    order = np.lexsort((log.ann_frame, log.ann_inst))  # by instance, then frame
    prev = [""] * len(ann_tok)
    nxt = [""] * len(ann_tok)
    first: dict[int, int] = {}
    last: dict[int, int] = {}
    count = np.bincount(log.ann_inst, minlength=n_inst)
    for a, b in zip(order[:-1], order[1:]):
        if log.ann_inst[a] == log.ann_inst[b]:
            nxt[a], prev[b] = ann_tok[b], ann_tok[a]
    for k in order:
        j = int(log.ann_inst[k])
        first.setdefault(j, int(k))
        last[j] = int(k)
    trans = np.round(log.ann_xyz, POS_DECIMALS).tolist()
    rot = yaw_quaternions(log.ann_yaw)
    size = np.round(log.inst_size, 3).tolist()
    vis = [str(int(v)) for v in log.ann_vis]
    for k in range(len(ann_tok)):
        j = int(log.ann_inst[k])
        recs["sample_annotation"].append({
            "token": ann_tok[k], "sample_token": sample_tok[int(log.ann_frame[k])], "instance_token": inst_tok[j],
            "visibility_token": vis[k],
            "attribute_tokens": [token(f"attribute/{a}") for a in _attribute(log, k, moving_mps)],
            "translation": trans[k], "size": size[j], "rotation": rot[k], "prev": prev[k], "next": nxt[k],
            "num_lidar_pts": int(log.ann_lidar[k]), "num_radar_pts": int(log.ann_radar[k])})
    for j in range(n_inst):
        recs["instance"].append({"token": inst_tok[j], "category_token": token(f"category/{log.inst_category[j]}"),
                                 "nbr_annotations": int(count[j]),
                                 "first_annotation_token": ann_tok[first[j]],
                                 "last_annotation_token": ann_tok[last[j]]})
    return recs


def scene_fragments(recs: dict[str, list[dict]]) -> dict[str, bytes]:
    """Each table's records as a JSON array body (no brackets), ready to be joined with commas."""
    return {t: orjson.dumps(r)[1:-1] for t, r in recs.items()}


def global_records(logs: list[dict[str, Any]], maps: dict[str, str]) -> dict[str, list[dict]]:
    """log, map, sensor, category, attribute, visibility records.

    ``logs``: dicts with logfile, vehicle, date_captured, location (in log order); ``maps``:
    location -> PNG filename (relative to the dataroot).
    """
    out: dict[str, list[dict]] = {
        "log": [{"token": token(f"log/{g['logfile']}"), "logfile": g["logfile"], "vehicle": g["vehicle"],
                 "date_captured": g["date_captured"], "location": g["location"]} for g in logs],
        "sensor": [{"token": token(f"sensor/{ch}"), "channel": ch, "modality": CALIBRATION[ch]["modality"]}
                   for ch in CHANNELS],
        "category": [{"token": token(f"category/{n}"), "name": n, "description": d} for n, d in CATEGORIES.items()],
        "attribute": [{"token": token(f"attribute/{n}"), "name": n, "description": d} for n, d in ATTRIBUTES.items()],
        "visibility": [{"token": t, "level": lv, "description": d} for t, lv, d in VISIBILITY],
        "map": [],
    }
    for loc in sorted(maps):
        out["map"].append({"category": "semantic_prior", "token": token(f"map/{loc}"), "filename": maps[loc],
                           "log_tokens": [token(f"log/{g['logfile']}") for g in logs if g["location"] == loc]})
    return out


def drivable_polygons(world: dict[str, Any]) -> list[np.ndarray]:
    """World-frame xy polygons of the drivable surfaces of a world JSON."""
    return [np.asarray(s["polygon"], dtype=np.float64)[:, :2] for s in world["surfaces"]
            if s["type"] in DRIVABLE_SURFACES]


def rasterize(polygons: list[np.ndarray], extent_m: float, res_m: float) -> np.ndarray:
    """uint8 (rows, cols) mask, 255 inside any polygon; MapMask pixel convention (see docstring)."""
    n = int(round(extent_m / res_m))
    mask = np.zeros((n, n), dtype=np.uint8)
    pts = [np.column_stack([p[:, 0] / res_m, n - p[:, 1] / res_m]).round().astype(np.int32) for p in polygons]
    if pts:
        cv2.fillPoly(mask, pts, 255)
    return mask


def write_tables(out: Path, fragments: dict[str, list[bytes]], globals_: dict[str, list[dict]]) -> dict[str, int]:
    """All 13 tables under ``<out>/v1.0-trainval/``; returns the byte size of each."""
    folder = out / VERSION
    folder.mkdir(parents=True, exist_ok=True)
    sizes = {}
    for t in TABLES:
        if t in globals_:
            blob = orjson.dumps(globals_[t])
        else:
            blob = b"[" + b",".join(f for f in fragments.get(t, []) if f) + b"]"
        (folder / f"{t}.json").write_bytes(blob)
        sizes[t] = len(blob)
    return sizes


def write_map(out: Path, location: str, mask: np.ndarray) -> str:
    """The PNG of ``location``; returns its filename relative to the dataroot."""
    rel = f"maps/{token(f'map/{location}')}.png"
    path = out / rel
    path.parent.mkdir(parents=True, exist_ok=True)
    ok, buf = cv2.imencode(".png", mask, [cv2.IMWRITE_PNG_COMPRESSION, 9])
    if not ok:
        raise RuntimeError(f"{path}: PNG encoding failed")
    path.write_bytes(buf.tobytes())
    return rel
