"""Simulated camera / lidar (pvi.sim.camera, pvi.sim.lidar, pvi.sim.sensors) and their files."""
from __future__ import annotations

import copy
import dataclasses
import hashlib
import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from pvi.data.extract import ExtractConfig, _window_frames
from pvi.params import load_params
from pvi.sensors.lidar import load_points
from pvi.sim import nuscenes as nu
from pvi.sim.config import load_config
from pvi.sim.camera import _clip, _planes, encode_jpeg, render_camera
from pvi.sim.generate import jobs_from_params, rngs, simulate_dataset, simulate_job
from pvi.sim.lidar import LidarSpec, cast_lidar, write_pcd
from pvi.sim.rig import Camera, Lidar, forward_camera_rotation, matrix_to_quat, pinhole, pose_matrix, quat_to_matrix, transform
from pvi.sim.scene import CLASS_COLOURS, GROUND_COLOURS, INTENSITY, SKY, Prism, Scene, rectangle, with_agents
from pvi.sim.sensors import sensor_frames, write_nuscenes_sensors

REPO = Path(__file__).resolve().parents[2]
PARAMS = load_params(REPO / "params.yaml")
EMPTY = Scene(ground=[], kerbs=[], prisms=[])
PARAMS_LIDAR = load_config("europvi", PARAMS).sensors.lidar
SPEC = LidarSpec(beams=16, elevation_deg=(-15.0, 5.0), azimuth_step_deg=1.0, min_range_m=1.0,
                 max_range_m=60.0, range_noise_m=0.0, dropout_prob=0.0, intensity_noise=0.0)


def small_cam(pitch: float = 2.0) -> Camera:
    return Camera(320, 200, pinhole(320, 200, 60.0), (1.5, 0.2, 1.4), tuple(forward_camera_rotation(pitch)))


def ego_pose(x: float = 3.0, y: float = -2.0, yaw: float = 0.7) -> np.ndarray:
    return pose_matrix([x, y, 0.0], [np.cos(yaw / 2), 0.0, 0.0, np.sin(yaw / 2)])


def tiny_params(**sensor_over) -> dict:
    p = copy.deepcopy(PARAMS)
    eu = p["simulate"]["europvi"]
    eu["n_train"], eu["n_valtest"] = 1, 1
    eu["sensors"]["camera"].update(width=160, height=101)
    eu["sensors"]["lidar"].update(azimuth_step_deg=4.0)
    eu["sensors"].update(sensor_over)
    return p


# ---- rig -----------------------------------------------------------------------------------
def test_quaternion_round_trip_and_camera_axes():
    rng = np.random.default_rng(0)
    for q in rng.normal(size=(5, 4)):
        q = q / np.linalg.norm(q) * (1 if q[0] >= 0 else -1)
        np.testing.assert_allclose(matrix_to_quat(quat_to_matrix(q)), q, atol=1e-12)
    r = quat_to_matrix(forward_camera_rotation(0.0))  # camera -> vehicle
    np.testing.assert_allclose(r @ [0, 0, 1], [1, 0, 0], atol=1e-12)  # optical axis = forward
    np.testing.assert_allclose(r @ [1, 0, 0], [0, -1, 0], atol=1e-12)  # image right = vehicle right
    np.testing.assert_allclose(r @ [0, 1, 0], [0, 0, -1], atol=1e-12)  # image down = down
    down = quat_to_matrix(forward_camera_rotation(10.0)) @ [0, 0, 1]
    assert down[2] == pytest.approx(-np.sin(np.radians(10.0)))


# ---- camera --------------------------------------------------------------------------------
def test_agent_lands_where_the_calibration_projects_it():
    """Independent chain (calibration JSON numbers, plain matrices): world -> ego -> camera -> pixel."""
    cam, pose = small_cam(), ego_pose()
    centre_vehicle = np.array([12.0, 1.5, 0.9])
    centre = transform(pose, centre_vehicle)
    scene = with_agents(EMPTY, ["ped"], centre[None], np.array([[0.6, 0.6, 1.8]]), np.zeros(1))
    img = render_camera(scene, pose, cam)
    cal = cam.to_json()
    k = np.asarray(cal["intrinsic"])
    r = quat_to_matrix(cal["rotation"])
    p_cam = r.T @ (centre_vehicle - np.asarray(cal["translation"]))
    u, v = (k @ p_cam)[:2] / (k @ p_cam)[2]
    assert 0 < u < cam.width and 0 < v < cam.height
    px = img[int(round(v)), int(round(u))].astype(int)
    assert np.abs(px - CLASS_COLOURS["ped"]).max() < 120 and px[0] > 100 and px[2] > 100 and px[1] < 60
    im = img.astype(int)
    mask = (im[..., 0] > 100) & (im[..., 2] > 100) & (im[..., 1] < 60)  # magenta: the pedestrian
    rows, cols = np.nonzero(mask)
    assert abs(cols.mean() - u) < 2.0 and rows.min() < v < rows.max()


def test_polygon_partly_behind_the_camera_is_clipped_not_dropped_or_mirrored():
    cam, pose = small_cam(), ego_pose()
    road = transform(pose, np.array([[-40.0, -6, 0], [40.0, -6, 0], [40.0, 6, 0], [-40.0, 6, 0]]))
    img = render_camera(Scene(ground=[("carriageway", road)], kerbs=[], prisms=[]), pose, cam)
    assert (img[-1] == GROUND_COLOURS["carriageway"]).all()  # bottom row: the road under the car
    assert (img[0] == SKY).all()  # nothing mirrored into the sky
    # and the clipper keeps exactly the part in front of the near plane
    planes = _planes(cam, 0.5)
    tri = np.array([[0.0, 0.0, -5.0], [0.0, 0.0, 5.0], [0.1, 0.1, 5.0]])
    out = _clip(tri, planes[:1])
    assert (out[:, 2] >= 0.5 - 1e-12).all() and len(out) == 4


def test_jpeg_bytes_are_deterministic(tmp_path):
    cam, pose = small_cam(), ego_pose()
    scene = with_agents(EMPTY, ["bike"], transform(pose, np.array([[9.0, 0.0, 0.8]])), np.array([[0.6, 1.8, 1.6]]),
                        np.zeros(1))
    a = encode_jpeg(render_camera(scene, pose, cam, noise_sigma=3.0, rng=np.random.default_rng(5)), 85)
    b = encode_jpeg(render_camera(scene, pose, cam, noise_sigma=3.0, rng=np.random.default_rng(5)), 85)
    c = encode_jpeg(render_camera(scene, pose, cam, noise_sigma=3.0, rng=np.random.default_rng(6)), 85)
    assert a == b and a != c
    dec = cv2.imdecode(np.frombuffer(a, np.uint8), cv2.IMREAD_COLOR)
    assert dec.shape == (cam.height, cam.width, 3)


# ---- lidar ---------------------------------------------------------------------------------
def test_lidar_box_returns_lie_on_its_faces():
    pose = ego_pose()
    lidar = Lidar((1.0, 0.0, 1.8), (1.0, 0.0, 0.0, 0.0))
    # a box 2 m long (x), 4 m wide (y), 1.5 m high, 10 m ahead (size is [w, l, h])
    centre_v = np.array([11.0, 0.0, 0.75])
    yaw = 0.7  # the ego's yaw: the box is aligned with the vehicle
    scene = with_agents(EMPTY, ["vehicle"], transform(pose, centre_v[None]), np.array([[4.0, 2.0, 1.5]]),
                        np.array([yaw]))
    pts = cast_lidar(scene, pose, lidar, SPEC, np.random.default_rng(0))
    assert pts.shape[1] == 5 and pts.dtype == np.float32
    v = transform(lidar.extrinsic, pts[:, :3].astype(np.float64))  # vehicle frame
    x, y, z = v.T
    inside = (np.abs(y) <= 2.0 + 1e-4) & (x >= 10.0 - 1e-4) & (x <= 12.0 + 1e-4)
    near = np.isclose(x, 10.0, atol=1e-4) & inside & (z >= -1e-4) & (z <= 1.5 + 1e-4)  # the face seen from behind
    top = np.isclose(z, 1.5, atol=1e-4) & inside  # the roof, seen from the higher sensor
    ground = np.isclose(z, 0.0, atol=1e-4) & ~inside  # flat ground at z = 0, not under the box
    assert (near | top | ground).all()
    assert near.sum() > 50 and ground.sum() > 1000
    assert set(np.unique(pts[:, 4]).astype(int)) <= set(range(SPEC.beams))
    assert np.isclose(pts[near | top, 3], 60.0).all()  # the vehicle material's intensity


def _ray_prism(o: np.ndarray, d: np.ndarray, fp: np.ndarray, z0: float, z1: float) -> np.ndarray:
    """Test oracle: entry distance (R,) of the rays o + t d (d (R, 3)) into a convex prism (CCW
    footprint ``fp`` (K, 2), base z0, top z1) by float64 Cyrus-Beck clipping, inf where missed or
    where ``o`` is inside (the entry must be at t > 0)."""
    eps = 1e-9
    edges = np.roll(fp, -1, axis=0) - fp
    normals = np.column_stack([edges[:, 1], -edges[:, 0]])  # outward
    num = np.sum(normals * (fp - o[:2]), axis=1)
    den = d[:, :2] @ normals.T
    with np.errstate(divide="ignore", invalid="ignore"):
        t = num[None, :] / den
        ta, tb = (z0 - o[2]) / d[:, 2], (z1 - o[2]) / d[:, 2]
    t_out = np.where(den > eps, t, np.inf).min(axis=1)
    t_in = np.maximum(0.0, np.where(den < -eps, t, -np.inf).max(axis=1))
    never = ((np.abs(den) <= eps) & (num[None, :] < 0)).any(axis=1)
    flat = np.abs(d[:, 2]) <= eps
    t_in = np.maximum(t_in, np.where(flat, -np.inf, np.minimum(ta, tb)))
    t_out = np.minimum(t_out, np.where(flat, np.inf, np.maximum(ta, tb)))
    never |= flat & ((o[2] < z0) | (o[2] > z1))
    return np.where(~never & (t_in <= t_out) & (t_in > 0), t_in, np.inf)


def _noise_free(spec: LidarSpec) -> LidarSpec:
    return dataclasses.replace(spec, range_noise_m=0.0, dropout_prob=0.0, intensity_noise=0.0)


def _per_ray(pts: np.ndarray, spec: LidarSpec) -> tuple[np.ndarray, np.ndarray]:
    """Range and intensity (R,) of each ray (beam-major, as ``LidarSpec.directions``) of a
    noise-free sweep, NaN where it has no return (ring and azimuth column from each point)."""
    n_a = len(np.arange(0.0, 360.0, spec.azimuth_step_deg))
    col = np.round(np.degrees(np.arctan2(pts[:, 1], pts[:, 0])) / spec.azimuth_step_deg).astype(int) % n_a
    idx = pts[:, 4].astype(int) * n_a + col
    assert len(np.unique(idx)) == len(idx)
    r, it = np.full(spec.beams * n_a, np.nan), np.full(spec.beams * n_a, np.nan)
    r[idx], it[idx] = np.linalg.norm(pts[:, :3].astype(np.float64), axis=1), pts[:, 3]
    return r, it


def _oracle_sweep(scene: Scene, pose: np.ndarray, lidar: Lidar, spec: LidarSpec) -> tuple[np.ndarray, np.ndarray]:
    """Per-ray range and intensity of a noise-free sweep with the prisms by ``_ray_prism`` (every
    ray against every prism, float64) and the ground by cast_lidar on the scene without prisms (its
    road materials are not comparable: ``_ground_material``'s raster is aligned to the set of road
    hits)."""
    bare = dataclasses.replace(scene, prisms=[], agents=[])
    r_g, it_g = _per_ray(cast_lidar(bare, pose, lidar, spec, np.random.default_rng(0)), spec)
    to_world = pose @ lidar.extrinsic
    o, d = to_world[:3, 3], spec.directions().reshape(-1, 3) @ to_world[:3, :3].T
    t, inten = np.full(len(d), np.inf), np.full(len(d), np.nan)
    for p in scene.solids:
        tp = _ray_prism(o, d, p.footprint, p.z0, p.z1)
        nearer = tp < t
        t[nearer], inten[nearer] = tp[nearer], INTENSITY[p.material]
    ground = np.where(np.isnan(r_g), np.inf, r_g)  # no ground return within range: a prism must be nearer
    prism = t < ground
    keep = prism & (t >= spec.min_range_m) & (t <= spec.max_range_m)
    return np.where(prism, np.where(keep, t, np.nan), r_g), np.where(prism, np.where(keep, inten, np.nan), it_g)


def test_lidar_embree_matches_exact_prism_clipping():
    """The prisms cast by Embree (float32) give the returns of the exact float64 Cyrus-Beck test on
    a cluttered street (buildings the sensor stands beside, poles, trees, cars, pedestrians): the
    same rays return, with the same material (intensity), but for a bounded share of grazing rays
    (measured: 1 of 7.1 M prism hits on 656 simulated sweeps), and the ranges agree to float32
    precision (measured: max 2.9e-4 m, 99.9th percentile 2.5e-5 m)."""
    from pvi.sim.scene import scene_from_world
    from pvi.sim.sensors import europvi_rig, scene_at

    job = [j for j in jobs_from_params("europvi", tiny_params()) if j.sensors][0]
    lg = simulate_job(job)
    static = scene_from_world(lg.world)
    _, lidar = europvi_rig(job.cfg.sensors)
    spec = _noise_free(LidarSpec.from_config(PARAMS_LIDAR))  # the default sweep (tiny_params thins it)
    for f in (4, 9, 14):
        yaw = float(lg.ego_yaw[f])
        pose = pose_matrix(lg.ego_xyz[f], [np.cos(yaw / 2), 0, 0, np.sin(yaw / 2)])
        scene = scene_at(static, lg, f)
        r, it = _per_ray(cast_lidar(scene, pose, lidar, spec, np.random.default_rng(f)), spec)
        r_x, it_x = _oracle_sweep(scene, pose, lidar, spec)
        solid_codes = [INTENSITY[p.material] for p in scene.solids]  # no ground material has these
        solid, solid_x = np.isin(it, solid_codes), np.isin(it_x, solid_codes)
        assert len(scene.solids) > 10 and solid_x.sum() > 2_000 and np.isfinite(r).sum() > 20_000
        differ = (np.isnan(r) != np.isnan(r_x)) | (solid != solid_x) | (solid_x & (it != it_x))
        assert differ.mean() <= 1e-4  # <= 2 of 28,800 rays
        same = ~differ & ~np.isnan(r)
        assert np.abs(r - r_x)[same].max() <= 5e-4
        assert np.percentile(np.abs(r - r_x)[same & solid], 99.9) <= 1e-4


def test_lidar_box_known_ranges_and_materials():
    """Hand-computed returns: a vehicle box whose near face is 10 m ahead of the sensor (range
    10 / (cos elevation cos azimuth)), a bicyclist box beside and behind it (its near face at 19 m,
    with the bicyclist's intensity), and a pole within min_range: its rays return nothing (the
    nearest hit is dropped, not the ground behind it)."""
    spec = LidarSpec(beams=21, elevation_deg=(-10.0, 10.0), azimuth_step_deg=1.0, min_range_m=1.5,
                     max_range_m=60.0, range_noise_m=0.0, dropout_prob=0.0, intensity_noise=0.0)
    pose, lidar = ego_pose(), Lidar((0.0, 0.0, 1.5), (1.0, 0.0, 0.0, 0.0))
    centre_v = np.array([[11.0, 0.0, 1.5], [20.0, 5.0, 1.5], [0.0, -1.0, 1.5]])  # vehicle frame
    size = np.array([[4.0, 2.0, 3.0], [2.0, 2.0, 3.0], [0.4, 0.4, 3.0]])  # [w, l, h]
    yaw = 0.7  # the ego's: the boxes are aligned with the vehicle
    scene = with_agents(EMPTY, ["vehicle", "bike", "ped"], transform(pose, centre_v), size, np.full(3, yaw))
    r, it = _per_ray(cast_lidar(scene, pose, lidar, spec, np.random.default_rng(0)), spec)
    grid = np.meshgrid(np.linspace(-10.0, 10.0, 21), np.arange(0.0, 360.0), indexing="ij")  # as directions()
    el, az = (np.radians(a).ravel() for a in grid)
    d = np.column_stack([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)])

    def on_face(x: float, y0: float, y1: float) -> np.ndarray:  # rays through the face x = const, 0 <= z <= 3
        with np.errstate(divide="ignore", invalid="ignore"):
            y, z = x * d[:, 1] / d[:, 0], x * d[:, 2] / d[:, 0]
        return (d[:, 0] > 0) & (y > y0 + 1e-3) & (y < y1 - 1e-3) & (np.abs(z) < 1.5 - 1e-3)

    car, bike = on_face(10.0, -2.0, 2.0), on_face(19.0, 4.0, 6.0)
    assert car.sum() == 17 * 23 and bike.sum() == 9 * 6  # azimuths -11..11 / 12..17 deg
    for face, x, material in ((car, 10.0, "vehicle"), (bike, 19.0, "bike")):
        np.testing.assert_allclose(r[face], x / d[face, 0], atol=1e-4, rtol=0)
        assert (it[face] == INTENSITY[material]).all()
        assert (it == INTENSITY[material]).sum() == face.sum()  # nothing else of it is seen
    to_pole = np.abs(np.degrees(az) - 270.0)  # the pole: 1 m to the right, 0.2 m radius
    assert np.isnan(r[to_pole <= 10.0]).all()
    assert np.isfinite(r[(to_pole > 12.0) & (el < np.radians(-2.0))]).all()  # elsewhere the ground (< 43 m)


def test_lidar_prism_around_the_sensor_is_not_seen():
    """As in the exact test (entry at t > 0): a prism that contains the sensor (or has it on its
    surface) does not stop its rays -- the sweep is the sweep without it.  An agent of zero size
    (no triangle of it has an area) or with NaN coordinates is not seen either."""
    replace = dataclasses.replace
    pose, lidar = ego_pose(), Lidar((1.0, 0.0, 1.8), (1.0, 0.0, 0.0, 0.0))
    spec = _noise_free(SPEC)
    base = with_agents(EMPTY, ["vehicle"], transform(pose, np.array([[11.0, 0.0, 0.75]])), np.array([[4.0, 2.0, 1.5]]),
                       np.array([0.7]))
    want = cast_lidar(base, pose, lidar, spec, np.random.default_rng(0))
    sensor = transform(pose, np.array([[1.0, 0.0, 1.8]]))[0]
    around = Prism(rectangle(sensor, 3.0, 2.0, 0.3), 0.0, 3.0, (0, 0, 0), "building")  # the sensor inside
    below = Prism(rectangle(sensor, 3.0, 2.0, 0.3), 0.0, 1.8, (0, 0, 0), "building")  # the sensor on its roof
    odd = with_agents(base, ["ped", "vehicle"], np.array([[*sensor[:2] + 4.0, 0.5], [np.nan, 0.0, 0.75]]),
                      np.array([[0.0, 0.0, 1.0], [2.0, 4.0, 1.5]]), np.zeros(2))  # (Cyrus-Beck: a slab at z = 1)
    for scene in (replace(base, prisms=[around]), replace(base, prisms=[below]), odd):
        assert len(scene.solids) > len(base.solids)
        assert cast_lidar(scene, pose, lidar, spec, np.random.default_rng(0)).tobytes() == want.tobytes()
    assert len(want) > 1000  # the ground and the vehicle
    ceiling = replace(base, prisms=[Prism(rectangle(sensor, 6.0, 6.0, 0.3), 1.9, 3.0, (0, 0, 0), "building")])
    seen = cast_lidar(ceiling, pose, lidar, spec, np.random.default_rng(0))  # just above the sensor: seen
    roof = seen[:, 3] == INTENSITY["building"]
    assert roof.sum() > 100 and np.abs(seen[roof, 2] - 0.1).max() < 1e-4  # its base, 0.1 m above the sensor


def test_lidar_sweeps_are_deterministic():
    """The same inputs give the same bytes, on every call and after another scene was cast (the
    static-scene cache, Embree's scene per sweep), and a scene without prisms is the ground alone."""
    scene = with_agents(EMPTY, ["ped", "vehicle"], np.array([[8.0, 1.0, 0.9], [15.0, -3.0, 0.75]]),
                        np.array([[0.6, 0.6, 1.8], [1.8, 4.5, 1.5]]), np.array([0.0, 0.4]))
    pose, lidar = ego_pose(0, 0, 0), Lidar((0.0, 0.0, 1.8), (1.0, 0, 0, 0))
    spec = LidarSpec(16, (-15.0, 5.0), 1.0, 1.0, 60.0, 0.02, 0.1, 5.0)
    a = cast_lidar(scene, pose, lidar, spec, np.random.default_rng(3))
    ground = cast_lidar(EMPTY, pose, lidar, spec, np.random.default_rng(3))
    b = cast_lidar(scene, pose, lidar, spec, np.random.default_rng(3))
    assert a.tobytes() == b.tobytes() and len(a) > 1000
    assert np.abs(ground[:, 2] + 1.8).max() < 0.1 and len(ground) > 1000  # all on z = 0 (noisy ranges)


def test_clip_and_wall_fast_paths_match_the_plain_construction():
    """The vectorised Sutherland-Hodgman clip gives the hand-computed polygon, and one-tile walls
    built at once are exactly ``_tiles`` of each edge."""
    from pvi.sim.camera import _tiles, _wall_quads

    square = np.array([[-1.0, -1.0, 2.0], [1.0, -1.0, 2.0], [1.0, 1.0, 2.0], [-1.0, 1.0, 2.0]])
    keep_x_below_half = np.array([[-1.0, 0.0, 0.0, 0.5]])  # 0.5 - x >= 0
    np.testing.assert_array_equal(_clip(square, keep_x_below_half),
                                  [[-1.0, -1.0, 2.0], [0.5, -1.0, 2.0], [0.5, 1.0, 2.0], [-1.0, 1.0, 2.0]])
    assert _clip(square, np.array([[1.0, 0.0, 0.0, 5.0]])) is square  # wholly inside: untouched
    assert len(_clip(square, np.array([[1.0, 0.0, 0.0, -5.0]]))) == 0  # wholly outside: nothing
    fp = np.array([[0.3, 0.1], [0.1, 0.3], [-0.2, 0.25], [-0.3, -0.1], [0.05, -0.33]])
    nxt = np.roll(fp, -1, axis=0)
    walls = _wall_quads(fp, nxt, 0.07, 1.81)
    for k in range(len(fp)):
        assert np.array_equal(walls[k:k + 1], _tiles(fp[k], nxt[k], 0.07, 1.81, 3.0))


def test_pcd_round_trip_keeps_intensity(tmp_path):
    pts = cast_lidar(with_agents(EMPTY, ["ped"], np.array([[8.0, 1.0, 0.9]]), np.array([[0.6, 0.6, 1.8]]), np.zeros(1)),
                     ego_pose(0, 0, 0), Lidar((0.0, 0.0, 1.8), (1.0, 0, 0, 0)),
                     LidarSpec(16, (-15.0, 5.0), 1.0, 1.0, 60.0, 0.02, 0.1, 5.0), np.random.default_rng(3))
    write_pcd(tmp_path / "a.pcd", pts)
    back = load_points(tmp_path / "a.pcd")
    np.testing.assert_array_equal(back, pts[:, :4])
    assert len(np.unique(back[:, 3])) > 10  # noisy intensities survived, not a constant


def test_pcd_bytes_are_open3ds(tmp_path):
    """Our PCD writer writes byte for byte what open3d's tensor API writes for a sweep, and open3d
    reads it back with the intensities (the format stays the one the release tools read)."""
    import open3d as o3d

    pts = cast_lidar(with_agents(EMPTY, ["ped"], np.array([[8.0, 1.0, 0.9]]), np.array([[0.6, 0.6, 1.8]]), np.zeros(1)),
                     ego_pose(0, 0, 0), Lidar((0.0, 0.0, 1.8), (1.0, 0, 0, 0)),
                     LidarSpec(16, (-15.0, 5.0), 1.0, 1.0, 60.0, 0.02, 0.1, 5.0), np.random.default_rng(3))
    pc = o3d.t.geometry.PointCloud(o3d.core.Tensor(np.ascontiguousarray(pts[:, :3])))
    pc.point["intensity"] = o3d.core.Tensor(np.ascontiguousarray(pts[:, 3:4]))
    assert o3d.t.io.write_point_cloud(str(tmp_path / "o3d.pcd"), pc, write_ascii=False)
    write_pcd(tmp_path / "ours.pcd", pts)
    assert (tmp_path / "ours.pcd").read_bytes() == (tmp_path / "o3d.pcd").read_bytes()
    back = o3d.t.io.read_point_cloud(str(tmp_path / "ours.pcd"))
    np.testing.assert_array_equal(back.point["positions"].numpy(), pts[:, :3])
    np.testing.assert_array_equal(back.point["intensity"].numpy()[:, 0], pts[:, 3])
    write_pcd(tmp_path / "empty.pcd", pts[:0])  # a sweep without returns is a valid, empty file
    assert load_points(tmp_path / "empty.pcd").shape == (0, 4)


# ---- sequence files --------------------------------------------------------------------------
def test_sensor_frames_are_the_window_frames():
    sim = jobs_from_params("europvi", tiny_params())[0].cfg
    cfg = sim.sensors
    ex = ExtractConfig.from_params(PARAMS, "europvi").at_step(sim.frame_step_s)  # the windows at the sim's frame step
    for n in (10, 34, 35, 36, 80, 111):
        np.testing.assert_array_equal(sensor_frames(n, cfg), _window_frames(n, ex))


def _digest(root: Path) -> dict[str, str]:
    return {str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(root.rglob("*")) if p.is_file() and p.name != "summary.json"}


def test_europvi_sensor_files_deterministic_and_consistent(tmp_path):
    p = tiny_params()
    simulate_dataset("europvi", p, tmp_path / "a", workers=1)
    simulate_dataset("europvi", p, tmp_path / "b", workers=1)
    da, db = _digest(tmp_path / "a"), _digest(tmp_path / "b")
    assert da == db
    seq = tmp_path / "a" / "sensors" / "train" / "0"
    cal = json.loads((seq / "calibration.json").read_text())
    assert set(cal) == {"camera", "lidar"} and cal["camera"]["width"] == 160 and cal["camera"]["height"] == 101
    pose = json.loads((seq / "pose.json").read_text())["poses"]
    jpgs = sorted(x.stem for x in (seq / "camera").glob("*.jpg"))
    pcds = sorted(x.stem for x in (seq / "lidar").glob("*.pcd"))
    ts = sorted(pose, key=int)
    assert jpgs == pcds == [ts[f] for f in sensor_frames(len(ts), jobs_from_params("europvi", p)[0].cfg.sensors)]
    img = cv2.imread(str(seq / "camera" / f"{jpgs[0]}.jpg"))
    assert img.shape == (101, 160, 3)
    assert load_points(seq / "lidar" / f"{pcds[0]}.pcd").shape[1] == 4
    off = tiny_params(enabled=False)
    simulate_dataset("europvi", off, tmp_path / "c", workers=1)
    assert not list((tmp_path / "c").rglob("*.jpg"))
    # the trajectories do not depend on the sensors
    assert (tmp_path / "c" / "train.json").read_bytes() == (tmp_path / "a" / "train.json").read_bytes()


def test_nuscenes_files_at_their_sample_data_filenames(tmp_path):
    p = copy.deepcopy(PARAMS)
    p["simulate"]["nuscenes"]["n_train"], p["simulate"]["nuscenes"]["n_val"] = 1, 1
    p["simulate"]["nuscenes"]["sensors"]["lidar"]["azimuth_step_deg"] = 4.0
    job = jobs_from_params("nuscenes", p)[0]
    lg = simulate_job(job)
    recs = nu.scene_records(lg, job.log["logfile"], lg.meta["cam_offset_us"], 0.3)
    recs["sample_data"] = recs["sample_data"][:1] + recs["sample_data"][-1:]  # one lidar, one camera
    out = write_nuscenes_sensors(tmp_path, lg, recs, job.cfg.sensors, rngs(1, "nuscenes", "train", 1)["sensors"])
    assert [str(x.relative_to(tmp_path)) for x in out] == [r["filename"] for r in recs["sample_data"]]
    for path in out:
        if path.suffix == ".bin":
            pts = np.fromfile(path, np.float32).reshape(-1, 5)
            assert len(pts) > 100 and set(np.unique(pts[:, 4]).astype(int)) <= set(range(32))
        else:
            assert cv2.imread(str(path)).shape == (900, 1600, 3)


@pytest.mark.parametrize("dataset, key, value, match", [
    ("europvi", ("frame_stride",), 0, "frame_stride"),
    ("europvi", ("camera", "width"), None, "rig needs"),
    ("europvi", ("camera", "jpeg_quality"), 101, "jpeg_quality"),
    ("nuscenes", ("lidar", "yaw_deg"), 0.0, "must be null"),
    ("nuscenes", ("lidar", "colour"), 1, "unknown keys"),
])
def test_sensor_params_are_checked(dataset, key, value, match):
    from pvi.sim.config import load_config

    p = copy.deepcopy(PARAMS)
    node = p["simulate"][dataset]["sensors"]
    for k in key[:-1]:
        node = node[k]
    node[key[-1]] = value
    with pytest.raises(ValueError, match=match):
        load_config(dataset, p)


def test_scene_at_interpolates_agents_to_the_camera_time():
    from pvi.sim.sensors import scene_at

    job = jobs_from_params("europvi", tiny_params())[0]
    lg = simulate_job(job)
    static = EMPTY
    tr = lg.meta["truth"]
    k = 3
    mid = int((lg.timestamps[k] + lg.timestamps[k + 1]) // 2)
    at = scene_at(static, lg, k, mid)
    want = (tr["center"][k] + tr["center"][k + 1]) / 2
    got = np.array([p.footprint.mean(axis=0) for p in at.agents])
    np.testing.assert_allclose(got, want[:, :2], atol=1e-6)
    same = scene_at(static, lg, k)
    np.testing.assert_allclose([p.footprint.mean(axis=0) for p in same.agents], tr["center"][k][:, :2], atol=1e-9)
