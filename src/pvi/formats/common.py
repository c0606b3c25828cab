"""What every reader shares: the ``Tables`` it returns, quarantine, errors, timestamp checks, JSON.

A reader converts one raw on-disk format to the normalised tables of ``pvi.data.schema`` at its
boundary (``Tables``).  Data problems never end in a bare traceback and never vanish:

* a problem that makes the input unreadable (missing file, corrupt JSON, a missing field of a
  table, a timestamp that is not an integer) raises ``IngestError`` whose message names the file
  and the field;
* a problem confined to some records (NaN position, duplicate, unknown class, dangling token,
  missing sensor file, track gap, ...) is handled and recorded as one ``Quarantine`` row saying
  which file, field and record, what was wrong and what was done (``ACTIONS``).

Quarantine ``reason`` strings are written ``"<kind>: <detail>"``; the part before the first colon
is the kind that ``summarise`` counts (e.g. ``"track gap: 3 missing frames (12 -> 16)"``).
"""
from __future__ import annotations

import json
import os
import re
from abc import ABC, abstractmethod
from collections.abc import Iterable, Iterator, Sequence
from dataclasses import dataclass, fields
from pathlib import Path
from typing import Any, ClassVar

import numpy as np
import orjson
import pandas as pd
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq
from tqdm import tqdm

from pvi.data import schema

US_PER_S = 1_000_000
ACTIONS = ("dropped_row", "dropped_track", "dropped_sequence", "kept", "missing_file")
QUARANTINE_CSV = "quarantine.csv"


@dataclass(frozen=True)
class Reader(ABC):
    """One raw on-disk format.  Subclasses are dataclasses whose fields are the reader's options
    (from ``params.yaml``: ``datasets.<name>`` plus the shared ``ingest.frame_step_tolerance``)."""

    name: ClassVar[str]
    frame_step_tolerance: float  # |step/dt - round(step/dt)| above this is an irregular step

    @abstractmethod
    def read(self, root: str | Path) -> "Tables":
        """All tables of the dataset under ``root``."""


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

    @classmethod
    def names(cls) -> tuple[str, ...]:
        return tuple(f.name for f in fields(cls))


class Quarantine:
    """Collects quarantine rows (file, field, record, reason, action) in the order they are found."""

    def __init__(self) -> None:
        self._parts: list[pd.DataFrame] = []
        self._n = 0

    def add(self, file: str | Path, field: str, record: str, reason: str, action: str) -> None:
        self.add_many(file, field, [record], reason, action)

    def add_many(self, file: str | Path, field: str, records: Sequence[str] | np.ndarray,
                 reason: str | Sequence[str] | np.ndarray, action: str) -> None:
        """One row per record; ``reason`` is one string for all or one per record."""
        if action not in ACTIONS:
            raise ValueError(f"quarantine action {action!r} is not one of {ACTIONS}")
        n = len(records)
        if n == 0:
            return
        reasons = [reason] * n if isinstance(reason, str) else list(reason)
        if len(reasons) != n:
            raise ValueError("quarantine: one reason per record expected")
        self._parts.append(pd.DataFrame({
            "file": [str(file)] * n, "field": [field] * n,
            "record": [str(r) for r in records], "reason": reasons, "action": [action] * n,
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
        "quarantine_by_reason": {f"{act} / {kind}": int(n) for (act, kind), n in
                                 qk.groupby(["action", "kind"]).size().sort_index().items()},
    }


# ----------------------------------------------------------------------------------------------
# Writing and reading the interim folder
# ----------------------------------------------------------------------------------------------
def write_tables(tables: Tables, out_dir: str | Path) -> list[Path]:
    """Write one parquet file per table (same data -> same bytes) plus ``quarantine.csv``."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    written = []
    for name in Tables.names():
        df = getattr(tables, name)
        path = out / f"{name}.parquet"
        table = pa.Table.from_pandas(df, preserve_index=False)
        pq.write_table(table, path, compression="zstd", write_statistics=True)
        written.append(path)
    csv = out / QUARANTINE_CSV
    tables.quarantine.to_csv(csv, index=False, lineterminator="\n")
    written.append(csv)
    return written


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
              f"dt {dt_s:.6g} s)", "kept")
    off = np.abs(steps - np.maximum(1, np.rint(steps))) > tolerance
    for i in np.flatnonzero(off):
        q.add(file, field, f"{sequence} @ {labels[i + 1]}",
              f"irregular frame step: {steps[i]:.3f} x dt (tolerance {tolerance}); "
              f"numbered as frame {frames[i + 1]}", "kept")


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
               "kept")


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

    A row is malformed when it is not a list of at least ``width`` numbers; its values are NaN.
    ``null`` becomes NaN (caught by the caller's finiteness check).  Extra entries are ignored.
    """
    n = len(values)
    try:
        arr = np.asarray(values, dtype=np.float64)
        if arr.ndim == 2 and arr.shape[1] >= width:
            return np.ascontiguousarray(arr[:, :width]), np.zeros(n, bool)
        if n == 0:
            return np.zeros((0, width)), np.zeros(0, bool)
    except (ValueError, TypeError):
        pass
    out = np.full((n, width), np.nan)  # (N, width)
    bad = np.zeros(n, bool)
    for i, v in enumerate(values):
        try:
            row = [float(x) if x is not None else np.nan for x in v]
        except (TypeError, ValueError):
            bad[i] = True
            continue
        if len(row) < width:
            bad[i] = True
        else:
            out[i] = row[:width]
    return out, bad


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
            except (FileNotFoundError, NotADirectoryError):
                listing[folder] = set()
        out[i] = name in listing[folder]
    return out


# ----------------------------------------------------------------------------------------------
# JSON
# ----------------------------------------------------------------------------------------------
def _loads(blob: bytes | bytearray) -> Any:
    """orjson; the standard library as a fallback for NaN/Infinity literals (which orjson rejects)."""
    try:
        return orjson.loads(blob)
    except orjson.JSONDecodeError:
        return json.loads(bytes(blob))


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


def load_json(path: str | Path) -> Any:
    """Parse one JSON file; a missing or corrupt file raises ``IngestError`` with the line."""
    path = Path(path)
    try:
        data = path.read_bytes()
    except FileNotFoundError:
        raise IngestError(path, "-", "file not found") from None
    except IsADirectoryError:
        raise IngestError(path, "-", "is a folder, expected a JSON file") from None
    try:
        return _loads(data)
    except json.JSONDecodeError as e:
        raise IngestError(path, "-", f"invalid or truncated JSON at line {e.lineno} column "
                                     f"{e.colno}: {e.msg}") from None


_BOUNDARY = re.compile(rb"\}\s*,\s*\{")
_WS = b" \t\r\n"
_EDGE = 4096  # bytes read at each end of a file to check its brackets


def _check_array_edges(f: Any, size: int, path: Path) -> int:
    """Offset of the opening '['; ``IngestError`` unless the file is ``[ ... ]``."""
    head = f.read(min(size, _EDGE))
    start = len(head) - len(head.lstrip(_WS))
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
        return orjson.loads(view)
    except orjson.JSONDecodeError:
        return json.loads(bytes(view))  # NaN / Infinity literals
    finally:
        view.release()


def iter_json_array(path: str | Path, chunk_bytes: int, progress: bool = True) -> Iterator[list[Any]]:
    """Records of a JSON array file, in chunks of about ``chunk_bytes``, to bound peak memory.

    The file is read block by block; each block is cut after its last record (a ``}`` followed by
    ``, {``) and parsed in place.  A cut that fell inside a string makes that piece fail to parse
    (its string is unterminated) and the piece then grows by the next block, so the result always
    equals ``json.load`` of the whole file.  Raises ``IngestError`` for a missing, empty,
    truncated or invalid file (with the line of the problem).
    """
    path = Path(path)
    try:
        f = open(path, "rb")
    except FileNotFoundError:
        raise IngestError(path, "-", "file not found") from None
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
                    recs = _parse_prefix(pending, end)
                except json.JSONDecodeError as e:
                    raise IngestError(path, "-", f"invalid or truncated JSON near line "
                                                 f"{_line_at(path, base + e.pos)}: {e.msg}") from None
                bar.close()
                yield recs
                return
            j = len(pending)
            while (j := pending.rfind(b"}", 1, j)) >= 0 and not _BOUNDARY.match(pending, j):
                pass
            if j < 0:
                continue  # no complete record yet
            m = _BOUNDARY.match(pending, j)
            saved, pending[j + 1] = pending[j + 1], ord("]")  # '[' records ']' in place
            try:
                recs = _parse_prefix(pending, j + 2)
            except json.JSONDecodeError:
                pending[j + 1] = saved
                continue  # the cut was inside a string (or the data is bad): read on
            yield recs
            cut = m.end() - 1  # the next record's '{'
            base += cut - 1
            pending[: cut - 1] = b""
            pending[0] = ord("[")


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


def int_column(values: list[Any], field: str, path: str | Path) -> np.ndarray:
    """Integers (e.g. timestamps) as int64; anything else raises ``IngestError``."""
    try:
        arr = np.asarray(values)
        if len(arr) and arr.dtype.kind not in "iu":
            raise TypeError
        return arr.astype(np.int64)
    except (TypeError, ValueError, OverflowError):
        for i, v in enumerate(values):
            if isinstance(v, bool) or not isinstance(v, int):
                raise IngestError(path, field, f"record {i}: expected an integer, got {v!r}") from None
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


def finish(q: Quarantine, **tables: pd.DataFrame) -> Tables:
    """Conform and sort the five data tables and attach the quarantine (kept in finding order)."""
    out = {name: sort_table(schema.conform(df, name), SORT_KEYS[name]) for name, df in tables.items()}
    return Tables(quarantine=q.to_frame(), **out)
