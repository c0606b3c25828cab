"""Simulated sensors (pvi.sim, helper SIM's renderer) -> render: an agent placed at a known
position appears at the centre of its crop (by its rendered class colour) and of its BEV (by its
lidar returns), through the files the simulator writes (JPEG, open3d .pcd)."""
from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from pvi.data import schema
from pvi.formats.common import Tables, write_tables
from pvi.params import load_params
from pvi.sensors.render import RenderConfig, render_dataset

sim_camera = pytest.importorskip("pvi.sim.camera")
sim_lidar = pytest.importorskip("pvi.sim.lidar")
sim_rig = pytest.importorskip("pvi.sim.rig")
sim_scene = pytest.importorskip("pvi.sim.scene")

REPO = Path(__file__).resolve().parents[2]
PARAMS = load_params(REPO / "params.yaml")
W, H = 1280, 806
PED_SIZE = np.array([0.6, 0.6, 1.75])  # w, l, h
# (ego x, ego y, ego yaw, pedestrian in the vehicle frame: ahead, left): straight ahead, off to the
# left, and near the right image edge (the crop is then zero-padded but still centred)
CASES = [(0.0, 0.0, 0.0, 12.0, 0.0), (30.0, -4.0, 0.7, 9.0, 2.5), (-50.0, 20.0, -2.0, 8.0, -4.2)]


def ego_pose(x: float, y: float, yaw: float) -> tuple[list[float], list[float]]:
    return [x, y, 0.0], [math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2)]


def build(root: Path) -> tuple[Tables, pd.DataFrame]:
    cam = sim_rig.Camera(W, H, sim_rig.pinhole(W, H, 70.0), (1.6, 0.0, 1.45),
                         tuple(sim_rig.forward_camera_rotation(3.0)))
    lid = sim_rig.Lidar((1.2, 0.0, 1.85), (1.0, 0.0, 0.0, 0.0))
    spec = sim_lidar.LidarSpec(beams=64, elevation_deg=(-24.9, 2.0), azimuth_step_deg=0.4, min_range_m=2.5,
                               max_range_m=70.0, range_noise_m=0.0, dropout_prob=0.0, intensity_noise=0.0)
    sensors, agents, rows = [], [], []
    for k, (ex, ey, eyaw, ahead, left) in enumerate(CASES):
        seq = f"train/{k}"
        t, q = ego_pose(ex, ey, eyaw)
        pose = sim_rig.pose_matrix(t, q)
        centre = sim_rig.transform(pose, np.array([ahead, left, PED_SIZE[2] / 2]))
        road = np.array([[ex - 60, ey - 60, 0.0], [ex + 60, ey - 60, 0.0], [ex + 60, ey + 60, 0.0],
                         [ex - 60, ey + 60, 0.0]])
        scene = sim_scene.with_agents(sim_scene.Scene(ground=[("carriageway", road)], kerbs=[], prisms=[]),
                                      ["ped"], centre[None], PED_SIZE[None], np.array([eyaw]))
        img = sim_camera.render_camera(scene, pose, cam)
        pts = sim_lidar.cast_lidar(scene, pose, lid, spec, np.random.default_rng(k))
        cam_path, lid_path = f"sensors/{seq}/camera/0.jpg", f"sensors/{seq}/lidar/0.pcd"
        (root / cam_path).parent.mkdir(parents=True, exist_ok=True)
        (root / cam_path).write_bytes(sim_camera.encode_jpeg(img, 85))
        sim_lidar.write_pcd(root / lid_path, pts)
        for name, path, cid in (("camera", cam_path, "cam"), ("lidar", lid_path, "lid")):
            sensors.append(dict(sequence=seq, frame=0, timestamp=0, sensor=name, path=path, calibration_id=cid,
                                exists=True, ego_translation=t, ego_rotation=q))
        agents += [dict(sequence=seq, frame=0, instance="ego", cls="ego", x=t[0], y=t[1], z=0.0),
                   dict(sequence=seq, frame=0, instance="p", cls="ped", x=centre[0], y=centre[1], z=centre[2])]
        rows += [dict(window=k, sequence=seq, frame=0, instance=i, cls=c, dist_to_ego=math.hypot(ahead, left),
                      is_target=c == "ped") for i, c in (("ego", "ego"), ("p", "ped"))]
    cal = pd.DataFrame([dict(calibration_id="cam", sensor="camera", **_cal(cam.to_json())),
                        dict(calibration_id="lid", sensor="lidar", **_cal(lid.to_json()))])
    ag = pd.DataFrame(agents).assign(timestamp=0, category="x", yaw=0.0, width=np.nan, length=np.nan, height=np.nan)
    return Tables(sequences=schema.empty("sequences"), frames=schema.empty("frames"), agents=ag,
                  sensors=pd.DataFrame(sensors), calibrations=cal, quarantine=schema.empty("quarantine")), \
        pd.DataFrame(rows)


def _cal(js: dict) -> dict:
    """A calibration.json entry (contract 2) -> CALIBRATIONS columns."""
    k = js.get("intrinsic")
    return {"modality": js["modality"], "translation": js["translation"], "rotation": js["rotation"],
            "intrinsic": np.ravel(k).tolist() if k else [], "width": js.get("width", 0), "height": js.get("height", 0)}


@pytest.fixture(scope="module")
def rendered(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("simsensors")
    tables, rows = build(tmp / "raw")
    write_tables(tables, tmp / "interim")
    from test_sensors_render import write_windows  # tests/unit is on sys.path (rootdir-less layout)

    cfg = dataclasses.replace(RenderConfig.from_params(PARAMS, "europvi"), workers=1, scene_source="lidar")  # no maps here
    render_dataset(write_windows(tmp / "windows", rows), tmp / "interim", tmp / "raw", tmp / "out", cfg, progress=False)
    return (cfg, pd.read_parquet(tmp / "out" / "index.parquet"), np.load(tmp / "out" / "crops.npy"),
            np.load(tmp / "out" / "bev.npy"), pd.read_csv(tmp / "out" / "quarantine.csv"))


def ped_like(px: np.ndarray) -> np.ndarray:
    """Magenta (pvi.sim.scene.CLASS_COLOURS["ped"] after shading + JPEG): R and B high, G low."""
    r, g, b = (px[..., i].astype(int) for i in range(3))
    return (r > 110) & (b > 90) & (g < 0.5 * r) & (g < 0.6 * b)


def test_simulated_pedestrian_is_centred_in_its_crop(rendered):
    cfg, idx, crops, bev, q = rendered
    assert len(q) == 0 and idx["in_view"].all() and idx["has_camera"].all()
    m = cfg.out_px / 2 - 0.5
    for i in range(len(CASES)):
        mask = ped_like(crops[i])
        assert mask.sum() >= 6, f"case {i}: pedestrian colour not found in the crop"
        assert ped_like(crops[i][int(m), int(m)]) or ped_like(crops[i][int(m) + 1, int(m) + 1])
        cy, cx = np.argwhere(mask).mean(axis=0)
        # centroid of the visible body within 1.5 stored pixels (= 6 image px) of the crop centre
        assert abs(cx - m) < 1.5 and abs(cy - m) < 2.0, (i, cx, cy)


def test_simulated_pedestrian_is_centred_in_its_bev(rendered):
    cfg, idx, crops, bev, q = rendered
    assert idx["has_lidar"].all() and (idx["bev_points"] > 0).all()
    g = cfg.grid
    for i in range(len(CASES)):
        count = np.expm1(bev[i, 1].astype(np.float64))
        rows, cols = np.nonzero(count)
        r, c = np.average(rows, weights=count[rows, cols]), np.average(cols, weights=count[rows, cols])
        # the returns hit the side of the body facing the lidar: within its 0.3 m radius of the centre
        radius_cells = PED_SIZE[0] / 2 / cfg.bev_res_m
        assert math.hypot(r - (g - 1) / 2, c - (g - 1) / 2) <= radius_cells + 0.5, (i, r, c)
        assert np.abs(rows - (g - 1) / 2).max() <= radius_cells + 1  # nothing else in the 5 m square
        top = bev[i, 0].astype(np.float64).max()
        assert 1.0 < top <= PED_SIZE[2] + 0.05  # the body, above the ground
