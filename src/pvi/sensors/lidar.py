"""Lidar sweeps: loading (``.pcd.bin``, ``.pcd``), ground removal, BEV rasterisation.

Ground removal (``remove_ground``): the sweep is brought into the vehicle frame (z up, rear axle
at ground level); the ground plane is fitted by RANSAC on the candidate points -- within
``fit_radius_m`` of the sensor and below ``candidate_max_z_m`` in the vehicle frame (so walls and
cars do not win), thinned to at most ``max_fit_points`` by a fixed stride -- then refined by a
least-squares fit to its inliers.  The RANSAC is our own vectorised numpy one (``ransac_plane``,
random triples from ``numpy.random.default_rng(seed)``), not open3d's ``segment_plane``: that one
was checked and is NOT deterministic even after ``o3d.utility.random.seed`` (its parallel loop gave
2 different planes in 30 identical calls on the real keyframe, also with OMP_NUM_THREADS=1), and the
stage must give the same bytes for the same params.  If too few candidates exist or the plane tilts more than ``max_tilt_deg`` from horizontal, the
documented height rule is used instead: the plane ``z = 0`` of the vehicle frame (the ego frame
origin is on the ground in both formats).  A point's height above ground is its signed distance
to the plane; points below ``ground_clearance_m`` are ground (kerbs of ~0.12 m count as ground).
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from pvi.sensors.errors import SensorFileError, read_sensor_file
from pvi.sensors.geometry import Pose

NUSCENES_FIELDS = ("x", "y", "z", "intensity", "ring")  # .pcd.bin: float32 x 5 per point
PCD_FIELDS = ("x", "y", "z", "intensity")  # fields a .pcd sweep must have
PCD_TYPES = {("F", 4): "<f4", ("F", 8): "<f8", ("U", 1): "u1", ("U", 2): "<u2", ("U", 4): "<u4",
             ("I", 1): "i1", ("I", 2): "<i2", ("I", 4): "<i4"}
MAX_RING = 255  # ring indices are whole numbers 0..255 (a float32 x 4 file read as x 5 is not)


def load_pcd_bin(path: str | Path, max_bytes: float | None = None) -> np.ndarray:
    """Points (N, 4) float32 x, y, z, intensity (sensor frame) of a nuScenes ``.pcd.bin``.

    Layout checks: size a multiple of 5 float32, ring column whole numbers in 0..255,
    coordinates finite; a violation raises ``SensorFileError``.
    """
    blob = read_sensor_file(path, max_bytes)
    row = 4 * len(NUSCENES_FIELDS)
    if len(blob) == 0 or len(blob) % row:
        raise SensorFileError(path, "points", f"{len(blob)} bytes is not a whole number of "
                                              f"{len(NUSCENES_FIELDS)} x float32 points ({row} bytes)")
    pts = np.frombuffer(blob, "<f4").reshape(-1, len(NUSCENES_FIELDS))
    ring = pts[:, 4]
    if not (np.isfinite(ring).all() and (ring == np.round(ring)).all() and ring.min() >= 0
            and ring.max() <= MAX_RING):
        raise SensorFileError(path, "ring", "5th column is not a ring index (whole numbers 0..255): "
                                            "wrong point layout")
    return _finite(path, pts[:, :4].copy())


def load_pcd(path: str | Path, max_bytes: float | None = None) -> np.ndarray:
    """Points (N, 4) float32 x, y, z, intensity of a PCD file (``DATA ascii`` or ``binary`` parsed
    here; ``binary_compressed`` read with open3d's tensor I/O, which keeps custom fields)."""
    blob = read_sensor_file(path, max_bytes)
    header, body = _pcd_header(path, blob)
    fields = header["FIELDS"]
    missing = [f for f in PCD_FIELDS if f not in fields]
    if missing:
        raise SensorFileError(path, "FIELDS", f"fields {fields} lack {missing}: wrong point layout")
    n = _header_int(path, header, "POINTS")
    kind = header["DATA"][0]
    if kind == "binary":
        dtype = _pcd_dtype(path, header)
        if len(body) < n * dtype.itemsize:
            raise SensorFileError(path, "points", f"truncated: {len(body)} bytes of data for {n} "
                                                  f"points of {dtype.itemsize} bytes")
        rec = np.frombuffer(body, dtype, count=n)
        pts = np.stack([rec[f].astype(np.float32) for f in PCD_FIELDS], axis=1)
    elif kind == "ascii":
        try:
            table = np.loadtxt(body.decode("ascii").splitlines(), dtype=np.float64, ndmin=2)
        except (ValueError, UnicodeDecodeError) as e:
            raise SensorFileError(path, "points", f"ASCII data does not parse: {e}") from None
        if table.shape != (n, len(fields)):
            raise SensorFileError(path, "points", f"ASCII data is {table.shape}, header says "
                                                  f"{n} points x {len(fields)} fields")
        pts = table[:, [fields.index(f) for f in PCD_FIELDS]].astype(np.float32)
    elif kind == "binary_compressed":
        pts = _open3d_pcd(path, n)
    else:
        raise SensorFileError(path, "DATA", f"unknown PCD data kind {kind!r}")
    return _finite(path, pts)


def load_points(path: str | Path, max_bytes: float | None = None) -> np.ndarray:
    """Points (N, 4) x, y, z, intensity of a sweep, by file name (``.pcd.bin`` or ``.pcd``)."""
    name = str(path)
    if name.endswith(".pcd.bin") or name.endswith(".bin"):
        return load_pcd_bin(path, max_bytes)
    if name.endswith(".pcd"):
        return load_pcd(path, max_bytes)
    raise SensorFileError(path, "file", "unknown lidar file type (expected .pcd.bin or .pcd)")


def _finite(path: str | Path, pts: np.ndarray) -> np.ndarray:
    bad = ~np.isfinite(pts).all(axis=1)
    if bad.any():
        raise SensorFileError(path, "points", f"{int(bad.sum())} of {len(pts)} points are NaN/inf")
    return pts


def _pcd_header(path: str | Path, blob: bytes) -> tuple[dict[str, list[str]], bytes]:
    header: dict[str, list[str]] = {}
    pos = 0
    while True:
        end = blob.find(b"\n", pos)
        if end < 0:
            raise SensorFileError(path, "pcd_header", "no DATA line: not a PCD file or truncated header")
        try:
            line = blob[pos:end].decode("ascii").strip()
        except UnicodeDecodeError:
            raise SensorFileError(path, "pcd_header", "binary bytes in the header: not a PCD file") from None
        pos = end + 1
        if not line or line.startswith("#"):
            continue
        key, *vals = line.split()
        header[key.upper()] = vals
        if key.upper() == "DATA":
            break
    for key in ("FIELDS", "POINTS", "DATA"):
        if not header.get(key):
            raise SensorFileError(path, "pcd_header", f"header lacks {key}")
    return header, blob[pos:]


def _header_int(path: str | Path, header: dict[str, list[str]], key: str) -> int:
    try:
        return int(header[key][0])
    except (KeyError, IndexError, ValueError):
        raise SensorFileError(path, "pcd_header", f"{key} is not an integer") from None


def _pcd_dtype(path: str | Path, header: dict[str, list[str]]) -> np.dtype:
    fields = header["FIELDS"]
    sizes, types = header.get("SIZE", []), header.get("TYPE", [])
    counts = header.get("COUNT", ["1"] * len(fields))
    if not (len(sizes) == len(types) == len(counts) == len(fields)):
        raise SensorFileError(path, "pcd_header", "FIELDS, SIZE, TYPE and COUNT differ in length")
    parts = []
    for f, s, t, c in zip(fields, sizes, types, counts):
        code = PCD_TYPES.get((t.upper(), int(s)))
        if code is None:
            raise SensorFileError(path, "pcd_header", f"field {f}: unsupported TYPE {t} SIZE {s}")
        parts.append((f, code) if int(c) == 1 else (f, code, (int(c),)))
    return np.dtype(parts)


def _open3d_pcd(path: str | Path, n: int) -> np.ndarray:
    import open3d as o3d

    pc = o3d.t.io.read_point_cloud(str(path))
    pos = pc.point.positions.numpy() if "positions" in pc.point else np.zeros((0, 3))
    if len(pos) != n or "intensity" not in pc.point:
        raise SensorFileError(path, "points", f"compressed PCD did not decode to {n} points with intensity")
    return np.concatenate([pos, pc.point.intensity.numpy().reshape(-1, 1)], axis=1).astype(np.float32)


# ---- ground removal ------------------------------------------------------------------------------
@dataclass(frozen=True)
class GroundConfig:
    """Knobs of ``remove_ground`` (params ``render.ground``; module docstring)."""

    distance_threshold_m: float  # RANSAC inlier distance
    num_iterations: int
    fit_radius_m: float  # candidate points within this horizontal range of the sensor
    candidate_max_z_m: float  # ... and below this height in the vehicle frame
    max_fit_points: int  # candidates thinned to at most this many (fixed stride)
    min_fit_points: int  # fewer candidates: height rule
    max_tilt_deg: float  # a steeper plane is rejected: height rule
    ground_clearance_m: float  # points lower than this above the plane are ground
    seed: int  # of the RANSAC triples (the same for every sweep)


def fit_ground(points_vehicle: np.ndarray, sensor_xy: np.ndarray, cfg: GroundConfig
               ) -> tuple[np.ndarray, str]:
    """Plane ``(a, b, c, d)`` with ``a x + b y + c z + d = 0``, unit normal pointing up (c > 0), in
    the vehicle frame, and how it was found (``"ransac"`` or ``"height_rule"``)."""
    p = points_vehicle[:, :3]
    r2 = ((p[:, :2] - sensor_xy) ** 2).sum(axis=1)
    cand = p[(r2 <= cfg.fit_radius_m ** 2) & (p[:, 2] <= cfg.candidate_max_z_m)]
    if len(cand) > cfg.max_fit_points:
        cand = cand[:: int(np.ceil(len(cand) / cfg.max_fit_points))]
    flat = np.array([0.0, 0.0, 1.0, 0.0])
    if len(cand) < cfg.min_fit_points:
        return flat, "height_rule"
    plane = ransac_plane(cand, cfg.distance_threshold_m, cfg.num_iterations, np.random.default_rng(cfg.seed))
    if plane is None or plane[2] < np.cos(np.radians(cfg.max_tilt_deg)):
        return flat, "height_rule"
    return plane, "ransac"


RANSAC_CHUNK = 64  # hypotheses scored at once (bounds the (chunk, N) distance matrix)


def ransac_plane(p: np.ndarray, threshold: float, iterations: int, rng: np.random.Generator
                 ) -> np.ndarray | None:
    """Plane (a, b, c, d), unit normal with c >= 0, of points (N, 3): the random triple with the
    most points within ``threshold`` (first one on ties), refined by least squares (SVD) on its
    inliers; None when every triple is degenerate.  Deterministic for a given ``rng`` state."""
    tri = p[rng.integers(0, len(p), size=(iterations, 3))]  # (I, 3, 3)
    normal = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])  # (I, 3)
    norm = np.linalg.norm(normal, axis=1)
    ok = norm > 1e-9
    if not ok.any():
        return None
    normal, tri = normal[ok] / norm[ok, None], tri[ok]
    offset = -(normal * tri[:, 0]).sum(axis=1)  # (I,)
    pt = np.ascontiguousarray(p.T)  # (3, N): each hypothesis' distances are one contiguous row
    counts = np.concatenate([np.count_nonzero(
        np.abs(normal[i:i + RANSAC_CHUNK] @ pt + offset[i:i + RANSAC_CHUNK, None]) <= threshold, axis=1)
        for i in range(0, len(normal), RANSAC_CHUNK)])
    best = int(np.argmax(counts))
    inl = p[np.abs(p @ normal[best] + offset[best]) <= threshold]
    centre = inl.mean(axis=0)
    n = np.linalg.svd(inl - centre, full_matrices=False)[2][-1]  # direction of least variance
    if n[2] < 0:
        n = -n
    return np.r_[n, -n @ centre]


def remove_ground(points_sensor: np.ndarray, lidar_to_vehicle: Pose, cfg: GroundConfig
                  ) -> tuple[np.ndarray, np.ndarray, str]:
    """Non-ground points of a sweep: (M, 4) x, y, z (VEHICLE frame), intensity; their height
    above the ground plane (M,); and the method used (see ``fit_ground``)."""
    xyz = lidar_to_vehicle.apply(points_sensor[:, :3].astype(np.float64))
    plane, how = fit_ground(xyz, lidar_to_vehicle.trans[:2], cfg)
    height = xyz @ plane[:3] + plane[3]
    keep = height >= cfg.ground_clearance_m
    out = np.concatenate([xyz[keep], points_sensor[keep, 3:4].astype(np.float64)], axis=1)
    return out, height[keep], how


# ---- bird's-eye view -----------------------------------------------------------------------------
BEV_CHANNELS = ("max_height_above_ground_m", "log1p_point_count", "mean_intensity")


def bev_grid(size_m: float, res_m: float) -> int:
    """Cells per side of a ``size_m`` BEV at ``res_m`` (must divide evenly)."""
    g = int(round(size_m / res_m))
    if g <= 0 or abs(g * res_m - size_m) > 1e-9 * size_m:
        raise ValueError(f"render.bev_size_m {size_m} is not a whole number of render.bev_res_m {res_m}")
    return g


def bev_cells(xy_world: np.ndarray, centre_xy: np.ndarray, heading: float, size_m: float,
              res_m: float) -> tuple[np.ndarray, np.ndarray]:
    """Grid cell (row, col) of world points (N, 2) in the BEV centred at ``centre_xy`` whose rows
    run along ``heading`` (row 0 = the forward edge, col 0 = the left edge, looking down); -1 for
    points outside.  Returns (flat index (N,), inside mask (N,))."""
    g = bev_grid(size_m, res_m)
    d = xy_world - centre_xy
    c, s = np.cos(heading), np.sin(heading)
    fwd = d[:, 0] * c + d[:, 1] * s
    left = -d[:, 0] * s + d[:, 1] * c
    half = size_m / 2.0
    row = np.floor((half - fwd) / res_m).astype(np.int64)
    col = np.floor((half - left) / res_m).astype(np.int64)
    inside = (row >= 0) & (row < g) & (col >= 0) & (col < g)
    return np.where(inside, row * g + col, -1), inside


def rasterise(points_world: np.ndarray, height: np.ndarray, centre_xy: np.ndarray, heading: float,
              size_m: float, res_m: float, max_height_m: float) -> tuple[np.ndarray, int]:
    """BEV (len(BEV_CHANNELS), G, G) float32 of non-ground points (N, 4) world x, y, z, intensity
    with heights above ground (N,); points higher than ``max_height_m`` are left out.  Channels:
    maximum height above ground (0 in empty cells), log(1 + points per cell), mean intensity (raw
    units of the format).  Also returns the number of points in the grid."""
    g = bev_grid(size_m, res_m)
    half_diag = size_m / np.sqrt(2.0) + res_m
    near = (np.abs(points_world[:, 0] - centre_xy[0]) <= half_diag) & \
           (np.abs(points_world[:, 1] - centre_xy[1]) <= half_diag) & (height <= max_height_m)
    p, h = points_world[near], height[near]
    flat, inside = bev_cells(p[:, :2], centre_xy, heading, size_m, res_m)
    flat, h, inten = flat[inside], h[inside], p[inside, 3]
    count = np.bincount(flat, minlength=g * g).astype(np.float64)
    top = np.zeros(g * g)
    np.maximum.at(top, flat, np.maximum(h, 0.0))
    isum = np.bincount(flat, weights=inten, minlength=g * g)
    mean_i = np.divide(isum, count, out=np.zeros(g * g), where=count > 0)
    bev = np.stack([top, np.log1p(count), mean_i]).reshape(len(BEV_CHANNELS), g, g)
    return bev.astype(np.float32), int(len(flat))
