"""Test helper (not a test module): small synthetic ``Windows`` of straight constant-velocity tracks.

Every window holds an ego row (class ego, never a target) followed by ``agents_per_window`` target
agents alternating ped / bike, each moving on a straight line at a constant velocity, so the
constant-velocity prediction is exact.  Velocity features of both protocols are the true velocity,
accelerations 0.  ``closest_approach`` cycles through ``approaches``.
"""
from __future__ import annotations

import numpy as np
import pandas as pd

from pvi.data.schema import CLASS_ID
from pvi.data.windows import Windows

PROTOCOLS = ("leak_free", "paper")


def straight_windows(
    n_windows: int = 6,
    agents_per_window: int = 3,
    obs_len: int = 5,
    pred_len: int = 30,
    dt: float = 0.1,
    seed: int = 0,
    sequences: list[str] | None = None,
    approaches: tuple[float, ...] = (3.0, 9.0, 25.0, float("nan")),
) -> Windows:
    rng = np.random.default_rng(seed)
    sequences = sequences or [f"s{i % 3}" for i in range(n_windows)]
    steps = np.arange(-(obs_len - 1), pred_len + 1) * dt  # (obs_len + pred_len,) seconds from t
    hist, fut, vel, cls, target, agent_rows, starts = [], [], [], [], [], [], [0]
    for w in range(n_windows):
        for a in range(agents_per_window + 1):
            kind = "ego" if a == 0 else ("ped" if a % 2 else "bike")
            p0 = rng.uniform(-20, 20, 2)
            v = rng.uniform(-1.5, 1.5, 2) if kind != "ego" else np.array([6.0, 0.0])
            track = p0[None] + v[None] * steps[:, None]  # (obs_len + pred_len, 2)
            hist.append(track[:obs_len])
            fut.append(track[obs_len:])
            vel.append(np.repeat(v[None], obs_len, 0))
            cls.append(CLASS_ID[kind])
            target.append(kind != "ego")
            ca = float("nan") if kind == "ego" else approaches[(w + a) % len(approaches)]
            agent_rows.append({"window": w, "instance": str(a), "cls": kind, "dist_to_ego": 1.0, "closest_approach": ca})
        starts.append(starts[-1] + agents_per_window + 1)
    n = len(cls)
    vel_arr = np.asarray(vel, np.float32)  # (A, obs_len, 2)
    feats = {}
    for p in PROTOCOLS:
        feats[f"vel_{p}"] = vel_arr
        feats[f"acc_{p}"] = np.zeros_like(vel_arr)
    agents = pd.DataFrame(agent_rows)
    agents["instance"] = agents["instance"].astype("string")
    agents["cls"] = agents["cls"].astype("string")
    return Windows(
        dt=dt,
        hist=np.asarray(hist, np.float32),
        hist_mask=np.ones((n, obs_len), bool),
        fut=np.asarray(fut, np.float32),
        fut_mask=np.ones((n, pred_len), bool),
        cls=np.asarray(cls, np.int8),
        is_target=np.asarray(target, bool),
        window_start=np.asarray(starts, np.int64),
        windows=pd.DataFrame({
            "window": np.arange(n_windows, dtype=np.int64),
            "sequence": pd.array(sequences, dtype="string"),
            "frame": np.arange(n_windows, dtype=np.int64) * 5,
            "timestamp": np.arange(n_windows, dtype=np.int64) * 500_000,
        }),
        agents=agents,
        feats=feats,
    )


def splits_for(w: Windows, mapping: dict[str, str]) -> pd.DataFrame:
    """A splits table (sequence, split) from ``{sequence: split}``."""
    seqs = sorted(mapping)
    return pd.DataFrame({"sequence": pd.array(seqs, dtype="string"), "split": pd.array([mapping[s] for s in seqs], dtype="string")})
