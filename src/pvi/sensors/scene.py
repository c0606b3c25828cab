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
* ``map`` (the default on both datasets: a static world, nothing of the ego): a drivable-area mask,
  1 = drivable, area-averaged into the cells, outside the map 0.  nuScenes: the location's
  ``semantic_prior`` PNG (``maps/*.png``, one per location via the ``map`` table's ``log_tokens``
  and the ``log`` table's ``location``; ``render.scene.map_res_m`` per pixel).  Euro-PVI: one
  ``<sensors_dir>/<file>/<seq_idx>/map.png`` per sequence with its ``map.json`` (resolution and
  origin; ``pvi.sim.europvi``): written by the simulator only.

The ``lidar`` source is the EGO's sweep: its point density and occlusion shadows say where the ego
is, so a "P-P" model reading it sees the ego.  The real Euro-PVI release has no map: with
``source: map`` on it the render stage stops with a message naming both ways out (maps in the
layout above, or ``source: lidar`` with that caveat); the real nuScenes has both.
"""
from __future__ import annotations

import json
import math
from dataclasses import dataclass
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


# ---- the maps ----------------------------------------------------------------------------------
@dataclass(frozen=True)
class MapFile:
    """A drivable-area PNG: world (x, y) is pixel (col, row) = ((x - x0) / res_m, n_rows - (y - y0) / res_m)."""

    path: Path
    res_m: float
    origin: tuple[float, float] = (0.0, 0.0)  # (x0, y0): world position of the south-west corner


EUROPVI_MAP, EUROPVI_MAP_META = "map.png", "map.json"


def europvi_map_files(sensors_root: str | Path, sequences: list[str]) -> dict[str, MapFile]:
    """sequence (``"<file>/<seq_idx>"``) -> its static-world map, for every sequence with a
    ``<sensors_root>/<sequence>/map.json``; a ``ValueError`` naming the file and field when one is
    malformed.  None found at all is an error: the real Euro-PVI release has no map."""
    root = Path(sensors_root)
    out: dict[str, MapFile] = {}
    for seq in sequences:
        meta_path = root / seq / EUROPVI_MAP_META
        if not meta_path.is_file():
            continue
        try:
            meta = json.loads(meta_path.read_text())
        except (json.JSONDecodeError, UnicodeDecodeError) as e:
            raise ValueError(f"{meta_path}: not valid JSON ({e})") from e
        res, origin = (meta.get(k) if isinstance(meta, dict) else None for k in ("resolution_m", "origin"))
        if not isinstance(res, (int, float)) or isinstance(res, bool) or not res > 0:
            raise ValueError(f"{meta_path}: field 'resolution_m' must be a positive number (got {res!r})")
        finite = isinstance(origin, list) and all(
            isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) for v in origin)
        if not finite or len(origin) != 2:
            raise ValueError(f"{meta_path}: field 'origin' must be [x0, y0] in metres (got {origin!r})")
        out[seq] = MapFile(root / seq / EUROPVI_MAP, float(res), (float(origin[0]), float(origin[1])))
    if sequences and not out:
        raise FileNotFoundError(
            f"{root}: no sequence has a {EUROPVI_MAP_META} / {EUROPVI_MAP} (render.scene.source.europvi is map). "
            f"The real Euro-PVI release has no map; the simulator writes one per sequence. Give each sequence a "
            f"drivable-area map in that layout (docs/data.md), or set render.scene.source.europvi: lidar -- the "
            f"ego's own sweep, which tells a P-P model where the ego is (docs/models.md)")
    return out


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


def render_map_scenes(targets: pd.DataFrame, map_of: dict[str, str], files: dict[str, MapFile],
                      size_m: float, res_m: float, sink: Any = None, chunk: int = 2000, key_name: str = "location",
                      table: str = "map.json") -> tuple[np.ndarray | None, np.ndarray, list[dict[str, str]]]:
    """Map rasters (T, 1, G, G) of every target (``targets``: sequence, x, y), has_scene (T,) and
    quarantine rows (a target whose map key has no map, a map that does not decode: zeroed).
    ``map_of``: sequence -> map key (nuScenes: its location; Euro-PVI: the sequence itself, named
    ``key_name`` in the rows, whose file is ``table``); ``files``: map key -> its map.

    With ``sink``, the rasters are not gathered: ``sink(rows, rasters)`` receives them in blocks of
    at most ``chunk`` targets (bounded memory) and None is returned in their place."""
    g = lidar.bev_grid(size_m, res_m)
    out = None if sink is not None else np.zeros((len(targets), 1, g, g), np.float32)
    has = np.zeros(len(targets), bool)
    q: list[dict[str, str]] = []
    key = targets["sequence"].astype(str).map(map_of).fillna("").to_numpy()
    xy = targets[["x", "y"]].to_numpy(np.float64)
    for name in sorted(set(key)):
        idx = np.flatnonzero(key == name)
        mf = files.get(name)
        if mf is None:
            q.append({"file": table, "field": "log_tokens" if key_name == "location" else "file",
                      "record": name or f"(no {key_name})",
                      "reason": f"no map for {key_name} {name!r}: {len(idx)} targets without a scene raster",
                      "action": "zeroed"})
            continue
        try:
            mask = load_map(mf.path)
        except ValueError as e:
            q.append({"file": str(mf.path), "field": "file", "record": name, "reason": str(e).split(": ", 1)[-1],
                      "action": "zeroed"})
            continue
        origin = np.asarray(mf.origin, np.float64)
        for a in range(0, len(idx), chunk if sink is not None else max(len(idx), 1)):
            part = idx[a:a + chunk] if sink is not None else idx
            raster = map_scenes(mask, mf.res_m, xy[part] - origin, size_m, res_m)
            if sink is not None:
                sink(part, raster)
            else:
                out[part] = raster
        has[idx] = True
    return out, has, q
