"""Windows: scene snapshots flat over agents, the one input every model and metric reads.

A window is one scene at a last observed frame ``t``: every agent present at ``t`` (ego included),
each with up to ``obs_len`` observed positions (frames ``t-obs_len+1 .. t``) and ``pred_len``
future positions (frames ``t+1 .. t+pred_len``), masked where absent.  Agents of window ``w`` are
rows ``window_start[w]:window_start[w+1]`` of every per-agent array (like Social-GAN's
``seq_start_end``), so any number of agents batches without padding loops.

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

ARRAYS = ("hist", "hist_mask", "fut", "fut_mask", "cls", "is_target", "window_start")
FORMAT_VERSION = 1


@dataclass
class Windows:
    """All windows of one dataset (or a selection of them).

    Arrays (A = agent rows over all windows, W = windows):
      hist        float32 (A, obs_len, 2)  absolute world positions, 0 where masked
      hist_mask   bool    (A, obs_len)
      fut         float32 (A, pred_len, 2)
      fut_mask    bool    (A, pred_len)
      cls         int8    (A,)             index into schema.CLASSES
      is_target   bool    (A,)             a prediction target (ped/bike, full future, >= min_obs)
      window_start int64  (W+1,)           offsets of each window's agent rows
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

    @property
    def n_windows(self) -> int:
        return len(self.window_start) - 1

    @property
    def n_agents(self) -> int:
        return len(self.cls)

    @property
    def obs_len(self) -> int:
        return self.hist.shape[1]

    @property
    def pred_len(self) -> int:
        return self.fut.shape[1]

    def save(self, folder: str | Path) -> None:
        folder = Path(folder)
        folder.mkdir(parents=True, exist_ok=True)
        for name in ARRAYS:
            np.save(folder / f"{name}.npy", np.ascontiguousarray(getattr(self, name)))
        for name, arr in sorted(self.feats.items()):
            np.save(folder / f"feat_{name}.npy", np.ascontiguousarray(arr))
        self.windows.to_parquet(folder / "windows.parquet", index=False)
        self.agents.to_parquet(folder / "agents.parquet", index=False)
        meta = {"format_version": FORMAT_VERSION, "dt": self.dt, "feats": sorted(self.feats)}
        (folder / "meta.json").write_text(json.dumps(meta, indent=1) + "\n")

    @classmethod
    def load(cls, folder: str | Path, mmap: bool = False) -> "Windows":
        folder = Path(folder)
        meta_path = folder / "meta.json"
        if not meta_path.exists():
            raise FileNotFoundError(f"{folder}: no meta.json, not a windows folder (run the extract stage)")
        meta = json.loads(meta_path.read_text())
        mode = "r" if mmap else None
        arrays = {n: np.load(folder / f"{n}.npy", mmap_mode=mode) for n in ARRAYS}
        feats = {n: np.load(folder / f"feat_{n}.npy", mmap_mode=mode) for n in meta["feats"]}
        return cls(
            dt=float(meta["dt"]),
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
        )

    def split(self, name: str, splits: pd.DataFrame) -> "Windows":
        """The windows whose sequence the ``splits`` table (columns sequence, split) puts in ``name``."""
        seqs = set(splits.loc[splits["split"] == name, "sequence"])
        keep = self.windows["sequence"].isin(seqs).to_numpy()
        return self.select(np.flatnonzero(keep))
