"""Spinning-lidar ray casting against a ``Scene`` (numpy for the ground, open3d's Embree
``RaycastingScene`` for the prisms), and the point file formats.

A sweep is one ray per (beam, azimuth): ``beams`` elevations evenly spaced from
``elevation_deg[0]`` (lowest, ring 0) to ``elevation_deg[1]`` (highest) -- HDL-64E: -24.9 to +2 deg,
HDL-32E: -30.67 to +10.67 deg (the real beams are not quite evenly spaced) -- times azimuths every
``azimuth_step_deg`` over 360 deg, all cast at one instant (no motion during the sweep).
Each ray keeps its nearest hit among (the ground on a tie):

* the ground, analytically in float64: z = 0, or the kerb height where a raised surface (sidewalk,
  plaza) lies under the hit (a ray that passes the kerb height outside a raised surface and lands on
  one at z = 0 hit the kerb's face: it returns half way up, at the kerb);
* every convex prism of the scene, as a triangle mesh (caps and side quads) in one Embree scene per
  sweep (``_cast_prisms``): float32, vertices relative to the sensor, one thread (the same inputs
  give the same bytes).  Against the exact float64 ray-prism clipping (the test oracle in
  ``tests/unit/test_sim_sensors.py``) the same prism is hit on all but 1 of 7.1 M prism hits
  within 70 m of 656 simulated sweeps (a ray grazing an edge); the ranges differ by <= 3e-4 m
  (99.9th percentile 2e-5 m: float32, worst at grazing incidence).  A prism that contains
  the sensor (or has it on its surface) is left out: from inside its walls are not seen.  The
  static prisms' mesh is built once per scene, the agents' per sweep.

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


def _prism_mesh(prisms: list[Prism]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Triangle mesh of prisms: vertices (V, 3) float64 (world), triangles (T, 3) and the index of
    each triangle's prism (T,).  A prism with a K-gon footprint has 2K vertices (base, then top) and
    4K - 4 triangles: two fan-triangulated caps and two per side quad."""
    verts, tris, owner = [np.zeros((0, 3))], [np.zeros((0, 3), np.int64)], [np.zeros(0, np.int64)]
    n_v = 0
    sizes = np.array([len(p.footprint) for p in prisms], np.int64)
    for k in np.unique(sizes):  # prisms with the same footprint size at once
        idx = np.flatnonzero(sizes == k)
        fp = np.stack([prisms[i].footprint for i in idx])  # (P, K, 2)
        z = np.array([(prisms[i].z0, prisms[i].z1) for i in idx])  # (P, 2)
        v = np.concatenate([np.concatenate([fp, np.broadcast_to(z[:, j, None, None], (len(idx), k, 1))], axis=2)
                            for j in (0, 1)], axis=1)  # (P, 2K, 3)
        i, fan = np.arange(k), np.arange(1, k - 1)
        j = (i + 1) % k
        t = np.concatenate([np.column_stack([np.zeros(k - 2, np.int64), fan + 1, fan]),  # base
                            np.column_stack([np.full(k - 2, k), fan + k, fan + k + 1]),  # top
                            np.column_stack([i, j, j + k]), np.column_stack([i, j + k, i + k])])  # sides
        verts.append(v.reshape(-1, 3))
        tris.append((n_v + 2 * k * np.arange(len(idx))[:, None, None] + t[None]).reshape(-1, 3))
        owner.append(np.repeat(idx, len(t)))
        n_v += 2 * k * len(idx)
    return np.concatenate(verts), np.concatenate(tris), np.concatenate(owner)


def _footprints(prisms: list[Prism]) -> tuple[np.ndarray, np.ndarray]:
    """(P, K, 2) footprints padded to the longest by repeating their last vertex, and (P, 2) base
    and top heights."""
    k = max((len(p.footprint) for p in prisms), default=1)
    fp = np.zeros((len(prisms), k, 2))
    for i, p in enumerate(prisms):
        fp[i, :len(p.footprint)] = p.footprint
        fp[i, len(p.footprint):] = p.footprint[-1]
    return fp, np.array([(p.z0, p.z1) for p in prisms]).reshape(-1, 2)


def _contains(fp: np.ndarray, z: np.ndarray, o: np.ndarray) -> np.ndarray:
    """(P,) whether the point ``o`` lies in (or on) each prism (``_footprints``: convex CCW)."""
    a, e = fp - o[:2], np.roll(fp, -1, axis=1) - fp
    return (a[..., 0] * e[..., 1] - a[..., 1] * e[..., 0] >= 0).all(axis=1) & (z[:, 0] <= o[2]) & (o[2] <= z[:, 1])


class _StaticCache:
    """Per-scene work on the static parts (one sequence casts many sweeps over the same scene): the
    raised-surface raster and the static prisms' mesh, rebuilt when another scene comes."""

    def __init__(self) -> None:
        self.key: tuple | None = None

    def get(self, scene: Scene) -> tuple[_RaisedMap, tuple]:
        key = (id(scene.prisms), id(scene.raised), len(scene.prisms), len(scene.raised), scene.raised_z)
        if key != self.key:
            self.refs = (scene.prisms, scene.raised)  # keep the ids alive
            self.raised = _RaisedMap(scene)
            self.prisms = (*_prism_mesh(scene.prisms), *_footprints(scene.prisms))
            self.key = key
        return self.raised, self.prisms


_STATIC = _StaticCache()


@lru_cache(maxsize=8)
def _directions(spec: LidarSpec) -> np.ndarray:
    d = spec.directions()
    d.flags.writeable = False
    return d


def _cast_prisms(scene: Scene, static: tuple, o: np.ndarray, d: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Nearest prism hit of the rays o + t d (d (R, 3) world, unit): distance (R,) float64 (inf
    where none) and the index of the prism in ``scene.solids`` (-1 where none).  One Embree scene
    per call (open3d ``RaycastingScene``, float32, one thread: the same inputs give the same bytes),
    vertices relative to ``o`` so float32 keeps ~1e-5 m at 100 m.  Prisms that contain ``o`` are
    left out (their walls are not seen from inside)."""
    import open3d as o3d  # here: ~1 s to import, only where sweeps are cast

    sv, st, so, sfp, sz = static  # the static prisms' mesh and footprints (_StaticCache)
    av, at, ao = _prism_mesh(scene.agents)
    owner = np.concatenate([so, ao + len(scene.prisms)])
    tris = np.concatenate([st, at + len(sv)])
    inside = np.concatenate([_contains(sfp, sz, o), _contains(*_footprints(scene.agents), o)])
    if inside.any():
        tris, owner = tris[~inside[owner]], owner[~inside[owner]]
    if not len(tris):
        return np.full(len(d), np.inf), np.full(len(d), -1, np.int64)
    rs = o3d.t.geometry.RaycastingScene(nthreads=1)
    rs.add_triangles(o3d.core.Tensor((np.concatenate([sv, av]) - o).astype(np.float32)),
                     o3d.core.Tensor(tris.astype(np.uint32)))
    rays = np.zeros((len(d), 6), np.float32)
    rays[:, 3:] = d
    ans = rs.cast_rays(o3d.core.Tensor(rays), nthreads=1)
    t = ans["t_hit"].numpy().astype(np.float64)
    hit = np.isfinite(t)
    who = np.full(len(d), -1, np.int64)
    who[hit] = owner[ans["primitive_ids"].numpy()[hit].astype(np.int64)]
    return t, who


def cast_lidar(scene: Scene, ego_pose: np.ndarray, lidar: Lidar, spec: LidarSpec,
               rng: np.random.Generator) -> np.ndarray:
    """(N, 5) float32 returns of one sweep: x, y, z in the LIDAR frame, intensity, ring.

    The ground is intersected analytically (float64); the prisms by Embree (``_cast_prisms``); each
    ray keeps the nearer of the two (the ground on a tie).  The static scene's raster and prism mesh
    are built once per scene, the agents' mesh per sweep."""
    to_world = ego_pose @ lidar.extrinsic
    rot, o = to_world[:3, :3], to_world[:3, 3]
    d_l = _directions(spec)  # (B, A, 3)
    n_b, n_a = d_l.shape[:2]
    d = d_l.reshape(-1, 3) @ rot.T  # (R, 3) world
    raised, static = _STATIC.get(scene)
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
    # prisms
    t, who = _cast_prisms(scene, static, o, d)
    closer = t < best
    codes = np.array([MATERIAL_CODE[p.material] for p in scene.solids], np.int16)
    best[closer] = t[closer]
    mat[closer] = codes[who[closer]]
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
