"""The normalised tables every reader produces (DESIGN.md, "Normalised data and windows").

Readers in ``pvi.formats`` convert each raw format to these tables at the reader boundary, so
nothing downstream knows which format the data came from.  All tables are written as parquet by
``ingest`` under ``data/interim/<dataset>/``.

Conventions
-----------
* ``sequence``: string id of a sequence (Euro-PVI ``seq_idx``, nuScenes scene name, ETH/UCY file stem).
* ``timestamp``: int64 microseconds.  ``t``: float seconds since the first frame of its sequence.
* ``frame``: 0-based int index of the frame inside its sequence, counted at the sequence's own frame
  step ``dt`` (taken from the timestamps, see ``pvi.formats.common.frame_step``).  A gap in the
  recording leaves frame numbers out; it never renumbers.
* Positions are metres in one world frame per sequence; ``yaw`` radians from +x towards +y
  (NaN where the format does not give one).
* ``cls``: one of ``CLASSES``; ``category`` keeps the raw label of the source format.
* The ego-vehicle appears in ``agents`` as instance ``"ego"`` with class ``"ego"`` (and its pose
  in ``frames``), so track extraction needs only one table.
"""
from __future__ import annotations

import numpy as np
import pandas as pd

CLASSES = ("ego", "ped", "bike", "vehicle", "other")
CLASS_ID = {c: i for i, c in enumerate(CLASSES)}
EGO_INSTANCE = "ego"
TARGET_CLASSES = ("ped", "bike")

# column -> dtype; the order is the on-disk order.
SEQUENCES = {
    "dataset": "string",  # europvi | nuscenes | ethucy
    "sequence": "string",
    "source_split": "string",  # the split the raw files put it in (train, valtest, val, ...)
    "location": "string",
    "dt": "float64",  # frame step in seconds, measured from the timestamps
    "n_frames": "int64",
    "has_ego": "bool",
}
FRAMES = {
    "sequence": "string",
    "frame": "int64",
    "timestamp": "int64",
    "t": "float64",
    "ego_x": "float64",
    "ego_y": "float64",
    "ego_z": "float64",
    "ego_yaw": "float64",
}
AGENTS = {
    "sequence": "string",
    "frame": "int64",
    "timestamp": "int64",
    "instance": "string",
    "cls": "string",
    "category": "string",
    "x": "float64",
    "y": "float64",
    "z": "float64",
    "yaw": "float64",
    "width": "float64",
    "length": "float64",
    "height": "float64",
}
SENSORS = {
    "sequence": "string",
    "frame": "int64",
    "timestamp": "int64",
    "sensor": "string",  # CAM_FRONT, LIDAR_TOP, camera, lidar, ...
    "path": "string",  # relative to the dataset root
    "calibration_id": "string",
    "exists": "bool",
    "ego_translation": "object",  # [3] vehicle -> world at THIS record's timestamp
    "ego_rotation": "object",  # [4] quaternion w, x, y, z, vehicle -> world at this timestamp
}
CALIBRATIONS = {
    "calibration_id": "string",
    "sensor": "string",
    "modality": "string",  # camera | lidar
    "translation": "object",  # [3] sensor -> vehicle
    "rotation": "object",  # [4] quaternion w, x, y, z, sensor -> vehicle
    "intrinsic": "object",  # [9] row-major 3x3, [] for lidar
    "width": "int64",
    "height": "int64",
}
QUARANTINE = {
    "file": "string",  # the file the problem was found in
    "field": "string",  # the field / column / record key
    "record": "string",  # which record (token, timestamp, instance ...)
    "reason": "string",
    "action": "string",  # dropped_row | dropped_track | dropped_sequence | kept | missing_file
}

TABLES = {
    "sequences": SEQUENCES,
    "frames": FRAMES,
    "agents": AGENTS,
    "sensors": SENSORS,
    "calibrations": CALIBRATIONS,
    "quarantine": QUARANTINE,
}


def empty(table: str) -> pd.DataFrame:
    """An empty frame with the columns and dtypes of ``table``."""
    spec = TABLES[table]
    return pd.DataFrame({c: pd.Series(dtype=d) for c, d in spec.items()})


def conform(df: pd.DataFrame, table: str) -> pd.DataFrame:
    """Return ``df`` with exactly the columns of ``table`` in order and with their dtypes.

    Raises ``KeyError`` naming the missing columns: a reader that forgets one is a bug.
    """
    spec = TABLES[table]
    missing = [c for c in spec if c not in df.columns]
    if missing:
        raise KeyError(f"table {table!r} lacks columns {missing}")
    out = pd.DataFrame({c: df[c].astype(d) if d != "object" else df[c] for c, d in spec.items()})
    return out.reset_index(drop=True)


def class_ids(cls: pd.Series | np.ndarray) -> np.ndarray:
    return np.array([CLASS_ID[c] for c in cls], dtype=np.int8)
