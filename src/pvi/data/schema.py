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

import ctypes
import errno
import os
import shutil
import signal
import sys
import uuid
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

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
    "severity": "string",  # defect (the input is wrong) | info (a property of the recording, handled)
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


# ----------------------------------------------------------------------------------------------
# Output paths of the data stages (ingest, extract, split, resample, combine)
# ----------------------------------------------------------------------------------------------
class OutputError(ValueError):
    """An output path a stage cannot write; the message names the path and what is wrong."""


def check_output(path: str | Path, kind: str = "folder", marker: str | None = None) -> Path:
    """``path`` as a ``Path`` if a stage can write it (``kind`` folder or file), else ``OutputError``.

    Checked before any input is read: ``path`` must not be an existing entry of the other kind,
    an existing non-empty folder must be an earlier output of the stage (hold the file ``marker``:
    a stage replaces its output folder whole and must never delete a user's folder), every existing
    ancestor must be a folder, and the nearest existing ancestor must be writable (missing parents
    are created by the stage, as a fresh clone has no ``data/interim/``).
    """
    path = Path(path)
    if kind not in ("folder", "file"):
        raise ValueError(f"check_output: kind {kind!r} is not folder|file")
    if path.exists() and (path.is_dir() != (kind == "folder")):
        raise OutputError(f"{path}: output {kind} expected, but a {'folder' if path.is_dir() else 'file'} "
                          f"is there (choose another --out)")
    if marker and path.is_dir() and any(path.iterdir()) and not (path / marker).exists():
        raise OutputError(f"{path}: the folder holds other files and is no earlier output of this stage "
                          f"(no {marker}); choose another --out (the stage replaces its output folder whole)")
    parent = path.absolute().parent
    while not parent.exists():
        parent = parent.parent
    if not parent.is_dir():
        raise OutputError(f"{path}: cannot create the output {kind}: {parent} is a file, not a folder")
    if not os.access(parent, os.W_OK | os.X_OK):
        raise OutputError(f"{path}: cannot create the output {kind}: {parent} is not writable")
    return path


FREE_SPACE_MARGIN = 1.05  # an output's estimated size x this must be free (file-system overhead)


def existing_ancestor(path: str | Path) -> Path:
    """``path`` itself or its nearest existing ancestor (where a new output would be created)."""
    p = Path(path).absolute()
    while not p.exists() and p != p.parent:
        p = p.parent
    return p


def check_free_space(path: str | Path, need_bytes: float, what: str = "the output") -> None:
    """``OutputError`` naming ``path`` when its file system has less free space than ``need_bytes``
    (x ``FREE_SPACE_MARGIN``): checked before writing, so a full disk never leaves a half output
    (and a memory-mapped write never dies of SIGBUS)."""
    where = existing_ancestor(path)
    free = shutil.disk_usage(where).free
    if free < need_bytes * FREE_SPACE_MARGIN:
        raise OutputError(f"{path}: not enough free space for {what}: needs ~{_size(need_bytes)}, "
                          f"{_size(free)} free on the file system of {where}; free some space or choose another --out")


def _size(n: float) -> str:
    for unit in ("bytes", "KiB", "MiB", "GiB"):
        if n < 1024 or unit == "GiB":
            return f"{n:.0f} {unit}" if unit == "bytes" else f"{n:.1f} {unit}"
        n /= 1024
    return f"{n:.1f} TiB"


WRITE_ERRNOS = {errno.ENOSPC: "the disk is full", errno.EDQUOT: "the disk quota is exceeded",
                errno.EROFS: "the file system is read-only", errno.EACCES: "permission denied",
                errno.EPERM: "operation not permitted", errno.ENAMETOOLONG: "a file name is too long",
                errno.EIO: "input/output error"}


def write_error_message(out: str | Path, e: OSError) -> str:
    """One line for an ``OSError`` while writing the output ``out``: the path that failed, what the
    error means, and that the earlier output (if any) is left as it was (``atomic_output``)."""
    what = WRITE_ERRNOS.get(e.errno or -1, e.strerror or str(e))
    where = e.filename or out
    return (f"{out}: cannot write the output: {where}: [Errno {e.errno}] {what}; nothing was written "
            f"(an earlier output at {out}, if any, is left as it was)")


@contextmanager
def atomic_output(path: str | Path) -> Iterator[Path]:
    """Write an output (folder or file) under a temporary name beside ``path``; on success it
    replaces ``path`` in one rename, on any error the temporary is removed and ``path`` (an older
    output, if any) is left as it was -- never half-written, never stale-but-looking-new.

    Yields the temporary path to write to (it does not exist yet).
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    _remove_stale(path)
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}-{uuid.uuid4().hex[:8]}")
    try:
        yield tmp
        old = path.with_name(f".{path.name}.old-{os.getpid()}-{uuid.uuid4().hex[:8]}")
        if path.exists():
            os.replace(path, old)
        try:
            os.replace(tmp, path)
        except OSError:
            if old.exists():
                os.replace(old, path)
            raise
        _remove(old)
    finally:
        _remove(tmp)


def _remove_stale(path: Path) -> None:
    """Remove the temporaries beside ``path`` that a killed run of a stage left (SIGKILL, power loss:
    no ``finally`` ran); named ``.<name>.tmp-<pid>-<hex>``, only those whose process is gone."""
    for kind in ("tmp", "old"):
        for p in path.parent.glob(f".{path.name}.{kind}-*-*"):
            pid = p.name[len(f".{path.name}.{kind}-"):].split("-", 1)[0]
            if pid.isdigit() and not _pid_alive(int(pid)):
                if kind == "old" and not path.exists() and not path.is_symlink():
                    os.replace(p, path)  # killed between the two renames: the earlier output back
                else:
                    _remove(p)


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def _remove(p: Path) -> None:
    if p.is_dir() and not p.is_symlink():
        shutil.rmtree(p)
    elif p.exists() or p.is_symlink():
        p.unlink()


# ----------------------------------------------------------------------------------------------
# Worker processes of the stages
# ----------------------------------------------------------------------------------------------
PR_SET_PDEATHSIG = 1  # linux/prctl.h


def die_with_parent(parent: int | None = None) -> None:
    """Make this (worker) process die when its parent dies (SIGKILL, SIGBUS, the out-of-memory
    killer: no worker is left running): ``prctl(PR_SET_PDEATHSIG, SIGKILL)`` on Linux; and when
    ``parent`` is given and is no longer the parent (it died before this ran), exit at once.  A
    pool's ``initializer`` (``initargs=(os.getpid(),)``), or ``os.register_at_fork(after_in_child=...)``."""
    if sys.platform.startswith("linux"):
        try:
            ctypes.CDLL(None, use_errno=True).prctl(PR_SET_PDEATHSIG, signal.SIGKILL)
        except (OSError, AttributeError):
            pass
    if parent is not None and os.getppid() != parent:
        os._exit(1)
