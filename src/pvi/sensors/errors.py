"""The one error type of sensor files: names the file and the field that failed."""
from __future__ import annotations

from pathlib import Path


class SensorFileError(Exception):
    """A sensor file that is missing, does not decode or has a wrong layout (``field`` says which
    part: ``file``, ``jpeg``, ``image_size``, ``pcd_header``, ``points``, ...)."""

    def __init__(self, path: str | Path, field: str, reason: str):
        super().__init__(f"{path}: {field}: {reason}")
        self.path, self.field, self.reason = str(path), field, reason


def read_sensor_file(path: str | Path, max_bytes: float | None = None) -> bytes:
    """The bytes of a sensor file; ``SensorFileError`` (field ``file``) when it cannot be read or is
    larger than ``max_bytes`` (checked before reading: a stray multi-gigabyte file in a sensor
    folder would be read whole into memory, in every worker)."""
    try:
        if max_bytes is not None:
            size = Path(path).stat().st_size
            if size > max_bytes:
                raise SensorFileError(path, "file", f"{size} bytes is larger than render.max_sensor_file_mb = "
                                                    f"{max_bytes / 2**20:g} MB: not the sensor file of one frame")
        return Path(path).read_bytes()
    except OSError as e:
        raise SensorFileError(path, "file", f"cannot read: {e.strerror or e}") from None
