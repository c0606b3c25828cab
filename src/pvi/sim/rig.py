"""Rigid transforms and the sensor rig of the simulated vehicles (calibration records).

Conventions (the nuScenes ones, used for both datasets):

* quaternions are ``[w, x, y, z]``; ``pose_matrix(t, q)`` maps points of the child frame into the
  parent frame (``p_parent = R p_child + t``): a calibration maps sensor -> vehicle, an ego pose
  vehicle -> world;
* vehicle frame: x forward, y left, z up, origin at the rear axle on the ground;
* lidar frame: x forward, y left, z up at the sensor's optical centre;
* camera (optical) frame: x right, y down, z forward; ``intrinsic`` is the 3x3 pinhole matrix
  (no distortion: the simulated cameras are ideal pinholes).

The Euro-PVI rig is ours (the release publishes no calibration): a front camera at the windscreen
and a roof lidar at plausible heights, set in ``simulate.europvi.sensors.rig``.  The nuScenes rig
is the real one of vehicle n015 (``pvi.sim.nuscenes.CALIBRATION``).
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from pvi.sensors.geometry import quat_to_matrix  # the one copy (the render stage's geometry)

ROT_DECIMALS = 12  # calibration quaternions as written
__all__ = ["quat_to_matrix", "matrix_to_quat", "pose_matrix", "transform", "Camera", "Lidar", "pinhole",
           "forward_camera_rotation", "yaw_rotation"]


def matrix_to_quat(r: np.ndarray) -> list[float]:
    """[w, x, y, z] (w >= 0) of a rotation matrix (Shepperd's method, numerically stable)."""
    m = np.asarray(r, dtype=np.float64)
    tr = np.trace(m)
    if tr > 0:
        s = 2.0 * np.sqrt(tr + 1.0)
        q = [s / 4, (m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s]
    else:
        i = int(np.argmax(np.diag(m)))
        j, k = (i + 1) % 3, (i + 2) % 3
        s = 2.0 * np.sqrt(1.0 + m[i, i] - m[j, j] - m[k, k])
        v = np.zeros(3)
        v[i] = s / 4
        v[j] = (m[j, i] + m[i, j]) / s
        v[k] = (m[k, i] + m[i, k]) / s
        q = [(m[k, j] - m[j, k]) / s, *v]
    q = np.asarray(q)
    q = -q if q[0] < 0 else q
    return (q / np.linalg.norm(q)).tolist()


def pose_matrix(translation: Any, rotation: Any) -> np.ndarray:
    """(4, 4) homogeneous transform child -> parent from a translation and a quaternion."""
    t = np.eye(4)
    t[:3, :3] = quat_to_matrix(rotation)
    t[:3, 3] = np.asarray(translation, dtype=np.float64)
    return t


def transform(t: np.ndarray, pts: np.ndarray) -> np.ndarray:
    """Points (..., 3) mapped by the (4, 4) transform ``t``."""
    return pts @ t[:3, :3].T + t[:3, 3]


@dataclass(frozen=True)
class Camera:
    """A pinhole camera: intrinsics and its sensor -> vehicle extrinsics."""

    width: int
    height: int
    intrinsic: np.ndarray  # (3, 3)
    translation: tuple[float, float, float]
    rotation: tuple[float, float, float, float]  # w, x, y, z

    @property
    def extrinsic(self) -> np.ndarray:
        """(4, 4) camera -> vehicle."""
        return pose_matrix(self.translation, self.rotation)

    def project(self, pts_cam: np.ndarray) -> np.ndarray:
        """(..., 2) pixel coordinates (u right, v down; pixel centres at integers) of camera-frame points."""
        uvw = pts_cam @ self.intrinsic.T
        return uvw[..., :2] / uvw[..., 2:3]

    def to_json(self) -> dict[str, Any]:
        return {"modality": "camera", "translation": [float(v) for v in self.translation],
                "rotation": [round(float(v), ROT_DECIMALS) for v in self.rotation],
                "intrinsic": np.round(self.intrinsic, 6).tolist(), "width": self.width, "height": self.height}


@dataclass(frozen=True)
class Lidar:
    """A spinning lidar's sensor -> vehicle extrinsics (x forward, y left, z up)."""

    translation: tuple[float, float, float]
    rotation: tuple[float, float, float, float]

    @property
    def extrinsic(self) -> np.ndarray:
        return pose_matrix(self.translation, self.rotation)

    def to_json(self) -> dict[str, Any]:
        return {"modality": "lidar", "translation": [float(v) for v in self.translation],
                "rotation": [round(float(v), ROT_DECIMALS) for v in self.rotation]}


def pinhole(width: int, height: int, hfov_deg: float) -> np.ndarray:
    """(3, 3) intrinsics of square pixels with horizontal field of view ``hfov_deg``, principal
    point at the image centre ((W - 1) / 2, (H - 1) / 2 with pixel centres at integers)."""
    f = (width / 2.0) / np.tan(np.radians(hfov_deg) / 2.0)
    return np.array([[f, 0.0, (width - 1) / 2.0], [0.0, f, (height - 1) / 2.0], [0.0, 0.0, 1.0]])


def forward_camera_rotation(pitch_deg: float) -> list[float]:
    """Quaternion camera -> vehicle of a camera looking forward, pitched down by ``pitch_deg``."""
    p = np.radians(pitch_deg)
    z_cam = np.array([np.cos(p), 0.0, -np.sin(p)])  # optical axis
    y_cam = np.array([-np.sin(p), 0.0, -np.cos(p)])  # image down
    x_cam = np.cross(y_cam, z_cam)  # image right (= -y of the vehicle)
    return matrix_to_quat(np.column_stack([x_cam, y_cam, z_cam]))


def yaw_rotation(yaw_deg: float) -> list[float]:
    """Quaternion of a rotation by ``yaw_deg`` about +z."""
    h = np.radians(yaw_deg) / 2.0
    return [float(np.cos(h)), 0.0, 0.0, float(np.sin(h))]
