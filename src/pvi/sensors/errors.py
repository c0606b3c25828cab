"""The one error type of sensor files: names the file and the field that failed."""
from __future__ import annotations

from pathlib import Path


class SensorFileError(Exception):
    """A sensor file that is missing, does not decode or has a wrong layout (``field`` says which
    part: ``file``, ``jpeg``, ``image_size``, ``pcd_header``, ``points``, ...)."""

    def __init__(self, path: str | Path, field: str, reason: str):
        super().__init__(f"{path}: {field}: {reason}")
        self.path, self.field, self.reason = str(path), field, reason
