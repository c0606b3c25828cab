"""SoPhie's P-P scene raster carries no ego information (issue 27, item 2): with the static-world map
(``render.scene.source: map``, the default on both datasets) moving the ego -- the sensor origin --
by 5 m leaves every scene raster unchanged; with the ego's lidar sweep (``lidar``) it does not.
Also: the simulator's Euro-PVI map files, and a clear stop on Euro-PVI data without maps (the
real release has none)."""
from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from pvi.data import schema
from pvi.formats.common import Tables, write_tables
from pvi.params import load_params
from pvi.sensors import scene
from pvi.sensors.render import RenderConfig, render_dataset
from test_sensors_render import write_windows

sim_lidar = pytest.importorskip("pvi.sim.lidar")
sim_rig = pytest.importorskip("pvi.sim.rig")
sim_scene = pytest.importorskip("pvi.sim.scene")
sim_eu = pytest.importorskip("pvi.sim.europvi")

REPO = Path(__file__).resolve().parents[2]
PARAMS = load_params(REPO / "params.yaml")
SEQ = "train/0"
PED = np.array([[3.0, 5.0, 0.875], [-6.0, 4.5, 0.875]])  # two pedestrians on the north sidewalk (box centres)
PED_SIZE = np.array([0.6, 0.6, 1.75])


def rect(x0: float, x1: float, y0: float, y1: float, z: float = 0.0) -> list[list[float]]:
    return [[x0, y0, z], [x1, y0, z], [x1, y1, z], [x0, y1, z]]


def world() -> dict:
    """A straight east-west street: carriageway |y| < 4 m, sidewalks to |y| = 7 m, a building block
    north of it and a side street going south at x in [10, 17] m."""
    return {"kerb_height_m": 0.12, "kerbs": [], "markings": [], "crosswalks": [], "objects": [],
            "surfaces": [{"type": "carriageway", "height_m": 0.0, "polygon": rect(-60, 60, -4, 4)},
                         {"type": "side_street", "height_m": 0.0, "polygon": rect(10, 17, -40, -4)},
                         {"type": "sidewalk", "height_m": 0.12, "polygon": rect(-60, 60, 4, 7, 0.12)}],
            "buildings": [{"base_z": 0.12, "height_m": 12.0, "footprint": rect(-30, 30, 7, 15, 0.12)}]}


def build(root: Path, ego_xy: tuple[float, float]) -> tuple[Tables, pd.DataFrame]:
    """Raw files (the ego's lidar sweep from ``ego_xy``, heading east; the static-world map) and the
    interim tables of one Euro-PVI-like sequence with two pedestrian targets."""
    w = world()
    t, q = [ego_xy[0], ego_xy[1], 0.0], [1.0, 0.0, 0.0, 0.0]
    lid = sim_rig.Lidar((1.2, 0.0, 1.85), (1.0, 0.0, 0.0, 0.0))
    spec = sim_lidar.LidarSpec(beams=32, elevation_deg=(-24.9, 2.0), azimuth_step_deg=1.0, min_range_m=2.5,
                               max_range_m=70.0, range_noise_m=0.0, dropout_prob=0.0, intensity_noise=0.0)
    sc = sim_scene.with_agents(sim_scene.scene_from_world(w), ["ped", "ped"], PED, np.stack([PED_SIZE] * 2),
                               np.zeros(2))
    pts = sim_lidar.cast_lidar(sc, sim_rig.pose_matrix(t, q), lid, spec, np.random.default_rng(0))
    path = f"sensors/{SEQ}/lidar/0.pcd"
    (root / path).parent.mkdir(parents=True, exist_ok=True)
    sim_lidar.write_pcd(root / path, pts)
    sim_eu.write_static_map(root / "sensors" / SEQ, w)
    sensors = [dict(sequence=SEQ, frame=0, timestamp=0, sensor="lidar", path=path, calibration_id="lid",
                    exists=True, ego_translation=t, ego_rotation=q)]
    cal = pd.DataFrame([dict(calibration_id="lid", sensor="lidar", modality="lidar", translation=[1.2, 0.0, 1.85],
                             rotation=[1.0, 0.0, 0.0, 0.0], intrinsic=[], width=0, height=0)])
    agents = [dict(sequence=SEQ, frame=0, instance="ego", cls="ego", x=t[0], y=t[1], z=0.0)]
    agents += [dict(sequence=SEQ, frame=0, instance=f"p{i}", cls="ped", x=p[0], y=p[1], z=p[2]) for i, p in enumerate(PED)]
    ag = pd.DataFrame(agents).assign(timestamp=0, category="x", yaw=0.0, width=PED_SIZE[0], length=PED_SIZE[1],
                                     height=PED_SIZE[2])
    seqs = pd.DataFrame([dict(dataset="europvi", sequence=SEQ, source_split="train", location="unknown", dt=0.1,
                              n_frames=1, has_ego=True)])
    rows = pd.DataFrame([dict(window=0, sequence=SEQ, frame=0, instance=a["instance"], cls=a["cls"],
                              dist_to_ego=math.hypot(a["x"] - t[0], a["y"] - t[1]), is_target=a["cls"] == "ped")
                         for a in agents])
    tables = Tables(sequences=schema.conform(seqs, "sequences"), frames=schema.empty("frames"),
                    agents=schema.conform(ag, "agents"), sensors=schema.conform(pd.DataFrame(sensors), "sensors"),
                    calibrations=schema.conform(cal, "calibrations"), quarantine=schema.empty("quarantine"))
    return tables, rows


def scene_rasters(tmp: Path, ego_xy: tuple[float, float], source: str) -> np.ndarray:
    tables, rows = build(tmp / "raw", ego_xy)
    write_tables(tables, tmp / "interim")
    cfg = dataclasses.replace(RenderConfig.from_params(PARAMS, "europvi"), workers=1, scene_source=source)
    s = render_dataset(write_windows(tmp / "windows", rows), tmp / "interim", tmp / "raw", tmp / "out", cfg, progress=False)
    assert s["has_scene"] == len(PED) and s["scene_source"] == source
    return np.load(tmp / "out" / "scene.npy")


def test_moving_the_ego_by_5m_leaves_the_map_scene_raster_unchanged(tmp_path):
    assert RenderConfig.from_params(PARAMS, "europvi").scene_source == "map"  # the default: P-P never sees the ego
    assert RenderConfig.from_params(PARAMS, "nuscenes").scene_source == "map"  # the same kind on both datasets
    here = scene_rasters(tmp_path / "a", (-20.0, -1.5), "map")
    moved = scene_rasters(tmp_path / "b", (-15.0, -1.5), "map")  # the ego (the lidar's origin) 5 m further east
    assert here.shape == (len(PED), 1, 32, 32) and 0.1 < here.mean() < 0.9  # the street's kerb crosses the raster
    np.testing.assert_array_equal(moved, here)


def test_the_ego_lidar_scene_raster_moves_with_the_ego(tmp_path):
    """The same 5 m with the ego's sweep (``source: lidar``, Euro-PVI's default before issue 27):
    other returns, other shadows -- the raster tells where the ego is (this test shows the check can fail)."""
    here = scene_rasters(tmp_path / "a", (-20.0, -1.5), "lidar")
    moved = scene_rasters(tmp_path / "b", (-15.0, -1.5), "lidar")
    assert float(np.abs(moved.astype(np.float32) - here.astype(np.float32)).max()) > 0.1


def test_static_map_layout_and_orientation():
    """map.png is the drivable surfaces (carriageway, side street; not the sidewalk) in the nuScenes
    MapMask convention with the origin of map.json; a target's raster is north-up."""
    mask, meta = sim_eu.static_map(world())
    res, (x0, y0) = meta["resolution_m"], meta["origin"]
    assert meta["layer"] == "drivable" and res == sim_eu.MAP_RESOLUTION_M and mask.shape[0] == mask.shape[1]

    def at(x: float, y: float) -> int:
        return int(mask[int(mask.shape[0] - (y - y0) / res), int((x - x0) / res)])

    assert at(0.0, 0.0) == 255 and at(13.0, -20.0) == 255  # carriageway, side street
    assert at(0.0, 5.5) == 0 and at(0.0, 20.0) == 0 and at(0.0, -20.0) == 0  # sidewalk, building, off the street
    mf = scene.MapFile(Path("x"), res, (x0, y0))
    r = scene.map_scenes(mask, mf.res_m, np.array([[0.0, 4.0]]) - np.array(mf.origin), 20.0, 0.625)[0, 0]
    # kerb at y = 4: the north half is off the road, the south half on it down to the other kerb (y = -4)
    assert (r[:16] == 0).all() and (r[16:28] == 1).all() and (r[30:] == 0).all()  # (+- a 0.25 m map pixel)


def test_simulated_europvi_sequences_get_their_map(tmp_path):
    from pvi.sim.generate import jobs_from_params, simulate_job
    from test_sim_sensors import tiny_params

    job = jobs_from_params("europvi", tiny_params())[0]
    log = simulate_job(job)
    written = sim_eu.write_sequence_files(tmp_path, log)
    seq_dir = tmp_path / "sensors" / log.split / log.seq_id
    assert {seq_dir / "map.png", seq_dir / "map.json"} <= set(written)
    files = scene.europvi_map_files(tmp_path / "sensors", [f"{log.split}/{log.seq_id}"])
    mask = scene.load_map(files[f"{log.split}/{log.seq_id}"].path)
    assert 0 < (mask > 127).mean() < 1
    # the ego drives on the carriageway: its first position is drivable on the map
    mf = files[f"{log.split}/{log.seq_id}"]
    ego = log.ego_xyz[0, :2] - np.array(mf.origin)
    assert scene.map_scenes(mask, mf.res_m, ego[None], 2.0, 0.5)[0, 0].mean() > 0.5


def test_europvi_without_maps_stops_with_a_clear_message(tmp_path):
    """The real Euro-PVI release has no map: the render stage says so and names both ways out."""
    tables, rows = build(tmp_path / "raw", (-20.0, -1.5))
    for name in ("map.png", "map.json"):
        (tmp_path / "raw" / "sensors" / SEQ / name).unlink()
    write_tables(tables, tmp_path / "interim")
    cfg = dataclasses.replace(RenderConfig.from_params(PARAMS, "europvi"), workers=1)
    with pytest.raises(FileNotFoundError, match=r"no sequence has a map.json / map.png .*real Euro-PVI release has "
                                                 r"no map.*render.scene.source.europvi: lidar"):
        render_dataset(write_windows(tmp_path / "w", rows), tmp_path / "interim", tmp_path / "raw", tmp_path / "o",
                       cfg, progress=False)


def test_a_malformed_map_json_names_the_file_and_field(tmp_path):
    seq = tmp_path / "train" / "0"
    seq.mkdir(parents=True)
    (seq / "map.json").write_text(json.dumps({"resolution_m": 0.25, "origin": [1.0]}))
    with pytest.raises(ValueError, match=r"train/0/map.json: field 'origin' must be \[x0, y0\]"):
        scene.europvi_map_files(tmp_path, ["train/0"])
    (seq / "map.json").write_text(json.dumps({"resolution_m": -1, "origin": [0, 0]}))
    with pytest.raises(ValueError, match=r"map.json: field 'resolution_m' must be a positive number"):
        scene.europvi_map_files(tmp_path, ["train/0"])
    (seq / "map.json").write_text("{")
    with pytest.raises(ValueError, match=r"map.json: not valid JSON"):
        scene.europvi_map_files(tmp_path, ["train/0"])
