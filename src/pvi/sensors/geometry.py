"""Rigid transforms of the calibration chain world -> ego -> sensor -> image (float64 throughout)."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np


def quat_to_matrix(q: np.ndarray) -> np.ndarray:
    """Rotation matrix (3, 3) of a quaternion w, x, y, z (normalised here; need not be unit)."""
    w, x, y, z = np.asarray(q, dtype=np.float64) / np.linalg.norm(q)
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]])


def yaw_of(q: np.ndarray) -> float:
    """Heading (rad, from +x towards +y) of the x axis of a w, x, y, z rotation."""
    r = quat_to_matrix(q)
    return float(np.arctan2(r[1, 0], r[0, 0]))


@dataclass(frozen=True)
class Pose:
    """A rigid transform child -> parent: ``p_parent = rot @ p_child + trans``."""

    rot: np.ndarray  # (3, 3)
    trans: np.ndarray  # (3,)

    @classmethod
    def from_tq(cls, translation: np.ndarray, rotation_wxyz: np.ndarray) -> "Pose":
        t = np.asarray(translation, dtype=np.float64)
        q = np.asarray(rotation_wxyz, dtype=np.float64)
        if t.shape != (3,) or q.shape != (4,) or not (np.isfinite(t).all() and np.isfinite(q).all()):
            raise ValueError(f"pose needs a finite [3] translation and [4] quaternion, got {t!r}, {q!r}")
        return cls(quat_to_matrix(q), t)

    def apply(self, p: np.ndarray) -> np.ndarray:
        """Child -> parent of points (N, 3)."""
        return p @ self.rot.T + self.trans

    def inverse_apply(self, p: np.ndarray) -> np.ndarray:
        """Parent -> child of points (N, 3)."""
        return (p - self.trans) @ self.rot

    def then(self, parent: "Pose") -> "Pose":
        """The composition child -> parent's parent (``parent`` maps this pose's parent onward)."""
        return Pose(parent.rot @ self.rot, parent.rot @ self.trans + parent.trans)


def sensor_to_world(ego: Pose, calib: Pose) -> Pose:
    """Sensor -> world of a sensor with calibration ``calib`` (sensor -> vehicle) on an ego at
    pose ``ego`` (vehicle -> world)."""
    return calib.then(ego)


def project(points_world: np.ndarray, cam_to_world: Pose, intrinsic: np.ndarray
            ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Pixels of world points (N, 3): ``u, v`` (N,) (NaN where not in front, depth <= 0) and the
    depth ``z`` (N,) along the optical axis (metres, camera frame)."""
    p = cam_to_world.inverse_apply(np.atleast_2d(points_world))  # (N, 3) camera frame
    k = np.asarray(intrinsic, dtype=np.float64).reshape(3, 3)
    depth = p[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        h = p @ k.T
        u = np.where(depth > 0, h[:, 0] / depth, np.nan)
        v = np.where(depth > 0, h[:, 1] / depth, np.nan)
    return u, v, depth


def in_image(u: np.ndarray, v: np.ndarray, width: int, height: int) -> np.ndarray:
    """True where the pixel (u, v) lies inside the image ``[0, width) x [0, height)``."""
    with np.errstate(invalid="ignore"):
        return (u >= 0) & (u < width) & (v >= 0) & (v < height)
