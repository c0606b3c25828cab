"""Reader of nuScenes v1.0 (the 13 JSON tables under ``<dataroot>/<version>/``).

Normalisation:
* one sequence per ``scene`` (id = scene name); ``source_split`` from the official scene lists in
  ``nuscenes_splits.json`` for the version (train/val, test, mini_train/mini_val), ``"unknown"`` for
  a scene name not in them (a user's own scene is legitimate; the split stage decides);
  ``location`` from the scene's ``log``;
* frames = the scene's keyframes (``sample``) in timestamp order, checked against the
  ``first_sample_token``/``next`` chain; ``dt`` measured per scene (``frame_step``); a one-sample
  scene gets the format's 2 Hz (``KEYFRAME_DT_S``);
* ego pose of a frame = the ``ego_pose`` of the sample's LIDAR_TOP key-frame ``sample_data``
  (as the devkit does); yaw from its quaternion, z as given (0 in nuScenes);
* agents = ``sample_annotation`` rows (box centre, yaw of the rotation quaternion, size [w, l, h]),
  ``instance`` = instance token, ``category`` = category name and ``cls`` by ``category_class``
  (of the name mapped by ``category_map``: a user's renamed categories -> official names), plus the
  ego rows (instance ``"ego"``) from the frames.  A category outside the official taxonomy
  (``CATEGORIES``) is read by its prefix but reported, one ``kept`` row per category with its
  annotation count (a renamed ``human.pedestrian.adult`` would otherwise silently become ``other``);
* sensors = key-frame ``sample_data`` rows (sweeps, ``is_key_frame`` false, are not listed: windows
  live on keyframes), sensor = channel of its calibrated_sensor's sensor, path = filename relative
  to the dataroot, ``exists`` checked with one directory listing per folder (no sensor file is
  opened), ego pose (``ego_translation``, ``ego_rotation`` wxyz, vehicle -> world) from the
  sample_data's own ``ego_pose`` record; calibrations = ``calibrated_sensor`` rows (+ sensor modality, image size from its
  sample_data).

Speed and memory: each table is parsed in chunks (``iter_json_records``, ``json_chunk_mb``) and
converted to columns straight away; every join is a vectorised token lookup.  sample_data is
probed for ``is_key_frame`` and ego_pose for ``token`` (msgspec, nothing else built), and only the
key frames / the poses needed are decoded; sample_annotation, sample_data and ego_pose decode only
the fields read, in their types, where every record of a chunk fits them; any other chunk is
parsed whole as before (same values, checks and messages).  The cyclic GC is paused while reading
(``gc_paused``).  No Python loop runs per annotation beyond the field extraction.

Bad input: missing table / folder, corrupt JSON or a missing field of a table: ``IngestError``.
Record-level problems are quarantined (see ``read``): duplicate tokens, dangling tokens (scene,
sample, instance, category, calibrated_sensor, sensor, ego_pose), non-finite boxes, two samples of a
scene at one timestamp, an instance annotated twice in one sample, chain/timestamp disagreement,
an empty instance token (``dropped_row``), instance tokens differing only by white space / case
(``kept``), a category name differing from an official one only so (read as it, ``kept`` info),
a key twice in one record of a small table (``KEY_CHECKED``: ``kept``, the last value),
missing sensor files (``missing_file``, severity info), frame gaps and track gaps (``kept``, info),
scenes on another clock (``check_clocks``: dropped) and implausible positions (``check_positions``).
"""
from __future__ import annotations

import json
from collections.abc import Callable
from dataclasses import dataclass
from importlib import resources
from pathlib import Path
from typing import Annotated, Any, ClassVar

import msgspec

import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.compute as pc

from pvi.data import schema
from pvi.formats.common import (
    INFO,
    US_PER_S,
    IngestError,
    Quarantine,
    ReadCounts,
    Reader,
    RecordFilter,
    Tables,
    check_clocks,
    check_frame_steps,
    check_positions,
    absent,
    column,
    files_exist,
    finish,
    float_matrix,
    frame_numbers,
    frame_step,
    gc_paused,
    int_column,
    iter_json_records,
    later_duplicates,
    load_json,
    lookup,
    nonfinite_rows,
    quarantine_track_gaps,
    representable_bound,
    str_column,
    yaw_from_quaternion,
)

TABLES = ("attribute", "calibrated_sensor", "category", "ego_pose", "instance", "log", "map",
          "sample", "sample_annotation", "sample_data", "scene", "sensor", "visibility")
KEYFRAME_DT_S = 0.5  # nuScenes keyframes are 2 Hz (used only where a scene has one sample)
EGO_CHANNEL = "LIDAR_TOP"  # the devkit's ego pose of a sample hangs off its LIDAR_TOP sample_data
WITHOUT_RIDER = "cycle.without_rider"  # attribute of a parked bicycle (class "other")
EGO_CATEGORY = "ego"
SPLITS_FILE = "nuscenes_splits.json"
VERSION_SPLITS = {"v1.0-trainval": ("train", "val"), "v1.0-test": ("test",),
                  "v1.0-mini": ("mini_train", "mini_val")}
UNKNOWN = "unknown"
# The small tables checked for a key that appears twice in one record (a hand edit: the parsers keep
# the last value without a word; a quarantine row names it).  The large ones (sample, sample_data,
# sample_annotation, ego_pose, instance) are not: the check would parse them a second time.
KEY_CHECKED = ("attribute", "calibrated_sensor", "category", "log", "map", "scene", "sensor", "visibility")
MB = 1 << 20
# The official category names: the 23 annotated classes of v1.0 and the 9 more of nuScenes-lidarseg
# (category.json of v1.0-trainval / v1.0-mini with lidarseg).
CATEGORIES = (
    "animal", "human.pedestrian.adult", "human.pedestrian.child", "human.pedestrian.construction_worker",
    "human.pedestrian.personal_mobility", "human.pedestrian.police_officer", "human.pedestrian.stroller",
    "human.pedestrian.wheelchair", "movable_object.barrier", "movable_object.debris",
    "movable_object.pushable_pullable", "movable_object.trafficcone", "static_object.bicycle_rack",
    "vehicle.bicycle", "vehicle.bus.bendy", "vehicle.bus.rigid", "vehicle.car", "vehicle.construction",
    "vehicle.emergency.ambulance", "vehicle.emergency.police", "vehicle.motorcycle", "vehicle.trailer",
    "vehicle.truck",
    "noise", "flat.driveable_surface", "flat.other", "flat.sidewalk", "flat.terrain", "static.manmade",
    "static.other", "static.vegetation", "vehicle.ego",
)


def category_class(category: str, without_rider: bool = False) -> str:
    """Schema class of a nuScenes category: human.pedestrian.* -> ped; vehicle.bicycle -> bike
    (other when its attribute is cycle.without_rider: a parked bicycle); vehicle.* -> vehicle;
    anything else (movable_object.*, static_object.*, animal) -> other."""
    if category.startswith("human.pedestrian."):
        return "ped"
    if category == "vehicle.bicycle":
        return "other" if without_rider else "bike"
    if category.startswith("vehicle."):
        return "vehicle"
    return "other"


def official_scene_lists() -> dict[str, list[str]]:
    """``{split: [scene names in the official order]}`` for every official split list."""
    data = json.loads(resources.files("pvi.formats").joinpath(SPLITS_FILE).read_text())
    return {k: [f"scene-{int(n):04d}" for n in v] for k, v in data.items() if not k.startswith("_")}


def official_splits(version: str) -> dict[str, str]:
    """``{scene name: split}`` of the official lists for ``version`` (all lists if unknown)."""
    lists = official_scene_lists()
    keys = VERSION_SPLITS.get(version, tuple(lists))
    return {name: k for k in keys for name in lists[k]}


# ---- column converters: (values, field, path) -> array ---------------------------------------
# A converter's ``kind`` is the msgspec type of its values in a well-formed table: a table read with
# ``typed`` decodes just those fields, in those types, where every record fits (``iter_json_records``)
INT64 = Annotated[int, msgspec.Meta(ge=-(1 << 63), le=(1 << 63) - 1)]


def _kind(kind: Any) -> Callable[[Callable[..., Any]], Callable[..., Any]]:
    def mark(conv: Callable[..., Any]) -> Callable[..., Any]:
        conv.kind = kind  # type: ignore[attr-defined]
        return conv
    return mark


@_kind(str)
def _str(v: list[Any], f: str, p: Path) -> pa.Array:
    return str_column(v, f, p)


@_kind(INT64)
def _int(v: list[Any], f: str, p: Path) -> np.ndarray:
    return int_column(v, f, p)


def _vec(width: int) -> Callable[[list[Any], str, Path], tuple[np.ndarray, np.ndarray]]:
    @_kind(list[float])
    def conv(v: list[Any], f: str, p: Path) -> tuple[np.ndarray, np.ndarray]:
        return float_matrix(v, width)  # (N, width), (N,) malformed
    return conv


def _raw(v: list[Any], f: str, p: Path) -> list[Any]:
    return v


def _concat(parts: list[Any]) -> Any:
    first = parts[0]
    if isinstance(first, (pa.Array, pa.ChunkedArray)):
        return pa.chunked_array(parts, type=pa.string()).combine_chunks()
    if isinstance(first, tuple):
        return tuple(np.concatenate([p[i] for p in parts]) for i in range(len(first)))
    if isinstance(first, list):
        return [x for p in parts for x in p]
    return np.concatenate(parts)


def _strings(a: pa.Array) -> np.ndarray:
    return a.to_numpy(zero_copy_only=False)  # object array of str


@dataclass(frozen=True)
class _Samples:
    """Per-sample arrays (S = records of sample.json after duplicate tokens)."""

    token: np.ndarray  # (S,) str
    ts: np.ndarray  # (S,) int64 us
    scene: np.ndarray  # (S,) row in scene.json, -1 when dangling
    ok: np.ndarray  # (S,) bool: kept as a frame
    frame: np.ndarray  # (S,) frame index in its scene (-1 when not kept)
    seq: np.ndarray  # (S,) scene name ("" when not kept)
    kept: np.ndarray  # (K,) rows of the kept samples, by scene then time


def _ego_rows(frames: pd.DataFrame) -> pd.DataFrame:
    """AGENTS rows of the ego (instance "ego") where the frame has an ego pose."""
    e = frames[frames["ego_x"].notna()]
    return pd.DataFrame({
        "sequence": e["sequence"], "frame": e["frame"], "timestamp": e["timestamp"],
        "instance": schema.EGO_INSTANCE, "cls": "ego", "category": EGO_CATEGORY,
        "x": e["ego_x"], "y": e["ego_y"], "z": e["ego_z"], "yaw": e["ego_yaw"],
        "width": np.nan, "length": np.nan, "height": np.nan})


@dataclass(frozen=True)
class NuScenesReader(Reader):
    """Reads ``<dataroot>/<version>/*.json`` (and checks sensor files exist under the dataroot)."""

    version: str  # v1.0-mini | v1.0-trainval | v1.0-test (the folder name)
    json_chunk_mb: float  # bytes of JSON parsed at once (bounds peak memory)
    category_map: dict[str, str]  # a dataset's category name -> the official name it stands for

    name: ClassVar[str] = "nuscenes"

    def __post_init__(self) -> None:
        bad = sorted(v for v in self.category_map.values() if v not in CATEGORIES)
        if bad:
            raise ValueError(f"datasets.nuscenes.category_map: {bad} are not official nuScenes category names")

    def _path(self, root: Path, table: str) -> Path:
        return root / self.version / f"{table}.json"

    def _load(self, root: Path, table: str, fields: dict[str, Callable[..., Any]],
              keep: RecordFilter | None = None, typed: bool = False) -> dict[str, Any]:
        """Columns of one table (field -> converted array), records filtered by ``keep`` (the
        records it leaves out are not built) and, with ``typed``, only the fields read decoded
        (``iter_json_records``; each converter's ``kind``)."""
        path = self._path(root, table)
        parts: dict[str, list[Any]] = {f: [] for f in fields}
        shape = {f: conv.kind for f, conv in fields.items()} if typed else None  # type: ignore[attr-defined]
        offset = 0
        for chunk in iter_json_records(path, int(self.json_chunk_mb * MB), keep, shape):
            for f, conv in fields.items():
                parts[f].append(conv(chunk.column(f, path, offset), f, path))
            offset += chunk.n
            del chunk
        if offset == 0:
            for f, conv in fields.items():
                parts[f].append(conv([], f, path))
        return {f: _concat(p) for f, p in parts.items()}

    def _unique_tokens(self, root: Path, table: str, cols: dict[str, Any], q: Quarantine) -> dict[str, Any]:
        """Drop (and quarantine) later records whose token repeats an earlier one."""
        tok = cols["token"]
        dup = pd.Series(pd.array(tok, dtype="string")).duplicated().to_numpy()
        if not dup.any():
            return cols
        q.add_many(self._path(root, table), "token", _strings(tok.filter(pa.array(dup))),
                   "duplicate token: a record with this token came earlier; this one dropped",
                   "dropped_row")
        return _take(cols, np.flatnonzero(~dup))

    # ------------------------------------------------------------------------------------------
    def read(self, root: str | Path) -> Tables:
        """All tables; record-level problems become quarantine rows (module docstring)."""
        with gc_paused():
            return self._read(Path(root))

    def _read(self, root: Path) -> Tables:
        self._check_folder(root)
        q = Quarantine()
        tabs = self._small_tables(root, q)
        names, seq_info = self._scenes(root, q, tabs)
        smp, seq_rows = self._samples(root, q, tabs, names, seq_info)
        sensors, calibrations, pose_tok = self._sensor_data(root, q, tabs, smp)
        frames, sensors = self._poses(root, q, smp, pose_tok, sensors)
        ann, n_read, tracks_read = self._annotations(root, q, tabs, smp)
        agents = pd.concat([ann, _ego_rows(frames)], ignore_index=True)
        seqs = pd.DataFrame(seq_rows, columns=list(schema.SEQUENCES))
        dropped = check_clocks(q, seqs, [self._path(root, "sample")] * len(seqs), "timestamp",
                               self.sequence_dt_tolerance, " nuScenes timestamps are microseconds.")
        keep = lambda df: df[~df["sequence"].isin(dropped)]  # noqa: E731
        ann_path = self._path(root, "sample_annotation")
        agents = check_positions(q, ann_path, "translation", keep(agents), dict(zip(seqs["sequence"], seqs["dt"])),
                                 self.position_resolution_m, self.max_range_m, self.max_speed_mps)
        quarantine_track_gaps(q, ann_path, agents)
        unofficial = seqs.loc[seqs["source_split"] == UNKNOWN, "sequence"]
        q.add_many(self._path(root, "scene"), "name", unofficial[~unofficial.isin(dropped)].tolist(),
                   f"unofficial scene: not in the official {self.version} scene lists, source_split "
                   f"'{UNKNOWN}'; the split stage needs it in split.split_file", "kept", INFO)
        return finish(q, read=self._read_counts(agents, n_read, tracks_read), sequences=keep(seqs),
                      frames=keep(frames), agents=agents, sensors=keep(sensors), calibrations=calibrations)

    def official(self, name: str) -> str:
        """The official category a name stands for: ``category_map`` of the name, else of the name
        stripped of white space and case-folded when that is official (else the mapped name)."""
        got = self.category_map.get(name, name)
        if got in CATEGORIES:
            return got
        norm = name.strip().casefold()
        norm = self.category_map.get(norm, norm)
        return norm if norm in CATEGORIES else got

    def _read_counts(self, agents: pd.DataFrame, rows: int, tracks: int) -> ReadCounts:
        """``ReadCounts``: annotations and instances read; kept ones of an unknown category (read
        as class 'other' by their prefix: not what they are) are unclassified."""
        a = agents[agents["instance"] != schema.EGO_INSTANCE]
        cats = a["category"].astype(str)
        bad = cats.isin([c for c in cats.unique() if self.official(c) not in CATEGORIES]).to_numpy()
        return ReadCounts(rows=rows, tracks=tracks, unclassified_rows=int(bad.sum()),
                          unclassified_tracks=int(a.loc[bad, ["sequence", "instance"]].drop_duplicates().shape[0]))

    def _check_folder(self, root: Path) -> None:
        tdir = root / self.version
        if not tdir.is_dir():
            found = sorted(p.name for p in root.glob("v1.0-*") if p.is_dir()) if root.is_dir() else []
            raise IngestError(tdir, "version", f"nuScenes table folder not found (datasets.nuscenes."
                                               f"version is {self.version!r}; versions under the "
                                               f"dataroot: {found or 'none'})")
        why = {t: absent(self._path(root, t)) for t in TABLES}
        odd = [t for t, w in why.items() if w and w != "file not found"]  # a link loop, a broken link
        if odd:
            raise IngestError(self._path(root, odd[0]), "-", why[odd[0]])
        missing = [t for t, w in why.items() if w]
        if missing:
            raise IngestError(self._path(root, missing[0]), "-",
                              f"missing nuScenes table(s): {', '.join(f'{t}.json' for t in missing)}")

    def _small_tables(self, root: Path, q: Quarantine) -> dict[str, dict[str, Any]]:
        """Every table but sample_data / ego_pose / sample_annotation, as columns."""
        for t in ("map", "visibility"):  # not used, but a corrupt table is still an error
            self._load(root, t, {"token": _str})
        fields = {
            "attribute": {"token": _str, "name": _str},
            "category": {"token": _str, "name": _str},
            "log": {"token": _str, "location": _str},
            "scene": {"token": _str, "name": _str, "log_token": _str, "first_sample_token": _str},
            "sensor": {"token": _str, "channel": _str, "modality": _str},
            "calibrated_sensor": {"token": _str, "sensor_token": _str, "translation": _vec(3),
                                  "rotation": _vec(4), "camera_intrinsic": _raw},
            "instance": {"token": _str, "category_token": _str},
            "sample": {"token": _str, "timestamp": _int, "scene_token": _str, "next": _str},
        }
        tabs = {t: self._unique_tokens(root, t, self._load(root, t, f), q) for t, f in fields.items()}
        for t in KEY_CHECKED:  # (parsed once more whole: small; the large tables are not checked)
            load_json(self._path(root, t), q)
        return tabs

    def _scenes(self, root: Path, q: Quarantine, tabs: dict[str, dict[str, Any]]
                ) -> tuple[np.ndarray, dict[str, np.ndarray]]:
        """Scene names and per-scene ok / location / source_split (duplicate names dropped)."""
        scene, log = tabs["scene"], tabs["log"]
        path = self._path(root, "scene")
        names = _strings(scene["name"])
        ok = ~later_duplicates(names)
        q.add_many(path, "name", names[~ok],
                   "duplicate scene name: an earlier scene has this name; dropped with its samples",
                   "dropped_sequence")
        li = lookup(scene["log_token"], log["token"])
        q.add_many(path, "log_token", names[ok & (li < 0)],
                   "dangling token: log_token not in log table; location 'unknown'", "kept")
        splits = official_splits(self.version)
        return names, {"ok": ok, "location": _at(_strings(log["location"]), li, UNKNOWN),
                       "source_split": np.array([splits.get(n, UNKNOWN) for n in names], dtype=object)}

    def _samples(self, root: Path, q: Quarantine, tabs: dict[str, dict[str, Any]], names: np.ndarray,
                 seq_info: dict[str, np.ndarray]) -> tuple[_Samples, list[dict[str, Any]]]:
        """Samples -> frames of their scene (timestamp order, chain checked) and sequence rows."""
        sample, scene = tabs["sample"], tabs["scene"]
        path = self._path(root, "sample")
        tok, ts = _strings(sample["token"]), sample["timestamp"]  # (S,), (S,)
        sc = lookup(sample["scene_token"], scene["token"])  # (S,)
        q.add_many(path, "scene_token", tok[sc < 0],
                   "dangling token: scene_token not in scene table; sample dropped", "dropped_row")
        dropped_scene = (sc >= 0) & ~_at(seq_info["ok"], sc, True)
        q.add_many(path, "scene_token", tok[dropped_scene],
                   "dropped scene: its scene was dropped (duplicate name); sample dropped", "dropped_row")
        ok = (sc >= 0) & ~dropped_scene
        order = np.lexsort((ts, sc))  # by scene, then timestamp (ties: file order)
        order = order[ok[order]]
        dup = later_duplicates(sc[order], ts[order])
        q.add_many(path, "timestamp", tok[order[dup]],
                   "duplicate timestamp: another sample of the scene has this timestamp; sample and "
                   "its annotations dropped", "dropped_row")
        ok[order[dup]] = False
        order = order[~dup]
        frame = np.full(len(tok), -1, np.int64)  # (S,)
        groups: dict[int, np.ndarray] = {}  # scene -> its kept samples in time order
        if len(order):
            for chunk in np.split(order, np.flatnonzero(np.diff(sc[order])) + 1):
                groups[int(sc[chunk[0]])] = chunk
        next_idx = lookup(sample["next"], sample["token"])
        first_idx = lookup(scene["first_sample_token"], sample["token"])
        seq_rows = []
        for si in np.flatnonzero(seq_info["ok"]):
            idx = groups.get(int(si))
            if idx is None:
                q.add(self._path(root, "scene"), "token", names[si],
                      "empty scene: no sample belongs to it; dropped", "dropped_sequence")
                continue
            _check_chain(self._path(root, "scene"), names[si], int(first_idx[si]), next_idx, idx, ok, q)
            try:
                dt = frame_step(ts[idx])
            except ValueError:
                dt = KEYFRAME_DT_S
            frame[idx], steps = frame_numbers(ts[idx], dt)
            check_frame_steps(q, path, "timestamp", names[si], ts[idx], frame[idx], steps, dt,
                              self.frame_step_tolerance)
            seq_rows.append({"dataset": self.name, "sequence": names[si],
                             "source_split": seq_info["source_split"][si],
                             "location": seq_info["location"][si], "dt": dt, "n_frames": len(idx),
                             "has_ego": True})
        smp = _Samples(token=tok, ts=ts, scene=sc, ok=ok, frame=frame, kept=order,
                       seq=_at(names, np.where(ok, sc, -1), ""))
        return smp, seq_rows

    def _sensor_data(self, root: Path, q: Quarantine, tabs: dict[str, dict[str, Any]], smp: _Samples
                     ) -> tuple[pd.DataFrame, pd.DataFrame, np.ndarray]:
        """Key-frame sample_data -> sensors and calibrations tables, and the ego-pose token of
        each sample (its first LIDAR_TOP key frame; ``None`` where there is none)."""
        calib, sensor = tabs["calibrated_sensor"], tabs["sensor"]
        path = self._path(root, "sample_data")
        c_tok = _strings(calib["token"])
        c_sensor = lookup(calib["sensor_token"], sensor["token"])  # (C,)
        c_ok = c_sensor >= 0
        q.add_many(self._path(root, "calibrated_sensor"), "sensor_token", c_tok[~c_ok],
                   "dangling token: sensor_token not in sensor table; calibration and its sample_data "
                   "dropped", "dropped_row")
        c_channel = _at(_strings(sensor["channel"]), c_sensor, "")

        def key_frames(flags: list[Any], p: Path, offset: int) -> list[bool]:
            if not set(map(type, flags)) <= {bool}:  # bool has no subclasses
                bad = next(i for i, f in enumerate(flags) if not isinstance(f, bool))
                raise IngestError(p, "is_key_frame", f"record {offset + bad}: expected true/false")
            return flags

        sd = self._unique_tokens(root, "sample_data", self._load(root, "sample_data", {
            "token": _str, "sample_token": _str, "ego_pose_token": _str,
            "calibrated_sensor_token": _str, "timestamp": _int, "filename": _str,
            "width": _int, "height": _int}, keep=RecordFilter("is_key_frame", bool, key_frames), typed=True), q)
        d_tok = _strings(sd["token"])
        d_sample = lookup(sd["sample_token"], tabs["sample"]["token"])  # (D,)
        d_calib = lookup(sd["calibrated_sensor_token"], calib["token"])  # (D,)
        bad = np.zeros(len(d_tok), bool)
        for mask, field, reason in (
                (d_sample < 0, "sample_token",
                 "dangling token: sample_token not in sample table; sample_data dropped"),
                (~_at(smp.ok, d_sample, True), "sample_token",
                 "dropped sample: its sample was dropped (see its row); sample_data dropped"),
                (d_calib < 0, "calibrated_sensor_token",
                 "dangling token: calibrated_sensor token does not exist; sample_data dropped"),
                (~_at(c_ok, d_calib, True), "calibrated_sensor_token",
                 "dropped calibration: its calibrated_sensor was dropped; sample_data dropped")):
            mask = mask & ~bad
            q.add_many(path, field, d_tok[mask], reason, "dropped_row")
            bad |= mask
        di = np.flatnonzero(~bad)
        d_path = _strings(sd["filename"])[di]
        exists = files_exist(root, d_path.tolist())
        d_channel = c_channel[d_calib[di]]
        q.add_many(path, "filename", d_path[~exists],
                   [f"missing sensor file: {c} file not found under the dataroot; row kept with "
                    f"exists=False" for c in d_channel[~exists]], "missing_file", INFO)
        sensors = pd.DataFrame({
            "sequence": smp.seq[d_sample[di]], "frame": smp.frame[d_sample[di]],
            "timestamp": sd["timestamp"][di], "sensor": d_channel, "path": d_path,
            "calibration_id": c_tok[d_calib[di]], "exists": exists,
            "ego_pose_token": _strings(sd["ego_pose_token"])[di], "token": d_tok[di]})

        ci = np.flatnonzero(c_ok)
        size_of = pd.DataFrame({"c": d_calib[di], "w": sd["width"][di], "h": sd["height"][di]}
                               ).drop_duplicates("c").set_index("c")
        wh = size_of.reindex(ci).fillna(0).astype(np.int64)
        (ct, _), (cr, _) = calib["translation"], calib["rotation"]
        calibrations = pd.DataFrame({
            "calibration_id": c_tok[ci], "sensor": c_channel[ci],
            "modality": _at(_strings(sensor["modality"]), c_sensor[ci], ""),
            "translation": [r.tolist() for r in ct[ci]], "rotation": [r.tolist() for r in cr[ci]],
            "intrinsic": [_flat_intrinsic(calib["camera_intrinsic"][i], self._path(root, "calibrated_sensor"))
                          for i in ci],
            "width": wh["w"].to_numpy(), "height": wh["h"].to_numpy()})

        lid = di[d_channel == EGO_CHANNEL]
        lid = lid[np.lexsort((sd["timestamp"][lid], d_sample[lid]))]
        several = later_duplicates(d_sample[lid])
        q.add_many(path, "sample_token", d_tok[lid[several]],
                   f"several {EGO_CHANNEL} key frames: another one of this sample came first; the ego "
                   f"pose is taken from the first", "kept")
        lid = lid[~several]
        pose_tok = np.full(len(smp.token), None, dtype=object)  # (S,)
        pose_tok[d_sample[lid]] = _strings(sd["ego_pose_token"])[lid]
        return sensors, calibrations, pose_tok

    def _poses(self, root: Path, q: Quarantine, smp: _Samples, pose_tok: np.ndarray,
               sensors: pd.DataFrame) -> tuple[pd.DataFrame, pd.DataFrame]:
        """Frames table (kept samples with the ego pose of their LIDAR_TOP key frame) and the
        sensors table with ``ego_translation`` / ``ego_rotation`` from each sample_data's OWN
        ego_pose (cameras fire at other instants than the lidar: the ego moves in between).
        ego_pose.json is read once, keeping only the tokens either needs."""
        kept = smp.kept
        no_lidar = kept[pd.isna(pose_tok[kept])]
        q.add_many(self._path(root, "sample_data"), "sample_token", smp.token[no_lidar],
                   f"missing ego pose: no {EGO_CHANNEL} key-frame sample_data for this sample; "
                   f"ego pose NaN", "kept")
        has = kept[~pd.isna(pose_tok[kept])]
        s_tok = sensors.pop("ego_pose_token").to_numpy(dtype=object)
        d_tok = sensors.pop("token").to_numpy(dtype=object)
        needed = set(pose_tok[has].tolist()) | set(s_tok.tolist())

        def wanted(tokens: list[Any], p: Path, offset: int) -> list[bool]:
            return list(map(needed.__contains__, tokens))

        path = self._path(root, "ego_pose")
        ego = self._unique_tokens(root, "ego_pose", self._load(root, "ego_pose", {
            "token": _str, "translation": _vec(3), "rotation": _vec(4)}, keep=RecordFilter("token", str, wanted),
            typed=True), q)
        ei = lookup(pa.array(pose_tok[has].tolist(), type=pa.string()), ego["token"])
        q.add_many(path, "token", pose_tok[has][ei < 0],
                   "dangling token: ego_pose_token of a LIDAR_TOP sample_data not in ego_pose; ego "
                   "pose NaN", "kept")
        (xyz, xyz_bad), (rot, rot_bad) = ego["translation"], ego["rotation"]
        bad = xyz_bad | rot_bad | nonfinite_rows(xyz) | nonfinite_rows(rot)
        q.add_many(path, "translation", _strings(ego["token"])[bad],
                   "non-finite ego pose: malformed or NaN/inf translation or rotation; ego pose NaN",
                   "kept")
        huge = ~bad & (np.abs(xyz) >= representable_bound(self.position_resolution_m)).any(axis=1)
        q.add_many(path, "translation", _strings(ego["token"])[huge],
                   f"unrepresentable ego pose: |coordinate| >= {representable_bound(self.position_resolution_m):.3g} m "
                   f"cannot be held to ingest.position_resolution_m = {self.position_resolution_m} m; ego pose NaN",
                   "kept")
        bad |= huge
        xyz = np.where(bad[:, None], np.nan, xyz)  # (E, 3)
        rot = np.where(bad[:, None], np.nan, rot)  # (E, 4)
        has, ei = has[ei >= 0], ei[ei >= 0]
        ego_xyz = np.full((len(smp.token), 3), np.nan)  # (S, 3)
        ego_yaw = np.full(len(smp.token), np.nan)  # (S,)
        ego_xyz[has] = xyz[ei]
        ego_yaw[has] = yaw_from_quaternion(rot[ei])
        frames = pd.DataFrame({
            "sequence": smp.seq[kept], "frame": smp.frame[kept], "timestamp": smp.ts[kept],
            "t": (smp.ts[kept] - _first_ts(smp.scene[kept], smp.ts[kept])) / US_PER_S,
            "ego_x": ego_xyz[kept, 0], "ego_y": ego_xyz[kept, 1], "ego_z": ego_xyz[kept, 2],
            "ego_yaw": ego_yaw[kept]})

        si = lookup(pa.array(s_tok.tolist(), type=pa.string()), ego["token"])  # (D,)
        lidar = (sensors["sensor"] == EGO_CHANNEL).to_numpy()  # already quarantined above
        q.add_many(self._path(root, "sample_data"), "ego_pose_token", d_tok[(si < 0) & ~lidar],
                   "dangling token: ego_pose_token not in ego_pose; sensor row kept with NaN ego "
                   "pose", "kept")
        s_xyz, s_rot = _at_rows(xyz, si), _at_rows(rot, si)
        sensors["ego_translation"] = s_xyz.tolist()  # (D,) lists of 3 floats
        sensors["ego_rotation"] = s_rot.tolist()
        return frames, sensors

    # ------------------------------------------------------------------------------------------
    def _annotations(self, root: Path, q: Quarantine, tabs: dict[str, dict[str, Any]],
                     smp: _Samples) -> tuple[pd.DataFrame, int, int]:
        """sample_annotation -> AGENTS rows (vectorised joins to sample, instance, category), and
        the numbers of annotations and of instances read (``ReadCounts``)."""
        path = self._path(root, "sample_annotation")
        instance, category, attribute = tabs["instance"], tabs["category"], tabs["attribute"]
        attr_names = _strings(attribute["name"])
        wr = _strings(attribute["token"])[attr_names == WITHOUT_RIDER].tolist()
        wr_tok = wr[0] if wr else None

        @_kind(list[str])
        def without_rider(v: list[Any], f: str, p: Path) -> np.ndarray:
            if wr_tok is None:
                return np.zeros(len(v), bool)
            try:
                return np.fromiter((wr_tok in a for a in v), bool, len(v))
            except TypeError:
                raise IngestError(p, f, "expected a list of attribute tokens") from None

        ann = self._unique_tokens(root, "sample_annotation", self._load(root, "sample_annotation", {
            "token": _str, "sample_token": _str, "instance_token": _str, "translation": _vec(3),
            "size": _vec(3), "rotation": _vec(4), "attribute_tokens": without_rider}, typed=True), q)
        tok = _strings(ann["token"])
        n = len(tok)
        n_tracks = len(pc.unique(ann["instance_token"])) if n else 0
        keep = np.ones(n, bool)

        def drop(mask: np.ndarray, field: str, reason: str) -> None:
            nonlocal keep
            mask = mask & keep
            q.add_many(path, field, tok[mask], reason, "dropped_row")
            keep &= ~mask

        si = lookup(ann["sample_token"], tabs["sample"]["token"])  # (N,)
        drop(si < 0, "sample_token", "dangling token: sample_token not in sample table; annotation dropped")
        drop(~_at(smp.ok, si, True), "sample_token",
             "dropped sample: its sample was dropped (see its row); annotation dropped")
        ii = lookup(ann["instance_token"], instance["token"])  # (N,)
        drop(ii < 0, "instance_token", "dangling token: instance_token not in instance table; "
                                       "annotation dropped")
        inst_names = pd.Series(_strings(instance["token"]), dtype=object)  # (I,)
        norm = inst_names.str.strip().str.casefold()
        empty = (norm == "").to_numpy()
        drop(_at(empty, ii, False), "instance_token", "empty token: instance_token is empty or white space "
             "(an id that cannot tell instances apart); annotation dropped")
        near = norm[~empty & norm.duplicated(keep=False).to_numpy()]
        for _, g in near.groupby(near, sort=True):
            q.add(self._path(root, "instance"), "token", ", ".join(repr(t) for t in inst_names[g.index]),
                  f"near-duplicate ids: {len(g)} instance tokens differ only by white space / case; kept "
                  f"as distinct instances (one instance written twice?)", "kept")
        ci_of_inst = lookup(instance["category_token"], category["token"])  # (I,)
        ci = _at(ci_of_inst, ii, -1)  # (N,) category of each annotation
        bad_cat = keep & (ci < 0)
        if bad_cat.any():
            inst_tok = _strings(instance["token"])
            lost = pd.Series(ii[bad_cat]).value_counts().sort_index()
            q.add_many(self._path(root, "instance"), "category_token", inst_tok[lost.index.to_numpy()],
                       [f"unknown class: category_token not in category table; the instance's {c} "
                        f"annotation(s) dropped" for c in lost.to_numpy()], "dropped_track")
            keep &= ~bad_cat
        xyz, xyz_bad = ann["translation"]  # (N, 3)
        drop(xyz_bad | nonfinite_rows(xyz), "translation",
             "non-finite position: malformed or NaN/inf translation; annotation dropped")
        dup = np.zeros(n, bool)
        k = np.flatnonzero(keep)
        dup[k] = later_duplicates(ii[k], si[k])
        drop(dup, "instance_token", "duplicate annotation: instance annotated twice in one sample; "
                                    "repeat dropped")
        size, size_bad = ann["size"]
        size_bad = keep & (size_bad | nonfinite_rows(size))
        q.add_many(path, "size", tok[size_bad], "non-finite size: malformed or NaN/inf size; kept "
                                                "with NaN size", "kept")
        rot, rot_bad = ann["rotation"]
        rot_bad = keep & (rot_bad | nonfinite_rows(rot))
        q.add_many(path, "rotation", tok[rot_bad], "non-finite rotation: malformed or NaN/inf "
                                                   "rotation; kept with NaN yaw", "kept")
        k = np.flatnonzero(keep)
        cat_names = _strings(category["name"])
        official = np.array([self.official(c) for c in cat_names], dtype=object)
        # class per (category, without-rider) pair: a handful of unique combinations
        combo = ci[k] * 2 + ann["attribute_tokens"][k]
        uniq, inv = np.unique(combo, return_inverse=True)
        cls = np.array([category_class(official[u // 2], bool(u % 2)) for u in uniq], dtype=object)[inv]
        n_of = pd.Series(ci[k]).value_counts()
        for c in sorted(set(n_of.index.tolist())):
            if official[c] in CATEGORIES and self.category_map.get(cat_names[c], cat_names[c]) not in CATEGORIES:
                q.add(self._path(root, "category"), "name", _strings(category["token"])[c],
                      f"normalised name: {cat_names[c]!r} read as {official[c]!r} (white space / case) in "
                      f"{n_of[c]} annotation(s)", "kept", INFO)
            if official[c] not in CATEGORIES:
                q.add(self._path(root, "category"), "name", _strings(category["token"])[c],
                      f"unknown category: {cat_names[c]!r} is not in the nuScenes taxonomy; its {n_of[c]} "
                      f"annotation(s) read as class {category_class(official[c])!r} by its prefix (a renamed "
                      f"category? map it in datasets.nuscenes.category_map)", "kept")
        sz = np.where(size_bad[k, None], np.nan, size[k])  # (K, 3) w, l, h
        yaw = np.where(rot_bad[k], np.nan, yaw_from_quaternion(rot[k]))
        return pd.DataFrame({
            "sequence": smp.seq[si[k]], "frame": smp.frame[si[k]], "timestamp": smp.ts[si[k]],
            "instance": pd.array(ann["instance_token"].take(pa.array(k)), dtype="string"),
            "cls": cls, "category": cat_names[ci[k]],
            "x": xyz[k, 0], "y": xyz[k, 1], "z": xyz[k, 2], "yaw": yaw,
            "width": sz[:, 0], "length": sz[:, 1], "height": sz[:, 2]}), n, n_tracks

def _check_chain(file: Path, scene: str, first: int, next_idx: np.ndarray, idx: np.ndarray,
                 s_ok: np.ndarray, q: Quarantine) -> None:
    """Compare the first_sample_token/next chain with the timestamp order (``kept`` rows)."""
    if first < 0:
        q.add(file, "first_sample_token", scene, "broken sample chain: first_sample_token not in "
                                                 "sample table; frames ordered by timestamp", "kept")
        return
    chain, cur, seen = [], first, set()
    while cur >= 0 and cur not in seen and len(chain) <= len(next_idx):
        seen.add(cur)
        if s_ok[cur]:
            chain.append(cur)
        cur = int(next_idx[cur])
    if chain != idx.tolist():
        q.add(file, "first_sample_token", scene,
              f"unsorted timestamps: the first_sample_token/next chain ({len(chain)} samples) "
              f"disagrees with the timestamp order ({len(idx)} samples); frames ordered by timestamp",
              "kept")


def _at(values: np.ndarray, idx: np.ndarray, fill: Any) -> np.ndarray:
    """``values[idx]`` where ``idx >= 0``, ``fill`` where ``idx`` is -1 (a failed lookup)."""
    values = np.asarray(values)
    out = np.full(len(idx), fill, dtype=values.dtype)
    ok = idx >= 0
    out[ok] = values[idx[ok]]
    return out


def _at_rows(values: np.ndarray, idx: np.ndarray) -> np.ndarray:
    """Rows ``values[idx]`` (N, K) where ``idx >= 0``, NaN rows where ``idx`` is -1."""
    out = np.full((len(idx), values.shape[1]), np.nan)
    ok = idx >= 0
    out[ok] = values[idx[ok]]
    return out


def _take(cols: dict[str, Any], idx: np.ndarray) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for k, v in cols.items():
        if isinstance(v, pa.Array):
            out[k] = v.take(pa.array(idx))
        elif isinstance(v, tuple):
            out[k] = tuple(x[idx] for x in v)
        elif isinstance(v, list):
            out[k] = [v[i] for i in idx]
        else:
            out[k] = v[idx]
    return out


def _first_ts(scene_idx: np.ndarray, ts: np.ndarray) -> np.ndarray:
    """The first timestamp of each row's scene (rows sorted by scene then time)."""
    if len(ts) == 0:
        return ts
    start = np.r_[True, scene_idx[1:] != scene_idx[:-1]]
    return ts[np.flatnonzero(start)][np.cumsum(start) - 1]


def _flat_intrinsic(k: Any, path: Path) -> list[float]:
    """3x3 camera_intrinsic -> 9 floats row-major; [] for non-cameras."""
    if k is None or k == []:
        return []
    arr = np.asarray(k, dtype=np.float64)
    if arr.shape != (3, 3):
        raise IngestError(path, "camera_intrinsic", f"expected a 3x3 matrix or [], got shape {arr.shape}")
    return arr.ravel().tolist()
