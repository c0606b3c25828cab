"""What every reader shares: the ``Tables`` it returns, quarantine, errors, timestamp checks, JSON.

A reader converts one raw on-disk format to the normalised tables of ``pvi.data.schema`` at its
boundary (``Tables``).  Data problems never end in a bare traceback and never vanish:

* a problem that makes the input unreadable (missing file, corrupt JSON, a missing field of a
  table, a timestamp that is not an integer) raises ``IngestError`` whose message names the file
  and the field;
* a problem confined to some records (NaN position, duplicate, unknown class, dangling token,
  missing sensor file, track gap, ...) is handled and recorded as one ``Quarantine`` row saying
  which file, field and record, what was wrong and what was done (``ACTIONS``), with a
  ``severity``: ``defect`` (the input is wrong: something was dropped, cut, converted or guessed)
  or ``info`` (a property of the recording the pipeline handles by design: frame and track gaps,
  jittered frame steps, sensor files that are not there).  ``ingest.strict`` fails on defects only.

Checks every reader shares (``Reader`` fields, from ``params.yaml`` ``ingest``):

* ``check_clocks``: a sequence whose measured frame step is further than
  ``sequence_dt_tolerance`` (relative) from the dataset's median step is on another clock (another
  time unit, another frame rate): it is dropped and named, instead of blocking extraction of the
  whole dataset later;
* ``check_positions``: a coordinate too large to hold to ``position_resolution_m`` in float64 is
  dropped; a row further than ``max_range_m`` from its frame's ego (from its sequence's median
  position without an ego) is dropped; a step faster than ``max_speed_mps[cls]`` is either a lone
  outlier (the next step comes back: the row is dropped) or a lost track (the track is cut: the
  rows from there on become instance ``<instance>#<k>``); an ego jump is only reported.

The loss budget (``loss_budget``, run by the ingest stage): a reader returns with its tables what
the raw files held (``ReadCounts``: non-ego annotation rows and tracks); keeping less than
``1 - ingest.max_drop_share`` of either fails the stage, naming the main causes and their fixes.

Quarantine ``reason`` strings are written ``"<kind>: <detail>"``; the part before the first colon
is the kind that ``summarise`` counts (e.g. ``"track gap: 3 missing frames (12 -> 16)"``).
"""
from __future__ import annotations

import codecs
import errno
import contextlib
import functools
import gc
import itertools
import json
import operator
import os
import re
import sys
from abc import ABC, abstractmethod
from collections.abc import Callable, Iterable, Iterator, Sequence
from dataclasses import dataclass, fields
from pathlib import Path
from typing import Any, ClassVar

import msgspec
import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq
from tqdm import tqdm

from pvi.data import schema

US_PER_S = 1_000_000
ACTIONS = ("dropped_row", "dropped_track", "dropped_sequence", "kept", "missing_file")
DEFECT, INFO = "defect", "info"
SEVERITIES = (DEFECT, INFO)
QUARANTINE_CSV = "quarantine.csv"
TRACK_CUT = "#"  # instance "<id>#<k>": the k-th piece of a track cut at an implausible jump


@dataclass(frozen=True)
class Reader(ABC):
    """One raw on-disk format.  Subclasses are dataclasses whose fields are the reader's options
    (from ``params.yaml``: ``datasets.<name>`` plus the shared ``ingest`` keys ``SHARED_OPTIONS``)."""

    name: ClassVar[str]
    frame_step_tolerance: float  # |step/dt - round(step/dt)| above this is an irregular step
    sequence_dt_tolerance: float  # |dt / dataset median dt - 1| above this: another clock, dropped
    position_resolution_m: float  # coordinates must be representable to this in float64
    max_range_m: float  # a row further than this from its frame's ego is dropped
    max_speed_mps: dict[str, float]  # per class: a faster step is an implausible jump

    @abstractmethod
    def read(self, root: str | Path) -> "Tables":
        """All tables of the dataset under ``root``."""


SHARED_OPTIONS = ("frame_step_tolerance", "sequence_dt_tolerance", "position_resolution_m",
                  "max_range_m", "max_speed_mps")  # reader options every format takes from ``ingest``


class IngestError(Exception):
    """A data problem that stops ingest; the message names the file and the field."""

    def __init__(self, file: str | Path, field: str, message: str):
        self.file = str(file)
        self.field = field
        super().__init__(f"{self.file}: field {field!r}: {message}")


# ----------------------------------------------------------------------------------------------
# Tables and quarantine
# ----------------------------------------------------------------------------------------------
@dataclass
class Tables:
    """The normalised tables of one dataset (columns and dtypes of ``pvi.data.schema``)."""

    sequences: pd.DataFrame
    frames: pd.DataFrame
    agents: pd.DataFrame
    sensors: pd.DataFrame
    calibrations: pd.DataFrame
    quarantine: pd.DataFrame

    def __post_init__(self) -> None:
        for f in fields(self):
            setattr(self, f.name, schema.conform(getattr(self, f.name), f.name))
        self.read: ReadCounts | None = None  # what the raw files held (``finish``; the loss budget)

    @classmethod
    def names(cls) -> tuple[str, ...]:
        return tuple(f.name for f in fields(cls))


class Quarantine:
    """Collects quarantine rows (file, field, record, reason, action) in the order they are found."""

    def __init__(self) -> None:
        self._parts: list[pd.DataFrame] = []
        self._n = 0

    def add(self, file: str | Path, field: str, record: str, reason: str, action: str,
            severity: str = DEFECT) -> None:
        self.add_many(file, field, [record], reason, action, severity)

    def add_many(self, file: str | Path, field: str, records: Sequence[str] | np.ndarray,
                 reason: str | Sequence[str] | np.ndarray, action: str, severity: str = DEFECT) -> None:
        """One row per record; ``reason`` is one string for all or one per record."""
        if action not in ACTIONS:
            raise ValueError(f"quarantine action {action!r} is not one of {ACTIONS}")
        if severity not in SEVERITIES:
            raise ValueError(f"quarantine severity {severity!r} is not one of {SEVERITIES}")
        n = len(records)
        if n == 0:
            return
        reasons = [reason] * n if isinstance(reason, str) else list(reason)
        if len(reasons) != n:
            raise ValueError("quarantine: one reason per record expected")
        self._parts.append(pd.DataFrame({
            "file": [str(file)] * n, "field": [field] * n,
            "record": [str(r) for r in records], "reason": reasons, "action": [action] * n,
            "severity": [severity] * n,
        }))
        self._n += n

    def __len__(self) -> int:
        return self._n

    def to_frame(self) -> pd.DataFrame:
        if not self._parts:
            return schema.empty("quarantine")
        return schema.conform(pd.concat(self._parts, ignore_index=True), "quarantine")


def reason_kind(reason: pd.Series) -> pd.Series:
    """The kind of each quarantine reason: the text before the first colon."""
    return reason.astype("string").str.split(":", n=1).str[0].str.strip()


def summarise(tables: Tables) -> dict[str, Any]:
    """Counts for the ingest log: sequences, frames, agent rows and tracks per class, dt, quarantine."""
    a, s, q = tables.agents, tables.sequences, tables.quarantine
    tracks = a[["sequence", "instance", "cls"]].drop_duplicates()
    qk = q.assign(kind=reason_kind(q["reason"])) if len(q) else q.assign(kind=pd.Series(dtype="string"))
    return {
        "sequences": int(len(s)),
        "source_splits": {str(k): int(v) for k, v in s["source_split"].value_counts().sort_index().items()},
        "frames": int(len(tables.frames)),
        "dt_s": ({"min": float(s["dt"].min()), "median": float(s["dt"].median()),
                  "max": float(s["dt"].max())} if len(s) else {}),
        "agent_rows_per_class": {str(k): int(v) for k, v in a["cls"].value_counts().sort_index().items()},
        "tracks_per_class": {str(k): int(v) for k, v in tracks["cls"].value_counts().sort_index().items()},
        "sensor_rows": int(len(tables.sensors)),
        "sensor_files_existing": int(tables.sensors["exists"].sum()),
        "calibrations": int(len(tables.calibrations)),
        "quarantine_rows": int(len(q)),
        "quarantine_defects": int((q["severity"] == DEFECT).sum()),
        "quarantine_by_reason": {f"{sev} / {act} / {kind}": int(n) for (sev, act, kind), n in
                                 qk.groupby(["severity", "action", "kind"]).size().sort_index().items()},
    }


# ----------------------------------------------------------------------------------------------
# Writing and reading the interim folder
# ----------------------------------------------------------------------------------------------
def write_tables(tables: Tables, out_dir: str | Path) -> list[Path]:
    """Write one parquet file per table (same data -> same bytes) plus ``quarantine.csv``.

    The folder is written under a temporary name and renamed over ``out_dir`` when complete
    (``schema.atomic_output``): a failure leaves an older ``out_dir`` as it was, never a mix.
    """
    out = Path(out_dir)
    names = [f"{name}.parquet" for name in Tables.names()] + [QUARANTINE_CSV]
    with schema.atomic_output(out) as tmp:
        tmp.mkdir()
        for name in Tables.names():
            table = pa.Table.from_pandas(getattr(tables, name), preserve_index=False)
            pq.write_table(table, tmp / f"{name}.parquet", compression="zstd", write_statistics=True)
        tables.quarantine.to_csv(tmp / QUARANTINE_CSV, index=False, lineterminator="\n")
    return [out / n for n in names]


def read_tables(in_dir: str | Path) -> Tables:
    """Read the tables written by ``write_tables`` (list columns come back as numpy arrays)."""
    src = Path(in_dir)
    parts = {}
    for name in Tables.names():
        path = src / f"{name}.parquet"
        if not path.exists():
            raise IngestError(path, name, "interim table not found (run the ingest stage)")
        parts[name] = pd.read_parquet(path)
    return Tables(**parts)


# ----------------------------------------------------------------------------------------------
# Timestamps and frames
# ----------------------------------------------------------------------------------------------
def frame_step(timestamps_us: np.ndarray) -> float:
    """The frame step in seconds: the median positive difference of the timestamps.

    Taken from the data, never assumed.  For an even number of differences it is the lower
    median, so one gap in a short sequence cannot inflate it (steps 0.5, 1.0 give 0.5, not 0.75).
    Raises ``ValueError`` with fewer than two distinct timestamps (the caller decides the
    fallback and says so).
    """
    ts = np.unique(np.asarray(timestamps_us, dtype=np.int64))  # (F,) sorted distinct
    if len(ts) < 2:
        raise ValueError("fewer than two distinct timestamps: the frame step cannot be measured")
    d = np.sort(np.diff(ts))  # (F-1,)
    return float(d[(len(d) - 1) // 2]) / US_PER_S


def frame_numbers(timestamps_us: np.ndarray, dt_s: float) -> tuple[np.ndarray, np.ndarray]:
    """Frame index of each timestamp (sorted, distinct) at step ``dt_s``, and each step's size.

    Every step is rounded to a whole number of frames on its own (at least 1), so timing jitter
    never accumulates and a gap in the recording leaves frame numbers out.  Returns
    ``frames (F,) int64`` and ``steps (F-1,) float`` (step / dt, for irregularity checks).
    """
    ts = np.asarray(timestamps_us, dtype=np.int64)  # (F,)
    if len(ts) == 0:
        return np.zeros(0, np.int64), np.zeros(0)
    steps = np.diff(ts) / (dt_s * US_PER_S)  # (F-1,)
    whole = np.maximum(1, np.rint(steps)).astype(np.int64)
    return np.concatenate([[0], np.cumsum(whole)]), steps


def check_frame_steps(q: Quarantine, file: str | Path, field: str, sequence: str,
                      timestamps_us: np.ndarray, frames: np.ndarray, steps: np.ndarray,
                      dt_s: float, tolerance: float, labels: np.ndarray | None = None) -> None:
    """Quarantine rows ("kept") for missing frames and for steps off the frame grid.

    ``labels`` name each timestamp in the record column (default: the microsecond timestamps).
    """
    if len(steps) == 0:
        return
    labels = timestamps_us if labels is None else labels
    jumps = np.diff(frames)  # (F-1,)
    for i in np.flatnonzero(jumps > 1):
        q.add(file, field, f"{sequence} @ {labels[i + 1]}",
              f"frame gap: {jumps[i] - 1} missing frame(s) between frames {frames[i]} and "
              f"{frames[i + 1]} (step {(timestamps_us[i + 1] - timestamps_us[i]) / US_PER_S:.6g} s, "
              f"dt {dt_s:.6g} s)", "kept", INFO)
    off = np.abs(steps - np.maximum(1, np.rint(steps))) > tolerance
    for i in np.flatnonzero(off):
        q.add(file, field, f"{sequence} @ {labels[i + 1]}",
              f"irregular frame step: {steps[i]:.3f} x dt (tolerance {tolerance}); "
              f"numbered as frame {frames[i + 1]}", "kept", INFO)


def track_gaps(agents: pd.DataFrame) -> pd.DataFrame:
    """Gaps inside tracks: rows (sequence, instance, frame_before, frame_after, missing).

    ``agents`` needs columns sequence, instance, frame.  Vectorised over all tracks.
    """
    a = agents[["sequence", "instance", "frame"]].sort_values(["sequence", "instance", "frame"],
                                                               kind="stable")
    seq = a["sequence"].to_numpy(dtype=object)
    inst = a["instance"].to_numpy(dtype=object)
    fr = a["frame"].to_numpy(dtype=np.int64)  # (N,)
    same = (seq[1:] == seq[:-1]) & (inst[1:] == inst[:-1])  # (N-1,)
    jump = np.diff(fr)
    idx = np.flatnonzero(same & (jump > 1))
    return pd.DataFrame({"sequence": seq[idx + 1], "instance": inst[idx + 1],
                         "frame_before": fr[idx], "frame_after": fr[idx + 1],
                         "missing": jump[idx] - 1})


def quarantine_track_gaps(q: Quarantine, file: str | Path, agents: pd.DataFrame) -> None:
    """One "kept" row per gap of a non-ego track (extraction masks the missing frames)."""
    gaps = track_gaps(agents[agents["instance"] != schema.EGO_INSTANCE])
    q.add_many(file, "frame", [f"{s}/{i}" for s, i in zip(gaps["sequence"], gaps["instance"])],
               [f"track gap: {m} missing frame(s) ({b} -> {e}); kept, extraction masks it"
                for m, b, e in zip(gaps["missing"], gaps["frame_before"], gaps["frame_after"])],
               "kept", INFO)


# ----------------------------------------------------------------------------------------------
# Checks every reader shares: clocks and positions
# ----------------------------------------------------------------------------------------------
def check_clocks(q: Quarantine, sequences: pd.DataFrame, files: Sequence[str | Path], field: str,
                 tolerance: float, hint: str = "") -> list[str]:
    """Sequences on another clock: quarantined (``dropped_sequence``) and returned.

    ``sequences`` has columns sequence, dt (one row per sequence, ``files`` the file of each row).
    The dataset's clock is the median step of the largest group of sequences within ``tolerance``
    (relative) of each other (ties: the shorter step); a sequence further than ``tolerance`` from
    it is on another time unit (ratio ~1000) or another frame rate.  One dataset has one frame
    step, so such a sequence cannot stay; the rest of the dataset is unaffected.
    """
    dt = sequences["dt"].to_numpy(dtype=np.float64)
    ok = np.isfinite(dt) & (dt > 0)
    if not ok.any():
        return []
    d = np.sort(dt[ok])
    counts = np.searchsorted(d, d * (1 + tolerance), "right") - np.searchsorted(d, d, "left")
    i0 = int(np.argmax(counts))  # the group [d[i0], d[i0] (1 + tol)] holding the most sequences
    clock = float(np.median(d[i0:i0 + counts[i0]]))
    off = ok & (np.abs(dt / clock - 1) > tolerance)
    dropped = []
    for i in np.flatnonzero(off):
        seq = str(sequences["sequence"].iloc[i])
        q.add(files[i], field, seq,
              f"other clock: measured frame step {dt[i]:.6g} s is {dt[i] / clock:.4g} x the dataset's "
              f"{clock:.6g} s ({int((~off & ok).sum())} of {int(ok.sum())} sequences; allowed: "
              f"ingest.sequence_dt_tolerance = {tolerance}); another time unit or frame rate?{hint} "
              f"Sequence dropped", "dropped_sequence")
        dropped.append(seq)
    return dropped


def representable_bound(resolution_m: float) -> float:
    """The magnitude from which float64 cannot hold a coordinate to ``resolution_m`` (its spacing
    there exceeds the resolution): 2^43 m (8.8e12 m) for 1 mm."""
    return float(2.0 ** (np.floor(np.log2(resolution_m)) + np.finfo(np.float64).nmant + 1))


def check_positions(q: Quarantine, file: str | Path, field: str, agents: pd.DataFrame,
                    dt_of: dict[str, float], resolution_m: float, max_range_m: float,
                    max_speed_mps: dict[str, float]) -> pd.DataFrame:
    """Plausibility of the AGENTS rows (columns sequence, frame, instance, cls, x, y, z) of one
    file: returns the rows kept, with tracks cut at implausible jumps (module docstring).

    ``dt_of``: the frame step of each sequence (s).  Vectorised over integer codes of sequence,
    instance and class; a Python loop runs only over the rows it reports.
    """
    if len(agents) == 0:
        return agents
    a = agents.reset_index(drop=True)
    unknown = sorted(set(a["cls"].astype(str).unique()) - set(max_speed_mps))
    if unknown:
        raise ValueError(f"ingest.max_speed_mps: no bound for class(es) {unknown}")
    c = _Codes(a)

    def rec(mask: np.ndarray) -> list[str]:
        return [f"{c.seq_names[s]}/{c.inst_names[i]} @ frame {f}"
                for s, i, f in zip(c.seq[mask], c.inst[mask], c.frame[mask])]

    keep = np.ones(len(a), bool)
    # 1. coordinates float64 cannot hold to the resolution (1e39 and the like)
    bound = representable_bound(resolution_m)
    xyz = a[["x", "y", "z"]].to_numpy(dtype=np.float64)  # (N, 3)
    huge = (np.abs(xyz) >= bound).any(axis=1)
    if huge.any():
        q.add_many(file, field, rec(huge), f"unrepresentable position: |coordinate| >= {bound:.3g} m cannot "
                   f"be held to ingest.position_resolution_m = {resolution_m} m; row dropped", "dropped_row")
    keep &= ~huge

    # 2. range: rows far from their frame's ego (without an ego: the sequence's median position)
    frame_key = c.seq * (int(c.frame.max(initial=0)) + 1) + c.frame  # (N,) one int per (sequence, frame)
    ego_rows = np.flatnonzero(c.is_ego & keep)
    ego_at = pd.Index(frame_key[ego_rows]).get_indexer(frame_key)  # (N,) -1: no ego in that frame
    if len(ego_rows) and not pd.Index(frame_key[ego_rows]).is_unique:
        ego_at = pd.Index(frame_key[ego_rows]).drop_duplicates().get_indexer(frame_key)  # first ego row wins
        ego_rows = ego_rows[~pd.Index(frame_key[ego_rows]).duplicated()]
    centre = np.full((len(a), 2), np.nan)
    has = ego_at >= 0
    centre[has] = xyz[ego_rows[ego_at[has]], :2]
    others = ~c.is_ego & keep
    med = pd.DataFrame(xyz[others, :2], columns=["x", "y"]).groupby(c.seq[others]).median()
    med = med.reindex(np.arange(len(c.seq_names))).to_numpy(dtype=np.float64)  # (S, 2)
    centre[~has] = med[c.seq[~has]]
    dist = np.hypot(xyz[:, 0] - centre[:, 0], xyz[:, 1] - centre[:, 1])  # (N,)
    far = keep & ~c.is_ego & (dist > max_range_m)
    if far.any():
        q.add_many(file, field, rec(far), [
            f"out of range: {d:.4g} m from the {'ego' if e else 'median position of its sequence'} "
            f"(ingest.max_range_m = {max_range_m}); row dropped" for d, e in zip(dist[far], has[far])],
            "dropped_row")
    keep &= ~far

    # 3. implausible jumps along each track
    dt_seq = np.array([dt_of.get(s, np.nan) for s in c.seq_names], dtype=np.float64)  # (S,)
    speed_cls = np.array([max_speed_mps[k] for k in c.cls_names], dtype=np.float64)  # (K,)
    new_inst = _cut_jumps(q, file, field, c, np.flatnonzero(keep), xyz[:, :2], dt_seq[c.seq],
                          speed_cls[c.cls])
    if new_inst is not None:  # spikes dropped or tracks cut
        a = a.assign(instance=new_inst)
        keep &= a["instance"].notna().to_numpy()
    return a[keep].reset_index(drop=True)


class _Codes:
    """Integer codes of the agents table's sequence, instance and class columns (and names)."""

    def __init__(self, a: pd.DataFrame) -> None:
        self.seq, self.seq_names = pd.factorize(a["sequence"])
        self.inst, self.inst_names = pd.factorize(a["instance"])
        self.cls, self.cls_names = pd.factorize(a["cls"].astype(str))
        self.seq_names = np.asarray(self.seq_names, dtype=object)
        self.inst_names = np.asarray(self.inst_names, dtype=object)
        self.frame = a["frame"].to_numpy(dtype=np.int64)
        self.is_ego = self.inst == (int(np.flatnonzero(self.inst_names == schema.EGO_INSTANCE)[0])
                                    if (self.inst_names == schema.EGO_INSTANCE).any() else -1)


def _cut_jumps(q: Quarantine, file: str | Path, field: str, c: _Codes, rows_in: np.ndarray, xy: np.ndarray,
               dt: np.ndarray, bound: np.ndarray) -> pd.Series | None:
    """New instance ids of all rows of the table (NA: not among ``rows_in``, or a lone outlier,
    dropped), None when no row is dropped or renamed; ``xy``, ``dt`` (s), ``bound`` (m/s) per row.
    See the module docstring."""
    order = rows_in[np.lexsort((c.frame[rows_in], c.inst[rows_in], c.seq[rows_in]))]  # by track, then frame
    track = c.seq[order].astype(np.int64) * (len(c.inst_names) + 1) + c.inst[order]
    p, f, ego = xy[order], c.frame[order], c.is_ego[order]
    lim = bound[order] * dt[order]  # (N,) metres per frame at the bound

    def steps(r: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Per step r[k] -> r[k+1]: same track, distance, frames elapsed, too fast."""
        same = track[r[1:]] == track[r[:-1]]
        d = np.hypot(*(p[r[1:]] - p[r[:-1]]).T)
        n = f[r[1:]] - f[r[:-1]]
        return same, d, n, same & (d > lim[r[1:]] * n)

    def why(i: int, d: float, n: int) -> tuple[str, str]:
        r = order[i]
        name = c.cls_names[c.cls[r]]
        return (f"{c.seq_names[c.seq[r]]}/{c.inst_names[c.inst[r]]} @ frame {f[i]}",
                f"{d:.4g} m in {n * dt[r]:.3g} s ({d / (n * dt[r]):.4g} m/s > ingest.max_speed_mps.{name} = "
                f"{bound[r]:g})")

    rows = np.arange(len(order))
    same, d, n, fast = steps(rows)
    # a lone outlier: too fast into it and out of it, while skipping it is plausible
    spike = np.zeros(len(rows), bool)
    if len(rows) > 2:
        skip = np.hypot(*(p[2:] - p[:-2]).T) <= lim[2:] * (f[2:] - f[:-2])
        spike[1:-1] = fast[:-1] & fast[1:] & skip & ~ego[1:-1]
    for i in np.flatnonzero(spike):
        record, detail = why(i, d[i - 1], n[i - 1])
        q.add(file, field, record, f"implausible jump: {detail} and back; this row dropped", "dropped_row")
    rows = rows[~spike]
    same, d, n, fast = steps(rows)
    cut = np.zeros(len(rows), np.int64)  # 1 where a new piece of the track starts
    for k in np.flatnonzero(fast):
        record, detail = why(rows[k + 1], d[k], n[k])
        if ego[rows[k + 1]]:
            q.add(file, field, record, f"implausible ego jump: {detail}; kept", "kept")
        else:
            cut[k + 1] = 1
    if not spike.any() and not cut.any():
        return None
    csum = np.cumsum(cut)
    start = np.r_[True, ~same]
    pieces = csum - np.maximum.accumulate(np.where(start, csum - cut, 0))  # cuts so far within the track
    inst = c.inst_names[c.inst]  # (all rows,) object
    out = np.full(len(inst), None, dtype=object)
    kept = order[rows]
    out[kept] = inst[kept]
    for k in np.flatnonzero(cut):
        record, detail = why(rows[k], d[k - 1], n[k - 1])
        r = kept[k]
        q.add(file, field, record, f"implausible jump: {detail}; the track is cut: rows from here on are "
              f"instance {f'{inst[r]}{TRACK_CUT}{pieces[k]}'!r}", "kept")
    cut_rows = pieces > 0
    out[kept[cut_rows]] = [f"{inst[r]}{TRACK_CUT}{m}" for r, m in zip(kept[cut_rows], pieces[cut_rows])]
    return pd.Series(pd.array(out, dtype="string"))


def later_duplicates(*keys: np.ndarray | pd.Series) -> np.ndarray:
    """Mask of rows whose key tuple already occurred earlier (the first occurrence is kept)."""
    return pd.DataFrame({f"k{i}": np.asarray(k) for i, k in enumerate(keys)}).duplicated().to_numpy()


def first_unsorted(values: np.ndarray) -> int:
    """Index of the first value smaller than its predecessor, or -1 when sorted."""
    bad = np.flatnonzero(np.diff(np.asarray(values)) < 0)
    return int(bad[0] + 1) if len(bad) else -1


def nonfinite_rows(arr: np.ndarray) -> np.ndarray:
    """Rows of an (N, k) float array holding NaN or inf."""
    return ~np.isfinite(arr).all(axis=1)


def float_matrix(values: list[Any], width: int) -> tuple[np.ndarray, np.ndarray]:
    """Lists of numbers -> ``(N, width) float64`` plus a ``(N,)`` mask of malformed rows.

    A row is malformed when it is not a list of at least ``width`` numbers (``true`` / ``false``
    are not numbers, although numpy would read them as 1 / 0); its values are NaN.  ``null``
    becomes NaN (caught by the caller's finiteness check).  Extra entries are ignored.
    """
    n = len(values)
    try:
        arr = np.asarray(values, dtype=np.float64)
        if arr.ndim == 2 and arr.shape[1] >= width and not _has_bool(values):
            return np.ascontiguousarray(arr[:, :width]), np.zeros(n, bool)
        if n == 0:
            return np.zeros((0, width)), np.zeros(0, bool)
    except (ValueError, TypeError):
        pass
    out = np.full((n, width), np.nan)  # (N, width)
    bad = np.zeros(n, bool)
    for i, v in enumerate(values):
        try:
            if any(isinstance(x, bool) for x in v):
                raise TypeError
            row = [float(x) if x is not None else np.nan for x in v]
        except (TypeError, ValueError):
            bad[i] = True
            continue
        if len(row) < width:
            bad[i] = True
        else:
            out[i] = row[:width]
    return out, bad


def _has_bool(values: list[Any]) -> bool:
    """Whether any entry of the lists ``values`` is a JSON ``true`` / ``false``."""
    return bool in set(map(type, itertools.chain.from_iterable(values)))  # bool has no subclasses


def yaw_from_quaternion(q: np.ndarray) -> np.ndarray:
    """Heading about +z (rad, from +x towards +y) of (N, 4) quaternions w, x, y, z."""
    w, x, y, z = q[:, 0], q[:, 1], q[:, 2], q[:, 3]
    return np.arctan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))


def files_exist(root: str | Path, rel_paths: Iterable[str]) -> np.ndarray:
    """Whether each path (relative to ``root``) is an existing file; one listing per folder."""
    root = Path(root)
    paths = list(rel_paths)
    listing: dict[str, set[str]] = {}
    out = np.zeros(len(paths), bool)
    for i, p in enumerate(paths):
        folder, _, name = p.rpartition("/")
        if folder not in listing:
            d = root / folder
            try:
                listing[folder] = {e.name for e in os.scandir(d) if e.is_file()}
            except OSError:  # missing, not a folder, or a name the file system cannot hold
                listing[folder] = set()
        out[i] = name in listing[folder]
    return out


# ----------------------------------------------------------------------------------------------
# JSON
# ----------------------------------------------------------------------------------------------
def _parse_json(data: bytes | bytearray | memoryview) -> Any:
    """JSON text -> Python objects, as ``json.loads`` reads it: msgspec, which gives the same
    values (integers of any size exact, like the standard library; orjson makes integers beyond
    64 bits floats: 2**64 + 5 -> 1.8446744073709552e19), and the standard library for what
    msgspec rejects: NaN / Infinity literals, numbers beyond the float range (1e400 -> inf),
    lone surrogates, and invalid text (whose ``JSONDecodeError`` / ``UnicodeDecodeError`` the
    callers report or, for a chunk cut inside a string, read on: msgspec's own UnicodeDecodeError
    gives the byte's offset within its string, the standard library's within the text)."""
    try:
        return msgspec.json.decode(data)
    except RecursionError:
        raise JsonTooDeep from None
    except (msgspec.MsgspecError, UnicodeDecodeError):
        pass
    try:
        return json.loads(bytes(data))
    except RecursionError:  # the standard library recurses per level too
        raise JsonTooDeep from None


class JsonTooDeep(Exception):
    """JSON nested deeper than the parsers can follow (Python's recursion limit, about 1000
    levels; the formats read here nest at most 5).  Raised instead of a ``RecursionError``."""


TOO_DEEP = (f"JSON nested deeper than {sys.getrecursionlimit()} levels (arrays / objects inside "
            f"each other; these formats nest at most 5): not a file of this format, or a damaged one")


def _line_at(path: Path, offset: int) -> int:
    """1-based line number of byte ``offset`` of a file (read in blocks: error path only)."""
    lines, done, block = 1, 0, 1 << 24
    with open(path, "rb") as f:
        while done < offset:
            data = f.read(min(block, offset - done))
            if not data:
                break
            lines += data.count(b"\n")
            done += len(data)
    return lines


def load_json(path: str | Path, q: "Quarantine | None" = None) -> Any:
    """Parse one JSON file; a missing, unreadable or corrupt file raises ``IngestError`` with the
    cause (``read_error``) or the line.  A UTF-8 byte order mark is ignored (RFC 8259 allows a
    parser to); UTF-16 / UTF-32 text is an ``IngestError`` saying so.  With ``q``, a key that
    appears twice in one object (whose earlier value the parsers drop without a word) is one
    ``kept`` defect row per key naming it (``duplicate_keys``)."""
    path = Path(path)
    try:
        data = path.read_bytes()
    except OSError as e:
        raise read_error(path, e) from None
    start = _text_start(data, path)
    view = memoryview(data)[start:]
    try:
        doc = _parse_json(view)
    except json.JSONDecodeError as e:
        raise IngestError(path, "-", f"invalid or truncated JSON at line {e.lineno} column "
                                     f"{e.colno}: {e.msg}") from None
    except UnicodeDecodeError as e:
        raise _not_utf8(path, start + e.start) from None
    except JsonTooDeep:
        raise IngestError(path, "-", TOO_DEEP) from None
    if q is not None:
        for key, n in duplicate_keys(view, doc).items():
            q.add(path, str(key), f"{key} x{n}", f"duplicate key: {key!r} appears {n} times in one JSON "
                  f"object; only its last value is read (the parsers drop the earlier ones): fix the file",
                  "kept")
    return doc


_BOMS = ((b"\x00\x00\xfe\xff", "UTF-32-BE"), (b"\xff\xfe\x00\x00", "UTF-32-LE"),
         (b"\xfe\xff", "UTF-16-BE"), (b"\xff\xfe", "UTF-16-LE"))
UTF8_BOM = codecs.BOM_UTF8


def _text_start(data: bytes | bytearray, path: Path) -> int:
    """Offset of the JSON text: 3 after a UTF-8 byte order mark, else 0; ``IngestError`` for
    UTF-16 / UTF-32 text (a byte order mark, or NUL bytes among the first characters)."""
    if data[:3] == UTF8_BOM:
        return 3
    head = bytes(data[:4])
    enc = next((name for bom, name in _BOMS if head.startswith(bom)), None)
    if enc is None and len(head) >= 2 and b"\x00" in head:
        enc = "UTF-16 or UTF-32 (NUL bytes at the start)"
    if enc is not None:
        raise IngestError(path, "-", f"{enc} text; JSON files must be UTF-8 (RFC 8259): convert it, "
                                     f"e.g. iconv -f UTF-16 -t UTF-8 {path.name} > utf8_{path.name}")
    return 0


def read_error(path: str | Path, e: OSError) -> IngestError:
    """The ``IngestError`` for a file that cannot be read, naming the cause: a symbolic link loop,
    a broken link, a folder where a file is expected, a permission, or the system's message."""
    path = Path(getattr(e, "filename", None) or path)
    if e.errno == errno.ELOOP:
        why = "symbolic link loop (the link points back at itself): cannot be read"
    elif isinstance(e, FileNotFoundError):
        why = f"broken symbolic link (-> {os.readlink(path)})" if path.is_symlink() else "file not found"
    elif isinstance(e, IsADirectoryError):
        why = "is a folder, expected a file"
    elif isinstance(e, PermissionError):
        why = "permission denied: the file cannot be read (check its mode and owner)"
    else:
        why = f"cannot be read: {e.strerror or e}"
    return IngestError(path, "-", why)


def absent(path: str | Path) -> str:
    """Why ``path`` is not an existing file or folder ('' when it is one): 'file not found', a
    broken symbolic link, a symbolic link loop (``Path.exists`` is False for both)."""
    path = Path(path)
    try:
        os.stat(path)
        return ""
    except OSError as e:
        return str(read_error(path, e)).split(": ", 2)[-1]


def duplicate_keys(data: bytes | memoryview, doc: Any) -> dict[str, int]:
    """``{key: times}`` of the keys that appear more than once in one object of the JSON text
    ``data`` (``doc``: its parsed value).  Fast path: the number of ':' in the text (pairs, plus
    any inside strings) equals the number of pairs ``doc`` holds only when no key was repeated;
    only otherwise is the text parsed again keeping every pair (no recursion of ours)."""
    if bytes(data).count(b":") == _count_pairs(doc):
        return {}
    found: dict[str, int] = {}

    def pairs(kv: list[tuple[str, Any]]) -> dict[str, Any]:
        d = dict(kv)
        if len(d) != len(kv):
            seen: dict[str, int] = {}
            for k, _ in kv:
                seen[k] = seen.get(k, 0) + 1
            for k, n in seen.items():
                if n > 1:
                    found[k] = max(found.get(k, 0), n)
        return d

    try:
        json.loads(bytes(data), object_pairs_hook=pairs)
    except (ValueError, RecursionError):  # (parsed once already: cannot happen)
        return found
    return found


def _count_pairs(doc: Any) -> int:
    """Key-value pairs of all objects in ``doc``, level by level (no recursion)."""
    n, level = 0, [doc]
    while level:
        dicts = [o for o in level if type(o) is dict]
        # a list is looked into when its first item is a container: lists of numbers are skipped
        # at one look (a container after a number there is not counted: the slow path, still exact)
        lists = [o for o in level if type(o) is list and o and type(o[0]) in _CONTAINERS]
        n += sum(map(len, dicts))
        level = [v for v in itertools.chain(itertools.chain.from_iterable(map(dict.values, dicts)),
                                            itertools.chain.from_iterable(lists))
                 if type(v) in _CONTAINERS]
    return n


_CONTAINERS = frozenset((dict, list))


def _not_utf8(path: Path, offset: int) -> IngestError:
    """The error for a byte at file ``offset`` that is not UTF-8 (JSON text is UTF-8: RFC 8259)."""
    return IngestError(path, "-", f"not UTF-8 text: invalid byte at offset {offset} (line "
                                  f"{_line_at(path, offset)}); JSON files must be UTF-8")


_BOUNDARY = re.compile(rb"\}\s*,\s*\{")
_WS = b" \t\r\n"
_EDGE = 4096  # bytes read at each end of a file to check its brackets


def _check_array_edges(f: Any, size: int, path: Path) -> int:
    """Offset of the opening '['; ``IngestError`` unless the file is ``[ ... ]``."""
    head = f.read(min(size, _EDGE))
    bom = _text_start(head, path)  # a UTF-8 byte order mark is skipped, UTF-16 / 32 an error
    start = bom + len(head[bom:]) - len(head[bom:].lstrip(_WS))
    if start >= len(head) or head[start] != ord("["):
        raise IngestError(path, "-", "expected a JSON array of records (file does not start with '[')")
    f.seek(max(0, size - _EDGE))
    if not f.read().rstrip(_WS).endswith(b"]"):
        raise IngestError(path, "-", "truncated or invalid JSON: the array is not closed with ']'")
    f.seek(start)
    return start


def _parse_prefix(buf: bytearray, end: int) -> Any:
    """Parse ``buf[:end]`` without copying (a memoryview)."""
    view = memoryview(buf)[:end]
    try:
        return _parse_json(view)
    finally:
        view.release()


@dataclass(frozen=True)
class RecordFilter:
    """Which records of a JSON array ``iter_json_records`` materialises.

    ``select(values, path, offset)`` gets the value of ``field`` in every record of a chunk
    (``offset``: the file's index of the chunk's first record) and returns one bool per record; it
    checks the values itself (raising ``IngestError``).  ``kind`` is the type every value has in a
    well-formed file (``bool``, ``str``): chunks where it holds are probed without building the
    other records (msgspec); any other chunk is parsed whole and ``select`` sees its values as
    they are, so a malformed record meets the same checks and messages either way.
    """

    field: str
    kind: type
    select: Callable[[list[Any], Path, int], Any]

    def probe(self, data: memoryview) -> list[Any]:
        """The ``field`` of each record (msgspec; raises ``msgspec.MsgspecError`` unless every
        record is an object holding ``field`` of type ``kind``)."""
        return list(map(operator.attrgetter(self.field), _decoder(self.field, self.kind).decode(data)))


@functools.cache
def _decoder(field: str, kind: type) -> msgspec.json.Decoder:
    probe = msgspec.defstruct("Probe", [(field, kind)])
    return msgspec.json.Decoder(list[probe])  # type: ignore[valid-type]


_RAW_RECORDS = msgspec.json.Decoder(list[msgspec.Raw])


@dataclass
class JsonChunk:
    """One chunk of a JSON array: ``n`` records, of which the selected ones are ``records`` (as
    parsed) or, where the typed path decoded them, ``columns`` (field -> values of the selected
    records)."""

    n: int
    records: list[Any] | None = None
    columns: dict[str, list[Any]] | None = None

    def column(self, field: str, path: str | Path, offset: int) -> list[Any]:
        """The values of ``field`` in the selected records (``column`` of the records)."""
        if self.columns is not None:
            return self.columns[field]
        return column(self.records or [], field, path, offset)


@functools.cache
def _typed_decoder(shape: tuple[tuple[str, Any], ...]) -> msgspec.json.Decoder:
    return msgspec.json.Decoder(list[msgspec.defstruct("Record", list(shape))])  # type: ignore[misc]


def _typed_columns(data: bytes | memoryview, shape: tuple[tuple[str, Any], ...]) -> tuple[dict[str, list[Any]], int]:
    """Columns of the ``shape`` fields (msgspec; raises ``msgspec.MsgspecError`` unless every
    record holds every field with its type) and the number of records."""
    recs = _typed_decoder(shape).decode(data)
    return {f: list(map(operator.attrgetter(f), recs)) for f, _ in shape}, len(recs)


def _decode_chunk(buf: bytearray, end: int, keep: RecordFilter | None,
                  shape: tuple[tuple[str, Any], ...] | None, path: Path, offset: int) -> JsonChunk:
    """The records of ``buf[:end]`` that ``keep`` selects (all without it).

    They are the ones ``_parse_json`` of the whole chunk gives (the exact path).  msgspec takes
    over where it is sure to give the same values: ``keep`` is probed without building the other
    records, and with ``shape`` (field -> type, e.g. ``str``, ``list[float]``) only those fields
    are decoded, straight into columns.  A chunk that does not fit (a record that is not an
    object, a missing field, a value of another type, NaN literals ...) takes the exact path, so
    its errors and values stay the same.  So does a chunk with bad UTF-8 (msgspec does not check
    the fields it skips; the exact path rejects it).
    """
    view = memoryview(buf)[:end]
    data: bytes | memoryview = view
    try:
        sure = buf.isascii() or _valid_utf8(view)
        values = None
        if sure and keep is not None:
            try:
                values = keep.probe(view)
            except (msgspec.MsgspecError, RecursionError):
                sure = False  # not well-formed in the probe's sense
        if values is not None:
            mask = np.asarray(keep.select(values, path, offset), dtype=bool)  # type: ignore[union-attr]
            if not mask.all():
                raws = _RAW_RECORDS.decode(view)
                data = b"[" + b",".join([raws[i] for i in np.flatnonzero(mask)]) + b"]"
                del raws  # they point into buf, which the caller resizes
            if shape is None:
                return JsonChunk(len(values), records=_parse_json(data))
        if sure and shape is not None:
            try:
                cols, n = _typed_columns(data, shape)
                return JsonChunk(len(values) if values is not None else n, columns=cols)
            except (msgspec.MsgspecError, RecursionError):
                pass
        recs = _parse_json(view)  # JSONDecodeError: the caller reads on
        if keep is None:
            return JsonChunk(len(recs), records=recs)
        mask = keep.select(column(recs, keep.field, path, offset), path, offset)
        return JsonChunk(len(recs), records=[r for r, k in zip(recs, mask) if k])
    finally:
        del data
        view.release()


def _valid_utf8(data: memoryview) -> bool:
    try:
        codecs.utf_8_decode(data, "strict", True)
    except UnicodeDecodeError:
        return False
    return True


def iter_json_array(path: str | Path, chunk_bytes: int, progress: bool = True) -> Iterator[list[Any]]:
    """Records of a JSON array file, in chunks of about ``chunk_bytes``, to bound peak memory.

    The file is read block by block; each block is cut after its last record (a ``}`` followed by
    ``, {``) and parsed in place.  A cut that fell inside a string makes that piece fail to parse
    (its string is unterminated) and the piece then grows by the next block, so the result always
    equals ``json.load`` of the whole file.  Raises ``IngestError`` for a missing, empty,
    truncated or invalid file (with the line of the problem).
    """
    for chunk in iter_json_records(path, chunk_bytes, progress=progress):
        yield chunk.records or []


def iter_json_records(path: str | Path, chunk_bytes: int, keep: RecordFilter | None = None,
                      shape: dict[str, Any] | None = None, progress: bool = True) -> Iterator[JsonChunk]:
    """``iter_json_array`` that builds only the records ``keep`` selects (all without it) and, with
    ``shape`` (field -> msgspec type), only those fields where every record has them in that type
    (``_decode_chunk``).  The whole file is still checked to be valid JSON, with the same errors."""
    path = Path(path)
    try:
        f = open(path, "rb")  # a folder: IsADirectoryError
    except OSError as e:
        raise read_error(path, e) from None
    typed = tuple(shape.items()) if shape is not None else None

    def parse(buf: bytearray, end: int, offset: int) -> JsonChunk:
        """``buf[:end]`` (``buf[0]`` at file offset ``base``) as a chunk; bytes that are not UTF-8
        are an ``IngestError`` (a cut after a '}' never splits a multi-byte character)."""
        try:
            if keep is None and typed is None:
                recs = _parse_prefix(buf, end)
                return JsonChunk(len(recs), records=recs)
            return _decode_chunk(buf, end, keep, typed, path, offset)
        except UnicodeDecodeError as e:
            raise _not_utf8(path, base + e.start) from None
        except JsonTooDeep:
            raise IngestError(path, "-", f"record {offset} or after: {TOO_DEEP}") from None

    offset = 0  # records before the pending piece
    with f:
        size = os.fstat(f.fileno()).st_size
        if size == 0:
            raise IngestError(path, "-", "empty file, expected a JSON array of records")
        base = _check_array_edges(f, size, path)  # file offset of pending[0], always a '['
        pending = bytearray()
        bar = tqdm(total=size, unit="B", unit_scale=True, desc=path.name, leave=False,
                   disable=not progress or size < chunk_bytes)
        while True:
            block = f.read(chunk_bytes)
            bar.update(len(block))
            pending += block
            if not block:  # the rest: '[' records ']'
                end = len(pending.rstrip(_WS))
                try:
                    piece = parse(pending, end, offset)
                except json.JSONDecodeError as e:
                    raise IngestError(path, "-", f"invalid or truncated JSON near line "
                                                 f"{_line_at(path, base + e.pos)}: {e.msg}") from None
                bar.close()
                yield piece
                return
            j = len(pending)
            while (j := pending.rfind(b"}", 1, j)) >= 0 and not _BOUNDARY.match(pending, j):
                pass
            if j < 0:
                continue  # no complete record yet
            m = _BOUNDARY.match(pending, j)
            saved, pending[j + 1] = pending[j + 1], ord("]")  # '[' records ']' in place
            try:
                piece = parse(pending, j + 2, offset)
            except json.JSONDecodeError:
                pending[j + 1] = saved
                continue  # the cut was inside a string (or the data is bad): read on
            yield piece
            offset += piece.n
            del piece
            cut = m.end() - 1  # the next record's '{'
            base += cut - 1
            pending[: cut - 1] = b""
            pending[0] = ord("[")


@contextlib.contextmanager
def gc_paused() -> Iterator[None]:
    """Pause Python's cyclic garbage collector (restored after).  Parsing builds millions of lists
    and dicts, none in a cycle (reference counting frees them); each burst of allocations would
    start a collection that walks all of them: 29% of the old nuScenes reader's CPU time at
    v1.0-trainval size (docs/performance.md#nuscenes-ingest-at-v10-trainval-size-benchingest_nuscenespy)."""
    enabled = gc.isenabled()
    gc.disable()
    try:
        yield
    finally:
        if enabled:
            gc.enable()


def column(records: list[Any], field: str, path: str | Path, offset: int = 0) -> list[Any]:
    """``[r[field] for r in records]``; a missing field or a non-object raises ``IngestError``."""
    try:
        return [r[field] for r in records]
    except (KeyError, TypeError):
        for i, r in enumerate(records):
            if not isinstance(r, dict):
                raise IngestError(path, field, f"record {offset + i} is not a JSON object") from None
            if field not in r:
                raise IngestError(path, field, f"missing in record {offset + i} "
                                               f"(token {r.get('token')!r})") from None
        raise


_INT64 = np.iinfo(np.int64)


def int_column(values: list[Any], field: str, path: str | Path) -> np.ndarray:
    """Integers (e.g. timestamps) as int64; anything else, or an integer outside int64 (which
    NumPy would hold as uint64 and wrap, or as objects), raises ``IngestError``."""
    try:
        arr = np.asarray(values)
        if len(arr) and (arr.dtype.kind not in "iu" or (arr.dtype.kind == "u" and arr.max() > _INT64.max)):
            raise TypeError
        return arr.astype(np.int64)
    except (TypeError, ValueError, OverflowError):
        for i, v in enumerate(values):
            if isinstance(v, bool) or not isinstance(v, int):
                raise IngestError(path, field, f"record {i}: expected an integer, got {v!r}") from None
            if not _INT64.min <= v <= _INT64.max:
                raise IngestError(path, field, f"record {i}: integer {v} is outside the 64-bit range "
                                               f"[{_INT64.min}, {_INT64.max}]") from None
        raise


def str_column(values: list[Any], field: str, path: str | Path) -> pa.Array:
    """Strings as a pyarrow string array; anything else raises ``IngestError``."""
    try:
        return pa.array(values, type=pa.string())
    except (pa.ArrowInvalid, pa.ArrowTypeError):
        for i, v in enumerate(values):
            if not isinstance(v, str):
                raise IngestError(path, field, f"record {i}: expected a string, got {v!r}") from None
        raise


def lookup(values: pa.Array | pa.ChunkedArray, keys: pa.Array | pa.ChunkedArray) -> np.ndarray:
    """Row index of each value in ``keys`` (first occurrence), -1 where absent. Vectorised."""
    idx = pc.index_in(values, value_set=keys)
    return pc.fill_null(idx, -1).to_numpy(zero_copy_only=False).astype(np.int64)


# ----------------------------------------------------------------------------------------------
# Finishing
# ----------------------------------------------------------------------------------------------
SORT_KEYS = {
    "sequences": ["sequence"],
    "frames": ["sequence", "frame"],
    "agents": ["sequence", "frame", "instance"],
    "sensors": ["sequence", "frame", "sensor", "path"],
    "calibrations": ["calibration_id"],
}


def sort_table(df: pd.DataFrame, keys: Sequence[str]) -> pd.DataFrame:
    """Rows in the order of ``keys`` (strings by code point), so the output never depends on the
    order of the raw files.  Vectorised (``np.lexsort`` over factorised codes)."""
    if len(df) < 2:
        return df.reset_index(drop=True)
    codes = []
    for k in reversed(keys):  # lexsort: last key is primary
        col = df[k]
        if col.dtype.kind in "iufb":
            codes.append(col.to_numpy())
        else:
            codes.append(pd.factorize(col, sort=True)[0])
    order = np.lexsort(codes)
    return df.iloc[order].reset_index(drop=True)


def finish(q: Quarantine, read: ReadCounts | None = None, **tables: pd.DataFrame) -> Tables:
    """Conform and sort the five data tables and attach the quarantine (kept in finding order) and
    what the raw files held (``read``, for ``loss_budget``)."""
    out = {name: sort_table(schema.conform(df, name), SORT_KEYS[name]) for name, df in tables.items()}
    t = Tables(quarantine=q.to_frame(), **out)
    t.read = read
    return t


def normalise_names(q: Quarantine, file: str | Path, field: str, names: np.ndarray,
                    known: Sequence[str], mask: np.ndarray | None = None) -> np.ndarray:
    """``names`` with each one that is not in ``known`` but is after stripping white space and
    case-folding (``' ped'``, ``'PED'``, ``'bike\\n'``) replaced by that name; one ``kept`` info row
    per spelling read that way, with its count.  ``mask``: the rows to look at (default all)."""
    names = np.asarray(names, dtype=object)
    look = np.ones(len(names), bool) if mask is None else np.asarray(mask, bool)
    odd = look & ~np.isin(names, list(known))
    if not odd.any():
        return names
    out = names.copy()
    spellings, counts = np.unique(names[odd].astype(str), return_counts=True)
    known_set = set(known)
    for raw, n in zip(spellings.tolist(), counts.tolist()):
        norm = raw.strip().casefold()
        if norm in known_set:
            out[odd & (names == raw)] = norm
            q.add(file, field, repr(raw), f"normalised name: {raw!r} read as {norm!r} (white space / "
                  f"case) in {n} record(s)", "kept", INFO)
    return out


# ----------------------------------------------------------------------------------------------
# The loss budget
# ----------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class ReadCounts:
    """What a reader found in the raw files, before anything was dropped (``Tables.read``):
    non-ego annotation records and tracks, and of those kept the ones whose class is only a guess
    (an unknown nuScenes category read by its prefix: not what they are, e.g. no pedestrian)."""

    rows: int
    tracks: int
    unclassified_rows: int = 0
    unclassified_tracks: int = 0


# The fix of each common cause of loss (quarantine reason kind), for the budget's message.
FIXES = {
    "unknown category": "a renamed or misspelt category: map it to its official name in "
                        "datasets.nuscenes.category_map",
    "unknown class": "class names must be ego|ped|bike: fix the spelling in the file",
    "non-finite position": "positions are NaN / inf / not numbers: re-export the annotations",
    "malformed annotation": "annotations lack fields or hold the wrong types: check the export",
    "other clock": "sequences on another time unit or frame rate: set datasets.<dataset>.timestamp_unit "
                   "(ETH/UCY: ingest.ethucy.frame_period_overrides)",
    "out of range": "positions far from the ego: annotations in another frame or unit? "
                    "(bound: ingest.max_range_m)",
    "implausible jump": "positions jump faster than ingest.max_speed_mps: another unit, or lost tracks",
    "unreferenced timestamp": "ts_anno_dict holds frames seq_ts_dict does not list: an incomplete file?",
    "dangling token": "the tables do not belong together (tables of another version or export?)",
    "duplicate annotation": "instances listed twice per frame: check the export",
    "duplicate key": "a key appears twice in one JSON object: remove the repeat",
    "shared timestamps": "sequences list the same frames: check seq_ts_dict",
    "empty file": "files without data: re-export them",
}


def loss_budget(tables: Tables, max_share: float) -> str:
    """'' when what ``tables`` keep is within ``max_share`` of what the reader read (non-ego
    annotation rows and tracks, ``Tables.read``); else the message: both shares, and the main
    causes (defect quarantine kinds with their counts, an example and the fix)."""
    r = getattr(tables, "read", None)
    if r is None or (r.rows == 0 and r.tracks == 0):
        return ""
    a = tables.agents[tables.agents["instance"] != schema.EGO_INSTANCE]
    base = a["instance"].astype(str).str.split(TRACK_CUT, n=1).str[0]  # a cut track is one track read
    kept_rows = len(a) - r.unclassified_rows
    kept_tracks = len(pd.DataFrame({"s": a["sequence"].to_numpy(), "i": base.to_numpy()}).drop_duplicates()) \
        - r.unclassified_tracks
    lost = {"annotation rows": (r.rows, kept_rows), "tracks": (r.tracks, kept_tracks)}
    over = {k: (n, kept) for k, (n, kept) in lost.items() if n and (n - kept) / n > max_share}
    if not over:
        return ""
    lines = ["loss budget exceeded: kept " + ", ".join(
        f"{max(kept, 0)} of {n} {k} ({(n - kept) / n:.1%} lost)" for k, (n, kept) in lost.items() if n)
        + f"; allowed: ingest.max_drop_share = {max_share:g}"]
    q = tables.quarantine
    d = q[q["severity"] == DEFECT]
    if len(d):
        d = d.assign(kind=reason_kind(d["reason"]))
        lines.append("  main causes (quarantine rows of severity defect, by kind):")
        for kind, g in sorted(d.groupby("kind", sort=True), key=lambda kg: -len(kg[1]))[:6]:
            ex = g.iloc[0]
            lines.append(f"    {len(g):8d}  {kind} ({', '.join(sorted(set(g['action'])))}), e.g. {ex['file']} | "
                         f"{ex['field']} | {ex['record']}: {ex['reason']}")
            lines.append(f"              fix: {FIXES.get(kind, 'see these rows in the quarantine')}")
    else:
        lines.append("  no quarantine row of severity defect explains it")
    lines.append("  no tables were written; fix the input, or raise ingest.max_drop_share to accept the loss")
    return "\n".join(lines)
