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

Files: Euro-PVI ``.pcd`` (binary, FIELDS x y z intensity, float32, points in the lidar frame; the
bytes open3d's tensor API writes, written directly) -- intensity survives the round trip; nuScenes ``.pcd.bin`` = float32
(N, 5) x, y, z, intensity, ring, as the devkit's ``LidarPointCloud.from_file`` reads it.
"""
from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path

import cv2
import numpy as np

from pvi.sim.rig import Lidar
from pvi.sim.scene import INTENSITY, Prism, Scene

NUSCENES_COLUMNS = 5  # x, y, z, intensity, ring
RAISED_RES_M = 0.1  # resolution of the raised-surface lookup raster
EPS = 1e-9
BROAD_PHASE_MARGIN_M = 1e-3  # slack of the conservative skip tests of cast_lidar (m)
MATERIALS = tuple(INTENSITY)  # material names <-> small integer codes (cheaper than strings per ray)
MATERIAL_CODE = {m: i for i, m in enumerate(MATERIALS)}
MATERIAL_INTENSITY = np.array([INTENSITY[m] for m in MATERIALS])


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
        # cell indices as floats (NaN / inf fail every bound test), then one flat lookup
        fi = np.round((xy[..., 0] - self.lo[0]) / RAISED_RES_M)
        fj = np.round((xy[..., 1] - self.lo[1]) / RAISED_RES_M)
        h, w = self.mask.shape
        inside = (fi >= 0) & (fj >= 0) & (fi < w) & (fj < h)
        out = np.zeros(xy.shape[:-1], bool)
        out[inside] = self.mask.ravel()[fj[inside].astype(np.int64) * w + fi[inside].astype(np.int64)] > 0
        return out


@dataclass(frozen=True)
class _Solid:
    """A prism's per-scene constants for the ray test: the footprint with z = 0 appended (K, 3) and
    the outward edge normals (K, 2) (the same arithmetic as ``_ray_prism`` would do per call)."""

    fp3: np.ndarray
    normals: np.ndarray


def _solid(p: Prism) -> _Solid:
    edges = np.roll(p.footprint, -1, axis=0) - p.footprint
    return _Solid(np.column_stack([p.footprint, np.zeros(len(p.footprint))]),
                  np.column_stack([edges[:, 1], -edges[:, 0]]))


class _StaticCache:
    """Per-scene work on the static parts (one sequence casts many sweeps over the same scene): the
    raised-surface raster and the prisms' constants, rebuilt when another scene comes."""

    def __init__(self) -> None:
        self.key: tuple | None = None

    def get(self, scene: Scene) -> tuple[_RaisedMap, list[_Solid], np.ndarray]:
        key = (id(scene.prisms), id(scene.raised), len(scene.prisms), len(scene.raised), scene.raised_z)
        if key != self.key:
            self.refs = (scene.prisms, scene.raised)  # keep the ids alive
            self.raised, self.solids = _RaisedMap(scene), [_solid(p) for p in scene.prisms]
            self.padded = _padded([p.footprint for p in scene.prisms])
            self.key = key
        return self.raised, self.solids, self.padded


_STATIC = _StaticCache()


@lru_cache(maxsize=8)
def _directions(spec: LidarSpec) -> np.ndarray:
    d = spec.directions()
    d.flags.writeable = False
    return d


def _ray_prism(o: np.ndarray, d: np.ndarray, fp: np.ndarray, z0: float, z1: float,
               normals: np.ndarray | None = None) -> np.ndarray:
    """Entry distance (R,) of rays o + t d (d (R, 3)) into a convex prism, inf where missed
    (``normals``: the footprint's outward edge normals, when precomputed)."""
    t_in = np.zeros(len(d))
    t_out = np.full(len(d), np.inf)
    if normals is None:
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


def _padded(footprints: list[np.ndarray]) -> np.ndarray:
    """(S, K, 2) footprints padded to the longest by repeating their last vertex."""
    k = max((len(f) for f in footprints), default=1)
    out = np.zeros((len(footprints), k, 2))
    for i, f in enumerate(footprints):
        out[i, :len(f)] = f
        out[i, len(f):] = f[-1]
    return out


def _horizontal_range(o: np.ndarray, fp: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(S,) min and max horizontal distance from ``o`` (xy) to each convex CCW polygon of ``fp``
    (S, K, 2; padded by repeating a vertex); min 0 where ``o`` is inside (or on) one."""
    a = fp - o
    e = np.roll(fp, -1, axis=1) - fp
    cross = a[..., 0] * e[..., 1] - a[..., 1] * e[..., 0]  # >= 0 for every edge: o is inside
    far = np.sqrt((a * a).sum(axis=-1).max(axis=1))
    ee = (e * e).sum(axis=-1)
    u = np.clip(-(a * e).sum(axis=-1) / np.where(ee > 0, ee, 1.0), 0.0, 1.0)
    q = a + u[..., None] * e  # nearest point of each edge, relative to o
    near = np.sqrt((q * q).sum(axis=-1).min(axis=1))
    return np.where((cross >= 0).all(axis=1), 0.0, near), far


def cast_lidar(scene: Scene, ego_pose: np.ndarray, lidar: Lidar, spec: LidarSpec,
               rng: np.random.Generator) -> np.ndarray:
    """(N, 5) float32 returns of one sweep: x, y, z in the LIDAR frame, intensity, ring.

    Speed (the result is the same as testing every ray of a prism's azimuth columns): a prism is
    only tested on the rays of its columns that could still change the sweep -- rays that already
    hit something nearer than the prism's nearest footprint point, and rays whose slope passes
    above or below the prism over its horizontal distance range, are skipped (both bounds are
    conservative by ``BROAD_PHASE_MARGIN_M``).  The static scene's raster and prism constants are
    computed once per scene."""
    to_world = ego_pose @ lidar.extrinsic
    rot, o = to_world[:3, :3], to_world[:3, 3]
    d_l = _directions(spec)  # (B, A, 3)
    n_b, n_a = d_l.shape[:2]
    d = d_l.reshape(-1, 3) @ rot.T  # (R, 3) world
    raised, static_solids, static_padded = _STATIC.get(scene)
    # ground
    down = d[:, 2] < -EPS
    with np.errstate(divide="ignore"):
        t0 = np.where(down, -o[2] / d[:, 2], np.inf)
        t1 = np.where(down, (scene.raised_z - o[2]) / d[:, 2], np.inf)
    r1, r0 = np.zeros(len(d), bool), np.zeros(len(d), bool)
    dd = d[down, :2]
    r1[down] = raised(o[:2] + t1[down][:, None] * dd)
    r0[down] = raised(o[:2] + t0[down][:, None] * dd)
    best = np.where(r1, t1, np.where(r0, 0.5 * (t0 + t1), t0))
    mat = np.full(len(d), MATERIAL_CODE["far_ground"], np.int16)
    mat[r1] = MATERIAL_CODE["sidewalk"]
    mat[~r1 & r0] = MATERIAL_CODE["kerb"]
    # prisms, on the azimuth columns they span
    az_cols = np.arange(n_a)
    beam_idx = np.arange(n_b)[:, None] * n_a
    step = np.radians(spec.azimuth_step_deg)
    inv = np.linalg.inv(to_world)
    hxy = np.hypot(d[:, 0], d[:, 1])
    with np.errstate(divide="ignore", invalid="ignore"):
        slope = np.where(hxy > EPS, d[:, 2] / hxy, np.nan)  # dz per metre of horizontal distance
    solids = static_solids + [_solid(p) for p in scene.agents]
    ranges = [_horizontal_range(o[:2], static_padded), _horizontal_range(o[:2], _padded([p.footprint for p in scene.agents]))]
    near_all, far_all = (np.concatenate([r[k] for r in ranges]) for k in (0, 1))
    m = BROAD_PHASE_MARGIN_M
    for p, s, near, far in zip(scene.solids, solids, near_all, far_all):
        loc = (s.fp3 @ inv[:3, :3].T + inv[:3, 3])[:, :2]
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
        idx = (beam_idx + cols[None, :]).ravel()
        k = slope[idx]
        z_a, z_b = o[2] + k * near, o[2] + k * far  # ray height at the nearest / farthest distance
        miss = (np.minimum(z_a, z_b) > p.z1 + m) | (np.maximum(z_a, z_b) < p.z0 - m)
        cand = idx[~miss & ~(best[idx] < near - m)]  # (NaN slope: never skipped)
        if not len(cand):
            continue
        t = _ray_prism(o, d[cand], p.footprint, p.z0, p.z1, s.normals)
        closer = t < best[cand]
        best[cand[closer]] = t[closer]
        mat[cand[closer]] = MATERIAL_CODE[p.material]
    # the ground's material under road-level hits
    road = (mat == MATERIAL_CODE["far_ground"]) & (best <= spec.max_range_m)
    if road.any():
        mat[road] = _ground_material(scene, o[:2] + best[road][:, None] * d[road, :2])
    keep = np.isfinite(best) & (best >= spec.min_range_m) & (best <= spec.max_range_m)
    keep &= rng.random(len(best)) >= spec.dropout_prob
    rng_noise = rng.standard_normal(len(best)) * spec.range_noise_m
    it_noise = rng.standard_normal(len(best)) * spec.intensity_noise
    r = best[keep] + rng_noise[keep]
    pts = d_l.reshape(-1, 3)[keep] * r[:, None]
    inten = np.clip(MATERIAL_INTENSITY[mat[keep]] + it_noise[keep], 0.0, 255.0)
    ring = np.repeat(np.arange(n_b), n_a)[keep]
    return np.column_stack([pts, inten, ring]).astype(np.float32)


def _ground_material(scene: Scene, xy: np.ndarray) -> np.ndarray:
    """Material codes (``MATERIAL_CODE``) of road-level ground points (N, 2): the topmost
    road-level layer under each."""
    out = np.full(len(xy), MATERIAL_CODE["far_ground"], np.int16)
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
    return np.array([MATERIAL_CODE[n] for n in names], np.int16)[codes[ij[:, 1], ij[:, 0]]]


PCD_HEADER = ("# .PCD v0.7 - Point Cloud Data file format\nVERSION 0.7\nFIELDS x y z intensity\nSIZE 4 4 4 4\n"
              "TYPE F F F F\nCOUNT 1 1 1 1\nWIDTH {n}\nHEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS {n}\nDATA binary\n")


def pcd_bytes(points: np.ndarray) -> bytes:
    """Binary PCD v0.7 bytes (FIELDS x y z intensity, float32, unorganised) of a sweep (N, >=4):
    byte for byte what open3d's ``t.io.write_point_cloud(..., write_ascii=False)`` writes for
    these fields (checked by ``tests/unit/test_sim_sensors.py``), without its per-file cost."""
    data = np.ascontiguousarray(points[:, :4], dtype="<f4")
    return PCD_HEADER.format(n=len(data)).encode("ascii") + data.tobytes()


def write_pcd(path: Path, points: np.ndarray) -> None:
    """Euro-PVI sweep (N, >=4) -> binary ``.pcd`` (x y z intensity, float32; ``pcd_bytes``)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(pcd_bytes(points))


def nuscenes_bin(points: np.ndarray) -> bytes:
    """nuScenes ``.pcd.bin`` bytes of an (N, 5) sweep."""
    return np.ascontiguousarray(points[:, :NUSCENES_COLUMNS], dtype=np.float32).tobytes()
