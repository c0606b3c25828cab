"""Tracks at the dataset's frame step: reading the interim tables, dense per-sequence grids, and
derivatives of masked tracks.

A sequence's tracks are a dense grid ``pos (I, F, 2)`` with ``mask (I, F)`` over the frames
``first .. last`` of the sequence (frame numbers index the sequence's step ``dt``, see
``pvi.data.schema``).  Missing frames stay masked; nothing is interpolated.

Derivatives (both on masked position arrays ``(A, L, 2)``, masked steps get 0):

* ``backward_derivative`` (protocol ``leak_free``): ``d[k] = (p[k] - p[k-1]) / dt`` where ``k`` and
  ``k-1`` are both present; at the first step of each contiguous run the next step's value is
  copied (0 if the run has a single step).  Uses only the steps it is given, so features computed
  on the observed part see no future.
* ``central_derivative`` (protocol ``paper``): ``np.gradient`` within each contiguous run: central
  differences inside, one-sided first differences at the run's ends, 0 for single-step runs.  This
  is what the official Euro-PVI / Trajectron++ preprocessing did on whole tracks.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Iterator

import numpy as np
import pandas as pd

from pvi.data.schema import CLASSES, EGO_INSTANCE, TABLES

INTERIM_TABLES = ("sequences", "frames", "agents")


def read_interim(folder: str | Path, tables: tuple[str, ...] = INTERIM_TABLES) -> dict[str, pd.DataFrame]:
    """The interim parquet tables ``<folder>/<table>.parquet`` (as written by the ingest stage).

    Raises ``FileNotFoundError`` naming the missing file and ``KeyError`` naming missing columns.
    """
    folder = Path(folder)
    out: dict[str, pd.DataFrame] = {}
    for name in tables:
        path = folder / f"{name}.parquet"
        if not path.exists():
            raise FileNotFoundError(f"{path}: interim table missing (run the ingest stage)")
        df = pd.read_parquet(path)
        missing = [c for c in TABLES[name] if c not in df.columns]
        if missing:
            raise KeyError(f"{path}: lacks columns {missing}")
        out[name] = df
    return out


def check_agents(agents: pd.DataFrame, sequences: pd.DataFrame, source: str = "agents") -> None:
    """Errors naming ``source`` and the field for data problems extraction cannot work around."""
    bad_cls = sorted(set(agents["cls"].dropna().unique()) - set(CLASSES))
    if bad_cls or agents["cls"].isna().any():
        raise ValueError(f"{source}: field 'cls' has unknown classes {bad_cls or ['<NA>']} (known: {list(CLASSES)})")
    for c in ("x", "y"):
        bad = ~np.isfinite(agents[c].to_numpy(dtype=np.float64))
        if bad.any():
            r = agents.iloc[int(np.flatnonzero(bad)[0])]
            raise ValueError(
                f"{source}: field {c!r} not finite in {int(bad.sum())} rows, first at sequence={r['sequence']!r} "
                f"instance={r['instance']!r} frame={r['frame']}"
            )
    if (agents["frame"] < 0).any():
        raise ValueError(f"{source}: field 'frame' has negative values")
    dup = agents.duplicated(["sequence", "instance", "frame"])
    if dup.any():
        r = agents[dup].iloc[0]
        raise ValueError(
            f"{source}: field 'frame' duplicated for one instance in {int(dup.sum())} rows, first at "
            f"sequence={r['sequence']!r} instance={r['instance']!r} frame={r['frame']}"
        )
    unknown = sorted(set(agents["sequence"].unique()) - set(sequences["sequence"]))
    if unknown:
        raise ValueError(f"{source}: field 'sequence' has ids missing from the sequences table, e.g. {unknown[:3]}")
    dt = sequences["dt"].to_numpy(dtype=np.float64)
    if not (np.isfinite(dt) & (dt > 0)).all():
        s = sequences["sequence"].iloc[int(np.flatnonzero(~(np.isfinite(dt) & (dt > 0)))[0])]
        raise ValueError(f"sequences: field 'dt' is not a positive finite number for sequence {s!r}")


@dataclass
class SequenceTracks:
    """Dense tracks of one sequence.  Rows: the ego first (if kept), then instances sorted as strings."""

    sequence: str
    dt: float
    first_frame: int  # frame number of column 0
    instances: np.ndarray  # (I,) str
    cls: np.ndarray  # (I,) str, the class of the instance's first row
    pos: np.ndarray  # (I, F, 2) float64, 0 where masked
    mask: np.ndarray  # (I, F) bool
    timestamps: np.ndarray  # (F,) int64, -1 where no frame / agent row gives one

    @property
    def n_frames(self) -> int:
        return self.mask.shape[1]


def instance_order(instances: np.ndarray) -> np.ndarray:
    """Indices that put the ego first, then the other instances sorted by their id as strings."""
    inst = np.asarray(instances, dtype=str)
    is_ego = inst == EGO_INSTANCE
    return np.lexsort((inst, ~is_ego))


def iter_sequence_tracks(
    sequences: pd.DataFrame, frames: pd.DataFrame, agents: pd.DataFrame, keep_classes: list[str]
) -> Iterator[SequenceTracks]:
    """Dense tracks per sequence (sorted by sequence id) for the agents of ``keep_classes``.

    The frame range of a sequence is the union of its frames-table rows and all its agent rows (of
    any class).  Sequences without any kept agent still yield (with I = 0).
    """
    seq_sorted = sequences.sort_values("sequence", kind="stable")
    fr = frames[["sequence", "frame", "timestamp"]]
    ag_all = agents[["sequence", "frame", "timestamp"]]
    span = pd.concat([fr, ag_all], ignore_index=True).groupby("sequence", sort=False)["frame"].agg(["min", "max"])
    ts_rows = pd.concat([fr, ag_all], ignore_index=True).drop_duplicates(["sequence", "frame"], keep="first")
    ts_groups = {k: g for k, g in ts_rows.groupby("sequence", sort=False)}
    kept = agents[agents["cls"].isin(keep_classes)]
    groups = {k: g for k, g in kept.groupby("sequence", sort=False)}
    for seq, dt in zip(seq_sorted["sequence"].astype(str), seq_sorted["dt"].astype(float)):
        if seq not in span.index:
            continue  # a sequence with no frames at all: nothing to extract
        f0, f1 = int(span.loc[seq, "min"]), int(span.loc[seq, "max"])
        n_f = f1 - f0 + 1
        timestamps = np.full(n_f, -1, dtype=np.int64)
        g_ts = ts_groups[seq]
        timestamps[g_ts["frame"].to_numpy(dtype=np.int64) - f0] = g_ts["timestamp"].to_numpy(dtype=np.int64)
        g = groups.get(seq)
        if g is None:
            inst = np.zeros(0, dtype=str)
            yield SequenceTracks(seq, dt, f0, inst, inst.copy(), np.zeros((0, n_f, 2)), np.zeros((0, n_f), bool), timestamps)
            continue
        g = g.sort_values(["instance", "frame"], kind="stable")
        inst_all = g["instance"].to_numpy(dtype=str)
        uniq, first_idx, row_of = np.unique(inst_all, return_index=True, return_inverse=True)
        order = instance_order(uniq)  # grid row r holds instance uniq[order[r]]
        rank = np.empty_like(order)
        rank[order] = np.arange(len(order))
        rows = rank[row_of]  # (N,)
        cols = g["frame"].to_numpy(dtype=np.int64) - f0  # (N,)
        pos = np.zeros((len(uniq), n_f, 2))
        mask = np.zeros((len(uniq), n_f), dtype=bool)
        pos[rows, cols] = g[["x", "y"]].to_numpy(dtype=np.float64)
        mask[rows, cols] = True
        cls = g["cls"].to_numpy(dtype=str)[first_idx][order]
        yield SequenceTracks(seq, dt, f0, uniq[order], cls, pos, mask, timestamps)


def _shift(a: np.ndarray, k: int, fill) -> np.ndarray:
    """``a`` shifted along axis 1 so that out[:, i] = a[:, i - k] (filled outside)."""
    out = np.full_like(a, fill)
    if k > 0:
        out[:, k:] = a[:, :-k]
    elif k < 0:
        out[:, :k] = a[:, -k:]
    else:
        out[:] = a
    return out


def backward_derivative(p: np.ndarray, m: np.ndarray, dt: float) -> np.ndarray:
    """Backward differences of masked ``p (A, L, 2)`` with mask ``m (A, L)``; see module docstring."""
    prev_ok = m & _shift(m, 1, False)  # (A, L) k and k-1 present
    d = np.where(prev_ok[..., None], (p - _shift(p, 1, 0.0)) / dt, 0.0)  # (A, L, 2)
    first = m & ~prev_ok  # first step of a run
    nxt = _shift(d, -1, 0.0)  # d[k+1], 0 when k+1 absent (d is 0 there)
    return np.where(first[..., None], nxt, d)


def central_derivative(p: np.ndarray, m: np.ndarray, dt: float) -> np.ndarray:
    """``np.gradient`` of masked ``p (A, L, 2)`` within contiguous runs of ``m (A, L)``."""
    prev_ok = (m & _shift(m, 1, False))[..., None]  # (A, L, 1)
    next_ok = (m & _shift(m, -1, False))[..., None]
    p_prev, p_next = _shift(p, 1, 0.0), _shift(p, -1, 0.0)
    central = (p_next - p_prev) / (2 * dt)
    fwd = (p_next - p) / dt
    bwd = (p - p_prev) / dt
    return np.where(prev_ok & next_ok, central, np.where(next_ok, fwd, np.where(prev_ok, bwd, 0.0)))
