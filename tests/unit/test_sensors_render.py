"""Stage `render` (pvi.sensors.render): the real nuScenes keyframe against expected.json, a synthetic
dataset with an agent at a known position, bad sensor files, determinism."""
from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path

import cv2
import numpy as np
import pandas as pd
import pytest

from pvi.data import schema
from pvi.formats import build_reader
from pvi.formats.common import Tables, write_tables
from pvi.formats.ingest import reader_options
from pvi.params import load_params
from pvi.sensors import lidar
from pvi.sensors.geometry import Pose, sensor_to_world, project
from pvi.sensors.render import INDEX_COLUMNS, RenderConfig, render_dataset

REPO = Path(__file__).resolve().parents[2]
KEYFRAME = REPO.parent / "shared" / "data" / "real" / "nuscenes-keyframe"
PARAMS = load_params(REPO / "params.yaml")


def write_windows(folder: Path, rows: pd.DataFrame) -> Path:
    """A windows folder with what render reads: rows (window, sequence, frame, instance, cls,
    dist_to_ego, is_target), grouped by window."""
    folder.mkdir(parents=True, exist_ok=True)
    rows = rows.sort_values("window", kind="stable")
    rows.groupby("window", as_index=False).first()[["window", "sequence", "frame"]].assign(timestamp=0) \
        .to_parquet(folder / "windows.parquet", index=False)
    rows[["window", "instance", "cls", "dist_to_ego"]].assign(closest_approach=np.nan) \
        .to_parquet(folder / "agents.parquet", index=False)
    np.save(folder / "is_target.npy", rows["is_target"].to_numpy(bool))
    return folder


def run(tmp: Path, tables: Tables, rows: pd.DataFrame, raw: Path, cfg: RenderConfig, name: str = "out"
        ) -> tuple[dict, pd.DataFrame, np.ndarray, np.ndarray, pd.DataFrame]:
    write_tables(tables, tmp / "interim")
    windows = write_windows(tmp / "windows", rows)
    out = tmp / name
    summary = render_dataset(windows, tmp / "interim", raw, out, cfg, progress=False)
    return (summary, pd.read_parquet(out / "index.parquet"), np.load(out / "crops.npy", mmap_mode="r"),
            np.load(out / "bev.npy", mmap_mode="r"), pd.read_csv(out / "quarantine.csv"))


# ---- the real keyframe ---------------------------------------------------------------------------
@pytest.fixture(scope="module")
def real(tmp_path_factory):
    if not (KEYFRAME / "expected.json").exists():
        pytest.skip(f"real nuScenes keyframe fixture not found at {KEYFRAME}")
    e = json.loads((KEYFRAME / "expected.json").read_text())
    t = build_reader("nuscenes", **(reader_options(PARAMS, "nuscenes") | {"version": e["version"]})).read(KEYFRAME)
    a = t.agents[t.agents["cls"].isin(["ego", "ped"])].sort_values("cls", kind="stable")
    rows = pd.DataFrame({"window": 0, "sequence": a["sequence"], "frame": a["frame"], "instance": a["instance"],
                         "cls": a["cls"], "dist_to_ego": 0.0, "is_target": a["cls"] == "ped"})
    # the keyframe is a v1.0-mini dataroot whose (placeholder) map is at the real 0.1 m per pixel
    cfg = dataclasses.replace(RenderConfig.from_params(PARAMS, "nuscenes"), map_version=e["version"], map_res_m=0.1)
    return e, t, run(tmp_path_factory.mktemp("real"), t, rows, KEYFRAME, cfg), cfg


def test_real_index_layout(real):
    e, t, (s, idx, crops, bev, q), cfg = real
    assert list(idx.columns) == list(INDEX_COLUMNS)
    assert len(idx) == 30 == s["n_targets"] and len(q) == 0
    assert crops.shape == (30, cfg.out_px, cfg.out_px, 3) and crops.dtype == np.uint8
    assert bev.shape == (30, 3, cfg.grid, cfg.grid) and bev.dtype == np.float16
    assert idx["has_camera"].all() and idx["has_lidar"].all()
    assert idx["row"].tolist() == list(range(1, 31))  # row 0 is the ego (not a target)


def test_real_pixel_centres_match_expected(real):
    e, t, (s, idx, crops, bev, q), cfg = real
    by = idx.set_index("instance")
    for p in e["pedestrian_checks"]:
        r = by.loc[p["instance_token"]]
        assert abs(r["u"] - p["CAM_FRONT"]["center_px"][0]) < 1e-3  # expected.json: 1e-3 px (issue: 1 px)
        assert abs(r["v"] - p["CAM_FRONT"]["center_px"][1]) < 1e-3
        assert abs(r["depth_m"] - p["CAM_FRONT"]["depth_m"]) < 1e-5
        assert r["in_view"]
    assert idx["in_view"].sum() == e["pedestrians_with_centre_in_CAM_FRONT"] == 17


def test_real_behind_camera_is_out_of_view(real):
    e, t, (s, idx, crops, bev, q), cfg = real
    behind = idx[idx["depth_m"] < 0]
    assert len(behind) > 0
    assert not behind["in_view"].any() and behind["u"].isna().all() and behind["v"].isna().all()
    assert not np.asarray(crops[behind.index.to_numpy()]).any()  # zero crops
    assert np.asarray(crops[idx.index[idx["in_view"]].to_numpy()]).reshape(17, -1).any(axis=1).all()


def footprint_cells(box: pd.Series, heading: float, cfg: RenderConfig) -> np.ndarray:
    """(G, G) bool: BEV cells (centred at the box, rows along ``heading``) touching its footprint."""
    g, res = cfg.grid, cfg.bev_res_m
    half = cfg.bev_size_m / 2
    rr, cc = np.meshgrid(np.arange(g), np.arange(g), indexing="ij")
    fwd, left = half - (rr + 0.5) * res, half - (cc + 0.5) * res
    dx = fwd * math.cos(heading) - left * math.sin(heading)
    dy = fwd * math.sin(heading) + left * math.cos(heading)
    along = dx * math.cos(box["yaw"]) + dy * math.sin(box["yaw"])
    across = -dx * math.sin(box["yaw"]) + dy * math.cos(box["yaw"])
    return (np.abs(along) <= box["length"] / 2 + res / 2) & (np.abs(across) <= box["width"] / 2 + res / 2)


def test_real_bev_has_returns_in_each_pedestrian_footprint(real):
    e, t, (s, idx, crops, bev, q), cfg = real
    by = idx.reset_index().set_index("instance")
    boxes = t.agents.set_index("instance")
    lid = t.sensors.set_index("sensor").loc["LIDAR_TOP"]
    cal = t.calibrations.set_index("calibration_id").loc[lid["calibration_id"]]
    heading = math.atan2(*Pose.from_tq(lid["ego_translation"], lid["ego_rotation"]).rot[[1, 0], 0])
    pts = lidar.load_points(KEYFRAME / lid["path"])
    ng, _, how = lidar.remove_ground(pts, Pose.from_tq(cal["translation"], cal["rotation"]), cfg.ground)
    assert how == "ransac"
    world = Pose.from_tq(lid["ego_translation"], lid["ego_rotation"]).apply(ng[:, :3])
    for p in e["pedestrian_checks"]:
        assert p["num_lidar_pts"] > 0
        r, box = by.loc[p["instance_token"]], boxes.loc[p["instance_token"]]
        count = np.expm1(np.asarray(bev[r["index"], 1], dtype=np.float64))
        assert count[footprint_cells(box, heading, cfg)].sum() >= 1, p["instance_token"]
        assert r["bev_points"] >= count[footprint_cells(box, heading, cfg)].sum() - 1e-6
        d = world[:, :2] - [box["x"], box["y"]]
        along = d @ [math.cos(box["yaw"]), math.sin(box["yaw"])]
        across = d @ [-math.sin(box["yaw"]), math.cos(box["yaw"])]
        inside = (np.abs(along) <= box["length"] / 2) & (np.abs(across) <= box["width"] / 2)
        assert inside.sum() >= 1  # non-ground returns in the footprint itself


# ---- a synthetic dataset with a known answer -----------------------------------------------------
OPTICAL = [0.5, -0.5, 0.5, -0.5]
K = [[800.0, 0.0, 320.0], [0.0, 800.0, 200.0], [0.0, 0.0, 1.0]]
W, H = 640, 400
MAGENTA = (230, 40, 200)
CAM_T, LID_T = [1.5, 0.0, 1.4], [0.5, 0.0, 1.8]


def zq(yaw: float) -> list[float]:
    return [math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2)]


def write_pcd(path: Path, xyzi: np.ndarray) -> None:
    import open3d as o3d

    pc = o3d.t.geometry.PointCloud()
    pc.point.positions = o3d.core.Tensor(xyzi[:, :3].astype(np.float32))
    pc.point.intensity = o3d.core.Tensor(xyzi[:, 3:4].astype(np.float32))
    path.parent.mkdir(parents=True, exist_ok=True)
    o3d.t.io.write_point_cloud(str(path), pc)


def synthetic(root: Path, n_seq: int = 3) -> tuple[Tables, pd.DataFrame]:
    """``n_seq`` sequences of 2 frames; ego at (10 s, 0) heading 0.4 rad; one pedestrian 12 m ahead,
    2 m left, centre 0.9 m up: painted as a magenta disk at its projection and a 0.4 m-wide column
    of lidar returns (1.8 m tall) on a flat ground of returns.  Each sequence also gets the
    simulator's static-world map (a carriageway |y| < 4 m; render.scene.source.europvi: map)."""
    from pvi.sim.europvi import write_static_map
    cal = pd.DataFrame({"calibration_id": ["cam", "lid"], "sensor": ["camera", "lidar"],
                        "modality": ["camera", "lidar"], "translation": [CAM_T, LID_T],
                        "rotation": [OPTICAL, [1.0, 0, 0, 0]], "intrinsic": [np.ravel(K).tolist(), []],
                        "width": [W, 0], "height": [H, 0]})
    sensors, agents, rows = [], [], []
    rng = np.random.default_rng(0)
    for s in range(n_seq):
        seq = f"train/{s}"
        write_static_map(root / "sensors" / seq, {"surfaces": [{"type": "carriageway", "polygon": [
            [-60.0, -4.0, 0.0], [60.0, -4.0, 0.0], [60.0, 4.0, 0.0], [-60.0, 4.0, 0.0]]}]})
        for fr in range(2):
            ego_t, ego_q = [10.0 * s + fr, 0.0, 0.0], zq(0.4)
            ego = Pose.from_tq(ego_t, ego_q)
            ped = ego.apply(np.array([[1.5 + 12.0, 2.0, 0.9]]))[0]
            agents += [dict(sequence=seq, frame=fr, instance="ego", cls="ego", x=ego_t[0], y=0.0, z=0.0),
                       dict(sequence=seq, frame=fr, instance="p1", cls="ped", x=ped[0], y=ped[1], z=ped[2])]
            rows += [dict(window=2 * s + fr, sequence=seq, frame=fr, instance=i, cls=c, dist_to_ego=12.2,
                          is_target=c == "ped") for i, c in (("ego", "ego"), ("p1", "ped"))]
            img = np.full((H, W, 3), 90, np.uint8)
            u, v, _ = project(ped[None], sensor_to_world(ego, Pose.from_tq(CAM_T, OPTICAL)), np.array(K))
            cv2.circle(img, (int(round(u[0])), int(round(v[0]))), 30, MAGENTA, -1)
            cam_path = f"sensors/{seq}/camera/{fr}.jpg"
            (root / cam_path).parent.mkdir(parents=True, exist_ok=True)
            cv2.imwrite(str(root / cam_path), img[:, :, ::-1])
            g = rng.uniform(-25, 25, (6000, 2))
            ground = np.c_[g, np.zeros(len(g))]
            col = np.c_[rng.uniform(-0.2, 0.2, (300, 2)) + [13.5, 2.0], rng.uniform(0.05, 1.8, 300)]
            veh = np.concatenate([ground, col])
            xyz = Pose.from_tq(LID_T, [1.0, 0, 0, 0]).inverse_apply(veh)
            lid_path = f"sensors/{seq}/lidar/{fr}.pcd"
            write_pcd(root / lid_path, np.c_[xyz, np.r_[np.full(len(ground), 5.0), np.full(300, 100.0)]])
            for name, path, cid in (("camera", cam_path, "cam"), ("lidar", lid_path, "lid")):
                sensors.append(dict(sequence=seq, frame=fr, timestamp=fr, sensor=name, path=path,
                                    calibration_id=cid, exists=True, ego_translation=ego_t, ego_rotation=ego_q))
    ag = pd.DataFrame(agents).assign(timestamp=0, category="x", yaw=0.0, width=np.nan, length=np.nan, height=np.nan)
    seqs = pd.DataFrame([dict(dataset="europvi", sequence=f"train/{s}", source_split="train", location="unknown",
                              dt=0.1, n_frames=2, has_ego=True) for s in range(n_seq)])
    tables = Tables(sequences=schema.conform(seqs, "sequences"), frames=schema.empty("frames"),
                    agents=schema.conform(ag, "agents"), sensors=schema.conform(pd.DataFrame(sensors), "sensors"),
                    calibrations=schema.conform(cal, "calibrations"), quarantine=schema.empty("quarantine"))
    return tables, pd.DataFrame(rows)


def cfg_for(workers: int = 1) -> RenderConfig:
    return dataclasses.replace(RenderConfig.from_params(PARAMS, "europvi"), workers=workers, scene_source="lidar")  # no maps here


def is_magenta(px: np.ndarray) -> bool:
    r, g, b = (int(x) for x in px)
    return r > 150 and b > 120 and g < 90


def test_known_position_is_at_the_centre_of_crop_and_bev(tmp_path):
    tables, rows = synthetic(tmp_path / "raw")
    cfg = cfg_for()
    s, idx, crops, bev, q = run(tmp_path, tables, rows, tmp_path / "raw", cfg)
    assert len(idx) == 6 and idx["in_view"].all() and idx["has_camera"].all() and idx["has_lidar"].all()
    assert len(q) == 0 and s["ground_fit"] == {"ransac": 6}
    m, g = cfg.out_px // 2, cfg.grid // 2
    for i in range(6):
        c = np.asarray(crops[i])
        assert is_magenta(c[m, m]) and is_magenta(c[m - 1, m - 1])
        assert not is_magenta(c[0, 0]) and not is_magenta(c[-1, -1])  # disk radius 30 px of 256 -> ~8 px
        b = np.asarray(bev[i], dtype=np.float32)
        occupied = np.argwhere(b[1] > 0)
        np.testing.assert_allclose(occupied.mean(axis=0), [g - 0.5, g - 0.5], atol=0.6)  # centred
        assert np.abs(occupied - (g - 0.5)).max() <= 0.2 / cfg.bev_res_m + 1  # only the 0.4 m column
        assert 1.6 < b[0].max() <= 1.8 + 1e-3 and b[2][b[1] > 0].min() == 100  # column, not ground
        # the column's returns above ground_clearance_m (0.25 of its 0.05 .. 1.8 m), every one in the BEV
        assert 220 < idx["bev_points"].iloc[i] < 300
        assert idx["bev_points"].iloc[i] == pytest.approx(np.expm1(b[1].astype(np.float64)).sum(), abs=0.5)


def test_same_bytes_for_any_worker_count(tmp_path):
    tables, rows = synthetic(tmp_path / "raw")
    run(tmp_path, tables, rows, tmp_path / "raw", cfg_for(1), "one")
    run(tmp_path, tables, rows, tmp_path / "raw", cfg_for(2), "two")
    for f in ("index.parquet", "crops.npy", "bev.npy", "meta.json", "quarantine.csv"):
        assert (tmp_path / "one" / f).read_bytes() == (tmp_path / "two" / f).read_bytes(), f


def test_bad_sensor_files_are_quarantined_not_fatal(tmp_path):
    raw = tmp_path / "raw"
    tables, rows = synthetic(raw)
    (raw / "sensors/train/0/camera/0.jpg").write_bytes((raw / "sensors/train/0/camera/0.jpg").read_bytes()[:500])
    (raw / "sensors/train/1/camera/1.jpg").write_bytes(b"GIF89a....")
    np.zeros((10, 3), np.float32).tofile(raw / "sensors/train/0/lidar/1.pcd")  # not a PCD
    hdr = (raw / "sensors/train/1/lidar/0.pcd").read_bytes().replace(b"FIELDS x y z intensity", b"FIELDS x y z rgb")
    (raw / "sensors/train/1/lidar/0.pcd").write_bytes(hdr)
    sens = tables.sensors.copy()
    sens.loc[(sens["sequence"] == "train/2") & (sens["frame"] == 1) & (sens["sensor"] == "camera"),
             "calibration_id"] = "no-such-calibration"
    sens.loc[(sens["sequence"] == "train/2") & (sens["frame"] == 0) & (sens["sensor"] == "lidar"), "exists"] = False
    tables = dataclasses.replace(tables, sensors=sens)
    s, idx, crops, bev, q = run(tmp_path, tables, rows, raw, cfg_for())
    got = {(Path(f).relative_to(raw).as_posix() if f.startswith(str(raw)) else f, fld)
           for f, fld in zip(q["file"], q["field"])}
    assert got == {("sensors/train/0/camera/0.jpg", "jpeg"), ("sensors/train/1/camera/1.jpg", "jpeg"),
                   ("sensors/train/0/lidar/1.pcd", "pcd_header"), ("sensors/train/1/lidar/0.pcd", "FIELDS"),
                   ("sensors/train/2/camera/1.jpg", "calibration_id")}
    assert (q["action"] == "zeroed").all() and q["reason"].str.len().gt(10).all()
    assert q.set_index("field").loc["calibration_id", "reason"].startswith("calibration record 'no-such-calibration'")
    key = list(zip(idx["sequence"], idx["frame"]))
    no_cam = {("train/0", 0), ("train/1", 1), ("train/2", 1)}
    no_lid = {("train/0", 1), ("train/1", 0), ("train/2", 0)}
    assert [k not in no_cam for k in key] == idx["has_camera"].tolist()
    assert [k not in no_lid for k in key] == idx["has_lidar"].tolist()
    for i, k in enumerate(key):
        assert np.asarray(crops[i]).any() == (k not in no_cam)
        assert np.asarray(bev[i]).any() == (k not in no_lid)
    assert s["quarantined_files"] == 5


def test_missing_columns_and_targets_are_clear_errors(tmp_path):
    tables, rows = synthetic(tmp_path / "raw", n_seq=1)
    write_tables(tables, tmp_path / "old")  # an interim folder written before the ego pose columns
    tables.sensors.drop(columns=["ego_translation", "ego_rotation"]).to_parquet(tmp_path / "old" / "sensors.parquet")
    with pytest.raises(KeyError, match="sensors.parquet: lacks columns \\['ego_translation'"):
        render_dataset(write_windows(tmp_path / "w", rows), tmp_path / "old", tmp_path / "raw", tmp_path / "o",
                       cfg_for(), progress=False)
    lost = dataclasses.replace(tables, agents=tables.agents[tables.agents["instance"] != "p1"])
    with pytest.raises(ValueError, match="no box of target p1 at train/0 frame 0"):
        run(tmp_path, lost, rows, tmp_path / "raw", cfg_for())


# ---- the contact sheet ---------------------------------------------------------------------------
@pytest.mark.parametrize("real_path", ["keyframe", "missing"])
def test_contact_sheet(tmp_path, real_path):
    from pvi.sensors.sheet import contact_sheet

    tables, rows = synthetic(tmp_path / "raw")
    run(tmp_path, tables, rows, tmp_path / "raw", cfg_for())
    splits = pd.DataFrame({"sequence": ["train/0", "train/1", "train/2"], "split": ["test", "train", "test"]})
    params = json.loads(json.dumps(PARAMS))
    params["render"]["contact_sheet"]["real_keyframe"] = str(KEYFRAME if real_path == "keyframe" else tmp_path / "nope")
    out = tmp_path / "fig" / "sheet.png"
    shown = contact_sheet(tmp_path / "out", tmp_path / "interim", tmp_path / "raw", tmp_path / "windows", splits,
                          params, "europvi", out)
    assert [t["sequence"] for t in shown["targets"]] == ["train/0", "train/0", "train/2", "train/2"]
    assert out.stat().st_size > 10_000
    if real_path == "missing":
        assert shown["real"].startswith("real keyframe not found at")
    elif KEYFRAME.exists():
        assert shown["real"].startswith("scene-0061 pedestrian")


def test_real_ground_fit_is_deterministic(real):
    """The same sweep and seed give the same plane, call after call (open3d's segment_plane did
    not: see pvi.sensors.lidar), and the plane is the road: nearly level, about at z = 0."""
    e, t, _, cfg = real
    lid = t.sensors.set_index("sensor").loc["LIDAR_TOP"]
    cal = t.calibrations.set_index("calibration_id").loc[lid["calibration_id"]]
    pose = Pose.from_tq(cal["translation"], cal["rotation"])
    veh = pose.apply(lidar.load_points(KEYFRAME / lid["path"])[:, :3].astype(np.float64))
    planes = {lidar.fit_ground(veh, pose.trans[:2], cfg.ground)[0].tobytes() for _ in range(10)}
    assert len(planes) == 1
    plane = np.frombuffer(planes.pop())
    assert plane[2] > math.cos(math.radians(3)) and abs(plane[3]) < 0.2


def test_real_keyframe_with_broken_files_is_quarantined(tmp_path, real):
    """A copy of the keyframe whose CAM_FRONT JPEG is cut short and whose LIDAR_TOP .pcd.bin lost
    its ring column (float32 x 4): render quarantines both, the targets get zeros, no crash."""
    import shutil

    e, t, _, cfg = real
    root = tmp_path / "kf"
    shutil.copytree(KEYFRAME, root)
    cam = root / e["cameras"]["CAM_FRONT"]["filename"]
    cam.write_bytes(cam.read_bytes()[:20000])
    lid = root / e["lidar"]["filename"]
    np.fromfile(lid, np.float32).reshape(-1, 5)[:, :4].tofile(lid)
    ped = e["pedestrian_checks"][0]["instance_token"]
    rows = pd.DataFrame({"window": 0, "sequence": "scene-0061", "frame": 0, "instance": ["ego", ped],
                         "cls": ["ego", "ped"], "dist_to_ego": 0.0, "is_target": [False, True]})
    s, idx, crops, bev, q = run(tmp_path, t, rows, root, cfg)
    assert sorted(zip(q["field"], [Path(f).name for f in q["file"]])) == [
        ("jpeg", cam.name), ("points", lid.name)]  # 34688 * 16 bytes is not whole 20-byte points
    assert "truncated JPEG" in q.set_index("field").loc["jpeg", "reason"]
    r = idx.iloc[0]
    assert not r["has_camera"] and not r["has_lidar"] and r["in_view"]  # geometry still known
    assert not np.asarray(crops).any() and not np.asarray(bev).any()
