"""Interim tables resampled to a coarser frame step (e.g. Euro-PVI 10 Hz -> nuScenes 2 Hz).

Every ``factor``-th frame of each sequence is kept, counted from the sequence's first frame
(``factor = target_dt / dt`` must be a whole number within ``rel_tolerance``, else an error
naming the sequence); kept frames are renumbered ``(frame - first) // factor`` so that consecutive
kept frames are consecutive again, and ``dt`` / ``n_frames`` of the sequences table are updated.
No interpolation: positions are the annotated ones at the kept timestamps (a track with gaps keeps
its gaps).  Agent rows on dropped frames are removed (that is the resampling, not a data drop);
the counts are logged.
"""
from __future__ import annotations

import logging

import numpy as np
import pandas as pd

log = logging.getLogger(__name__)


def resample_factor(dt: float, target_dt: float, rel_tolerance: float, where: str) -> int:
    """The whole number of source frames per target frame."""
    if not (dt > 0 and target_dt > 0):
        raise ValueError(f"{where}: field 'dt' must be > 0 (got dt={dt}, target {target_dt})")
    ratio = target_dt / dt
    factor = int(round(ratio))
    if factor < 1 or abs(ratio / factor - 1) > rel_tolerance:
        raise ValueError(f"{where}: field 'dt' = {dt} s does not divide the target step {target_dt} s "
                         f"(ratio {ratio:.4f}; allowed relative deviation {rel_tolerance})")
    return factor


def resample_interim(tables: dict[str, pd.DataFrame], target_dt: float, rel_tolerance: float,
                     source: str = "interim") -> tuple[dict[str, pd.DataFrame], dict]:
    """(resampled sequences / frames / agents tables, summary counts).

    Other tables of ``tables`` (sensors, calibrations, ...) are passed through unchanged.
    """
    seqs = tables["sequences"].copy()
    frames, agents = tables["frames"], tables["agents"]
    factors = {str(s): resample_factor(float(d), target_dt, rel_tolerance, f"{source}/sequences.parquet sequence {s!r}")
               for s, d in zip(seqs["sequence"], seqs["dt"])}
    first = pd.concat([frames[["sequence", "frame"]], agents[["sequence", "frame"]]]).groupby("sequence")["frame"].min()

    def keep(df: pd.DataFrame) -> tuple[pd.DataFrame, np.ndarray]:
        seq = df["sequence"].astype(str)
        f = seq.map(factors)
        if f.isna().any():
            bad = seq[f.isna()].iloc[0]
            raise ValueError(f"{source}: sequence {bad!r} has frames but no row in sequences.parquet")
        rel = df["frame"].to_numpy(np.int64) - seq.map(first).to_numpy(np.int64)
        f = f.to_numpy(np.int64)
        mask = rel % f == 0
        out = df.loc[mask].copy()
        out["frame"] = (rel[mask] // f[mask]).astype(df["frame"].dtype)
        return out.reset_index(drop=True), mask

    new_frames, fmask = keep(frames)
    new_agents, amask = keep(agents)
    seqs["dt"] = [float(d) * factors[str(s)] for s, d in zip(seqs["sequence"], seqs["dt"])]
    counts = new_frames.groupby("sequence")["frame"].max() + 1
    seqs["n_frames"] = seqs["sequence"].astype(str).map(counts).fillna(0).astype(seqs["n_frames"].dtype)
    out = dict(tables)
    out.update(sequences=seqs, frames=new_frames, agents=new_agents)
    summary = {"target_dt": target_dt, "factors": sorted(set(factors.values())),
               "frames_kept": int(fmask.sum()), "frames_in": int(len(fmask)),
               "agent_rows_kept": int(amask.sum()), "agent_rows_in": int(len(amask))}
    return out, summary
