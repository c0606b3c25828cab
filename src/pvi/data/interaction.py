"""Interaction measurements between the ego-vehicle and pedestrians / bicyclists (paper Fig. 3).

All functions read the normalised tables of ``pvi.data.schema`` (the ego is instance ``"ego"`` of
class ``"ego"`` in AGENTS; SEQUENCES gives each sequence's frame step ``dt``).

* ``closest_approach``: per ped/bike track, the minimum xy distance to the ego over the frames
  where both exist (Fig. 3 left).
* ``accel_vs_distance``: per frame, smoothed acceleration magnitude against distance to the ego
  (for pedestrians / bicyclists) or to the nearest pedestrian / bicyclist (for the ego)
  (Fig. 3 right).
* ``binned``: per distance bin statistics of any value column.
* ``ego_braking_fraction``: fraction of sequences in which the ego brakes while a pedestrian or
  bicyclist is close ahead.

Kinematics (approximations, documented here once):
  positions are smoothed by a centred moving average of ``w = round(smooth_s / dt)`` frames
  (made odd by adding one when even; ``w = 1`` means no smoothing).  The average is taken only
  where the whole window lies inside one contiguous run of frames of the track; nearer to a gap
  or a track end the smoothed position is NaN (no shrinking windows, which would bias the
  derivatives at track ends).  Velocity and acceleration are central differences of the smoothed
  positions at the sequence's ``dt``: ``v[k] = (s[k+1] - s[k-1]) / (2 dt)``,
  ``a[k] = (s[k+1] - 2 s[k] + s[k-1]) / dt**2``, NaN unless frames ``k-1, k, k+1`` all have a
  smoothed position (so nothing is differenced across a missing frame).  The paper does not say
  how it differentiates; annotation noise makes the raw second difference noisy, hence the
  smoothing knob ``stats.accel_smooth_s``.  Distances use the raw (unsmoothed) positions.
"""
from __future__ import annotations

import numpy as np
import pandas as pd

from pvi.data.schema import EGO_INSTANCE, TARGET_CLASSES

EGO_CLASS = "ego"
KEY = ["sequence", "instance", "frame"]


# ----------------------------------------------------------------------------------------------
# input checks and helpers


def _check_agents(agents: pd.DataFrame) -> pd.DataFrame:
    """The ego and ped/bike rows with the columns needed here, sorted by (sequence, instance,
    frame); other classes (vehicles, static objects) play no part in these measurements.  Errors
    name the field."""
    need = ["sequence", "instance", "cls", "frame", "x", "y"]
    missing = [c for c in need if c not in agents.columns]
    if missing:
        raise KeyError(f"agents table lacks columns {missing}")
    df = agents.loc[_is_ego(agents) | _is_target(agents["cls"]), need]
    df = df.sort_values(KEY, kind="stable").reset_index(drop=True)
    for c in ("x", "y"):
        bad = ~np.isfinite(df[c].to_numpy(dtype=np.float64))
        if bad.any():
            r = df.loc[np.flatnonzero(bad)[0]]
            raise ValueError(
                f"agents table: field {c!r} is not finite ({bad.sum()} rows), first at "
                f"sequence={r['sequence']!r} instance={r['instance']!r} frame={r['frame']}"
            )
    dup = df.duplicated(KEY)
    if dup.any():
        r = df.loc[np.flatnonzero(dup.to_numpy())[0]]
        raise ValueError(
            f"agents table: field 'frame' duplicated for one instance ({int(dup.sum())} rows), first at "
            f"sequence={r['sequence']!r} instance={r['instance']!r} frame={r['frame']}"
        )
    return df


def _dt_per_row(df: pd.DataFrame, sequences: pd.DataFrame) -> np.ndarray:
    """The sequence's frame step for every row of ``df``; error for unknown sequences or bad dt."""
    if "dt" not in sequences.columns or "sequence" not in sequences.columns:
        raise KeyError("sequences table lacks columns 'sequence' and/or 'dt'")
    dt_map = sequences.drop_duplicates("sequence").set_index("sequence")["dt"].astype("float64")
    bad = dt_map[~(np.isfinite(dt_map.to_numpy()) & (dt_map.to_numpy() > 0))]
    if len(bad):
        raise ValueError(f"sequences table: field 'dt' is not a positive finite number for sequence {bad.index[0]!r}")
    dt = df["sequence"].map(dt_map).to_numpy(dtype=np.float64)  # (N,)
    if np.isnan(dt).any():
        seq = df["sequence"].iloc[int(np.flatnonzero(np.isnan(dt))[0])]
        raise ValueError(f"sequences table: field 'sequence' has no row for {seq!r} found in agents")
    return dt


def _is_target(cls: pd.Series) -> np.ndarray:
    return cls.isin(TARGET_CLASSES).to_numpy()


def _is_ego(df: pd.DataFrame) -> np.ndarray:
    return (df["instance"] == EGO_INSTANCE).to_numpy()


def smoothing_window(smooth_s: float, dt: float) -> int:
    """Odd number of frames of the centred moving average: ``round(smooth_s / dt)``, made odd, >= 1."""
    w = max(int(round(smooth_s / dt)), 1)
    return w + 1 if w % 2 == 0 else w


def _segments(df: pd.DataFrame) -> tuple[np.ndarray, np.ndarray]:
    """Row index of the first and last row of each row's contiguous run (same track, frame step 1).

    ``df`` is sorted by (sequence, instance, frame).  Returns (start, end), both (N,) int64.
    """
    n = len(df)
    idx = np.arange(n)
    frame = df["frame"].to_numpy(dtype=np.int64)
    new = np.ones(n, dtype=bool)
    if n:
        same_track = (df["sequence"].to_numpy()[1:] == df["sequence"].to_numpy()[:-1]) & (
            df["instance"].to_numpy()[1:] == df["instance"].to_numpy()[:-1]
        )
        new[1:] = ~(same_track & (np.diff(frame) == 1))
    last = np.r_[new[1:], True] if n else new
    start = np.maximum.accumulate(np.where(new, idx, 0))  # (N,)
    end = np.minimum.accumulate(np.where(last, idx, n)[::-1])[::-1]  # (N,)
    return start, end


def kinematics(agents: pd.DataFrame, sequences: pd.DataFrame, smooth_s: float) -> pd.DataFrame:
    """Smoothed positions, velocities and accelerations of the ego and ped/bike tracks (see the
    module docstring).

    Returns the agents' rows sorted by (sequence, instance, frame) with columns sequence, instance,
    cls, frame, x, y (raw), sx, sy (smoothed), vx, vy, ax, ay (NaN where not computable).
    """
    df = _check_agents(agents)
    dt = _dt_per_row(df, sequences)  # (N,)
    n = len(df)
    idx = np.arange(n)
    start, end = _segments(df)
    room = np.minimum(idx - start, end - idx)  # (N,) frames available on both sides in the run
    pos = df[["x", "y"]].to_numpy(dtype=np.float64)  # (N, 2)

    # The window can differ per sequence only through dt; loop over the few distinct dt values.
    half = np.zeros(n, dtype=np.int64)
    for d in np.unique(dt):
        half[dt == d] = smoothing_window(smooth_s, float(d)) // 2
    # rows whose window does not fit in their run end up NaN: no window wider than the longest run
    # is needed (a wrong dt, 1e-9 s, would otherwise ask for a 1e9-row padding)
    hmax = int(min(half.max(), room.max() + 1)) if n else 0
    pad = np.pad(pos, ((hmax, hmax), (0, 0)))  # (N + 2h, 2)
    acc = np.zeros_like(pos)
    for k in range(-hmax, hmax + 1):
        use = (np.abs(k) <= half)[:, None]  # (N, 1)
        acc += np.where(use, pad[hmax + k : hmax + k + n], 0.0)
    smooth = acc / (2 * half + 1)[:, None]  # (N, 2)
    smooth[room < half] = np.nan  # window does not fit inside the contiguous run

    vel = np.full_like(pos, np.nan)  # (N, 2)
    accel = np.full_like(pos, np.nan)  # (N, 2)
    inner = room >= 1  # rows with both neighbours in the run
    ii = idx[inner]
    d = dt[inner][:, None]
    vel[ii] = (smooth[ii + 1] - smooth[ii - 1]) / (2 * d)
    accel[ii] = (smooth[ii + 1] - 2 * smooth[ii] + smooth[ii - 1]) / d**2

    out = df.copy()
    out["sx"], out["sy"] = smooth[:, 0], smooth[:, 1]
    out["vx"], out["vy"] = vel[:, 0], vel[:, 1]
    out["ax"], out["ay"] = accel[:, 0], accel[:, 1]
    return out


def _with_ego(df: pd.DataFrame, cols: list[str]) -> pd.DataFrame:
    """Ped/bike rows of ``df`` joined with the ego row of the same (sequence, frame) (inner join).

    The ego's columns get the prefix ``ego_``; the result keeps the ped/bike row order.
    """
    tgt = df[_is_target(df["cls"])]
    ego = df[_is_ego(df)][["sequence", "frame", *cols]].rename(columns={c: f"ego_{c}" for c in cols})
    return tgt.merge(ego, on=["sequence", "frame"], how="inner", sort=False)


# ----------------------------------------------------------------------------------------------
# public measurements


def closest_approach(agents: pd.DataFrame) -> pd.DataFrame:
    """Closest approach of every ped/bike track to the ego (paper Fig. 3 left).

    Returns one row per ped/bike track, sorted by (sequence, instance): sequence, instance, cls
    (of the track's first frame), closest_approach_m (min xy distance over the frames where agent
    and ego both exist; NaN when never co-present), frame_at_closest (nullable Int64; the first
    such frame on ties).
    """
    df = _check_agents(agents)
    tracks = df[_is_target(df["cls"])].groupby(["sequence", "instance"], sort=True, as_index=False).agg(cls=("cls", "first"))
    both = _with_ego(df, ["x", "y"])
    both["dist"] = np.hypot(both["x"] - both["ego_x"], both["y"] - both["ego_y"])
    both = both.sort_values(["sequence", "instance", "dist", "frame"], kind="stable")
    best = both.drop_duplicates(["sequence", "instance"], keep="first")[["sequence", "instance", "dist", "frame"]]
    out = tracks.merge(best, on=["sequence", "instance"], how="left", sort=False)
    out = out.rename(columns={"dist": "closest_approach_m", "frame": "frame_at_closest"})
    out["closest_approach_m"] = out["closest_approach_m"].astype("float64")
    out["frame_at_closest"] = out["frame_at_closest"].astype("Int64")
    for c in ("sequence", "instance", "cls"):
        out[c] = out[c].astype("string")
    return out[["sequence", "instance", "cls", "closest_approach_m", "frame_at_closest"]].reset_index(drop=True)


def accel_vs_distance(agents: pd.DataFrame, sequences: pd.DataFrame, smooth_s: float) -> pd.DataFrame:
    """Per-frame acceleration magnitude against distance (paper Fig. 3 right).

    Ped/bike rows: ``accel`` = |smoothed acceleration| of the agent, ``dist`` = distance to the ego
    at that frame (NaN where the ego is absent).  Ego rows (cls ``"ego"``): ``accel`` of the ego,
    ``dist`` = distance to the nearest ped/bike at that frame (NaN if none).  ``accel`` is NaN
    where not computable (see the module docstring).  Columns: sequence, instance, cls, frame,
    dist, accel; ped/bike rows first, then ego rows, each sorted by (sequence, instance, frame).
    """
    kin = kinematics(agents, sequences, smooth_s)
    kin["accel"] = np.hypot(kin["ax"], kin["ay"])
    both = _with_ego(kin, ["x", "y"])
    both["dist"] = np.hypot(both["x"] - both["ego_x"], both["y"] - both["ego_y"])

    tgt = kin[_is_target(kin["cls"])].merge(both[KEY + ["dist"]], on=KEY, how="left", sort=False)
    nearest = both.groupby(["sequence", "frame"], sort=False, as_index=False)["dist"].min()
    ego = kin[_is_ego(kin)].merge(nearest, on=["sequence", "frame"], how="left", sort=False)
    ego["cls"] = EGO_CLASS
    cols = ["sequence", "instance", "cls", "frame", "dist", "accel"]
    out = pd.concat([tgt[cols], ego[cols]], ignore_index=True)
    for c in ("sequence", "instance", "cls"):
        out[c] = out[c].astype("string")
    out["frame"] = out["frame"].astype("int64")
    return out


def binned(df: pd.DataFrame, value_col: str, dist_col: str, bins: list[float] | np.ndarray) -> pd.DataFrame:
    """Statistics of ``value_col`` per distance bin ``[lo, hi)`` of ``dist_col``.

    Rows where either column is NaN, or the distance falls outside all bins, are not counted.
    Returns one row per bin: lo, hi, count, mean, max, median (NaN statistics for empty bins).
    """
    edges = np.asarray(bins, dtype=np.float64)
    if edges.ndim != 1 or len(edges) < 2 or not np.all(np.diff(edges) > 0):
        raise ValueError(f"bins must be a strictly increasing list of at least 2 edges, got {list(edges)}")
    v = df[value_col].to_numpy(dtype=np.float64)  # (N,)
    d = df[dist_col].to_numpy(dtype=np.float64)  # (N,)
    ok = np.isfinite(v) & np.isfinite(d)
    b = np.searchsorted(edges, d[ok], side="right") - 1  # bin index, [lo, hi)
    inside = (b >= 0) & (b < len(edges) - 1)
    vals = pd.DataFrame({"bin": b[inside], "v": v[ok][inside]})
    g = vals.groupby("bin")["v"].agg(["count", "mean", "max", "median"])
    g = g.reindex(np.arange(len(edges) - 1))
    out = pd.DataFrame({"lo": edges[:-1], "hi": edges[1:]})
    out["count"] = g["count"].fillna(0).astype("int64").to_numpy()
    for c in ("mean", "max", "median"):
        out[c] = g[c].to_numpy(dtype=np.float64)
    return out


def ego_braking_fraction(
    agents: pd.DataFrame, sequences: pd.DataFrame, smooth_s: float, decel_mps2: float, radius_m: float
) -> float:
    """Fraction of sequences (with an ego) where the ego brakes for someone close ahead.

    A sequence counts when at one frame the ego's smoothed longitudinal deceleration
    ``-(a . v / |v|)`` exceeds ``decel_mps2`` while a ped/bike is within ``radius_m`` (raw xy
    distance) and ahead: positive projection of (agent - ego) on the ego's velocity direction.
    Frames where the ego's speed is zero or unknown (track ends) never count.  The denominator is
    the number of sequences with at least one ego row; NaN when there is none (e.g. ETH/UCY).
    """
    kin = kinematics(agents, sequences, smooth_s)
    ego_rows = kin[_is_ego(kin)]
    n_seq = ego_rows["sequence"].nunique()
    if n_seq == 0:
        return float("nan")
    both = _with_ego(kin, ["x", "y", "vx", "vy", "ax", "ay"])
    speed = np.hypot(both["ego_vx"], both["ego_vy"]).to_numpy()  # (M,)
    with np.errstate(invalid="ignore", divide="ignore"):
        ux = both["ego_vx"].to_numpy() / speed
        uy = both["ego_vy"].to_numpy() / speed
    a_long = both["ego_ax"].to_numpy() * ux + both["ego_ay"].to_numpy() * uy  # (M,)
    rx = (both["x"] - both["ego_x"]).to_numpy()
    ry = (both["y"] - both["ego_y"]).to_numpy()
    ahead = rx * ux + ry * uy > 0
    close = np.hypot(rx, ry) <= radius_m
    braking = (-a_long > decel_mps2) & (speed > 0)
    hit = braking & ahead & close  # NaN comparisons are False
    return float(both.loc[hit, "sequence"].nunique() / n_seq)
