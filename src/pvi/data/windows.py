"""Windows: scene snapshots flat over agents, the one input every model and metric reads.

A window is one scene at a last observed frame ``t``: every agent present at ``t`` (ego included),
each with up to ``obs_len`` observed positions (frames ``t-obs_len+1 .. t``) and ``pred_len``
future positions (frames ``t+1 .. t+pred_len``), masked where absent.  Agents of window ``w`` are
rows ``window_start[w]:window_start[w+1]`` of every per-agent array (like Social-GAN's
``seq_start_end``), so any number of agents batches without padding loops.

Positions are metres in a per-window frame: ``hist`` / ``fut`` are float32 offsets from the
window's ``origin`` (float64, the position at ``t`` of the window's first agent row: the ego when
it is in the window), so world coordinates of any size (UTM: x ~ 650 km, y ~ 5,640 km, where
float32 spacing is 0.5 m) keep millimetres.  The world position of agent row ``a`` is
``origin[window of a] + hist[a]`` (``world_hist`` / ``world_fut``).  Every consumer that compares
positions of one window (models, metrics, plots of one window) works in this frame unchanged;
models' samples are in it too.  Differences (velocities, distances) are frame-independent.

``dt`` is the measured frame step (median over the sequences, real clocks drift and jitter) and
``clock_tolerance_steps`` the stated tolerance with which a duration in seconds counts as a whole
number of those steps (``pvi.metrics.displacement.horizon_steps``, the transfer / joint dt checks).

On disk a ``Windows`` is a folder of ``.npy`` arrays (memory-mappable, byte-deterministic) plus two
parquet tables: ``windows.parquet`` (one row per window) and ``agents.parquet`` (one row per agent
row).  Derivative features are stored per protocol (``vel_<protocol>``, ``acc_<protocol>``).
"""
from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pandas as pd

def same_frame_step(dt_a: float, dt_b: float, n_steps: int, tolerance_steps: float | None) -> bool:
    """Whether two measured frame steps are the same step: over ``n_steps`` steps (the predicted
    horizon) they drift apart by at most ``tolerance_steps`` of a step (``None``: float noise,
    1e-6 relative)."""
    if tolerance_steps is None:
        return abs(dt_a - dt_b) <= FLOAT_NOISE_REL * max(abs(dt_a), abs(dt_b))
    return n_steps * abs(dt_a / dt_b - 1) <= tolerance_steps


FLOAT_NOISE_REL = 1e-6  # equal frame steps up to float rounding, where no clock tolerance is stated
ARRAYS = ("hist", "hist_mask", "fut", "fut_mask", "cls", "is_target", "window_start", "origin")
FORMAT_VERSION = 2  # 2: positions relative to a per-window origin, clock tolerance in meta.json


@dataclass
class Windows:
    """All windows of one dataset (or a selection of them).

    Arrays (A = agent rows over all windows, W = windows):
      hist        float32 (A, obs_len, 2)  positions relative to the window's origin, 0 where masked
      hist_mask   bool    (A, obs_len)
      fut         float32 (A, pred_len, 2)  (relative to the origin too)
      fut_mask    bool    (A, pred_len)
      cls         int8    (A,)             index into schema.CLASSES
      is_target   bool    (A,)             a prediction target (ped/bike, full future, >= min_obs)
      window_start int64  (W+1,)           offsets of each window's agent rows
      origin      float64 (W, 2)           world position of each window's frame origin (None: zeros)
      feats       {name: float32 (A, obs_len, 2)}  vel_<protocol>, acc_<protocol>
    Tables:
      windows  (W rows): window, sequence, frame, timestamp
      agents   (A rows): window, instance, cls, dist_to_ego, closest_approach
    """

    dt: float
    hist: np.ndarray
    hist_mask: np.ndarray
    fut: np.ndarray
    fut_mask: np.ndarray
    cls: np.ndarray
    is_target: np.ndarray
    window_start: np.ndarray
    windows: pd.DataFrame
    agents: pd.DataFrame
    feats: dict[str, np.ndarray] = field(default_factory=dict)
    origin: np.ndarray | None = None  # (W, 2) float64; None: zeros (windows built in absolute metres)
    clock_tolerance_steps: float | None = None  # None: horizon_steps' float-noise default

    def __post_init__(self) -> None:
        if self.origin is None:
            self.origin = np.zeros((self.n_windows, 2), np.float64)

    @property
    def n_windows(self) -> int:
        return len(self.window_start) - 1

    @property
    def agent_window(self) -> np.ndarray:
        """(A,) int64: the window of each agent row."""
        return np.repeat(np.arange(self.n_windows, dtype=np.int64), np.diff(self.window_start))

    def world_hist(self) -> np.ndarray:
        """(A, obs_len, 2) float64 world positions (NaN where masked)."""
        return self._world(self.hist, self.hist_mask)

    def world_fut(self) -> np.ndarray:
        """(A, pred_len, 2) float64 world positions (NaN where masked)."""
        return self._world(self.fut, self.fut_mask)

    def _world(self, rel: np.ndarray, mask: np.ndarray) -> np.ndarray:
        out = np.asarray(self.origin, np.float64)[self.agent_window][:, None] + np.asarray(rel, np.float64)
        return np.where(np.asarray(mask)[..., None], out, np.nan)

    @property
    def n_agents(self) -> int:
        return len(self.cls)

    @property
    def obs_len(self) -> int:
        return self.hist.shape[1]

    @property
    def pred_len(self) -> int:
        return self.fut.shape[1]

    def nbytes(self) -> int:
        """Bytes of the arrays ``save`` writes (the tables add a little)."""
        arrays = [getattr(self, n) for n in ARRAYS] + list(self.feats.values())
        return int(sum(np.asarray(a).nbytes for a in arrays))

    def save(self, folder: str | Path) -> None:
        folder = Path(folder)
        folder.mkdir(parents=True, exist_ok=True)
        for name in ARRAYS:
            np.save(folder / f"{name}.npy", np.ascontiguousarray(getattr(self, name)))
        for name, arr in sorted(self.feats.items()):
            np.save(folder / f"feat_{name}.npy", np.ascontiguousarray(arr))
        self.windows.to_parquet(folder / "windows.parquet", index=False)
        self.agents.to_parquet(folder / "agents.parquet", index=False)
        meta = {"format_version": FORMAT_VERSION, "dt": self.dt, "clock_tolerance_steps": self.clock_tolerance_steps,
                "feats": sorted(self.feats)}
        (folder / "meta.json").write_text(json.dumps(meta, indent=1) + "\n")

    @classmethod
    def load(cls, folder: str | Path, mmap: bool = False) -> "Windows":
        folder = Path(folder)
        meta_path = folder / "meta.json"
        if not meta_path.exists():
            raise FileNotFoundError(f"{folder}: no meta.json, not a windows folder (run the extract stage)")
        meta = json.loads(meta_path.read_text())
        if meta.get("format_version") != FORMAT_VERSION:
            raise ValueError(f"{meta_path}: windows format {meta.get('format_version')}, this code reads "
                             f"{FORMAT_VERSION} (re-run the extract stage)")
        mode = "r" if mmap else None
        arrays = {n: _load_array(folder / f"{n}.npy", mode) for n in ARRAYS}
        feats = {n: _load_array(folder / f"feat_{n}.npy", mode) for n in meta["feats"]}
        tol = meta["clock_tolerance_steps"]
        return cls(
            dt=float(meta["dt"]),
            clock_tolerance_steps=None if tol is None else float(tol),
            windows=pd.read_parquet(folder / "windows.parquet"),
            agents=pd.read_parquet(folder / "agents.parquet"),
            feats=feats,
            **arrays,
        )

    def select(self, window_ids: np.ndarray) -> "Windows":
        """The windows whose index (row of ``self.windows``) is in ``window_ids``, in that order."""
        window_ids = np.asarray(window_ids, dtype=np.int64)
        starts, ends = self.window_start[window_ids], self.window_start[window_ids + 1]
        rows = np.concatenate([np.arange(s, e) for s, e in zip(starts, ends)]) if len(window_ids) else np.zeros(0, np.int64)
        counts = ends - starts
        new_start = np.concatenate([[0], np.cumsum(counts)]).astype(np.int64)
        win = self.windows.iloc[window_ids].reset_index(drop=True)
        agents = self.agents.iloc[rows].reset_index(drop=True)
        old_to_new = {int(o): i for i, o in enumerate(win["window"])}
        agents["window"] = agents["window"].map(old_to_new).astype("int64")
        win["window"] = np.arange(len(win), dtype=np.int64)
        return Windows(
            dt=self.dt,
            hist=np.asarray(self.hist[rows]),
            hist_mask=np.asarray(self.hist_mask[rows]),
            fut=np.asarray(self.fut[rows]),
            fut_mask=np.asarray(self.fut_mask[rows]),
            cls=np.asarray(self.cls[rows]),
            is_target=np.asarray(self.is_target[rows]),
            window_start=new_start,
            windows=win,
            agents=agents,
            feats={k: np.asarray(v[rows]) for k, v in self.feats.items()},
            origin=np.asarray(self.origin[window_ids]),
            clock_tolerance_steps=self.clock_tolerance_steps,
        )

    def split(self, name: str, splits: pd.DataFrame) -> "Windows":
        """The windows whose sequence the ``splits`` table (columns sequence, split) puts in ``name``."""
        seqs = set(splits.loc[splits["split"] == name, "sequence"])
        keep = self.windows["sequence"].isin(seqs).to_numpy()
        return self.select(np.flatnonzero(keep))


def _load_array(path: Path, mode: str | None) -> np.ndarray:
    """``np.load`` naming the file when it is missing, truncated or not a ``.npy`` (no pickles)."""
    try:
        return np.load(path, mmap_mode=mode)
    except FileNotFoundError:
        raise FileNotFoundError(f"{path}: array missing from the windows folder (re-run the extract stage)") from None
    except (OSError, ValueError, EOFError) as e:
        raise ValueError(f"{path}: unreadable array: {e} (re-run the extract stage)") from None
