"""SoPhie's scene raster (pvi.sensors.scene, render.scene): north-up lidar rasters, nuScenes map
rasters (orientation, area averaging, the map / log tables), and the render stage's scene.npy."""
from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import cv2
import numpy as np
import pandas as pd
import pytest

from pvi.params import load_params
from pvi.sensors import lidar, scene
from pvi.sensors.render import RenderConfig

REPO = Path(__file__).resolve().parents[2]
PARAMS = load_params(REPO / "params.yaml")


def test_lidar_scene_is_north_up_in_world_axes():
    """A return 5 m east of the agent lands right of the centre, one 5 m north above it, whatever the
    ego heading (the raster is in the trajectories' world frame)."""
    centre = np.array([100.0, -50.0])
    pts = np.array([[105.0, -50.0, 1.0, 10.0], [100.0, -45.0, 1.5, 20.0]])  # east, north of the agent
    height = np.array([1.0, 1.5])
    r = scene.lidar_scene(pts, height, centre, size_m=20.0, res_m=0.625, max_height_m=3.0)  # (3, 32, 32)
    g, half = 32, 16
    count = np.expm1(r[1])
    (rows, cols) = np.nonzero(count)
    cells = sorted(zip(rows.tolist(), cols.tolist()))
    east = (half, half + int(5.0 / 0.625))  # row of the centre, 8 cells east
    north = (half - int(5.0 / 0.625), half)  # 8 cells up
    assert cells == sorted([east, north])
    assert r[0][east] == pytest.approx(1.0) and r[0][north] == pytest.approx(1.5)
    assert r.shape == (len(lidar.BEV_CHANNELS), g, g)


def test_map_scenes_orientation_and_area_average():
    """Map pixel (col, row) = (x / res, n_rows - y / res) (MapMask): a map drivable north of y = 50 m
    gives a raster whose top (north) rows are 1 and bottom rows 0; a 0.1 m map averaged into
    0.625 m cells gives the drivable fraction of each cell."""
    res = 0.1
    n = 1000  # 100 m x 100 m
    mask = np.zeros((n, n), np.uint8)
    mask[: n // 2] = 255  # rows 0..499 = y in [50, 100): the north half
    out = scene.map_scenes(mask, res, np.array([[50.0, 50.0], [50.0, 50.3125]]), size_m=20.0, res_m=0.625)
    assert out.shape == (2, 1, 32, 32)
    a = out[0, 0]
    assert (a[:16] == 1).all() and (a[16:] == 0).all()  # the boundary y = 50 is the raster's middle
    # centre 0.3125 m further north: the boundary sits half a cell lower, inside row 16
    b = out[1, 0]
    assert (b[:16] == 1).all() and (b[17:] == 0).all() and np.allclose(b[16], 0.5, atol=1 / 7)
    # outside the map: 0; a 1 m map (the simulator's) upsampled by nearest sub-samples
    far = scene.map_scenes(mask, res, np.array([[-500.0, -500.0]]), 20.0, 0.625)
    assert far.sum() == 0
    coarse = np.zeros((100, 100), np.uint8)
    coarse[:, 60:] = 255  # x >= 60 m drivable
    c = scene.map_scenes(coarse, 1.0, np.array([[60.0, 30.0]]), 20.0, 0.625)[0, 0]
    assert (c[:, 16:] == 1).all() and (c[:, :16] == 0).all()  # east half: right columns


def _tables(folder: Path, maps: list[dict], logs: list[dict]) -> None:
    folder.mkdir(parents=True, exist_ok=True)
    (folder / "map.json").write_text(json.dumps(maps))
    (folder / "log.json").write_text(json.dumps(logs))


def test_nuscenes_map_files_and_clear_errors(tmp_path):
    _tables(tmp_path / "v1.0-mini", [{"filename": "maps/a.png", "log_tokens": ["l1", "l2"], "category": "semantic_prior"}],
            [{"token": "l1", "location": "boston-seaport"}, {"token": "l2", "location": "boston-seaport"}])
    assert scene.nuscenes_map_files(tmp_path, "v1.0-mini") == {"boston-seaport": tmp_path / "maps/a.png"}
    with pytest.raises(FileNotFoundError, match=r"v1.0-trainval/map.json: missing"):
        scene.nuscenes_map_files(tmp_path, "v1.0-trainval")
    _tables(tmp_path / "bad", [{"filename": "maps/a.png"}], [])
    with pytest.raises(ValueError, match=r"map.json: record 0 lacks field 'log_tokens'"):
        scene.nuscenes_map_files(tmp_path, "bad")
    _tables(tmp_path / "two", [{"filename": "maps/a.png", "log_tokens": ["l1"]}, {"filename": "maps/b.png", "log_tokens": ["l2"]}],
            [{"token": "l1", "location": "x"}, {"token": "l2", "location": "x"}])
    with pytest.raises(ValueError, match="location 'x' has two maps"):
        scene.nuscenes_map_files(tmp_path, "two")


def test_render_map_scenes_quarantines_what_it_cannot_draw(tmp_path):
    (tmp_path / "maps").mkdir()
    cv2.imwrite(str(tmp_path / "maps" / "a.png"), np.full((100, 100), 255, np.uint8))
    (tmp_path / "maps" / "broken.png").write_bytes(b"not a png")
    files = {"a": scene.MapFile(tmp_path / "maps" / "a.png", 1.0), "b": scene.MapFile(tmp_path / "maps" / "broken.png", 1.0)}
    map_of = {"s1": "a", "s2": "b", "s3": "c"}  # sequence -> location
    targets = pd.DataFrame({"sequence": ["s1", "s2", "s3", "s1"], "x": [50.0, 50, 50, 0], "y": [50.0, 50, 50, 0]})
    out, has, q = scene.render_map_scenes(targets, map_of, files, 20.0, 0.625)
    assert has.tolist() == [True, False, False, True]
    assert (out[0] == 1).all() and out[1:3].sum() == 0
    assert 0 < out[3].mean() < 0.5  # the map's corner: a quarter of the square is on the map
    reasons = sorted(r["reason"] for r in q)
    assert len(q) == 2 and "no map for location 'c'" in reasons[1] and "does not decode" in reasons[0]
    assert all(r["action"] == "zeroed" for r in q)


def test_config_errors_are_clear():
    params = json.loads(json.dumps(PARAMS))
    params["render"]["scene"]["source"]["europvi"] = "camera"
    with pytest.raises(ValueError, match="render.scene.source: unknown source 'camera'"):
        RenderConfig.from_params(params, "europvi")
    params = json.loads(json.dumps(PARAMS))
    params["render"]["scene"]["map_res_m"] = 0.1  # the simulator writes 1 m maps
    with pytest.raises(ValueError, match=r"render.scene.map_res_m \(0.1\) differs from simulate.nuscenes"):
        RenderConfig.from_params(params, "nuscenes")
    cfg = RenderConfig.from_params(PARAMS, "nuscenes")
    assert (cfg.scene_source, cfg.map_version, cfg.scene_grid, cfg.scene_channels) == ("map", "v1.0-trainval", 32, ("drivable",))
    assert dataclasses.replace(cfg, scene_source="lidar").scene_channels == lidar.BEV_CHANNELS


def test_render_stage_writes_north_up_lidar_scenes(tmp_path):
    """Simulated sweeps (test_sensors_sim's three pedestrians, ego headings 0, 0.7 and -2 rad): every
    target's scene raster has its own returns at the grid centre and says so in the index / meta."""
    pytest.importorskip("pvi.sim.lidar")
    from pvi.formats.common import write_tables
    from pvi.sensors.render import render_dataset
    from test_sensors_render import write_windows
    from test_sensors_sim import CASES, PED_SIZE, build

    tables, rows = build(tmp_path / "raw")
    write_tables(tables, tmp_path / "interim")
    cfg = dataclasses.replace(RenderConfig.from_params(PARAMS, "europvi"), workers=1, scene_source="lidar")
    summary = render_dataset(write_windows(tmp_path / "windows", rows), tmp_path / "interim", tmp_path / "raw",
                             tmp_path / "out", cfg, progress=False)
    sc = np.load(tmp_path / "out" / "scene.npy")
    index = pd.read_parquet(tmp_path / "out" / "index.parquet")
    assert sc.shape == (len(CASES), 3, 32, 32) and sc.dtype == np.float16
    assert index["has_scene"].all() and summary["has_scene"] == len(CASES)
    assert summary["scene_source"] == "lidar" and summary["scene_channels"] == list(lidar.BEV_CHANNELS)
    for i in range(len(CASES)):
        count = np.expm1(sc[i, 1].astype(np.float64))
        r, c = np.nonzero(count)
        rr, cc = np.average(r, weights=count[r, c]), np.average(c, weights=count[r, c])
        assert np.hypot(rr - 15.5, cc - 15.5) <= PED_SIZE[0] / 2 / cfg.scene_res_m + 0.75, (i, rr, cc)


def test_render_stage_writes_map_scenes_for_every_nuscenes_target(tmp_path):
    """The real keyframe (v1.0-mini; its map is a blank placeholder at 0.1 m per pixel): every
    pedestrian gets a map raster (has_scene), camera and lidar or not."""
    keyframe = REPO.parent / "shared" / "data" / "real" / "nuscenes-keyframe"
    if not (keyframe / "expected.json").exists():
        pytest.skip(f"real nuScenes keyframe fixture not found at {keyframe}")
    from pvi.formats import build_reader
    from pvi.formats.common import write_tables
    from pvi.formats.ingest import reader_options
    from pvi.sensors.render import render_dataset
    from test_sensors_render import write_windows

    version = json.loads((keyframe / "expected.json").read_text())["version"]
    t = build_reader("nuscenes", **(reader_options(PARAMS, "nuscenes") | {"version": version})).read(keyframe)
    peds = t.agents[t.agents["cls"] == "ped"]
    rows = pd.DataFrame({"window": 0, "sequence": peds["sequence"], "frame": peds["frame"], "instance": peds["instance"],
                         "cls": "ped", "dist_to_ego": 0.0, "is_target": True})
    write_tables(t, tmp_path / "interim")
    cfg = dataclasses.replace(RenderConfig.from_params(PARAMS, "nuscenes"), workers=1, map_version=version, map_res_m=0.1)
    s = render_dataset(write_windows(tmp_path / "w", rows), tmp_path / "interim", keyframe, tmp_path / "out", cfg,
                       progress=False)
    sc = np.load(tmp_path / "out" / "scene.npy")
    assert sc.shape == (len(rows), 1, 32, 32) and s["has_scene"] == len(rows) and s["scene_source"] == "map"
    assert (sc == 0).all()  # the placeholder map is blank
    assert pd.read_parquet(tmp_path / "out" / "index.parquet")["has_scene"].all()
