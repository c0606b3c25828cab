"""pvi.sensors geometry, crops, point-file loading, ground removal and BEV: hand-computed answers."""
from __future__ import annotations

import math

import numpy as np
import pytest

from pvi.sensors import camera, lidar
from pvi.sensors.errors import SensorFileError
from pvi.sensors.geometry import Pose, in_image, project, quat_to_matrix, sensor_to_world, yaw_of

OPTICAL = [0.5, -0.5, 0.5, -0.5]  # camera (x right, y down, z forward) -> vehicle (x fwd, y left, z up)
K = np.array([[1000.0, 0.0, 640.0], [0.0, 1000.0, 403.0], [0.0, 0.0, 1.0]])


def zq(yaw: float) -> list[float]:
    return [math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2)]


def test_quaternions():
    np.testing.assert_allclose(quat_to_matrix(OPTICAL), [[0, 0, 1], [-1, 0, 0], [0, -1, 0]], atol=1e-15)
    r = quat_to_matrix(zq(0.3))
    np.testing.assert_allclose(r @ [1, 0, 0], [math.cos(0.3), math.sin(0.3), 0], atol=1e-15)
    np.testing.assert_allclose(quat_to_matrix([2.0, 0, 0, 0]), np.eye(3))  # normalised
    assert yaw_of(zq(-2.5)) == pytest.approx(-2.5)


def test_pose_round_trip_and_composition():
    rng = np.random.default_rng(0)
    a = Pose.from_tq([1.0, 2.0, 3.0], rng.normal(size=4))
    b = Pose.from_tq([-4.0, 0.5, 0.0], zq(1.1))
    p = rng.normal(size=(7, 3))
    np.testing.assert_allclose(a.inverse_apply(a.apply(p)), p, atol=1e-12)
    np.testing.assert_allclose(a.then(b).apply(p), b.apply(a.apply(p)), atol=1e-12)
    with pytest.raises(ValueError, match="finite"):
        Pose.from_tq([np.nan, 0, 0], zq(0))


def test_projection_known_answer():
    """Ego at (10, 5) heading 90 deg; camera 1.5 m ahead of the rear axle, 1.4 m up, looking forward.
    A point 20 m ahead of the camera at its height lands on the principal point; 2 m to the left
    of it at u = 640 - 1000 * 2 / 20 = 540; 1 m lower at v = 403 + 50 = 453; one behind: NaN."""
    ego = Pose.from_tq([10.0, 5.0, 0.0], zq(math.pi / 2))
    cam = sensor_to_world(ego, Pose.from_tq([1.5, 0.0, 1.4], OPTICAL))
    pts = np.array([[10.0, 5 + 1.5 + 20, 1.4], [10.0 - 2.0, 5 + 1.5 + 20, 1.4], [10.0, 5 + 1.5 + 20, 0.4],
                    [10.0, 5 - 3.0, 1.4]])
    u, v, d = project(pts, cam, K)
    np.testing.assert_allclose(u[:3], [640, 540, 640], atol=1e-9)
    np.testing.assert_allclose(v[:3], [403, 403, 453], atol=1e-9)
    np.testing.assert_allclose(d, [20, 20, 20, -4.5], atol=1e-9)
    assert np.isnan(u[3]) and np.isnan(v[3])
    assert in_image(u, v, 1280, 806).tolist() == [True, True, True, False]
    assert not in_image(np.array([1280.0]), np.array([10.0]), 1280, 806)[0]


def test_crop_centre_padding_and_resize():
    img = np.zeros((100, 200, 3), np.uint8)
    img[40, 150] = [255, 0, 0]
    c = camera.crop(img, 150.0, 40.0, 9, 9)
    assert c.shape == (9, 9, 3) and c[4, 4].tolist() == [255, 0, 0] and c.sum() == 255
    img[:] = 7
    edge = camera.crop(img, 0.0, 0.0, 10, 10)  # centre at the corner: top-left quadrant padded
    x0, y0 = camera.crop_window(0.0, 0.0, 10)
    assert (x0, y0) == (-4, -4)  # the 10 px crop x0 .. x0 + 9 has its centre at x0 + 4.5 ~ 0
    assert (edge[:4, :] == 0).all() and (edge[:, :4] == 0).all() and (edge[4:, 4:] == 7).all()
    small = camera.crop(np.full((300, 300, 3), 9, np.uint8), 150, 150, 256, 64)
    assert small.shape == (64, 64, 3) and (small == 9).all()
    out = camera.crop(img, 1000.0, 1000.0, 16, 8)
    assert out.shape == (8, 8, 3) and not out.any()


def test_jpeg_checks(tmp_path):
    import cv2

    img = np.full((20, 30, 3), 100, np.uint8)
    p = tmp_path / "a.jpg"
    cv2.imwrite(str(p), img)
    assert camera.load_jpeg(p, 30, 20).shape == (20, 30, 3)
    with pytest.raises(SensorFileError, match="calibration says 31x20"):
        camera.load_jpeg(p, 31, 20)
    blob = p.read_bytes()
    (tmp_path / "t.jpg").write_bytes(blob[: len(blob) // 2])
    with pytest.raises(SensorFileError, match="truncated"):
        camera.load_jpeg(tmp_path / "t.jpg", 30, 20)
    (tmp_path / "x.jpg").write_bytes(b"not a jpeg")
    with pytest.raises(SensorFileError, match="not a JPEG"):
        camera.load_jpeg(tmp_path / "x.jpg", 30, 20)
    with pytest.raises(SensorFileError, match="cannot read"):
        camera.load_jpeg(tmp_path / "missing.jpg", 30, 20)


def points5(n: int = 50) -> np.ndarray:
    rng = np.random.default_rng(1)
    p = np.zeros((n, 5), np.float32)
    p[:, :3] = rng.normal(size=(n, 3))
    p[:, 3] = rng.uniform(0, 255, n)
    p[:, 4] = rng.integers(0, 32, n)
    return p


def test_pcd_bin_round_trip_and_layout_errors(tmp_path):
    p = points5()
    f = tmp_path / "a.pcd.bin"
    p.tofile(f)
    np.testing.assert_array_equal(lidar.load_points(f), p[:, :4])
    p[:48, :4].tofile(tmp_path / "four.pcd.bin")  # 4 floats per point: 192 floats, not x5 ...
    with pytest.raises(SensorFileError, match="whole number of 5"):
        lidar.load_points(tmp_path / "four.pcd.bin")
    p[:50, :4].tofile(tmp_path / "four50.pcd.bin")  # ... 200 floats: divisible by 5, ring is not a ring
    with pytest.raises(SensorFileError, match="ring"):
        lidar.load_points(tmp_path / "four50.pcd.bin")
    bad = p.copy()
    bad[3, 0] = np.nan
    bad.tofile(tmp_path / "nan.pcd.bin")
    with pytest.raises(SensorFileError, match="NaN"):
        lidar.load_points(tmp_path / "nan.pcd.bin")


@pytest.mark.parametrize("how", ["binary", "ascii", "binary_compressed"])
def test_pcd_written_by_open3d_keeps_intensity(tmp_path, how):
    import open3d as o3d

    p = points5()
    pc = o3d.t.geometry.PointCloud()
    pc.point.positions = o3d.core.Tensor(p[:, :3])
    pc.point.intensity = o3d.core.Tensor(p[:, 3:4])
    f = tmp_path / "a.pcd"
    o3d.t.io.write_point_cloud(str(f), pc, write_ascii=how == "ascii", compressed=how == "binary_compressed")
    got = lidar.load_points(f)
    np.testing.assert_allclose(got, p[:, :4], rtol=1e-6, atol=1e-4 if how == "ascii" else 0)


def test_pcd_errors(tmp_path):
    head = "VERSION 0.7\nFIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nCOUNT 1 1 1\nWIDTH 2\nHEIGHT 1\nPOINTS 2\nDATA binary\n"
    (tmp_path / "noint.pcd").write_bytes(head.encode() + np.zeros(6, np.float32).tobytes())
    with pytest.raises(SensorFileError, match="lack \\['intensity'\\]"):
        lidar.load_points(tmp_path / "noint.pcd")
    head4 = head.replace("x y z", "x y z intensity").replace("4 4 4", "4 4 4 4").replace("F F F", "F F F F") \
        .replace("1 1 1", "1 1 1 1")
    (tmp_path / "short.pcd").write_bytes(head4.encode() + np.zeros(5, np.float32).tobytes())
    with pytest.raises(SensorFileError, match="truncated"):
        lidar.load_points(tmp_path / "short.pcd")
    (tmp_path / "junk.pcd").write_bytes(b"\x00\xff" * 50)
    with pytest.raises(SensorFileError, match="pcd_header|header"):
        lidar.load_points(tmp_path / "junk.pcd")
    with pytest.raises(SensorFileError, match="unknown lidar file type"):
        lidar.load_points(tmp_path / "a.ply")


GROUND = lidar.GroundConfig(distance_threshold_m=0.1, num_iterations=100, fit_radius_m=30.0,
                            candidate_max_z_m=0.5, max_fit_points=5000, min_fit_points=50,
                            max_tilt_deg=15.0, ground_clearance_m=0.25, seed=3)


def scene_points() -> np.ndarray:
    """Vehicle frame: a ground plane z = 0.02 x (tilted 1.1 deg), a wall at y = 6 (from 1 m up), a 1 m post at (5, 2)."""
    rng = np.random.default_rng(2)
    g = rng.uniform(-20, 20, (4000, 2))
    ground = np.c_[g, 0.02 * g[:, 0]]
    wall = np.c_[rng.uniform(-20, 20, 3000), np.full(3000, 6.0), rng.uniform(1.0, 8, 3000)]
    post = np.c_[np.full(40, 5.0), np.full(40, 2.0), np.linspace(0.5, 1.4, 40)]
    xyz = np.concatenate([ground, wall, post])
    return np.c_[xyz, np.arange(len(xyz)) % 7].astype(np.float64)


def test_ground_fit_is_the_ground_and_repeatable():
    pts = scene_points()
    plane, how = lidar.fit_ground(pts, np.zeros(2), GROUND)
    assert how == "ransac"
    np.testing.assert_allclose(plane[:3] / plane[2], [-0.02, 0.0, 1.0], atol=2e-3)
    again, _ = lidar.fit_ground(pts, np.zeros(2), GROUND)
    np.testing.assert_array_equal(plane, again)
    ident = Pose.from_tq([0.0, 0.0, 0.0], [1.0, 0, 0, 0])
    ng, h, _ = lidar.remove_ground(pts, ident, GROUND)
    assert len(ng) == 3000 + 40  # wall + post stay, the ground goes
    post = (np.abs(ng[:, 0] - 5) < 1e-9) & (np.abs(ng[:, 1] - 2) < 1e-9)
    np.testing.assert_allclose(h[post].max(), 1.4 - 0.1, atol=0.02)  # 1.4 m up, ground at 0.1 there


def test_ground_height_rule_fallbacks():
    few = scene_points()[4000:4010]  # wall + post only, too few candidates
    plane, how = lidar.fit_ground(few, np.zeros(2), GROUND)
    assert how == "height_rule" and plane.tolist() == [0, 0, 1, 0]
    rng = np.random.default_rng(0)
    steep = np.c_[rng.uniform(-5, 5, (500, 1)), rng.uniform(-5, 5, (500, 1)), np.zeros(500)]
    steep[:, 2] = steep[:, 0] * 0.2 - 1.0  # 11 deg: fitted ...
    assert lidar.fit_ground(steep, np.zeros(2), GROUND)[1] == "ransac"
    steep[:, 2] = steep[:, 0] * 0.5 - 2.0  # 27 deg: rejected
    assert lidar.fit_ground(steep, np.zeros(2), GROUND)[1] == "height_rule"


def test_bev_axes_and_channels():
    """Heading 90 deg (ego faces +y): a point 1 m ahead (+y) of the centre is in the top half, one
    1 m to the ego's left (-x) in the left half; channels by hand."""
    c = np.array([100.0, 50.0])
    pts = np.array([[100.0, 51.0, 0, 10], [100.0, 51.0, 0, 30], [99.0, 50.0, 0, 5], [100.0, 58.0, 0, 1],
                    [100.2, 50.2, 0, 7]])
    h = np.array([1.0, 1.5, 0.5, 1.0, 9.0])  # the last is above bev_max_height_m
    bev, n = lidar.rasterise(pts, h, c, math.pi / 2, 5.0, 0.5, 3.0)
    assert bev.shape == (3, 10, 10) and n == 3
    # ahead 1 m -> row floor((2.5 - 1) / 0.5) = 3; left 0 -> col 5
    assert bev[0, 3, 5] == 1.5 and bev[1, 3, 5] == pytest.approx(math.log(3)) and bev[2, 3, 5] == 20
    # left 1 m -> col floor((2.5 - 1) / 0.5) = 3, row 5
    assert bev[0, 5, 3] == 0.5 and bev[2, 5, 3] == 5
    assert np.count_nonzero(bev[1]) == 2
    with pytest.raises(ValueError, match="whole number"):
        lidar.bev_grid(5.0, 0.3)
