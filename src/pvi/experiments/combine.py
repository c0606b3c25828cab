"""Several datasets' windows (same ``dt``, ``obs_len``, ``pred_len``, features) as one ``Windows``,
and their splits tables as one, for joint training.

"Same ``dt``": the measured frame steps agree within the first part's clock tolerance over the
predicted horizon (``pvi.data.windows.same_frame_step``; real nuScenes keyframes are 0.499896 s,
Euro-PVI resampled to 2 Hz 0.5 s); the combination keeps the first part's ``dt`` and tolerance.
Each window keeps its own origin (positions are relative to it).

Sequence ids are prefixed ``<name>:`` in both (two datasets may both have a sequence ``0``), so
``Windows.split`` keeps working on the combination.
"""
from __future__ import annotations

import numpy as np
import pandas as pd

from pvi.data.windows import Windows, same_frame_step

SEP = ":"


def combine_windows(parts: dict[str, Windows]) -> Windows:
    """One Windows of ``{name: windows}`` (in the mapping's order)."""
    if not parts:
        raise ValueError("combine_windows: no windows given")
    items = list(parts.items())
    name0, w0 = items[0]
    for name, w in items[1:]:
        for attr in ("obs_len", "pred_len"):
            if getattr(w, attr) != getattr(w0, attr):
                raise ValueError(f"windows {name!r}: {attr} {getattr(w, attr)} differs from {name0!r} ({getattr(w0, attr)})")
        if not same_frame_step(w.dt, w0.dt, w0.pred_len, w0.clock_tolerance_steps):
            raise ValueError(f"windows {name!r}: dt {w.dt} s differs from {name0!r} ({w0.dt} s) by more than the "
                             f"clock tolerance of {w0.clock_tolerance_steps} of a step over {w0.pred_len} steps; "
                             f"resample first")
        if sorted(w.feats) != sorted(w0.feats):
            raise ValueError(f"windows {name!r}: features {sorted(w.feats)} differ from {name0!r} ({sorted(w0.feats)})")
    win_tables, agent_tables, starts = [], [], [np.zeros(1, np.int64)]
    w_off = a_off = 0
    for name, w in items:
        win = w.windows.copy()
        win["window"] = win["window"].to_numpy(np.int64) + w_off
        win["sequence"] = (name + SEP + win["sequence"].astype(str)).astype("string")
        ag = w.agents.copy()
        ag["window"] = ag["window"].to_numpy(np.int64) + w_off
        win_tables.append(win)
        agent_tables.append(ag)
        starts.append(np.asarray(w.window_start[1:], np.int64) + a_off)
        w_off += w.n_windows
        a_off += w.n_agents
    cat = lambda attr: np.concatenate([np.asarray(getattr(w, attr)) for _, w in items])  # noqa: E731
    return Windows(
        dt=w0.dt, hist=cat("hist"), hist_mask=cat("hist_mask"), fut=cat("fut"), fut_mask=cat("fut_mask"),
        cls=cat("cls"), is_target=cat("is_target"), window_start=np.concatenate(starts),
        windows=pd.concat(win_tables, ignore_index=True), agents=pd.concat(agent_tables, ignore_index=True),
        feats={k: np.concatenate([np.asarray(w.feats[k]) for _, w in items]) for k in sorted(w0.feats)},
        origin=cat("origin"), clock_tolerance_steps=w0.clock_tolerance_steps,
    )


def combine_splits(parts: dict[str, pd.DataFrame]) -> pd.DataFrame:
    """The splits tables of ``{name: splits}`` with sequence ids prefixed like ``combine_windows``."""
    out = []
    for name, df in parts.items():
        df = df.copy()
        df["sequence"] = name + SEP + df["sequence"].astype(str)
        out.append(df)
    return pd.concat(out, ignore_index=True)
