"""Reader of ETH/UCY trajectory text files (``frame ped_id x y``, metres, no ego).

Layout: the leave-one-out folders ``{eth,hotel,univ,zara1,zara2}/{train,val,test}/*.txt`` (as
distributed with Social-GAN / Trajectron++), or any folder of ``.txt`` files (searched
recursively), or a single ``.txt`` file.  Columns are tab- or whitespace-separated; extra columns
are ignored.  ``read(root, scenes=[...])`` reads only ``<root>/<scene>/{train,val,test}/*.txt`` of
the given scenes and ignores everything else under ``root`` with one log line: Trajectron++'s
``experiments/pedestrians/raw/`` holds the five scene folders AND a ``raw/`` folder
(``all_data``, ``train``, ``val``) with the same data, which must not be read as more scenes.

Normalisation:
* sequence = the file's path relative to the root without ``.txt`` (``"eth/test/biwi_eth"``),
  ``source_split`` = its folder (``"eth/test"``; ``"unknown"`` for a file at the root),
  ``location`` = the first folder (the leave-one-out scene) or the file stem;
* the frame step in frame ids is measured from the data (median positive difference of the
  distinct frame ids: usually 10); ``timestamp`` = frame id x ``frame_period_s`` (the video frame
  period; ``frame_period_overrides`` gives another period for files whose stem is a key or starts
  with ``key_``: the Social-GAN / Trajectron++ files all step 10 ids at 0.04 s, but the original ETH
  ``obsmat`` steps 6 ids of 15 fps video, ``{biwi_eth: 1/15}``), so that dt = 0.4 s;
* every row is a pedestrian (``cls`` ped, ``category`` "pedestrian", z 0, yaw and size NaN);
  ``has_ego`` is False and the frames' ego pose is NaN.

Bad input: a line that is not numbers, or a missing file: ``IngestError`` (file and line); so is a
file that cannot be read (a link loop, a folder named ``*.txt``), UTF-16 text, or bytes that are not
UTF-8 (the offset); a UTF-8 byte order mark is ignored.
An empty file (0 bytes or only blank lines): ``dropped_sequence`` (the other files are read).
NaN/inf positions, non-integer frame ids and a pedestrian listed twice in one frame: the row is
dropped (``dropped_row``); unsorted frames: sorted (one ``kept`` row per file); frame and track
gaps: ``kept`` rows (info).  A file on another frame clock than the others (``check_clocks``, e.g.
the original ETH ``obsmat`` at 15 fps without its ``frame_period_overrides`` entry): dropped,
named.  Implausible positions: ``check_positions``.
"""
from __future__ import annotations

import logging
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, ClassVar

import numpy as np
import pandas as pd

from pvi.data import schema
from pvi.formats.common import (
    INFO,
    US_PER_S,
    UTF8_BOM,
    IngestError,
    Quarantine,
    ReadCounts,
    Reader,
    Tables,
    check_clocks,
    check_frame_steps,
    check_positions,
    finish,
    first_unsorted,
    frame_numbers,
    frame_step,
    later_duplicates,
    nonfinite_rows,
    quarantine_track_gaps,
    read_error,
)

SUFFIX = ".txt"
N_COLUMNS = 4  # frame, ped_id, x, y
CATEGORY = "pedestrian"
UNKNOWN = "unknown"
SCENE_SPLITS = ("train", "val", "test")  # the leave-one-out sub-folders of a scene folder

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class EthUcyReader(Reader):
    """Reads every ``*.txt`` under a root (or one file)."""

    frame_period_s: float  # seconds per frame id (25 fps video: 0.04)
    frame_period_overrides: dict[str, float]  # file-stem prefix -> seconds per frame id

    name: ClassVar[str] = "ethucy"

    def read(self, root: str | Path, scenes: Sequence[str] | None = None) -> Tables:
        """Every ``*.txt`` under ``root`` (or the file ``root``); with ``scenes``, only the
        leave-one-out folders ``<root>/<scene>/{train,val,test}/*.txt`` of those scenes."""
        root = Path(root)
        if root.is_file() and scenes is None:
            files, base = [root], root.parent
        elif root.is_dir():
            files, base = (_all_files(root) if scenes is None else _scene_files(root, scenes)), root
        else:
            raise IngestError(root, "raw", "ETH/UCY file or folder not found" if not root.exists() else
                              "expected the folder holding the scene folders, got a file")
        if not files:
            raise IngestError(root, "raw", f"no {SUFFIX} files found")
        q = Quarantine()
        seqs, frames, agents, paths = [], [], [], []
        counts = [0, 0]  # rows, tracks read (the loss budget)
        for path in files:
            rel = path.relative_to(base).with_suffix("")
            part = self._read_file(path, rel.as_posix(), q, counts)
            if part is None:
                continue
            seqs.append(part[0])
            frames.append(part[1])
            agents.append(part[2])
            paths.append(path)
        if not seqs:
            raise IngestError(root, "raw", f"every {SUFFIX} file is empty (see the quarantine rows)")
        seq_table = pd.DataFrame(seqs, columns=list(schema.SEQUENCES))
        dropped = set(check_clocks(q, seq_table, paths, "frame", self.sequence_dt_tolerance,
                                   " Give its frame period in ingest.ethucy.frame_period_overrides."))
        kept = []
        for s, path, a in zip(seqs, paths, agents):  # per file, on the clock it was read with
            if s["sequence"] not in dropped:
                a = check_positions(q, path, "x,y", a, {s["sequence"]: s["dt"]}, self.position_resolution_m,
                                    self.max_range_m, self.max_speed_mps)
                quarantine_track_gaps(q, path, a)
                kept.append(a)
        keep = lambda df: df[~df["sequence"].isin(dropped)]  # noqa: E731
        return finish(q, read=ReadCounts(rows=counts[0], tracks=counts[1]), sequences=keep(seq_table), frames=keep(pd.concat(frames, ignore_index=True)),
                      agents=pd.concat(kept, ignore_index=True) if kept else schema.empty("agents"),
                      sensors=schema.empty("sensors"), calibrations=schema.empty("calibrations"))

    def period(self, stem: str) -> float:
        """Seconds per frame id of a file: the longest matching override prefix, else the default."""
        hits = [k for k in self.frame_period_overrides if stem == k or stem.startswith(f"{k}_")]
        return float(self.frame_period_overrides[max(hits, key=len)]) if hits else float(self.frame_period_s)

    def _read_file(self, path: Path, seq: str, q: Quarantine, counts: list[int]
                   ) -> tuple[dict[str, Any], pd.DataFrame, pd.DataFrame] | None:
        """(sequence row, frames, agents) of one file; None for an empty file (quarantined).
        ``counts`` (rows, tracks read) grows by the file's data lines and pedestrian ids."""
        data = _parse(path)  # (N, 5) frame, ped, x, y, line
        counts[0] += len(data)
        counts[1] += len(pd.unique(data[:, 1]))
        if len(data) == 0:
            q.add(path, "-", seq, f"empty file: {path.stat().st_size} bytes and no data line; no sequence",
                  "dropped_sequence")
            return None
        rec = np.array([f"{seq} line {n}" for n in data[:, 4].astype(np.int64)], dtype=object)
        keep = np.ones(len(data), bool)

        def drop(mask: np.ndarray, field: str, reason: str) -> None:
            nonlocal keep
            mask = mask & keep
            q.add_many(path, field, rec[mask], reason, "dropped_row")
            keep &= ~mask

        drop(nonfinite_rows(data[:, 2:4]), "x,y", "non-finite position: NaN or inf; row dropped")
        ids = data[:, :2]
        drop(nonfinite_rows(ids) | (ids != np.round(ids)).any(axis=1), "frame,ped_id",
             "non-integer id: frame or ped_id is not a whole number; row dropped")
        frame_id = np.where(keep, data[:, 0], 0).astype(np.int64)
        ped = np.where(keep, data[:, 1], 0).astype(np.int64)
        dup = np.zeros(len(data), bool)
        k = np.flatnonzero(keep)
        dup[k] = later_duplicates(frame_id[k], ped[k])
        drop(dup, "frame,ped_id", "duplicate annotation: pedestrian listed twice in one frame; "
                                  "repeat dropped")
        k = np.flatnonzero(keep)
        bad = first_unsorted(frame_id[k])
        if bad >= 0:
            q.add(path, "frame", rec[k[bad]], f"unsorted frames: frame {frame_id[k[bad]]} after a "
                                               f"later one; sorted", "kept")
        k = k[np.argsort(frame_id[k], kind="stable")]
        period = self.period(Path(seq).name)
        uniq = np.unique(frame_id[k])  # (F,)
        ts = np.rint(uniq * period * US_PER_S).astype(np.int64)  # (F,)
        try:
            dt = frame_step(ts)
            fr, steps = frame_numbers(ts, dt)
            check_frame_steps(q, path, "frame", seq, ts, fr, steps, dt, self.frame_step_tolerance,
                              labels=uniq)
        except ValueError:
            dt, fr = np.nan, np.zeros(len(ts), np.int64)
            q.add(path, "frame", seq, "single frame: dt cannot be measured; NaN", "kept", INFO)
        pos = np.searchsorted(uniq, frame_id[k])
        parts = Path(seq).parts
        seq_row = {"dataset": self.name, "sequence": seq,
                   "source_split": "/".join(parts[:-1]) or UNKNOWN,
                   "location": parts[0] if len(parts) > 1 else parts[-1],
                   "dt": dt, "n_frames": len(uniq), "has_ego": False}
        frames = pd.DataFrame({"sequence": seq, "frame": fr, "timestamp": ts,
                               "t": (ts - ts[0]) / US_PER_S if len(ts) else np.zeros(0),
                               "ego_x": np.nan, "ego_y": np.nan, "ego_z": np.nan, "ego_yaw": np.nan})
        agents = pd.DataFrame({"sequence": seq, "frame": fr[pos], "timestamp": ts[pos],
                               "instance": ped[k].astype(str), "cls": "ped", "category": CATEGORY,
                               "x": data[k, 2], "y": data[k, 3], "z": 0.0, "yaw": np.nan,
                               "width": np.nan, "length": np.nan, "height": np.nan})
        return seq_row, frames, agents


def _all_files(root: Path) -> list[Path]:
    return sorted(root.rglob(f"*{SUFFIX}"), key=lambda p: p.relative_to(root).as_posix())


def _scene_files(root: Path, scenes: Sequence[str]) -> list[Path]:
    """The ``.txt`` files of ``<root>/<scene>/{train,val,test}/`` for each scene; a missing scene
    folder is an ``IngestError``; whatever else is under ``root`` is listed in one log line."""
    found = sorted(p.name for p in root.iterdir() if p.is_dir())
    files, ignored = [], sorted(set(p.name for p in root.iterdir()) - set(scenes))
    for scene in scenes:
        d = root / scene
        if not d.is_dir():
            raise IngestError(d, "scene", f"scene folder not found (ethucy_experiment.scenes lists {scene!r}; "
                                          f"folders under {root}: {found or 'none'})")
        for p in sorted(d.iterdir()):
            if p.is_dir() and p.name in SCENE_SPLITS:
                files += sorted(p.rglob(f"*{SUFFIX}"), key=lambda f: f.relative_to(root).as_posix())
            else:
                ignored.append(f"{scene}/{p.name}")
    if ignored:
        log.info("%s: read the scene folders %s; ignored (not <scene>/{%s}): %s", root, list(scenes),
                 ",".join(SCENE_SPLITS), ", ".join(ignored))
    return files


def _parse(path: Path) -> np.ndarray:
    """(N, 5) float64: frame, ped_id, x, y, line number; blank lines skipped."""
    try:
        data = path.read_bytes()
    except OSError as e:  # missing, a folder, a symbolic link loop, no permission
        raise read_error(path, e) from None
    if data[:3] == UTF8_BOM:
        data = data[3:]  # a byte order mark (Windows editors): ignored
    elif data[:2] in (b"\xff\xfe", b"\xfe\xff") or b"\x00" in data[:4]:
        raise IngestError(path, "-", "UTF-16 / UTF-32 text (a byte order mark or NUL bytes at the start); "
                                     "expected ASCII / UTF-8 text: convert it, e.g. iconv -f UTF-16 -t UTF-8")
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError as e:
        line = data.count(b"\n", 0, e.start) + 1
        raise IngestError(path, f"line {line}",
                          f"not UTF-8 text: invalid byte {data[e.start:e.start + 1]!r} at offset {e.start} "
                          f"(a binary file, or another encoding?)") from None
    rows = []
    for n, line in enumerate(text.splitlines(), start=1):
        cols = line.split()
        if not cols:
            continue
        if len(cols) < N_COLUMNS:
            raise IngestError(path, f"line {n}", f"expected {N_COLUMNS} columns (frame ped_id x y), "
                                                 f"got {len(cols)}: {line.strip()!r}")
        try:
            rows.append([float(c) for c in cols[:N_COLUMNS]] + [n])
        except ValueError:
            raise IngestError(path, f"line {n}", f"not numbers: {line.strip()!r}") from None
    return np.asarray(rows, dtype=np.float64).reshape(-1, N_COLUMNS + 1)
