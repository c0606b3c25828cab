"""Reader of the official Euro-PVI trajectory release (``train.json`` + ``valtest.json``).

Each file is ``{"seq_ts_dict": {"<seq_idx>": ["<ts>", ...]}, "ts_anno_dict": {"<ts>":
{"annotations": [{"inst_id": int, "pos": [x, y, (z)], "class": "ego"|"ped"|"bike"}]}}}``;
``inst_id`` 0 is the ego-vehicle, positions are metres in one absolute frame per sequence.

Normalisation:
* sequence id ``"<file stem>/<seq_idx>"`` (``"train/12"``), ``source_split`` the file stem;
* timestamps are integer strings in the unit ``timestamp_unit`` (``auto``: the unit that puts the
  median frame step, pooled over both files, inside ``auto_step_range_s``; it is an error when no
  unit or several do); converted to int64 microseconds (``ns`` is floored to whole microseconds);
* ``dt`` per sequence from its own timestamps (``frame_step``), so 5 Hz or 15 Hz data read as well
  as the official 10 Hz; a one-frame sequence gets the median dt of the dataset (quarantine "kept");
* instance ``"ego"`` for ``inst_id`` 0 (class ego), ``str(inst_id)`` otherwise (exact for any
  integer, also beyond 64 bits); ``category`` is the raw class; ``z`` is ``pos[2]`` or 0 (also when
  ``pos[2]`` is null / NaN: a ``kept`` row says so); yaw and box size are not in the format (NaN),
  except the ego yaw, taken from the optional pose file (below).

Ego pose (a layout we define, the release's sensor layout is not public):
``<root>/<sensors_dir>/<file stem>/<seq_idx>/pose.json`` =
``{"frame": "world", "poses": {"<ts>": {"translation": [x, y, z], "rotation": [w, x, y, z]}}}``
(vehicle-to-world).  The heading is taken from it for the ego's agent rows (the ego position stays
the annotated ``inst_id`` 0 position); the full pose fills the sensors table.

Sensors (our layout, README "Euro-PVI sensor layout"), next to pose.json:
``calibration.json`` = ``{"camera": {"modality": "camera", "translation": [3], "rotation": [4]
w,x,y,z sensor->vehicle, "intrinsic": [[3x3]], "width", "height"}, "lidar": {"modality": "lidar",
"translation", "rotation"}}``, ``camera/<ts>.jpg``, ``lidar/<ts>.pcd``.  Sensor names ``camera``
and ``lidar``; calibration ids ``"<file>/<seq_idx>/<sensor>"``; one sensors row per (sensor,
timestamp) of the union of both folders' timestamps, with the ego pose of pose.json at that
timestamp (``ego_translation`` / ``ego_rotation``, NaN when pose.json has none) and ``exists``
(the file is there and not empty).  Decoding (corrupt JPEG / PCD, wrong point layout, wrong image
size) is checked by the render stage, which lists such files in its own quarantine.csv.

Bad input:
* unreadable file / missing ``seq_ts_dict`` / non-integer timestamp: ``IngestError``;
* duplicate timestamp in a sequence: the repeat is dropped (quarantine ``dropped_row``);
* a timestamp listed by two sequences of one file (the same frame would sit in both, maybe in val
  and test): it stays in the first sequence (by id) and is dropped from the later one
  (``dropped_row``, one row per pair of sequences; ``dropped_sequence`` when nothing is left);
* a sequence on another clock (``check_clocks``): dropped (``dropped_sequence``);
* unsorted timestamps: sorted, one ``kept`` row per sequence saying so;
* malformed annotation (also a boolean coordinate: ``true`` is not a number), NaN/inf x or y,
  unknown class, ``class: ego`` with ``inst_id`` != 0, an instance annotated twice in one frame:
  that annotation dropped (``dropped_row``); implausible positions (``check_positions``);
* ``"annotations"`` not a list (e.g. null): the frame is kept without agents (``kept``);
* a frame without the ego (``inst_id`` 0): the frame is KEPT for the other agents with the ego pose
  NaN in ``frames`` and no ego row in ``agents`` (``kept`` row); extraction masks the ego there;
* ``ts_anno_dict`` entries no sequence lists: dropped (one ``dropped_row`` per timestamp);
* frame gaps and track gaps: kept, one ``kept`` row each noting the number of missing frames;
* ``pose.json`` missing: no ego yaw (no row); corrupt or truncated: the sequence's ego yaw and
  sensor ego poses are NaN (one ``kept`` row); a malformed entry, or a NaN / inf value in one
  ("non-finite pose value", naming the field and timestamp): NaN at that timestamp (``kept``);
* ``pose.json`` in another frame than the annotations (the median x-y distance of the ego's
  annotated position from the pose translation beyond ``pose_tolerance_m``, e.g. UTM annotations
  with local poses): the sequence's ego yaw and sensor ego poses are NaN (one ``kept`` defect row
  naming both positions);
* a timestamp of ``seq_ts_dict`` and its ``ts_anno_dict`` key differing only by white space:
  matched (one ``kept`` info row);
* a class spelt with white space or capitals (``' ped'``, ``'PED'``): read as that class (one
  ``kept`` info row per spelling, with its count);
* a key twice in one JSON object (e.g. a timestamp of ``ts_anno_dict``): the last value is read,
  one ``kept`` defect row names the file and the key (``load_json``);
* a sensor file that cannot be stat'ed (a link loop) or is a folder: ``kept`` with ``exists`` false;
* a sequence id that cannot be a folder name (longer than the file system allows): its sensor
  folder cannot exist, the sequence is read without sensors (``kept``);
* sensors: a missing / corrupt ``calibration.json`` or a malformed sensor entry: that sequence's
  records of the sensor(s) are dropped (``dropped_row``); an unknown sensor key in it is ignored
  (``kept``); a file listed for one sensor whose counterpart is missing: ``missing_file`` (row
  kept, ``exists`` false); an empty file: ``kept`` with ``exists`` false; a file whose name is
  not a timestamp of the sequence: ``dropped_row``.
"""
from __future__ import annotations

import stat
from dataclasses import dataclass
from pathlib import Path
from typing import Any, ClassVar

import numpy as np
import pandas as pd
from tqdm import tqdm

from pvi.data import schema
from pvi.formats.common import (
    INFO,
    US_PER_S,
    IngestError,
    Quarantine,
    ReadCounts,
    Reader,
    Tables,
    absent,
    check_clocks,
    check_frame_steps,
    check_positions,
    finish,
    first_unsorted,
    frame_numbers,
    frame_step,
    later_duplicates,
    load_json,
    nonfinite_rows,
    normalise_names,
    quarantine_track_gaps,
    yaw_from_quaternion,
)

FILES = ("train", "valtest")  # file stems of the release, in this order
EGO_INST_ID = 0
FILE_CLASSES = ("ego", "ped", "bike")  # the classes the format defines (they equal schema classes)
UNIT_US = {"s": 1_000_000, "ms": 1_000, "us": 1}  # microseconds per unit; "ns" divides by 1000
NS_PER_US = 1_000
UNITS = ("s", "ms", "us", "ns")
POSE_FILE = "pose.json"
POSE_FRAME = "world"
LOCATION = "unknown"  # the release does not say where each sequence was recorded
PROGRESS_MIN = 50  # sequences before a progress bar is worth showing
ANN_COLUMNS = ["sequence", "frame", "timestamp", "inst", "cls", "x", "y", "z", "record"]


@dataclass(frozen=True)
class EuroPVIReader(Reader):
    """Reads ``<root>/train.json`` and ``<root>/valtest.json`` (+ optional ego pose files)."""

    timestamp_unit: str  # auto | s | ms | us | ns
    auto_step_range_s: tuple[float, float]  # [lo, hi] the median step must fall in for "auto"
    sensors_dir: str  # folder of per-sequence sensor files, relative to root (or absolute)
    pose_tolerance_m: float = 2.0  # ego annotation vs pose.json translation (median, xy): further
    # apart, the two are not in the same frame (UTM annotations, local poses): the pose is not used

    name: ClassVar[str] = "europvi"

    def __post_init__(self) -> None:
        if self.timestamp_unit not in ("auto", *UNITS):
            raise ValueError(f"datasets.europvi.timestamp_unit: {self.timestamp_unit!r} is not one of "
                             f"auto|{'|'.join(UNITS)}")

    # ------------------------------------------------------------------------------------------
    def read(self, root: str | Path) -> Tables:
        root = Path(root)
        if not root.is_dir():
            raise IngestError(root, "raw", "Euro-PVI folder not found")
        q = Quarantine()
        docs = []
        for stem in FILES:
            path = root / f"{stem}.json"
            why = absent(path)
            if why:
                raise IngestError(path, "-", why + (" (a Euro-PVI folder holds train.json and valtest.json)"
                                                    if why == "file not found" else ""))
            docs.append((stem, path, *_parse_doc(path, load_json(path, q))))
        unit = self._unit(docs)
        steps = pd.DataFrame([(f"{stem}/{idx}", _step(ts, path, idx, unit), path)
                              for stem, path, seq_ts, _ in docs for idx, ts in seq_ts.items()],
                             columns=["sequence", "dt", "file"])
        other_clock = set(check_clocks(q, steps, steps["file"].tolist(), "seq_ts_dict", self.sequence_dt_tolerance,
                                       " (datasets.europvi.timestamp_unit is one unit for both files.)"))
        owner: dict[str, tuple[str, Path]] = {}  # timestamp -> (sequence, file) listing it first, over both files
        parts = [self._read_file(root, stem, path, seq_ts, ts_anno, unit, q, other_clock, owner)
                 for stem, path, seq_ts, ts_anno in docs]
        seq_rows, frames, agents, sensors, cals = (pd.concat([p[i] for p in parts], ignore_index=True)
                                                   for i in range(5))
        file_of = {stem: path for stem, path, _, _ in docs}
        # one-frame sequences: dt cannot be measured, use the dataset's median
        one = seq_rows["dt"].isna()
        if one.any():
            fallback = float(seq_rows.loc[~one, "dt"].median()) if (~one).any() else np.nan
            for stem, seqs in seq_rows[one].groupby("source_split", sort=True)["sequence"]:
                q.add_many(file_of[stem], "seq_ts_dict", seqs.tolist(),
                           f"single frame: dt cannot be measured, set to the dataset median "
                           f"{fallback:.6g} s", "kept", INFO)
            seq_rows.loc[one, "dt"] = fallback
        return finish(q, read=_read_counts(docs), sequences=seq_rows, frames=frames, agents=agents,
                      sensors=sensors, calibrations=cals)

    # ------------------------------------------------------------------------------------------
    def _unit(self, docs: list[tuple[str, Path, dict, dict]]) -> str:
        """The timestamp unit: the param, or the one unit putting the median step in range."""
        if self.timestamp_unit != "auto":
            return self.timestamp_unit
        steps = []
        for _, path, seq_ts, _ in docs:
            for seq_idx, ts in seq_ts.items():
                raw = np.unique(_ints(ts, path, seq_idx))
                steps.append(np.diff(raw))
        pooled = np.concatenate(steps) if steps else np.zeros(0, np.int64)
        files = ", ".join(str(p) for _, p, _, _ in docs)
        if len(pooled) == 0:
            raise IngestError(files, "seq_ts_dict", "cannot infer the timestamp unit: no sequence has "
                                                    "two frames; set datasets.europvi.timestamp_unit")
        med = float(np.median(pooled))
        lo, hi = self.auto_step_range_s
        as_s = {u: med * (UNIT_US[u] if u in UNIT_US else 1 / NS_PER_US) / US_PER_S for u in UNITS}
        fits = [u for u, s in as_s.items() if lo <= s <= hi]
        if len(fits) != 1:
            what = "is ambiguous" if fits else "fits no unit"
            raise IngestError(files, "seq_ts_dict",
                              f"timestamp unit {what}: median step {med:g} would be "
                              + ", ".join(f"{s:g} s in {u}" for u, s in as_s.items())
                              + f" (auto accepts [{lo}, {hi}] s); set datasets.europvi.timestamp_unit")
        return fits[0]

    # ------------------------------------------------------------------------------------------
    def _read_file(self, root: Path, stem: str, path: Path, seq_ts: dict[str, Any],
                   ts_anno: dict[str, Any], unit: str, q: Quarantine, skip: set[str],
                   owner: dict[str, tuple[str, Path]]
                   ) -> tuple[pd.DataFrame, pd.DataFrame, pd.DataFrame, pd.DataFrame, pd.DataFrame]:
        """The tables of one file; the sequences in ``skip`` (on another clock, already quarantined)
        are left out with their annotations.  ``owner`` (timestamp -> first sequence listing it and
        its file, updated here) spans the files: a frame of train.json is no val or test frame."""
        seq_rows: list[dict[str, Any]] = []
        frame_parts: list[pd.DataFrame] = []
        rows: list[tuple[Any, ...]] = []  # one per annotation, columns ANN_COLUMNS
        used: set[str] = set()
        padded = {k.strip(): k for k in ts_anno if k != k.strip()}  # ts_anno_dict keys with white space
        for seq_idx in tqdm(sorted(seq_ts, key=_seq_sort_key), desc=f"{path.name} sequences",
                            leave=False, disable=len(seq_ts) < PROGRESS_MIN):
            seq = f"{stem}/{seq_idx}"
            ts_str = [str(t) for t in seq_ts[seq_idx]]
            if seq in skip:
                used.update(ts_str)  # its annotations go with it (one dropped_sequence row says so)
                continue
            raw = _ints(seq_ts[seq_idx], path, seq_idx)  # (F,)
            if len(raw) == 0:
                q.add(path, f"seq_ts_dict/{seq_idx}", seq, "empty sequence: no timestamps; dropped",
                      "dropped_sequence")
                continue
            dup = later_duplicates(raw)
            if dup.any():
                q.add_many(path, f"seq_ts_dict/{seq_idx}", [f"{seq} @ {t}" for t in raw[dup]],
                           "duplicate timestamp: listed twice in the sequence; the repeat is dropped",
                           "dropped_row")
                raw, ts_str = raw[~dup], [t for t, d in zip(ts_str, dup) if not d]
            shared = np.array([t in owner for t in ts_str], bool)
            if shared.any():
                others = pd.Series([owner[t] for t, s in zip(ts_str, shared) if s])
                for (other, other_path), n in others.value_counts().sort_index().items():
                    where = "" if other_path == path else f" of {other_path}"
                    q.add(path, f"seq_ts_dict/{seq_idx}", seq,
                          f"shared timestamps: {n} of its {len(ts_str)} timestamps are also listed by "
                          f"{other}{where} (the same frames cannot be in two sequences); dropped here, kept "
                          f"in {other}", "dropped_row")
                raw, ts_str = raw[~shared], [t for t, s in zip(ts_str, shared) if not s]
                if len(raw) == 0:
                    q.add(path, f"seq_ts_dict/{seq_idx}", seq, "empty sequence: every timestamp is "
                          "listed by an earlier sequence; dropped", "dropped_sequence")
                    continue
            owner.update(dict.fromkeys(ts_str, (seq, path)))
            bad = first_unsorted(raw)
            if bad >= 0:
                q.add(path, f"seq_ts_dict/{seq_idx}", f"{seq} @ {raw[bad]}",
                      f"unsorted timestamps: first out of order at position {bad}; sorted", "kept")
                order = np.argsort(raw, kind="stable")
                raw, ts_str = raw[order], [ts_str[i] for i in order]
            ts_us = _to_us(raw, unit)  # (F,)
            try:
                dt = frame_step(ts_us)
                frames, steps = frame_numbers(ts_us, dt)
                check_frame_steps(q, path, f"seq_ts_dict/{seq_idx}", seq, ts_us, frames, steps, dt,
                                  self.frame_step_tolerance, labels=raw)
            except ValueError:  # one frame: dt filled in by read()
                dt, frames = np.nan, np.zeros(len(ts_us), np.int64)
            used.update(ts_str)
            for fr, t_us, t in zip(frames, ts_us, ts_str):
                entry = ts_anno.get(t)
                key = t.strip() if t.strip() in ts_anno else padded.get(t.strip())
                if entry is None and key is not None:  # the same timestamp but for white space
                    q.add(path, f"seq_ts_dict/{seq_idx}", f"{seq} @ {t!r}", f"white space in a timestamp: "
                          f"{t!r} of seq_ts_dict matched to the ts_anno_dict key {key!r}", "kept", INFO)
                    used.add(key)
                    entry = ts_anno[key]
                if entry is None:
                    q.add(path, "ts_anno_dict", f"{seq} @ {t}",
                          "missing frame annotations: timestamp listed in seq_ts_dict has no "
                          "ts_anno_dict entry; frame kept without agents", "kept")
                    continue
                annots = entry.get("annotations") if isinstance(entry, dict) else None
                if not isinstance(annots, list):
                    q.add(path, f"ts_anno_dict/{t}/annotations", f"{seq} @ {t}",
                          f"malformed frame: annotations is {type(annots).__name__ if annots is not None else 'null'}"
                          f", not a list; frame kept without agents", "kept")
                    continue
                for k, a in enumerate(annots):
                    rec = f"{seq} @ {t} #{k}"
                    parsed = _annotation(a)
                    if isinstance(parsed, str):
                        q.add(path, f"ts_anno_dict/{t}/annotations/{parsed}", rec,
                              f"malformed annotation: {parsed!r} missing or of the wrong type", "dropped_row")
                        continue
                    rows.append((seq, fr, t_us, *parsed, rec))
            seq_rows.append({"dataset": self.name, "sequence": seq, "source_split": stem,
                             "location": LOCATION, "dt": dt, "n_frames": len(ts_us), "has_ego": True})
            frame_parts.append(pd.DataFrame({"sequence": seq, "frame": frames, "timestamp": ts_us,
                                             "t": (ts_us - ts_us[0]) / US_PER_S,
                                             "raw_ts": raw}))
        unused = sorted(set(ts_anno) - used, key=_seq_sort_key)
        q.add_many(path, "ts_anno_dict", unused,
                   "unreferenced timestamp: no sequence of seq_ts_dict lists it; its annotations are "
                   "dropped", "dropped_row")
        frames = (pd.concat(frame_parts, ignore_index=True) if frame_parts else
                  schema.empty("frames").assign(raw_ts=pd.Series(dtype="int64")))
        agents = _clean_annotations(pd.DataFrame.from_records(rows, columns=ANN_COLUMNS), path, q)
        agents = check_positions(q, path, "pos", agents, {r["sequence"]: r["dt"] for r in seq_rows},
                                 self.position_resolution_m, self.max_range_m, self.max_speed_mps)
        frames = _attach_ego(frames, agents, path, q)
        poses = self._attach_pose(root, stem, path, frames, agents, q)
        quarantine_track_gaps(q, path, agents)
        sensors, cals = self._read_sensors(root, stem, frames, poses, q)
        return pd.DataFrame(seq_rows, columns=list(schema.SEQUENCES)), frames, agents, sensors, cals

    # ------------------------------------------------------------------------------------------
    def _sensor_base(self, root: Path) -> Path:
        return Path(self.sensors_dir) if Path(self.sensors_dir).is_absolute() else root / self.sensors_dir

    def _attach_pose(self, root: Path, stem: str, path: Path, frames: pd.DataFrame,
                     agents: pd.DataFrame, q: Quarantine) -> dict[str, dict[int, tuple[list, list]]]:
        """Ego yaw from ``<sensors_dir>/<stem>/<seq_idx>/pose.json`` where that file exists (in
        place); returns ``{sequence: {raw ts: (translation, rotation)}}`` of the pose files read."""
        base = self._sensor_base(root)
        yaw = np.full(len(frames), np.nan)  # (F,)
        poses: dict[str, dict[int, tuple[list, list]]] = {}
        for seq, idx in frames.groupby("sequence", sort=True).indices.items():
            pose_path = base / stem / seq.split("/", 1)[1] / POSE_FILE
            if not _exists(pose_path, path, seq, q):
                continue
            try:
                by_ts, poses[seq] = _read_pose(pose_path, seq, q)
            except IngestError as e:
                q.add(pose_path, e.field, seq, f"unreadable pose file: {e}; the sequence's ego yaw and "
                      f"sensor ego poses are NaN", "kept")
                continue
            raw = frames["raw_ts"].to_numpy()[idx]
            if not self._same_frame(pose_path, seq, raw, frames[["ego_x", "ego_y"]].to_numpy()[idx],
                                    poses[seq], q):
                del poses[seq]
                continue
            got = np.array([by_ts.get(int(t), np.nan) for t in raw])
            missing = np.isnan(got)
            q.add_many(pose_path, "poses", [f"{seq} @ {t}" for t in raw[missing]],
                       "missing ego pose: no pose for this timestamp; ego yaw NaN", "kept")
            yaw[idx] = got
        frames["ego_yaw"] = yaw
        ego = agents["instance"] == schema.EGO_INSTANCE
        key = frames.set_index(["sequence", "frame"])["ego_yaw"]
        agents.loc[ego, "yaw"] = key.reindex(pd.MultiIndex.from_arrays(
            [agents.loc[ego, "sequence"], agents.loc[ego, "frame"]])).to_numpy()
        return poses

    def _same_frame(self, pose_path: Path, seq: str, raw: np.ndarray, ego_xy: np.ndarray,
                    pose: dict[int, tuple[list, list]], q: Quarantine) -> bool:
        """Whether the ego's annotated positions ``ego_xy`` (F, 2) (frames at raw timestamps
        ``raw``) and the pose file's translations agree: their median distance (x, y, over the
        frames with both) is within ``pose_tolerance_m``.  Otherwise one defect row names the
        sequence and both positions at the first such frame."""
        tr = np.array([pose[int(t)][0][:2] if int(t) in pose else (np.nan, np.nan) for t in raw],
                      dtype=np.float64).reshape(-1, 2)  # (F, 2)
        both = np.isfinite(tr).all(axis=1) & np.isfinite(ego_xy).all(axis=1)
        if not both.any():
            return True
        d = np.hypot(*(tr[both] - ego_xy[both]).T)
        med = float(np.median(d))
        if med <= self.pose_tolerance_m:
            return True
        i = int(np.flatnonzero(both)[0])
        q.add(pose_path, "poses/translation", seq,
              f"pose frame mismatch: the ego's annotated position ({ego_xy[i, 0]:.6g}, {ego_xy[i, 1]:.6g}) "
              f"and its pose.json translation ({tr[i, 0]:.6g}, {tr[i, 1]:.6g}) at {raw[i]} are {d[0]:.6g} m "
              f"apart ({med:.6g} m median over {int(both.sum())} frames; ingest.europvi.pose_tolerance_m = "
              f"{self.pose_tolerance_m:g}): annotations and poses are not in the same frame (UTM vs local?); "
              f"the sequence's ego yaw and sensor ego poses are NaN", "kept")
        return False

    # ------------------------------------------------------------------------------------------
    def _read_sensors(self, root: Path, stem: str, frames: pd.DataFrame,
                      poses: dict[str, dict[int, tuple[list, list]]], q: Quarantine
                      ) -> tuple[pd.DataFrame, pd.DataFrame]:
        """SENSORS and CALIBRATIONS rows of the sequences of one file (see the module docstring)."""
        base = self._sensor_base(root)
        rows: list[dict[str, Any]] = []
        cal_rows: list[dict[str, Any]] = []
        groups = frames.groupby("sequence", sort=True).indices
        for seq, idx in tqdm(groups.items(), desc=f"{stem} sensors", leave=False,
                             disable=len(groups) < PROGRESS_MIN):
            seq_dir = base / stem / seq.split("/", 1)[1]
            if not _exists(seq_dir, None, seq, q):
                continue  # a sequence id too long for a folder name was reported by _attach_pose
            files = {s: _sensor_files(seq_dir / s, SENSOR_EXT[s]) for s in SENSOR_NAMES}
            if not any(files.values()) and not (seq_dir / CALIBRATION_FILE).exists():
                continue  # no sensors recorded for this sequence
            cals = _read_calibration(seq_dir / CALIBRATION_FILE, seq, {s: len(f) for s, f in files.items()}, q)
            frame_of = dict(zip(frames["raw_ts"].to_numpy()[idx].tolist(), frames["frame"].to_numpy()[idx].tolist()))
            us_of = dict(zip(frames["raw_ts"].to_numpy()[idx].tolist(), frames["timestamp"].to_numpy()[idx].tolist()))
            stamps: set[int] = set()
            for s in SENSOR_NAMES:
                for name, p in files[s].items():
                    if not name.isdigit() or int(name) not in frame_of:
                        q.add(p, "filename", f"{seq} {s} {name}",
                              f"unknown timestamp: {p.name} is not a timestamp of {seq}; file ignored", "dropped_row")
                        continue
                    stamps.add(int(name))
            pose = poses.get(seq, {})
            for s in SENSOR_NAMES:
                if s not in cals:
                    continue
                cal_rows.append(cals[s])
                for t in sorted(stamps):
                    p = files[s].get(str(t))
                    rel = (seq_dir / s / f"{t}{SENSOR_EXT[s]}")
                    rel = rel.relative_to(root) if rel.is_relative_to(root) else rel
                    ok = p is not None
                    if not ok:
                        q.add(seq_dir / s / f"{t}{SENSOR_EXT[s]}", "-", f"{seq} {s} {t}",
                              f"missing file: the other sensor has a file at {t}, this one has none", "missing_file")
                    else:
                        problem = _check_file(p)
                        if problem:
                            q.add(p, "-", f"{seq} {s} {t}", f"{problem}; record kept with exists = false", "kept")
                            ok = False
                    tr, rot = pose.get(t, ([np.nan] * 3, [np.nan] * 4))
                    rows.append({"sequence": seq, "frame": frame_of[t], "timestamp": us_of[t], "sensor": s,
                                 "path": str(rel), "calibration_id": cals[s]["calibration_id"], "exists": ok,
                                 "ego_translation": list(tr), "ego_rotation": list(rot)})
        sensors = pd.DataFrame(rows, columns=list(schema.SENSORS)) if rows else schema.empty("sensors")
        cal = pd.DataFrame(cal_rows, columns=list(schema.CALIBRATIONS)) if cal_rows else schema.empty("calibrations")
        return sensors, cal


# ----------------------------------------------------------------------------------------------
def _parse_doc(path: Path, doc: Any) -> tuple[dict[str, Any], dict[str, Any]]:
    if not isinstance(doc, dict):
        raise IngestError(path, "-", "expected a JSON object with seq_ts_dict and ts_anno_dict")
    for key in ("seq_ts_dict", "ts_anno_dict"):
        if not isinstance(doc.get(key), dict):
            raise IngestError(path, key, "missing or not a JSON object")
    for seq_idx, ts in doc["seq_ts_dict"].items():
        if not isinstance(ts, list):
            raise IngestError(path, f"seq_ts_dict/{seq_idx}", "expected a list of timestamps")
    return doc["seq_ts_dict"], doc["ts_anno_dict"]


def _seq_sort_key(s: str) -> tuple[int, int, str]:
    """Numeric ids in numeric order, then anything else by text (deterministic either way)."""
    return (0, int(s), "") if s.isdigit() else (1, 0, s)


def _ints(ts: list[Any], path: Path, seq_idx: str) -> np.ndarray:
    """Integer-string timestamps (plain JSON integers are accepted too) -> int64."""
    out = np.empty(len(ts), np.int64)  # (F,)
    for i, t in enumerate(ts):
        try:
            if isinstance(t, (bool, float)) or not isinstance(t, (str, int)):
                raise TypeError
            out[i] = int(t)
        except (TypeError, ValueError, OverflowError):
            raise IngestError(path, f"seq_ts_dict/{seq_idx}",
                              f"timestamp {t!r} is not an integer string") from None
    return out


def _step(ts: list[Any], path: Path, seq_idx: str, unit: str) -> float:
    """The measured frame step (s) of one ``seq_ts_dict`` entry, NaN with fewer than two timestamps."""
    try:
        return frame_step(_to_us(np.unique(_ints(ts, path, seq_idx)), unit))
    except ValueError:
        return np.nan


def _to_us(raw: np.ndarray, unit: str) -> np.ndarray:
    if unit == "ns":
        return raw // NS_PER_US
    return raw * UNIT_US[unit]


def _annotation(a: Any) -> tuple[int, str, float, float, float] | str:
    """(inst_id, class, x, y, z) or the name of the first malformed field.  ``z`` is NaN when
    ``pos[2]`` is null (``_clean_annotations`` reports it and uses 0, as for a 2-element pos)."""
    if not isinstance(a, dict):
        return "annotation"
    inst = a.get("inst_id")
    if isinstance(inst, float) and inst.is_integer():
        inst = int(inst)
    if isinstance(inst, bool) or not isinstance(inst, int):
        return "inst_id"
    c = a.get("class")
    if not isinstance(c, str):
        return "class"
    pos = a.get("pos")
    if not isinstance(pos, list) or len(pos) < 2 or any(isinstance(v, bool) for v in pos[:3]):
        return "pos"
    try:
        x, y = float(pos[0]), float(pos[1])
        z = (np.nan if pos[2] is None else float(pos[2])) if len(pos) > 2 else 0.0
    except (TypeError, ValueError):
        return "pos"
    return inst, c, x, y, z


def _clean_annotations(ann: pd.DataFrame, path: Path, q: Quarantine) -> pd.DataFrame:
    """Quarantine bad annotation rows (one row each, first reason wins) -> schema AGENTS rows."""
    n = len(ann)
    keep = np.ones(n, bool)
    rec = ann["record"].to_numpy(dtype=object) if n else np.zeros(0, object)

    def drop(mask: np.ndarray, field: str, reasons: str | list[str]) -> None:
        """Quarantine and drop the rows of ``mask`` (a subset of the rows still kept)."""
        nonlocal keep
        q.add_many(path, field, rec[mask], reasons, "dropped_row")
        keep &= ~mask

    if n:
        xyz = ann[["x", "y", "z"]].to_numpy(dtype=np.float64)  # (N, 3)
        drop(nonfinite_rows(xyz[:, :2]), "pos", "non-finite position: NaN or inf in pos; annotation dropped")
        no_z = keep & ~np.isfinite(xyz[:, 2])
        q.add_many(path, "pos", rec[no_z], "unknown z: pos[2] is null, NaN or inf; x, y kept, z set to 0 "
                   "(as for a 2-element pos)", "kept")
        ann.loc[no_z, "z"] = 0.0
        cls = ann["cls"].to_numpy(dtype=object)
        cls = normalise_names(q, path, "class", cls, FILE_CLASSES, keep)
        ann["cls"] = cls
        unknown = keep & ~np.isin(cls, FILE_CLASSES)
        drop(unknown, "class", [f"unknown class: {c!r} (expected one of {'|'.join(FILE_CLASSES)}); "
                                f"annotation dropped" for c in cls[unknown]])
        inst = ann["inst"].to_numpy(dtype=object)  # Python ints: any size (ids beyond 64 bits stay exact)
        drop(keep & (cls == "ego") & (inst != EGO_INST_ID), "class",
             "ego class on a non-ego instance: class 'ego' but inst_id != 0; annotation dropped")
        wrong = keep & (inst == EGO_INST_ID) & (cls != "ego")
        q.add_many(path, "class", rec[wrong], [f"ego class mismatch: inst_id 0 has class {c!r}; "
                                               f"read as the ego" for c in cls[wrong]], "kept")
        dup = np.zeros(n, bool)
        kidx = np.flatnonzero(keep)
        dup[kidx] = later_duplicates(ann["sequence"].to_numpy()[kidx], ann["frame"].to_numpy()[kidx],
                                     inst[kidx])
        drop(dup, "inst_id", "duplicate annotation: instance annotated twice in one frame; repeat dropped")
    a = ann[keep].reset_index(drop=True)
    is_ego = a["inst"].to_numpy(dtype=object) == EGO_INST_ID
    return pd.DataFrame({
        "sequence": a["sequence"], "frame": a["frame"], "timestamp": a["timestamp"],
        "instance": np.where(is_ego, schema.EGO_INSTANCE, a["inst"].astype(str).to_numpy()),
        "cls": np.where(is_ego, "ego", a["cls"].to_numpy(dtype=object)),
        "category": a["cls"], "x": a["x"], "y": a["y"], "z": a["z"],
        "yaw": np.nan, "width": np.nan, "length": np.nan, "height": np.nan,
    })


def _attach_ego(frames: pd.DataFrame, agents: pd.DataFrame, path: Path, q: Quarantine) -> pd.DataFrame:
    """Ego position per frame from the ego rows; frames without one keep NaN (quarantine "kept")."""
    ego = agents[agents["instance"] == schema.EGO_INSTANCE].set_index(["sequence", "frame"])
    at = ego.reindex(pd.MultiIndex.from_arrays([frames["sequence"], frames["frame"]]))
    frames = frames.assign(ego_x=at["x"].to_numpy(), ego_y=at["y"].to_numpy(),
                           ego_z=at["z"].to_numpy(), ego_yaw=np.nan)
    missing = frames["ego_x"].isna().to_numpy()
    q.add_many(path, "ts_anno_dict", [f"{s} @ {t}" for s, t in
                                      zip(frames["sequence"][missing], frames["raw_ts"][missing])],
               "missing ego: no inst_id 0 annotation in this frame; frame kept with ego pose NaN",
               "kept")
    return frames


def _exists(p: Path, pose_of: Path | None, seq: str, q: Quarantine) -> bool:
    """``p.exists()``; a name the file system cannot hold (too long) is reported (once: when
    ``pose_of``, the annotation file, is given) and counts as absent."""
    try:
        return p.exists()
    except OSError as e:
        if pose_of is not None:
            q.add(pose_of, "seq_ts_dict", seq, f"sensor folder name impossible: {e.strerror} "
                  f"({len(str(p.parent).encode())} bytes); the sequence is read without pose and sensors",
                  "kept")
        return False


def _read_pose(path: Path, seq: str, q: Quarantine) -> tuple[dict[int, float], dict[int, tuple[list, list]]]:
    """(``{raw timestamp: ego yaw}``, ``{raw timestamp: (translation, rotation)}``) of one pose file.

    ``IngestError`` when the file as a whole is unusable (corrupt JSON, no ``poses`` object, wrong
    ``frame``); a malformed entry is one ``kept`` row (NaN pose at that timestamp)."""
    doc = load_json(path, q)
    if not isinstance(doc, dict) or not isinstance(doc.get("poses"), dict):
        raise IngestError(path, "poses", "missing or not a JSON object")
    if doc.get("frame") != POSE_FRAME:
        raise IngestError(path, "frame", f"expected {POSE_FRAME!r}, got {doc.get('frame')!r}")
    ts, rot, trans = [], [], []
    for k, entry in doc["poses"].items():
        entry = entry if isinstance(entry, dict) else {}
        r, t = entry.get("rotation"), entry.get("translation")
        bad = ("" if k.lstrip("-").isdigit() else "timestamp: not an integer string") or \
              ("" if _numbers(r, 4) else "rotation: not a quaternion [w, x, y, z] of numbers") or \
              ("" if _numbers(t, 3) else "translation: not [x, y, z] numbers")
        if bad:
            q.add(path, f"poses/{k}", f"{seq} @ {k}", f"malformed pose: {bad}; ego pose NaN at this "
                  f"timestamp", "kept")
            continue
        nonfinite = [f"{name}[{j}] = {v}" for name, vals in (("translation", t), ("rotation", r))
                     for j, v in enumerate(vals) if not np.isfinite(v)]
        if nonfinite:
            q.add(path, f"poses/{k}/{nonfinite[0].split('[')[0]}", f"{seq} @ {k}",
                  f"non-finite pose value: {', '.join(nonfinite)} at timestamp {k}; ego pose NaN at this "
                  f"timestamp", "kept")
            continue
        ts.append(int(k))
        rot.append(r)
        trans.append(t)
    quat = np.asarray(rot, dtype=np.float64).reshape(-1, 4)  # (P, 4)
    xyz = np.asarray(trans, dtype=np.float64).reshape(-1, 3)  # (P, 3)
    full = {t: (x.tolist(), r.tolist()) for t, x, r in zip(ts, xyz, quat)}
    return dict(zip(ts, yaw_from_quaternion(quat).tolist())), full


def _numbers(v: Any, n: int) -> bool:
    """Whether ``v`` is a list of ``n`` JSON numbers (not booleans)."""
    return isinstance(v, list) and len(v) == n and all(
        isinstance(x, (int, float)) and not isinstance(x, bool) for x in v)


# ------------------------------------------------------------------------------------ sensors
def _sensor_files(folder: Path, ext: str) -> dict[str, Path]:
    """``{file stem: path}`` of the ``*ext`` files of a sensor folder (empty when it is absent)."""
    if not folder.is_dir():
        return {}
    return {p.name[: -len(ext)]: p for p in sorted(folder.iterdir()) if p.name.endswith(ext)}


def _read_calibration(path: Path, seq: str, n_files: dict[str, int], q: Quarantine) -> dict[str, dict[str, Any]]:
    """CALIBRATIONS rows by sensor name of one ``calibration.json``; problems go to ``q``."""
    def drop(sensors: list[str], field: str, reason: str) -> None:
        for s in sensors:
            if n_files.get(s):
                q.add(path, field, f"{seq} {s}", f"{reason}; the sequence's {n_files[s]} {s} records are dropped",
                      "dropped_row")

    if not path.exists():
        drop(list(SENSOR_NAMES), "-", "missing calibration: no calibration.json next to the sensor files")
        return {}
    try:
        doc = load_json(path, q)
    except IngestError as e:
        drop(list(SENSOR_NAMES), "-", f"corrupt calibration JSON: {e}")
        return {}
    if not isinstance(doc, dict):
        drop(list(SENSOR_NAMES), "-", "corrupt calibration JSON: expected an object keyed by sensor")
        return {}
    for key in sorted(set(doc) - set(SENSOR_NAMES)):
        q.add(path, key, seq, f"unknown sensor key {key!r} (expected {'|'.join(SENSOR_NAMES)}); ignored", "kept")
    out = {}
    for s in SENSOR_NAMES:
        if s not in doc:
            drop([s], s, f"missing calibration record: calibration.json has no {s!r} entry")
            continue
        row = _calibration_row(doc[s], s)
        if isinstance(row, str):
            drop([s], f"{s}/{row}", f"malformed calibration: {row!r} missing or of the wrong type")
            continue
        row["calibration_id"] = f"{seq}/{s}"
        out[s] = row
    return out


def _calibration_row(entry: Any, sensor: str) -> dict[str, Any] | str:
    """A CALIBRATIONS row (without id) of one calibration.json entry, or the first bad field."""
    if not isinstance(entry, dict):
        return "-"
    modality = SENSOR_MODALITY[sensor]
    if entry.get("modality") != modality:
        return "modality"
    vals = {}
    for name, n in (("translation", 3), ("rotation", 4)):
        v = entry.get(name)
        try:
            arr = np.asarray(v, dtype=np.float64)
        except (TypeError, ValueError):
            return name
        if arr.shape != (n,) or not np.isfinite(arr).all() or (name == "rotation" and np.linalg.norm(arr) == 0):
            return name
        vals[name] = arr.tolist()
    intrinsic, width, height = [], 0, 0
    if modality == "camera":
        try:
            k = np.asarray(entry.get("intrinsic"), dtype=np.float64)
        except (TypeError, ValueError):
            return "intrinsic"
        if k.shape != (3, 3) or not np.isfinite(k).all() or k[2, 2] == 0:
            return "intrinsic"
        intrinsic = k.ravel().tolist()
        width, height = entry.get("width"), entry.get("height")
        for name, v in (("width", width), ("height", height)):
            if isinstance(v, bool) or not isinstance(v, int) or v <= 0:
                return name
    return {"sensor": sensor, "modality": modality, "translation": vals["translation"],
            "rotation": vals["rotation"], "intrinsic": intrinsic, "width": width, "height": height}


def _check_file(path: Path) -> str:
    """'' or why ``path`` cannot be a sensor file (ingest checks presence and size only: decoding,
    image size and point layout are the render stage's checks, in its quarantine.csv)."""
    try:
        st = path.stat()
    except OSError as e:  # a symbolic link loop, a broken link: named, this record only
        return f"unreadable file: {absent(path) or e.strerror}"
    if stat.S_ISDIR(st.st_mode):
        return "a folder, not a file"
    return "" if st.st_size > 0 else "empty file: 0 bytes"


SENSOR_NAMES = ("camera", "lidar")
SENSOR_MODALITY = {"camera": "camera", "lidar": "lidar"}
SENSOR_EXT = {"camera": ".jpg", "lidar": ".pcd"}
CALIBRATION_FILE = "calibration.json"


def _read_counts(docs: list[tuple[str, Path, dict, dict]]) -> ReadCounts:
    """What the files hold, for the loss budget: non-ego annotations of every ``ts_anno_dict``
    entry, and tracks (file, sequence, inst_id) over the timestamps each sequence lists."""
    rows, tracks = 0, set()
    for stem, _, seq_ts, ts_anno in docs:
        ids_of: dict[str, list[Any]] = {}
        for t, entry in ts_anno.items():
            ann = entry.get("annotations") if isinstance(entry, dict) else None
            if isinstance(ann, list):
                ids = [_inst_key(a) for a in ann]
                ids_of[t] = [i for i in ids if i != EGO_INST_ID]
                rows += len(ids_of[t])
        for idx, ts in seq_ts.items():
            for t in ts:
                tracks.update((stem, idx, i) for i in ids_of.get(str(t), ()))
    return ReadCounts(rows=rows, tracks=len(tracks))


def _inst_key(a: Any) -> Any:
    """A hashable stand-in for an annotation's ``inst_id`` (0: the ego)."""
    inst = a.get("inst_id") if isinstance(a, dict) else None
    if isinstance(inst, bool):
        return repr(inst)
    if isinstance(inst, float) and inst.is_integer():
        return int(inst)
    return inst if isinstance(inst, (int, str, float)) or inst is None else repr(inst)
