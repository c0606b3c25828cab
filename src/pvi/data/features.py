"""Visual features of the prediction targets (the render stage's ``data/features/<dataset>/``),
memory-mapped and looked up by agent row.

The contract (written by the render stage; read here):

* ``index.parquet``: one row per prediction target; columns used here: ``row`` (int64, the agent
  row in the FULL windows arrays of ``data/processed/<dataset>/windows``, unique), ``has_camera``,
  ``in_view``, ``has_lidar`` (bool).  Other columns (window, sequence, frame, instance, cls,
  bev_points, dist_to_ego, ...) are carried but not read.
* ``crops.npy``: uint8 (N, P, P, 3) RGB camera crops aligned with the index rows (zeros where none);
* ``bev.npy``: float16 (N, C, G, G) lidar bird's-eye-view rasters aligned with the index rows,
  rows along the ego heading; ``bev_north.npy`` (read instead for ``bev_frame`` ``north``; written
  with ``render.bev_north``): the same rasters north-up (world axes);
* ``scene.npy`` (read for visual ``scene``, SoPhie): float16 (N, C_s, G_s, G_s) north-up scene rasters
  (``pvi.sensors.scene``), with index column ``has_scene``;
* ``meta.json``: channel names and sizes; when it lists ``bev_channels`` (names) their number must
  be C.  Sizes are otherwise taken from the arrays themselves.

Windows rows are the full arrays' rows: ``pvi.train.runs.load_split`` adds the column
``source_row`` to a split's ``agents`` table so a split's rows can be mapped back.  Agent rows that
are not in the index (non-targets, the ego), or whose ``has_camera`` / ``has_lidar`` is false, get
a false mask and zeros; so do camera crops of targets that are not ``in_view`` (behind the camera
or outside the image: the render stage stores an all-zero crop for them, which is no picture of
the agent; 37 % of the default Euro-PVI targets).  The model replaces every false-mask row with a
learned "missing" embedding.
"""
from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import torch

from pvi.data.windows import Windows

INDEX_FILE, CROPS_FILE, BEV_FILE, META_FILE = "index.parquet", "crops.npy", "bev.npy", "meta.json"
SCENE_FILE = "scene.npy"
BEV_FILES = {"ego": BEV_FILE, "north": "bev_north.npy"}  # bev_frame -> the BEV file (render.bev_north writes north)
INDEX_COLUMNS = ("row", "has_camera", "in_view", "has_lidar")
SOURCE_ROW = "source_row"  # agents column: row of the full windows arrays (pvi.train.runs.load_split)
MODALITIES = {"none": (), "camera": ("camera",), "lidar": ("lidar",), "camera+lidar": ("camera", "lidar"),
              "scene": ("scene",)}
RGB_MAX = 255.0


@dataclass
class VisualFeatures:
    """One features folder: the index and the memory-mapped crops / BEV arrays."""

    folder: Path
    rows: np.ndarray  # (N,) int64 sorted full-windows agent rows of the index
    order: np.ndarray  # (N,) int64 index-row position of each entry of ``rows``
    has_camera: np.ndarray  # (N,) bool, in index order: a crop of the agent exists (camera file AND in view)
    has_lidar: np.ndarray  # (N,) bool
    crops: np.ndarray  # (N, P, P, 3) uint8 (memory map)
    bev: np.ndarray  # (N, C, G, G) float16 (memory map)
    meta: dict[str, Any]
    modalities: tuple[str, ...] = ("camera", "lidar")  # what ``take`` returns
    has_scene: np.ndarray | None = None  # (N,) bool, in index order (visual scene only)
    scene: np.ndarray | None = None  # (N, C_s, G_s, G_s) float16 (memory map; visual scene only)

    @classmethod
    def load(cls, folder: str | Path, visual: str = "camera+lidar", bev_frame: str = "ego") -> "VisualFeatures":
        """Open ``folder`` for the run's ``visual`` kind, its BEV in ``bev_frame`` (``ego``: bev.npy,
        ``north``: bev_north.npy); a clear error naming the file and field for anything missing or
        inconsistent."""
        folder = Path(folder)
        if visual not in MODALITIES or visual == "none":
            raise ValueError(f"{folder}: visual {visual!r} has no features (known: {', '.join(k for k in MODALITIES if k != 'none')})")
        if bev_frame not in BEV_FILES:
            raise ValueError(f"{folder}: bev_frame {bev_frame!r} unknown (known: {', '.join(BEV_FILES)})")
        bev_file = BEV_FILES[bev_frame]
        if bev_frame != "ego" and not (folder / bev_file).is_file():
            raise FileNotFoundError(f"{folder / bev_file}: missing (bev_frame {bev_frame}: run the render stage "
                                    f"with render.bev_north: true)")
        wants_scene = "scene" in MODALITIES[visual]
        for name in (INDEX_FILE, CROPS_FILE, bev_file, META_FILE, *((SCENE_FILE,) if wants_scene else ())):
            if not (folder / name).is_file():
                raise FileNotFoundError(f"{folder / name}: missing (run the render stage)")
        try:
            meta = json.loads((folder / META_FILE).read_text())
        except json.JSONDecodeError as exc:
            raise ValueError(f"{folder / META_FILE}: not valid JSON ({exc})") from exc
        index = pd.read_parquet(folder / INDEX_FILE)
        for col in (*INDEX_COLUMNS, *(("has_scene",) if wants_scene else ())):
            if col not in index.columns:
                raise ValueError(f"{folder / INDEX_FILE}: column {col!r} missing (have: {list(index.columns)})")
        rows = index["row"].to_numpy()
        if not np.issubdtype(rows.dtype, np.integer) or (rows < 0).any():
            raise ValueError(f"{folder / INDEX_FILE}: field 'row' must be non-negative integers")
        if len(np.unique(rows)) != len(rows):
            raise ValueError(f"{folder / INDEX_FILE}: field 'row' repeats agent rows")
        crops = np.load(folder / CROPS_FILE, mmap_mode="r")
        bev = np.load(folder / bev_file, mmap_mode="r")
        n = len(index)
        if crops.dtype != np.uint8 or crops.ndim != 4 or crops.shape[0] != n or crops.shape[3] != 3 or crops.shape[1] != crops.shape[2]:
            raise ValueError(f"{folder / CROPS_FILE}: expected uint8 ({n}, P, P, 3), got {crops.dtype} {crops.shape}")
        if bev.ndim != 4 or bev.shape[0] != n or bev.shape[2] != bev.shape[3] or not np.issubdtype(bev.dtype, np.floating):
            raise ValueError(f"{folder / bev_file}: expected float (N={n}, C, G, G), got {bev.dtype} {bev.shape}")
        names = meta.get("bev_channels")
        if isinstance(names, list) and len(names) != bev.shape[1]:
            raise ValueError(f"{folder / META_FILE}: field 'bev_channels' names {len(names)} channels, {bev_file} has {bev.shape[1]}")
        scene = has_scene = None
        if wants_scene:
            scene = np.load(folder / SCENE_FILE, mmap_mode="r")
            if scene.ndim != 4 or scene.shape[0] != n or scene.shape[2] != scene.shape[3] or not np.issubdtype(scene.dtype, np.floating):
                raise ValueError(f"{folder / SCENE_FILE}: expected float (N={n}, C, G, G), got {scene.dtype} {scene.shape}")
            names = meta.get("scene_channels")
            if isinstance(names, list) and len(names) != scene.shape[1]:
                raise ValueError(f"{folder / META_FILE}: field 'scene_channels' names {len(names)} channels, "
                                 f"scene.npy has {scene.shape[1]}")
            has_scene = index["has_scene"].to_numpy(dtype=bool)
        order = np.argsort(rows, kind="stable")
        return cls(folder, rows[order].astype(np.int64), order.astype(np.int64),
                   index["has_camera"].to_numpy(dtype=bool) & index["in_view"].to_numpy(dtype=bool),
                   index["has_lidar"].to_numpy(dtype=bool),
                   crops, bev, meta, MODALITIES[visual], has_scene, scene)

    @property
    def crop_px(self) -> int:
        return int(self.crops.shape[1])

    @property
    def bev_channels(self) -> int:
        return int(self.bev.shape[1])

    @property
    def bev_px(self) -> int:
        return int(self.bev.shape[2])

    @property
    def scene_channels(self) -> int:
        return int(self.scene.shape[1]) if self.scene is not None else 0

    def lookup(self, source_rows: np.ndarray) -> np.ndarray:
        """(k,) int64 index row of each full-windows agent row, -1 where the index has none."""
        source_rows = np.asarray(source_rows, dtype=np.int64)
        if len(self.rows) == 0:
            return np.full(len(source_rows), -1, dtype=np.int64)
        pos = np.minimum(np.searchsorted(self.rows, source_rows), len(self.rows) - 1)  # (k,)
        return np.where(self.rows[pos] == source_rows, self.order[pos], -1)

    def take(self, w: Windows, rows: np.ndarray) -> dict[str, torch.Tensor]:
        """The ``Batch`` visual fields for agent rows ``rows`` of ``w`` (a split of the full windows)."""
        if SOURCE_ROW not in w.agents.columns:
            raise ValueError(f"{self.folder}: windows agents lack column {SOURCE_ROW!r} "
                             "(load splits with pvi.train.runs.load_split)")
        idx = self.lookup(w.agents[SOURCE_ROW].to_numpy()[rows])  # (A,)
        have = idx >= 0
        out: dict[str, torch.Tensor] = {}
        if "camera" in self.modalities:
            mask = have & self.has_camera[np.maximum(idx, 0)]  # (A,)
            img = np.zeros((len(idx), 3, self.crop_px, self.crop_px), dtype=np.float32)  # (A, 3, P, P)
            if mask.any():
                img[mask] = np.asarray(self.crops[idx[mask]]).transpose(0, 3, 1, 2) / RGB_MAX
            out["camera"], out["camera_mask"] = torch.from_numpy(img), torch.from_numpy(mask)
        if "lidar" in self.modalities:
            mask = have & self.has_lidar[np.maximum(idx, 0)]
            grid = np.zeros((len(idx), self.bev_channels, self.bev_px, self.bev_px), dtype=np.float32)
            if mask.any():
                grid[mask] = np.asarray(self.bev[idx[mask]], dtype=np.float32)
            out["lidar"], out["lidar_mask"] = torch.from_numpy(grid), torch.from_numpy(mask)
        if "scene" in self.modalities:
            mask = have & self.has_scene[np.maximum(idx, 0)]
            g = self.scene.shape[2]
            grid = np.zeros((len(idx), self.scene_channels, g, g), dtype=np.float32)
            if mask.any():
                grid[mask] = np.asarray(self.scene[idx[mask]], dtype=np.float32)
            out["scene"], out["scene_mask"] = torch.from_numpy(grid), torch.from_numpy(mask)
        return out
