"""SoPhie's scene input: a top-view raster of the static scene around each prediction target.

SoPhie (Sadeghian et al., CVPR 2019) attends over CNN features of a top-view image of the scene.
Neither dataset has such an image, so the render stage writes, per target, a ``size_m`` square
raster centred at the target, NORTH-UP (rows along world +y: row 0 = the +y edge; col 0 = the -x
edge), i.e. in the frame of the trajectories the models see (world coordinates), from one source
per dataset (params ``render.scene.source``):

* ``lidar`` (Euro-PVI: every window's last observed frame has a sweep): the sweep's non-ground
  returns, rasterised as the lidar BEV (``pvi.sensors.lidar.rasterise``: max height above ground,
  log(1 + count), mean intensity) but wider and coarser -- buildings, parked cars, poles, kerbside
  objects and the other road users at that frame;
* ``map`` (nuScenes: sweeps exist for 20 of 850 simulated scenes, the maps for all): the
  location's ``semantic_prior`` drivable-area mask (``maps/*.png``, one per location via the
  ``map`` table's ``log_tokens`` and the ``log`` table's ``location``), 1 = drivable, area-averaged
  into the cells; outside the map 0.

The real Euro-PVI release has no map, the real nuScenes has both (``source`` is a param).
"""
from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pandas as pd

from pvi.sensors import lidar

SOURCES = ("lidar", "map")
MAP_CHANNELS = ("drivable",)
NORTH_UP = math.pi / 2  # a BEV whose rows run along world +y (pvi.sensors.lidar.bev_cells heading)
MAP_CHUNK_CELLS = 4_000_000  # map lookups per vectorised chunk of targets (bounds memory)
AXES = ("scene[n, c, row, col]: cell side render.scene.res_m; NORTH-UP in the world frame of the "
        "trajectories: row 0 = the +y edge (+size_m/2 from the agent), col 0 = the -x edge; the agent "
        "centre is the grid centre")


def channels(source: str) -> tuple[str, ...]:
    if source not in SOURCES:
        raise ValueError(f"render.scene.source: unknown source {source!r} (known: {', '.join(SOURCES)})")
    return lidar.BEV_CHANNELS if source == "lidar" else MAP_CHANNELS


def lidar_scene(points_world: np.ndarray, height: np.ndarray, centre_xy: np.ndarray, size_m: float,
                res_m: float, max_height_m: float) -> np.ndarray:
    """(len(BEV_CHANNELS), G, G) float32 north-up raster of a sweep's non-ground returns."""
    return lidar.rasterise(points_world, height, centre_xy, NORTH_UP, size_m, res_m, max_height_m)[0]


# ---- the nuScenes maps -------------------------------------------------------------------------
def _records(path: Path, fields: tuple[str, ...]) -> list[dict[str, Any]]:
    if not path.is_file():
        raise FileNotFoundError(f"{path}: missing (the nuScenes table of the maps, render.scene.source map)")
    try:
        recs = json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise ValueError(f"{path}: not valid JSON ({e})") from e
    if not isinstance(recs, list):
        raise ValueError(f"{path}: expected a list of records")
    for i, r in enumerate(recs):
        for f in fields:
            if not isinstance(r, dict) or f not in r:
                raise ValueError(f"{path}: record {i} lacks field {f!r}")
    return recs


def nuscenes_map_files(raw_root: str | Path, version: str) -> dict[str, Path]:
    """location -> its map PNG, from ``<raw_root>/<version>/map.json`` (filename, log_tokens) and
    ``log.json`` (token, location).  A clear error naming the file and field when a table is
    missing or malformed, or when one location has two different maps."""
    folder = Path(raw_root) / version
    maps = _records(folder / "map.json", ("filename", "log_tokens"))
    logs = _records(folder / "log.json", ("token", "location"))
    location = {str(r["token"]): str(r["location"]) for r in logs}
    out: dict[str, Path] = {}
    for r in maps:
        for tok in r["log_tokens"]:
            loc = location.get(str(tok))
            if loc is None:
                continue  # a dangling log token: ingest already reports the scene's log
            path = Path(raw_root) / str(r["filename"])
            if out.get(loc, path) != path:
                raise ValueError(f"{folder / 'map.json'}: field 'log_tokens': location {loc!r} has two maps "
                                 f"({out[loc].name}, {path.name})")
            out[loc] = path
    return out


def load_map(path: Path) -> np.ndarray:
    """uint8 (rows, cols) mask of a map PNG; ``ValueError`` naming the file when it does not decode."""
    mask = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE) if path.is_file() else None
    if mask is None:
        raise ValueError(f"{path}: map PNG missing or does not decode")
    return mask


def map_scenes(mask: np.ndarray, map_res_m: float, centres_xy: np.ndarray, size_m: float, res_m: float
               ) -> np.ndarray:
    """(T, 1, G, G) float32 drivable fraction of each cell of the north-up squares centred at
    ``centres_xy`` (T, 2), area-averaged from ``k x k`` sub-samples per cell (k = ceil(res_m /
    map_res_m)); the map pixel of world (x, y) is (col, row) = (x / res, n_rows - y / res), the
    devkit's MapMask convention; outside the map 0."""
    g = lidar.bev_grid(size_m, res_m)
    k = max(1, math.ceil(res_m / map_res_m - 1e-9))
    n = g * k
    offs = (np.arange(n) + 0.5) / n * size_m - size_m / 2.0  # (n,) sub-sample offsets, west -> east / south -> north
    out = np.zeros((len(centres_xy), 1, g, g), np.float32)
    step = max(1, MAP_CHUNK_CELLS // (n * n))
    rows_px, cols_px = mask.shape
    for s in range(0, len(centres_xy), step):
        c = centres_xy[s:s + step]  # (t, 2)
        col = np.floor((c[:, 0, None] + offs[None]) / map_res_m).astype(np.int64)  # (t, n) west -> east
        row = np.floor(rows_px - (c[:, 1, None] - offs[None]) / map_res_m).astype(np.int64)  # (t, n) north -> south
        ok = ((row >= 0) & (row < rows_px))[:, :, None] & ((col >= 0) & (col < cols_px))[:, None, :]  # (t, n, n)
        val = mask[np.clip(row, 0, rows_px - 1)[:, :, None], np.clip(col, 0, cols_px - 1)[:, None, :]]  # (t, n, n)
        val = np.where(ok, val > 127, False).astype(np.float32)
        out[s:s + step, 0] = val.reshape(len(c), g, k, g, k).mean(axis=(2, 4))
    return out


def render_map_scenes(targets: pd.DataFrame, sequences: pd.DataFrame, files: dict[str, Path],
                      map_res_m: float, size_m: float, res_m: float, sink: Any = None, chunk: int = 2000
                      ) -> tuple[np.ndarray | None, np.ndarray, list[dict[str, str]]]:
    """Map rasters (T, 1, G, G) of every target (``targets``: sequence, x, y), has_scene (T,) and
    quarantine rows (a location without a map, a map that does not decode: its targets zeroed).

    With ``sink``, the rasters are not gathered: ``sink(rows, rasters)`` receives them in blocks of
    at most ``chunk`` targets (bounded memory) and None is returned in their place."""
    g = lidar.bev_grid(size_m, res_m)
    out = None if sink is not None else np.zeros((len(targets), 1, g, g), np.float32)
    has = np.zeros(len(targets), bool)
    q: list[dict[str, str]] = []
    loc_of = dict(zip(sequences["sequence"].astype(str), sequences["location"].astype(str)))
    loc = targets["sequence"].astype(str).map(loc_of).fillna("").to_numpy()
    xy = targets[["x", "y"]].to_numpy(np.float64)
    for name in sorted(set(loc)):
        idx = np.flatnonzero(loc == name)
        path = files.get(name)
        if path is None:
            q.append({"file": "map.json", "field": "log_tokens", "record": name or "(no location)",
                      "reason": f"no map for location {name!r}: {len(idx)} targets without a scene raster",
                      "action": "zeroed"})
            continue
        try:
            mask = load_map(path)
        except ValueError as e:
            q.append({"file": str(path), "field": "file", "record": name, "reason": str(e).split(": ", 1)[-1],
                      "action": "zeroed"})
            continue
        for a in range(0, len(idx), chunk if sink is not None else max(len(idx), 1)):
            part = idx[a:a + chunk] if sink is not None else idx
            raster = map_scenes(mask, map_res_m, xy[part], size_m, res_m)
            if sink is not None:
                sink(part, raster)
            else:
                out[part] = raster
        has[idx] = True
    return out, has, q
