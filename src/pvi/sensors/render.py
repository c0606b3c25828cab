"""Stage ``render``: a camera crop and a lidar BEV for every prediction target of every window.

For each target (``is_target`` row of the windows) the agent's 3D box centre at the window's last
observed frame (interim ``agents``: x, y, z) is projected into the front camera through the real
calibration chain (world -> ego at the camera record's own timestamp -> camera -> pixels); a
``crop_px`` square centred there (zero padded) is cut and resized to ``out_px``.  The lidar sweep
of that frame goes to the vehicle frame, loses its ground (``pvi.sensors.lidar``), goes to the
world with the sweep's ego pose and is rasterised to a ``bev_size_m`` BEV centred at the agent,
rows along the ego heading at the sweep (row 0 = forward edge, col 0 = left edge).  With
``render.bev_north`` the same returns are also rasterised north-up (rows along world +y, row 0 =
the north edge, col 0 = the west edge: no ego heading in the raster's axes), into ``bev_north.npy``;
a visual run reads it with ``models.joint_beta_cvae_visual.bev_frame: north`` (issue 27: how much of
the camera + lidar gain is the ego heading in the BEV's axes).

Each image and sweep is decoded ONCE per frame and every target of that frame is cut from it;
sequences are spread over a process pool (``render.workers``); the bytes written do not depend on
the number of workers.  A file that fails to decode or has a wrong layout becomes a quarantine row
(file, field, record, reason, action ``zeroed``: its targets get has_camera / has_lidar false and
zero arrays); a calibration record that does not exist, likewise.  Frames without a sensor record
or whose file is missing (``exists`` false: ingest already lists those as ``missing_file``) get
zero arrays without a new row.

SoPhie's scene raster (``pvi.sensors.scene``, params ``render.scene``): a wider, north-up
top-view raster per target, from the same sweep (source ``lidar``: the ego's sweep) or from a
drivable-area map of the static world (source ``map``, the default on both datasets: every target,
with or without sensor files; nuScenes: its location's map, Euro-PVI: the sequence's map.png, which
only the simulator writes).

Outputs (``out_dir``): ``index.parquet`` (one row per target, columns ``INDEX_COLUMNS``),
``crops.npy`` uint8 (N, out_px, out_px, 3) RGB, ``bev.npy`` float16 (N, C, G, G) (and
``bev_north.npy``, the same shape, with ``bev_north``), ``scene.npy``
float16 (N, C_s, G_s, G_s), ``meta.json``, ``quarantine.csv``.  Rows of the arrays that stay zero
are never written, so the ``.npy`` files are sparse on disk where few targets have sensors
(nuScenes crops / BEVs).  They are written with ``os.pwrite`` (not memory maps: a full disk is an
``OSError``, never a SIGBUS), after a free-space check against an upper bound of the bytes written.
Workers die with the stage process (``schema.die_with_parent``).  A sequence whose targets lie implausibly
far from its sensors' ego poses, or all come out empty, gets a ``defect`` row (``_frame_check``).
"""
from __future__ import annotations

import json
import logging
import multiprocessing as mp
import os
from concurrent.futures import ProcessPoolExecutor
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, Iterator

import numpy as np
import pandas as pd
from tqdm import tqdm

from pvi.data import schema
from pvi.sensors import camera, lidar, scene
from pvi.sensors.errors import SensorFileError
from pvi.sensors.geometry import Pose, in_image, project, sensor_to_world, yaw_of

log = logging.getLogger("render")

INDEX_COLUMNS = ("row", "window", "sequence", "frame", "instance", "cls", "in_view", "u", "v",
                 "depth_m", "has_camera", "has_lidar", "bev_points", "has_scene", "dist_to_ego")
ZEROED = "zeroed"  # quarantine action: the frame's targets get zero arrays and has_* false
FORMAT_VERSION = 2  # 2: + scene.npy / has_scene (SoPhie's scene raster)
BEV_NORTH = "bev_north"  # the north-up BEV file's stem (render.bev_north)


@dataclass(frozen=True)
class RenderConfig:
    """Params ``render`` (see params.yaml) plus the dataset's sensor names."""

    crop_px: int
    out_px: int
    bev_size_m: float
    bev_res_m: float
    bev_max_height_m: float
    workers: int
    camera_sensor: str
    lidar_sensor: str
    ground: lidar.GroundConfig
    scene_source: str = "lidar"  # render.scene.source.<dataset>: lidar | map (pvi.sensors.scene)
    scene_size_m: float = 20.0
    scene_res_m: float = 0.625
    map_res_m: float = 1.0  # metres per map pixel (source map, nuScenes; Euro-PVI maps carry their own)
    map_version: str | None = None  # the nuScenes tables folder holding map.json / log.json (source map)
    map_sensors_dir: str | None = None  # Euro-PVI (no map_version): the folder of <file>/<seq_idx>/map.png (source map)
    max_task_targets: int = 2000  # targets per worker task (bounds a task's arrays: ~28 KB a target)
    max_sensor_file_mb: float | None = None  # a larger camera / lidar file is quarantined unread (None: any)
    frame_check: dict[str, float] | None = None  # render.frame_check (annotation vs pose frames); None: off
    bev_north: bool = False  # render.bev_north: also write bev_north.npy, the BEV in world axes (north-up)

    @classmethod
    def from_params(cls, params: dict[str, Any], dataset: str) -> "RenderConfig":
        r = params["render"]
        names = r["sensors"][dataset]
        sc = r["scene"]
        source = sc["source"].get(dataset)
        if source is None:
            raise KeyError(f"params.yaml: render.scene.source has no entry for dataset {dataset!r}")
        scene.channels(source)  # a clear error for an unknown source
        ds = params["datasets"].get(dataset, {})
        # nuScenes' simulated maps: one resolution, two params (Euro-PVI maps carry theirs in map.json)
        if source == "map" and "version" in ds and ds.get("source") == "simulated":
            sim_res = params["simulate"][dataset]["nuscenes"]["map_resolution_m"]
            if float(sim_res) != float(sc["map_res_m"]):
                raise ValueError(f"params.yaml: render.scene.map_res_m ({sc['map_res_m']}) differs from "
                                 f"simulate.{dataset}.nuscenes.map_resolution_m ({sim_res}), the simulated maps' resolution")
        return cls(crop_px=int(r["crop_px"]), out_px=int(r["out_px"]), bev_size_m=float(r["bev_size_m"]),
                   bev_res_m=float(r["bev_res_m"]), bev_max_height_m=float(r["bev_max_height_m"]),
                   workers=int(r["workers"]), camera_sensor=names["camera"], lidar_sensor=names["lidar"],
                   ground=lidar.GroundConfig(**r["ground"], seed=int(params["seed"])),
                   scene_source=str(source), scene_size_m=float(sc["size_m"]), scene_res_m=float(sc["res_m"]),
                   map_res_m=float(sc["map_res_m"]), map_version=ds.get("version"),
                   map_sensors_dir=None if "version" in ds else ds.get("sensors_dir"),
                   max_task_targets=int(r.get("max_task_targets", 2000)),
                   max_sensor_file_mb=None if r.get("max_sensor_file_mb") is None else float(r["max_sensor_file_mb"]),
                   frame_check={k: float(v) for k, v in r["frame_check"].items()} if r.get("frame_check") else None,
                   bev_north=bool(r.get("bev_north", False)))

    @property
    def max_file_bytes(self) -> float | None:
        return None if self.max_sensor_file_mb is None else self.max_sensor_file_mb * 2**20

    @property
    def grid(self) -> int:
        return lidar.bev_grid(self.bev_size_m, self.bev_res_m)

    @property
    def scene_grid(self) -> int:
        return lidar.bev_grid(self.scene_size_m, self.scene_res_m)

    @property
    def scene_channels(self) -> tuple[str, ...]:
        return scene.channels(self.scene_source)


# ---- inputs ----------------------------------------------------------------------------------------
def targets_table(windows_dir: Path, agents: pd.DataFrame) -> pd.DataFrame:
    """One row per prediction target: windows row index, window, sequence, frame, instance, cls,
    dist_to_ego, and the agent's box centre x, y, z at that frame (interim ``agents``)."""
    win = pd.read_parquet(windows_dir / "windows.parquet")
    ag = pd.read_parquet(windows_dir / "agents.parquet")
    try:
        is_target = np.load(windows_dir / "is_target.npy")
    except (OSError, ValueError, EOFError) as e:  # (a truncated or foreign file; FileNotFoundError is an OSError)
        if isinstance(e, FileNotFoundError):
            raise FileNotFoundError(f"{windows_dir / 'is_target.npy'}: not found (run the extract stage)") from None
        raise ValueError(f"{windows_dir / 'is_target.npy'}: unreadable array: {e} (re-run the extract stage)") from None
    if len(is_target) != len(ag):
        raise ValueError(f"{windows_dir}: is_target.npy has {len(is_target)} rows, agents.parquet {len(ag)}")
    rows = np.flatnonzero(is_target)
    t = ag.iloc[rows][["window", "instance", "cls", "dist_to_ego"]].reset_index(drop=True)
    t.insert(0, "row", rows.astype(np.int64))
    t = t.merge(win[["window", "sequence", "frame"]], on="window", how="left", validate="many_to_one")
    centre = agents[["sequence", "frame", "instance", "x", "y", "z"]]
    t = t.merge(centre, on=["sequence", "frame", "instance"], how="left", validate="many_to_one")
    lost = t["x"].isna()
    if lost.any():
        r = t[lost].iloc[0]
        raise ValueError(f"agents.parquet: no box of target {r['instance']} at {r['sequence']} frame "
                         f"{r['frame']} ({int(lost.sum())} targets without a box)")
    return t


def _sensor_records(sensors: pd.DataFrame, calibrations: pd.DataFrame, name: str) -> pd.DataFrame:
    """One record per (sequence, frame) of sensor ``name`` with its calibration columns joined
    (NaN where the calibration record does not exist)."""
    s = sensors[sensors["sensor"] == name].drop_duplicates(["sequence", "frame"])
    c = calibrations.rename(columns={"translation": "cal_t", "rotation": "cal_q"})
    return s.merge(c[["calibration_id", "cal_t", "cal_q", "intrinsic", "width", "height"]],
                   on="calibration_id", how="left")


# ---- per-sequence work (in worker processes) ---------------------------------------------------
@dataclass
class _Frame:
    frame: int
    targets: np.ndarray  # (T,) positions in the targets table
    centres: np.ndarray  # (T, 3) world
    cam: dict[str, Any] | None
    lid: dict[str, Any] | None


@dataclass
class _Result:
    idx: np.ndarray  # (n,) positions in the targets table
    u: np.ndarray
    v: np.ndarray
    depth: np.ndarray
    in_view: np.ndarray
    has_camera: np.ndarray
    has_lidar: np.ndarray
    bev_points: np.ndarray
    has_scene: np.ndarray  # (n,) bool: a lidar scene raster (source lidar; the map source is rendered apart)
    ego_dist: np.ndarray  # (n,) m from the sensor record's ego position (NaN: no usable record)
    crops: np.ndarray  # (n, out, out, 3) uint8 (zeros where nothing)
    bev: np.ndarray  # (n, C, G, G) float16
    bev_north: np.ndarray  # (n, C, G, G) float16 north-up (render.bev_north; else (n, 0, 0, 0))
    scene: np.ndarray  # (n, C_s, G_s, G_s) float16
    quarantine: list[dict[str, str]]
    ground: dict[str, int]
    n_frames: int


def _quarantine_row(raw_root: Path, rec: dict[str, Any], field: str, reason: str) -> dict[str, str]:
    return {"file": str(raw_root / rec["path"]), "field": field,
            "record": f"{rec['sequence']}/{int(rec['frame'])}/{rec['sensor']}", "reason": reason,
            "action": ZEROED, "severity": "defect"}  # an unusable sensor file or record


def _pose(rec: dict[str, Any], raw_root: Path, q: list[dict[str, str]]) -> tuple[Pose, Pose] | None:
    """(ego vehicle -> world, sensor -> vehicle) of a record, or None (quarantined) when unusable."""
    if not isinstance(rec.get("cal_t"), (list, np.ndarray)):
        q.append(_quarantine_row(raw_root, rec, "calibration_id", f"calibration record "
                                 f"{rec['calibration_id']!r} does not exist in calibrations"))
        return None
    try:
        ego = Pose.from_tq(rec["ego_translation"], rec["ego_rotation"])
    except (ValueError, TypeError) as e:
        q.append(_quarantine_row(raw_root, rec, "ego_translation", f"no usable ego pose: {e}"))
        return None
    return ego, Pose.from_tq(rec["cal_t"], rec["cal_q"])


def _render_frame(f: _Frame, raw_root: Path, cfg: RenderConfig, q: list[dict[str, str]],
                  ground: dict[str, int]) -> dict[str, np.ndarray]:
    n, g, out = len(f.targets), cfg.grid, cfg.out_px
    res = {"u": np.full(n, np.nan), "v": np.full(n, np.nan), "depth": np.full(n, np.nan),
           "in_view": np.zeros(n, bool), "has_camera": np.zeros(n, bool), "has_lidar": np.zeros(n, bool),
           "bev_points": np.zeros(n, np.int64), "crops": np.zeros((n, out, out, 3), np.uint8),
           "bev": np.zeros((n, len(lidar.BEV_CHANNELS), g, g), np.float16), "has_scene": np.zeros(n, bool),
           "bev_north": np.zeros((n, len(lidar.BEV_CHANNELS), g, g) if cfg.bev_north else (n, 0, 0, 0), np.float16),
           "scene": np.zeros((n, len(cfg.scene_channels), cfg.scene_grid, cfg.scene_grid), np.float16),
           "ego_dist": np.full(n, np.nan)}
    if _has_file(f.cam):
        poses = _pose(f.cam, raw_root, q)
        if poses is not None:
            res["ego_dist"] = np.hypot(*(f.centres[:, :2] - poses[0].trans[:2]).T)
            w, h = int(f.cam["width"]), int(f.cam["height"])
            u, v, depth = project(f.centres, sensor_to_world(*poses), np.asarray(f.cam["intrinsic"]))
            res["u"], res["v"], res["depth"] = u, v, depth
            res["in_view"] = (depth > 0) & in_image(u, v, w, h)
            try:
                img = camera.load_jpeg(raw_root / f.cam["path"], w, h, cfg.max_file_bytes)
            except SensorFileError as e:
                q.append(_quarantine_row(raw_root, f.cam, e.field, e.reason))
            else:
                res["has_camera"][:] = True
                for i in np.flatnonzero(res["in_view"]):
                    res["crops"][i] = camera.crop(img, u[i], v[i], cfg.crop_px, out)
    if _has_file(f.lid):
        poses = _pose(f.lid, raw_root, q)
        if poses is not None:
            ego, cal = poses
            res["ego_dist"] = np.hypot(*(f.centres[:, :2] - ego.trans[:2]).T)
            try:
                pts = lidar.load_points(raw_root / f.lid["path"], cfg.max_file_bytes)
            except SensorFileError as e:
                q.append(_quarantine_row(raw_root, f.lid, e.field, e.reason))
            else:
                ng, height, how = lidar.remove_ground(pts, cal, cfg.ground)
                ground[how] = ground.get(how, 0) + 1
                world = np.concatenate([ego.apply(ng[:, :3]), ng[:, 3:4]], axis=1)
                heading = yaw_of(f.lid["ego_rotation"])
                res["has_lidar"][:] = True
                for i in range(n):
                    bev, k = lidar.rasterise(world, height, f.centres[i, :2], heading, cfg.bev_size_m,
                                             cfg.bev_res_m, cfg.bev_max_height_m)
                    res["bev"][i], res["bev_points"][i] = bev.astype(np.float16), k
                    if cfg.bev_north:  # the same returns in world axes (bev_points stays the ego frame's count)
                        res["bev_north"][i] = lidar.rasterise(world, height, f.centres[i, :2], scene.NORTH_UP,
                                                              cfg.bev_size_m, cfg.bev_res_m,
                                                              cfg.bev_max_height_m)[0].astype(np.float16)
                if cfg.scene_source == "lidar":
                    res["has_scene"][:] = True
                    for i in range(n):
                        res["scene"][i] = scene.lidar_scene(world, height, f.centres[i, :2], cfg.scene_size_m,
                                                            cfg.scene_res_m, cfg.bev_max_height_m).astype(np.float16)
    return res


def _render_sequence(args: tuple[list[_Frame], Path, RenderConfig]) -> _Result:
    frames, raw_root, cfg = args
    q: list[dict[str, str]] = []
    ground: dict[str, int] = {}
    parts = [_render_frame(f, raw_root, cfg, q, ground) for f in frames]
    cat = {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}
    return _Result(idx=np.concatenate([f.targets for f in frames]), u=cat["u"], v=cat["v"],
                   depth=cat["depth"], in_view=cat["in_view"], has_camera=cat["has_camera"],
                   has_lidar=cat["has_lidar"], bev_points=cat["bev_points"], has_scene=cat["has_scene"],
                   ego_dist=cat["ego_dist"],
                   crops=cat["crops"], bev=cat["bev"], bev_north=cat["bev_north"], scene=cat["scene"],
                   quarantine=q, ground=ground,
                   n_frames=len(frames))


def _tasks(targets: pd.DataFrame, cams: pd.DataFrame, lids: pd.DataFrame, max_targets: int = 2**62
           ) -> Iterator[list[_Frame]]:
    """Per sequence (sorted), its frames with their targets and sensor records, in tasks of at most
    ``max_targets`` targets (a frame with more is split: its files are decoded once per part)."""
    key = ["sequence", "frame"]
    cam_of = {k: r for k, r in zip(map(tuple, cams[key].to_numpy()), cams.to_dict("records"))}
    lid_of = {k: r for k, r in zip(map(tuple, lids[key].to_numpy()), lids.to_dict("records"))}
    order = targets.sort_values(key + ["row"], kind="stable")
    xyz = targets[["x", "y", "z"]].to_numpy(np.float64)
    for _, seq in order.groupby("sequence", sort=True):
        frames, n = [], 0
        for fr, grp in seq.groupby("frame", sort=True):
            k = (grp["sequence"].iloc[0], int(fr))
            all_idx = grp.index.to_numpy()
            for a in range(0, len(all_idx), max_targets):
                idx = all_idx[a:a + max_targets]
                if frames and n + len(idx) > max_targets:
                    yield frames
                    frames, n = [], 0
                frames.append(_Frame(int(fr), idx, xyz[idx], cam_of.get(k), lid_of.get(k)))
                n += len(idx)
        if frames:
            yield frames


# ---- the stage ---------------------------------------------------------------------------------
RESULT_FIELD = {"u": "u", "v": "v", "depth_m": "depth", "in_view": "in_view", "has_camera": "has_camera",
                "has_lidar": "has_lidar", "bev_points": "bev_points", "has_scene": "has_scene"}


def _render_all(targets: pd.DataFrame, sensors: pd.DataFrame, calibrations: pd.DataFrame,
                raw_root: Path, cfg: RenderConfig, desc: str, progress: bool
                ) -> Iterator[_Result]:
    """Results per sequence (in sequence order) of every target with a sensor file at its frame."""
    cams = _sensor_records(sensors, calibrations, cfg.camera_sensor)
    lids = _sensor_records(sensors, calibrations, cfg.lidar_sensor)
    tasks = [(frames, raw_root, cfg) for frames in _tasks(targets, cams, lids, cfg.max_task_targets)
             if any(_has_file(f.cam) or _has_file(f.lid) for f in frames)]
    with tqdm(total=sum(len(t[0]) for t in tasks), desc=desc, unit="frame", disable=not progress) as bar:
        for r in _map(_render_sequence, tasks, cfg.workers):
            bar.update(r.n_frames)
            yield r


class _Collector:
    """Index columns, quarantine rows and ground-fit counts gathered over results."""

    def __init__(self, targets: pd.DataFrame):
        self.targets = targets
        n = len(targets)
        self.cols = {"u": np.full(n, np.nan), "v": np.full(n, np.nan), "depth_m": np.full(n, np.nan),
                     "in_view": np.zeros(n, bool), "has_camera": np.zeros(n, bool),
                     "has_lidar": np.zeros(n, bool), "bev_points": np.zeros(n, np.int64),
                     "has_scene": np.zeros(n, bool)}
        self.ego_dist = np.full(n, np.nan)  # (not an index column: the frame check's evidence)
        self.quarantine: list[dict[str, str]] = []
        self.ground: dict[str, int] = {}
        self.n_frames = 0

    def add(self, r: _Result) -> tuple[np.ndarray, np.ndarray]:
        """Store ``r``; returns the target rows whose crop / BEV (and lidar scene) hold data."""
        for name, field in RESULT_FIELD.items():
            self.cols[name][r.idx] = getattr(r, field)
        self.ego_dist[r.idx] = r.ego_dist
        self.quarantine += r.quarantine
        for k, v in r.ground.items():
            self.ground[k] = self.ground.get(k, 0) + v
        self.n_frames += r.n_frames
        return np.flatnonzero(r.has_camera & r.in_view), np.flatnonzero(r.has_lidar)

    def index(self) -> pd.DataFrame:
        index = self.targets[["row", "window", "sequence", "frame", "instance", "cls", "dist_to_ego"]].copy()
        for name, val in self.cols.items():
            index[name] = val
        return index[list(INDEX_COLUMNS)]

    def quarantine_frame(self) -> pd.DataFrame:
        q = pd.DataFrame(self.quarantine, columns=list(schema.QUARANTINE))
        return q.sort_values(["file", "field"], kind="stable").reset_index(drop=True)


def render_targets(targets: pd.DataFrame, sensors: pd.DataFrame, calibrations: pd.DataFrame,
                   raw_root: str | Path, cfg: RenderConfig
                   ) -> tuple[pd.DataFrame, np.ndarray, np.ndarray, pd.DataFrame]:
    """In memory (small inputs: tests, the contact sheet): index, crops, BEVs and quarantine of
    ``targets`` (columns of ``targets_table``, any ``row`` / ``window`` values); no scene rasters."""
    targets = targets.reset_index(drop=True)
    n, g = len(targets), cfg.grid
    crops = np.zeros((n, cfg.out_px, cfg.out_px, 3), np.uint8)
    bev = np.zeros((n, len(lidar.BEV_CHANNELS), g, g), np.float16)
    col = _Collector(targets)
    for r in _render_all(targets, sensors, calibrations, Path(raw_root), cfg, "render", False):
        cam_rows, lid_rows = col.add(r)
        crops[r.idx[cam_rows]] = r.crops[cam_rows]
        bev[r.idx[lid_rows]] = r.bev[lid_rows]
    index = col.index()
    index["has_scene"] = False  # (no scene rasters here)
    return index, crops, bev, col.quarantine_frame()


def render_dataset(windows_dir: str | Path, interim_dir: str | Path, raw_root: str | Path,
                   out_dir: str | Path, cfg: RenderConfig, progress: bool = True) -> dict[str, Any]:
    """Write the render outputs of one dataset into ``out_dir`` (module docstring); returns the
    summary also stored in ``meta.json``."""
    windows_dir, interim_dir, raw_root, out_dir = map(Path, (windows_dir, interim_dir, raw_root, out_dir))
    tabs = {t: pd.read_parquet(interim_dir / f"{t}.parquet") for t in ("agents", "sensors", "calibrations")}
    files = map_of = None
    if cfg.scene_source == "map":  # before the long sensor pass: a broken or absent map fails at once
        sequences = pd.read_parquet(interim_dir / "sequences.parquet")
        seq_ids = sequences["sequence"].astype(str).tolist()
        if cfg.map_version is not None:  # nuScenes: one map per location
            files = {loc: scene.MapFile(path, cfg.map_res_m)
                     for loc, path in scene.nuscenes_map_files(raw_root, cfg.map_version).items()}
            map_of = dict(zip(seq_ids, sequences["location"].astype(str)))
            key_name, table = "location", "map.json"
        elif cfg.map_sensors_dir is not None:  # Euro-PVI: one static-world map per sequence (the simulator's)
            root = Path(cfg.map_sensors_dir)
            root = root if root.is_absolute() else raw_root / root
            files, map_of = scene.europvi_map_files(root, seq_ids), {q: q for q in seq_ids}
            key_name, table = "sequence", scene.EUROPVI_MAP_META
        else:
            raise KeyError("params.yaml: render.scene.source map needs datasets.<dataset>.version (the nuScenes "
                           "tables) or datasets.<dataset>.sensors_dir (Euro-PVI: the per-sequence map.png)")
    for t in ("sensors", "calibrations"):
        missing = [c for c in getattr(schema, t.upper()) if c not in tabs[t].columns]
        if missing:
            raise KeyError(f"{interim_dir / (t + '.parquet')}: lacks columns {missing} (re-run ingest)")
    targets = targets_table(windows_dir, tabs["agents"])
    if targets.empty:
        raise ValueError(f"{windows_dir / 'is_target.npy'}: the windows hold no prediction target: nothing to "
                         f"render (re-run the extract stage)")
    n, g, c = len(targets), cfg.grid, len(lidar.BEV_CHANNELS)
    gs = cfg.scene_grid
    shapes = {"crops": (np.uint8, (n, cfg.out_px, cfg.out_px, 3)), "bev": (np.float16, (n, c, g, g)),
              "scene": (np.float16, (n, len(cfg.scene_channels), gs, gs))}
    if cfg.bev_north:
        shapes[BEV_NORTH] = shapes["bev"]
    schema.check_free_space(out_dir, _estimated_bytes(targets, tabs["sensors"], cfg, shapes), "the render outputs")
    out_dir.mkdir(parents=True, exist_ok=True)
    crops, bev, scenes = (_NpyRows(out_dir / f"{name}.npy", *shapes[name]) for name in ("crops", "bev", "scene"))
    north = _NpyRows(out_dir / f"{BEV_NORTH}.npy", *shapes[BEV_NORTH]) if cfg.bev_north else None
    if north is None:  # no stale north-up BEV of an earlier render beside this one's bev.npy
        (out_dir / f"{BEV_NORTH}.npy").unlink(missing_ok=True)
    col = _Collector(targets)
    try:
        for r in _render_all(targets, tabs["sensors"], tabs["calibrations"], raw_root, cfg,
                             f"render {windows_dir.parent.name}", progress):
            cam_rows, lid_rows = col.add(r)
            crops.write(r.idx[cam_rows], r.crops[cam_rows])  # only rows with data: the rest stays sparse zeros
            bev.write(r.idx[lid_rows], r.bev[lid_rows])
            if north is not None:
                north.write(r.idx[lid_rows], r.bev_north[lid_rows])
            if cfg.scene_source == "lidar":
                scenes.write(r.idx[lid_rows], r.scene[lid_rows])
        if files is not None:
            _, has, mq = scene.render_map_scenes(targets, map_of, files, cfg.scene_size_m, cfg.scene_res_m,
                                                 sink=scenes.write, chunk=cfg.max_task_targets,
                                                 key_name=key_name, table=table)
            col.cols["has_scene"][:] = has
            col.quarantine += mq
    finally:
        for f in (crops, bev, scenes, *((north,) if north is not None else ())):
            f.close()
    col.quarantine += _frame_check(col, interim_dir / "sensors.parquet", cfg)
    index, q = col.index(), col.quarantine_frame()
    index.to_parquet(out_dir / "index.parquet", index=False)
    q.to_csv(out_dir / "quarantine.csv", index=False)
    sizes = _sensor_records(tabs["sensors"], tabs["calibrations"], cfg.camera_sensor)
    summary = _summary(index, q, col.ground, cfg, sizes, col.n_frames)
    (out_dir / "meta.json").write_text(json.dumps(summary, indent=1, sort_keys=True) + "\n")
    return summary


class _NpyRows:
    """A ``.npy`` file of ``shape`` whose rows are written one by one with ``os.pwrite``; rows never
    written stay sparse zeros (the file is truncated to its full size, not filled).  Unlike a
    memory map, a write to a full disk is an ``OSError`` (ENOSPC) naming the file, never a SIGBUS."""

    def __init__(self, path: Path, dtype: Any, shape: tuple[int, ...]):
        self.path, self.dtype, self.shape = path, np.dtype(dtype), shape
        self.row_bytes = int(np.prod(shape[1:], dtype=np.int64)) * self.dtype.itemsize
        with open(path, "wb") as f:
            np.lib.format.write_array_header_1_0(f, {"descr": np.lib.format.dtype_to_descr(self.dtype),
                                                     "fortran_order": False, "shape": shape})
            self.offset = f.tell()
            f.truncate(self.offset + shape[0] * self.row_bytes)
        self.fd: int | None = os.open(path, os.O_WRONLY)

    def write(self, rows: np.ndarray, values: np.ndarray) -> None:
        values = np.ascontiguousarray(values, self.dtype)
        for i, v in zip(rows, values):
            data, at = memoryview(v.reshape(-1)).cast("B"), self.offset + int(i) * self.row_bytes
            while len(data):
                try:
                    k = os.pwrite(self.fd, data, at)
                except OSError as e:  # (pwrite names no file)
                    raise OSError(e.errno, e.strerror, str(self.path)) from None
                data, at = data[k:], at + k

    def close(self) -> None:
        if self.fd is not None:
            os.close(self.fd)
            self.fd = None


def _estimated_bytes(targets: pd.DataFrame, sensors: pd.DataFrame, cfg: RenderConfig,
                     shapes: dict[str, tuple[Any, tuple[int, ...]]]) -> int:
    """An upper bound of the bytes ``render_dataset`` writes: a crop per target with a camera file
    at its frame, a BEV (and lidar scene raster) per target with a sweep, every scene raster with
    the map source, and the tables (~200 bytes a target)."""
    row = {k: int(np.prod(sh[1:], dtype=np.int64)) * np.dtype(dt).itemsize for k, (dt, sh) in shapes.items()}
    have = sensors.loc[sensors["exists"].astype(bool), ["sequence", "frame", "sensor"]].drop_duplicates()
    key = targets[["sequence", "frame"]]
    n_cam, n_lid = (int(key.merge(have[have["sensor"] == name][["sequence", "frame"]], how="inner").shape[0])
                    for name in (cfg.camera_sensor, cfg.lidar_sensor))
    n_scene = len(targets) if cfg.scene_source == "map" else n_lid
    return n_cam * row["crops"] + n_lid * (row["bev"] + row.get(BEV_NORTH, 0)) + n_scene * row["scene"] + 200 * len(targets) + 3 * 4096


def _frame_check(col: _Collector, sensors_path: Path, cfg: RenderConfig) -> list[dict[str, str]]:
    """A ``defect`` row per sequence whose targets are implausibly placed for its sensors: at least
    ``min_targets`` with a usable sensor record and either a share of ``far_share`` or more of them
    farther than ``range_m`` from the record's ego position, or every one of them out of the camera
    view (or no camera) and with an empty BEV (or no sweep).  Both say the annotations and the ego
    poses are not in the same frame (e.g. UTM-scale annotations with local poses)."""
    fc = cfg.frame_check
    if not fc or not len(col.targets):
        return []
    c = col.cols
    t = pd.DataFrame({"sequence": col.targets["sequence"].astype(str).to_numpy(), "dist": col.ego_dist,
                      "cam": c["has_camera"], "lid": c["has_lidar"],
                      "empty": ~(c["has_camera"] & c["in_view"]) & ~(c["has_lidar"] & (c["bev_points"] > 0))})
    t = t[np.isfinite(t["dist"]) & (t["cam"] | t["lid"])]
    rows = []
    for seq, g in t.groupby("sequence", sort=True):
        n = len(g)
        if n < fc["min_targets"]:
            continue
        far, empty = int((g["dist"] > fc["range_m"]).sum()), int(g["empty"].sum())
        if far < fc["far_share"] * n and empty < n:
            continue
        n_cam, n_lid = int(g["cam"].sum()), int(g["lid"].sum())
        reason = (f"{far} of its {n} targets with a sensor record are farther than render.frame_check.range_m = "
                  f"{fc['range_m']:g} m from the record's ego position (median {np.median(g['dist']):.4g} m); "
                  f"{int((g['cam'] & g['empty']).sum())} of {n_cam} with a camera image are out of its view, "
                  f"{int((g['lid'] & g['empty']).sum())} of {n_lid} with a sweep have an empty BEV: the annotations "
                  f"and the ego poses are likely not in the same frame (e.g. UTM-scale annotations with local poses)")
        rows.append({"file": str(sensors_path), "field": "ego_translation", "record": str(seq), "reason": reason,
                     "action": "kept", "severity": "defect"})
        log.warning("%s: %s: %s", sensors_path, seq, reason)
    return rows


def _has_file(rec: dict[str, Any] | None) -> bool:
    return rec is not None and bool(rec["exists"])


def _map(fn: Any, tasks: list[Any], workers: int) -> Iterator[Any]:
    """``map(fn, tasks)`` in order, over a fork process pool when ``workers > 1``."""
    if workers <= 1 or len(tasks) <= 1:
        yield from map(fn, tasks)
        return
    with ProcessPoolExecutor(workers, mp_context=mp.get_context("fork"), initializer=schema.die_with_parent,
                             initargs=(os.getpid(),)) as ex:
        yield from ex.map(fn, tasks, chunksize=1)




def _summary(index: pd.DataFrame, q: pd.DataFrame, ground: dict[str, int], cfg: RenderConfig,
             cams: pd.DataFrame, n_frames: int) -> dict[str, Any]:
    sizes = cams[["width", "height"]].dropna().drop_duplicates().astype(int).to_numpy().tolist()
    return {
        "format_version": FORMAT_VERSION,
        # every param that shapes the output (workers, max_task_targets do not: same bytes for any count)
        "params": {k: v for k, v in asdict(cfg).items() if k not in ("ground", "workers", "max_task_targets")}
        | {"ground": asdict(cfg.ground)},
        "grid": cfg.grid,
        "bev_channels": list(lidar.BEV_CHANNELS),
        "scene_grid": cfg.scene_grid,
        "scene_channels": list(cfg.scene_channels),
        "scene_source": cfg.scene_source,
        "scene_axes": scene.AXES,
        "bev_axes": "bev[n, c, row, col]: cell side bev_res_m; rows along the ego heading at the "
                    "sweep, row 0 = forward edge (+bev_size_m/2 ahead of the agent), col 0 = left edge; "
                    "the agent centre is the grid centre",
        **({"bev_north_axes": "bev_north[n, c, row, col]: as bev, rows along world +y (north-up): row 0 = "
                              "north edge, col 0 = west edge"} if cfg.bev_north else {}),
        "crop": "crops[n] = RGB crop_px square centred at (u, v) (pixel i has its centre at i), zero "
                "padded outside the image, area-resized to out_px; zeros where not in_view or no camera",
        "image_sizes": sizes,
        "n_targets": int(len(index)),
        "n_frames_with_sensor_records": int(n_frames),
        "has_camera": int(index["has_camera"].sum()),
        "has_lidar": int(index["has_lidar"].sum()),
        "in_view": int(index["in_view"].sum()),
        "in_view_with_camera": int((index["in_view"] & index["has_camera"]).sum()),
        "has_scene": int(index["has_scene"].sum()),
        "quarantined_files": int(q["file"].nunique()) if len(q) else 0,
        "ground_fit": dict(sorted(ground.items())),
    }
