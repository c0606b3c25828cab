"""Spinning-lidar ray casting against a ``Scene`` (vectorised numpy), and the point file formats.

A sweep is one ray per (beam, azimuth): ``beams`` elevations evenly spaced from
``elevation_deg[0]`` (lowest, ring 0) to ``elevation_deg[1]`` (highest) -- HDL-64E: -24.9 to +2 deg,
HDL-32E: -30.67 to +10.67 deg (the real beams are not quite evenly spaced) -- times azimuths every
``azimuth_step_deg`` over 360 deg, all cast at one instant (no motion during the sweep).
Each ray keeps its nearest hit among:

* the ground: z = 0, or the kerb height where a raised surface (sidewalk, plaza) lies under the
  hit (a ray that passes the kerb height outside a raised surface and lands on one at z = 0 hit the
  kerb's face: it returns half way up, at the kerb);
* every convex prism of the scene (Cyrus-Beck clipping of the ray by the footprint's edge planes
  and the base/top planes), tested only on the azimuth columns its footprint spans.

Returns beyond ``max_range_m`` or within ``min_range_m`` (the own vehicle) are discarded; each
return is dropped with probability ``dropout_prob``; ranges get Gaussian noise
``range_noise_m``; intensity = material intensity (``pvi.sim.scene.INTENSITY``) + Gaussian
``intensity_noise``, clipped to 0..255.

Files: Euro-PVI ``.pcd`` written by open3d's tensor API (binary, FIELDS x y z intensity, float32,
points in the lidar frame) -- intensity survives the round trip; nuScenes ``.pcd.bin`` = float32
(N, 5) x, y, z, intensity, ring, as the devkit's ``LidarPointCloud.from_file`` reads it.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from pvi.sim.rig import Lidar
from pvi.sim.scene import INTENSITY, Scene

NUSCENES_COLUMNS = 5  # x, y, z, intensity, ring
RAISED_RES_M = 0.1  # resolution of the raised-surface lookup raster
EPS = 1e-9


@dataclass(frozen=True)
class LidarSpec:
    beams: int
    elevation_deg: tuple[float, float]  # lowest, highest beam
    azimuth_step_deg: float
    min_range_m: float
    max_range_m: float
    range_noise_m: float
    dropout_prob: float
    intensity_noise: float

    @classmethod
    def from_config(cls, c: "LidarConfig") -> "LidarSpec":  # noqa: F821 (pvi.sim.config)
        return cls(c.beams, tuple(c.elevation_deg), c.azimuth_step_deg, c.min_range_m, c.max_range_m,
                   c.range_noise_m, c.dropout_prob, c.intensity_noise)

    def directions(self) -> np.ndarray:
        """(B, A, 3) unit ray directions in the lidar frame; beam 0 = the lowest."""
        el = np.radians(np.linspace(self.elevation_deg[0], self.elevation_deg[1], self.beams))
        az = np.radians(np.arange(0.0, 360.0, self.azimuth_step_deg))
        ce = np.cos(el)[:, None]
        return np.stack([ce * np.cos(az)[None, :], ce * np.sin(az)[None, :],
                         np.broadcast_to(np.sin(el)[:, None], (len(el), len(az)))], axis=-1)


class _RaisedMap:
    """Point-in-raised-surface lookup on a raster of the scene's raised polygons."""

    def __init__(self, scene: Scene) -> None:
        self.ok = bool(scene.raised)
        if not self.ok:
            return
        allp = np.concatenate(scene.raised)
        self.lo = allp.min(axis=0)
        size = np.ceil((allp.max(axis=0) - self.lo) / RAISED_RES_M).astype(int) + 1
        self.mask = np.zeros((size[1], size[0]), np.uint8)
        cv2.fillPoly(self.mask, [np.round((p - self.lo) / RAISED_RES_M).astype(np.int32) for p in scene.raised], 1)

    def __call__(self, xy: np.ndarray) -> np.ndarray:
        if not self.ok:
            return np.zeros(xy.shape[:-1], bool)
        finite = np.isfinite(xy).all(axis=-1)
        ij = np.round((np.where(finite[..., None], xy, self.lo) - self.lo) / RAISED_RES_M).astype(np.int64)
        inside = finite & (ij[..., 0] >= 0) & (ij[..., 1] >= 0) & (ij[..., 0] < self.mask.shape[1]) & (ij[..., 1] < self.mask.shape[0])
        out = np.zeros(xy.shape[:-1], bool)
        out[inside] = self.mask[ij[inside][:, 1], ij[inside][:, 0]] > 0
        return out


def _ray_prism(o: np.ndarray, d: np.ndarray, fp: np.ndarray, z0: float, z1: float) -> np.ndarray:
    """Entry distance (R,) of rays o + t d (d (R, 3)) into a convex prism, inf where missed."""
    t_in = np.zeros(len(d))
    t_out = np.full(len(d), np.inf)
    edges = np.roll(fp, -1, axis=0) - fp
    normals = np.column_stack([edges[:, 1], -edges[:, 0]])  # outward (CCW footprint)
    num = np.sum(normals * (fp - o[:2]), axis=1)  # (K,)
    den = d[:, :2] @ normals.T  # (R, K)
    with np.errstate(divide="ignore", invalid="ignore"):
        t = num[None, :] / den
    t_out = np.minimum(t_out, np.where(den > EPS, t, np.inf).min(axis=1))
    t_in = np.maximum(t_in, np.where(den < -EPS, t, -np.inf).max(axis=1))
    never = ((np.abs(den) <= EPS) & (num[None, :] < 0)).any(axis=1)
    dz = d[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        ta, tb = (z0 - o[2]) / dz, (z1 - o[2]) / dz
    flat = np.abs(dz) <= EPS
    t_in = np.maximum(t_in, np.where(flat, -np.inf, np.minimum(ta, tb)))
    t_out = np.minimum(t_out, np.where(flat, np.inf, np.maximum(ta, tb)))
    never |= flat & ((o[2] < z0) | (o[2] > z1))
    hit = (~never) & (t_in <= t_out) & (t_in > 0)
    return np.where(hit, t_in, np.inf)


def cast_lidar(scene: Scene, ego_pose: np.ndarray, lidar: Lidar, spec: LidarSpec,
               rng: np.random.Generator) -> np.ndarray:
    """(N, 5) float32 returns of one sweep: x, y, z in the LIDAR frame, intensity, ring."""
    to_world = ego_pose @ lidar.extrinsic
    rot, o = to_world[:3, :3], to_world[:3, 3]
    d_l = spec.directions()  # (B, A, 3)
    n_b, n_a = d_l.shape[:2]
    d = d_l.reshape(-1, 3) @ rot.T  # (R, 3) world
    best = np.full(len(d), np.inf)
    mat = np.full(len(d), "", dtype=object)
    # ground
    down = d[:, 2] < -EPS
    with np.errstate(divide="ignore"):
        t0 = np.where(down, -o[2] / d[:, 2], np.inf)
        t1 = np.where(down, (scene.raised_z - o[2]) / d[:, 2], np.inf)
    raised = _RaisedMap(scene)
    r1 = raised(o[:2] + np.where(np.isfinite(t1), t1, 0.0)[:, None] * d[:, :2]) & down
    r0 = raised(o[:2] + np.where(np.isfinite(t0), t0, 0.0)[:, None] * d[:, :2]) & down
    t_ground = np.where(r1, t1, np.where(r0, 0.5 * (t0 + t1), t0))
    best = t_ground
    mat[:] = "far_ground"
    mat[r1] = "sidewalk"
    mat[~r1 & r0] = "kerb"
    # prisms, on the azimuth columns they span
    az_cols = np.arange(n_a)
    step = np.radians(spec.azimuth_step_deg)
    inv = np.linalg.inv(to_world)
    for p in scene.solids:
        loc = (np.column_stack([p.footprint, np.zeros(len(p.footprint))]) @ inv[:3, :3].T + inv[:3, 3])[:, :2]
        if np.min(np.hypot(loc[:, 0], loc[:, 1])) > spec.max_range_m:
            continue
        ang = np.arctan2(loc[:, 1], loc[:, 0])
        centre = np.arctan2(*loc.mean(axis=0)[::-1])
        rel = (ang - centre + np.pi) % (2 * np.pi) - np.pi
        if np.ptp(rel) > np.pi * 0.95:  # the sensor is (nearly) inside: test every column
            cols = az_cols
        else:
            lo, hi = centre + rel.min(), centre + rel.max()
            cols = np.arange(int(np.floor(lo / step)) - 1, int(np.ceil(hi / step)) + 2) % n_a
        idx = (np.arange(n_b)[:, None] * n_a + cols[None, :]).ravel()
        t = _ray_prism(o, d[idx], p.footprint, p.z0, p.z1)
        closer = t < best[idx]
        best[idx[closer]] = t[closer]
        mat[idx[closer]] = p.material
    # the ground's material under road-level hits
    road = (mat == "far_ground") & (best <= spec.max_range_m)
    if road.any():
        mat[road] = _ground_material(scene, o[:2] + best[road][:, None] * d[road, :2])
    keep = np.isfinite(best) & (best >= spec.min_range_m) & (best <= spec.max_range_m)
    keep &= rng.random(len(best)) >= spec.dropout_prob
    rng_noise = rng.standard_normal(len(best)) * spec.range_noise_m
    it_noise = rng.standard_normal(len(best)) * spec.intensity_noise
    r = best[keep] + rng_noise[keep]
    pts = d_l.reshape(-1, 3)[keep] * r[:, None]
    inten = np.clip(np.array([INTENSITY[m] for m in mat[keep]]) + it_noise[keep], 0.0, 255.0)
    ring = np.repeat(np.arange(n_b), n_a)[keep]
    return np.column_stack([pts, inten, ring]).astype(np.float32)


def _ground_material(scene: Scene, xy: np.ndarray) -> np.ndarray:
    """Material name of road-level ground points (N, 2): the topmost road-level layer under each."""
    out = np.full(len(xy), "far_ground", dtype=object)
    if not len(xy):
        return out
    lo = xy.min(axis=0) - 1.0
    size = np.ceil((xy.max(axis=0) + 1.0 - lo) / RAISED_RES_M).astype(int) + 1
    codes = np.zeros((size[1], size[0]), np.uint8)
    names = ["far_ground"]
    for material, poly in scene.ground:
        if material not in names:
            names.append(material)
        cv2.fillPoly(codes, [np.round((poly[:, :2] - lo) / RAISED_RES_M).astype(np.int32)], names.index(material))
    ij = np.round((xy - lo) / RAISED_RES_M).astype(np.int64)
    return np.array(names, dtype=object)[codes[ij[:, 1], ij[:, 0]]]


def write_pcd(path: Path, points: np.ndarray) -> None:
    """Euro-PVI sweep (N, >=4) -> binary ``.pcd`` (x y z intensity, float32) via open3d."""
    import open3d as o3d

    pc = o3d.t.geometry.PointCloud(o3d.core.Tensor(np.ascontiguousarray(points[:, :3], dtype=np.float32)))
    pc.point["intensity"] = o3d.core.Tensor(np.ascontiguousarray(points[:, 3:4], dtype=np.float32))
    path.parent.mkdir(parents=True, exist_ok=True)
    if not o3d.t.io.write_point_cloud(str(path), pc, write_ascii=False):
        raise OSError(f"{path}: open3d could not write the point cloud")


def nuscenes_bin(points: np.ndarray) -> bytes:
    """nuScenes ``.pcd.bin`` bytes of an (N, 5) sweep."""
    return np.ascontiguousarray(points[:, :NUSCENES_COLUMNS], dtype=np.float32).tobytes()
