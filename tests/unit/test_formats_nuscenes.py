"""nuScenes reader: the real keyframe fixture, a small hand-built scene, and every bad input."""
from __future__ import annotations

import copy
import json
import math
from pathlib import Path

import numpy as np
import pytest

from pvi.formats import build_reader
from pvi.formats.common import IngestError, Tables
from pvi.formats.ingest import reader_options
from pvi.formats.nuscenes import category_class, official_splits
from pvi.params import load_params

REPO = Path(__file__).resolve().parents[2]
KEYFRAME = REPO.parent / "shared" / "data" / "real" / "nuscenes-keyframe"
PARAMS = load_params(REPO / "params.yaml")
VERSION = "v1.0-trainval"
US = 1_000_000
T0 = 1_533_000_000_000_000


def reader(version: str = VERSION, **over):
    opts = reader_options(PARAMS, "nuscenes") | {"version": version} | over
    return build_reader("nuscenes", **opts)


# ---- the real keyframe ---------------------------------------------------------------------------
@pytest.fixture(scope="module")
def keyframe() -> tuple[Tables, dict]:
    if not (KEYFRAME / "expected.json").exists():
        pytest.skip(f"real nuScenes keyframe fixture not found at {KEYFRAME}")
    expected = json.loads((KEYFRAME / "expected.json").read_text())
    return reader(expected["version"]).read(KEYFRAME), expected


def test_keyframe_counts(keyframe):
    t, e = keyframe
    ann = t.agents[t.agents["instance"] != "ego"]
    assert len(ann) == e["num_annotations"] == 69
    assert ann["category"].value_counts().sort_index().to_dict() == e["annotations_per_category"]
    assert ann["instance"].nunique() == e["num_instances"]
    assert ann["cls"].value_counts().to_dict() == {"ped": 30, "other": 26, "vehicle": 12, "bike": 1}
    assert len(t.sequences) == 1 and t.sequences["sequence"].iloc[0] == e["scene_name"]
    assert t.sequences["source_split"].iloc[0] == "mini_train"
    assert t.sequences["location"].iloc[0] == "singapore-onenorth"
    assert len(t.frames) == 1 and t.frames["timestamp"].iloc[0] == e["sample_timestamp_us"]
    assert len(t.sensors) == e["num_sample_data"] == 7 and t.sensors["exists"].all()
    assert len(t.calibrations) == 7
    assert len(t.quarantine) == 0


def test_keyframe_pedestrians_and_ego(keyframe):
    t, e = keyframe
    a = t.agents.set_index("instance")
    for p in e["pedestrian_checks"]:
        r = a.loc[p["instance_token"]]
        assert r["cls"] == "ped" and r["category"] == p["category"]
        np.testing.assert_allclose([r.x, r.y, r.z], p["translation_global"], atol=1e-5)
        np.testing.assert_allclose([r.width, r.length, r.height], p["size_wlh"], atol=1e-9)
        assert abs(r.yaw - p["yaw_global_rad"]) < 1e-9
    f = t.frames.iloc[0]
    np.testing.assert_allclose([f.ego_x, f.ego_y, f.ego_z], e["ego_translation_at_lidar"], atol=1e-5)
    ego = a.loc["ego"]
    assert ego["cls"] == "ego" and ego["x"] == f.ego_x


def test_keyframe_sensors_and_calibration(keyframe):
    t, e = keyframe
    lidar = t.sensors[t.sensors["sensor"] == "LIDAR_TOP"].iloc[0]
    assert lidar["path"] == e["lidar"]["filename"]
    cams = t.sensors[t.sensors["sensor"].str.startswith("CAM_")].set_index("sensor")
    for name, cam in e["cameras"].items():
        assert cams.loc[name, "path"] == cam["filename"]
        assert cams.loc[name, "timestamp"] == cam["timestamp_us"]
    c = t.calibrations.set_index("sensor")
    assert c.loc["LIDAR_TOP", "modality"] == "lidar" and len(c.loc["LIDAR_TOP", "intrinsic"]) == 0
    front = c.loc["CAM_FRONT"]
    assert (front["width"], front["height"]) == (1600, 900) and len(front["intrinsic"]) == 9


def test_keyframe_sensor_ego_pose_is_its_own(keyframe):
    """Each sensors row carries the ego pose of ITS sample_data (the ego moves ~0.33 m between the
    CAM_FRONT and LIDAR_TOP instants), read straight from ego_pose.json."""
    t, e = keyframe
    poses = {p["token"]: p for p in json.loads((KEYFRAME / e["version"] / "ego_pose.json").read_text())}
    sd = {d["filename"]: d for d in json.loads((KEYFRAME / e["version"] / "sample_data.json").read_text())}
    for _, r in t.sensors.iterrows():
        p = poses[sd[r["path"]]["ego_pose_token"]]
        np.testing.assert_allclose(r["ego_translation"], p["translation"], atol=1e-12)
        np.testing.assert_allclose(r["ego_rotation"], p["rotation"], atol=1e-12)
    s = t.sensors.set_index("sensor")
    np.testing.assert_allclose(s.loc["LIDAR_TOP", "ego_translation"], e["ego_translation_at_lidar"], atol=1e-5)
    gap = np.linalg.norm(np.subtract(s.loc["CAM_FRONT", "ego_translation"], s.loc["LIDAR_TOP", "ego_translation"]))
    assert 0.2 < gap < 0.5


# ---- a small hand-built scene --------------------------------------------------------------------
def quat(yaw: float) -> list[float]:
    return [math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2)]


def scene_tables() -> dict[str, list[dict]]:
    """One scene (scene-0001, official train), 4 samples at 0.5 s, a pedestrian on all 4, a
    bicycle with rider, a parked bicycle, a car; LIDAR_TOP and CAM_FRONT key frames per sample."""
    n = 4
    t = {name: [] for name in ("attribute", "calibrated_sensor", "category", "ego_pose", "instance",
                               "log", "map", "sample", "sample_annotation", "sample_data", "scene",
                               "sensor", "visibility")}
    t["log"] = [{"token": "log0", "logfile": "n000-test", "vehicle": "n000", "date_captured": "2018-01-01",
                 "location": "boston-seaport"}]
    t["map"] = [{"category": "semantic_prior", "token": "map0", "filename": "maps/map0.png",
                 "log_tokens": ["log0"]}]
    t["visibility"] = [{"token": str(i), "level": f"v{i}", "description": ""} for i in range(1, 5)]
    t["attribute"] = [{"token": "at_wr", "name": "cycle.with_rider", "description": ""},
                      {"token": "at_wo", "name": "cycle.without_rider", "description": ""},
                      {"token": "at_pm", "name": "pedestrian.moving", "description": ""}]
    t["category"] = [{"token": "c_ped", "name": "human.pedestrian.adult", "description": ""},
                     {"token": "c_bike", "name": "vehicle.bicycle", "description": ""},
                     {"token": "c_car", "name": "vehicle.car", "description": "a }, { in a string"}]
    t["sensor"] = [{"token": "sn_lid", "channel": "LIDAR_TOP", "modality": "lidar"},
                   {"token": "sn_cam", "channel": "CAM_FRONT", "modality": "camera"}]
    t["calibrated_sensor"] = [
        {"token": "cs_lid", "sensor_token": "sn_lid", "translation": [0.94, 0.0, 1.84],
         "rotation": quat(-math.pi / 2), "camera_intrinsic": []},
        {"token": "cs_cam", "sensor_token": "sn_cam", "translation": [1.70, 0.02, 1.51],
         "rotation": [0.5, -0.5, 0.5, -0.5],
         "camera_intrinsic": [[1266.4, 0.0, 816.3], [0.0, 1266.4, 491.5], [0.0, 0.0, 1.0]]}]
    t["scene"] = [{"token": "sc0", "log_token": "log0", "nbr_samples": n, "first_sample_token": "s0",
                   "last_sample_token": f"s{n - 1}", "name": "scene-0001",
                   "description": "test scene, with }, { inside"}]
    insts = {"i_ped": "c_ped", "i_bike": "c_bike", "i_parked": "c_bike", "i_car": "c_car"}
    t["instance"] = [{"token": k, "category_token": c, "nbr_annotations": n,
                      "first_annotation_token": f"a_{k}_0", "last_annotation_token": f"a_{k}_{n - 1}"}
                     for k, c in insts.items()]
    for k in range(n):
        ts = T0 + k * US // 2
        t["sample"].append({"token": f"s{k}", "timestamp": ts, "prev": f"s{k - 1}" if k else "",
                            "next": f"s{k + 1}" if k < n - 1 else "", "scene_token": "sc0"})
        for ch, cs, dts, ext in (("LIDAR_TOP", "cs_lid", 0, "pcd.bin"), ("CAM_FRONT", "cs_cam", -30_000, "jpg")):
            tok = f"sd_{ch}_{k}"
            t["sample_data"].append({
                "token": tok, "sample_token": f"s{k}", "ego_pose_token": tok, "calibrated_sensor_token": cs,
                "timestamp": ts + dts, "fileformat": ext.split(".")[0], "is_key_frame": True,
                "height": 900 if ch == "CAM_FRONT" else 0, "width": 1600 if ch == "CAM_FRONT" else 0,
                "filename": f"samples/{ch}/n000-test__{ch}__{ts + dts}.{ext}", "prev": "", "next": ""})
            t["ego_pose"].append({"token": tok, "timestamp": ts + dts, "rotation": quat(0.1 * k),
                                  "translation": [100.0 + 5.0 * k + dts * 1e-5, 200.0, 0.0]})
        # a sweep (not a key frame): never listed
        t["sample_data"].append({
            "token": f"sweep_{k}", "sample_token": f"s{k}", "ego_pose_token": f"ep_sweep_{k}",
            "calibrated_sensor_token": "cs_lid", "timestamp": ts + 50_000, "fileformat": "pcd",
            "is_key_frame": False, "height": 0, "width": 0,
            "filename": f"sweeps/LIDAR_TOP/n000-test__LIDAR_TOP__{ts + 50_000}.pcd.bin", "prev": "", "next": ""})
        t["ego_pose"].append({"token": f"ep_sweep_{k}", "timestamp": ts + 50_000, "rotation": quat(0.0),
                              "translation": [0.0, 0.0, 0.0]})
        boxes = {"i_ped": ([110.0 + 0.7 * k, 205.0, 0.9], [0.6, 0.7, 1.8], quat(0.5), ["at_pm"]),
                 "i_bike": ([120.0, 190.0 + 2.0 * k, 1.0], [0.6, 1.8, 1.7], quat(1.5), ["at_wr"]),
                 "i_parked": ([95.0, 210.0, 0.5], [0.5, 1.7, 1.0], quat(0.0), ["at_wo"]),
                 "i_car": ([80.0 + 8.0 * k, 196.0, 0.8], [1.9, 4.6, 1.6], quat(0.0), [])}
        for inst, (xyz, wlh, rot, attrs) in boxes.items():
            t["sample_annotation"].append({
                "token": f"a_{inst}_{k}", "sample_token": f"s{k}", "instance_token": inst,
                "visibility_token": "4", "attribute_tokens": attrs, "translation": xyz, "size": wlh,
                "rotation": rot, "prev": f"a_{inst}_{k - 1}" if k else "",
                "next": f"a_{inst}_{k + 1}" if k < n - 1 else "", "num_lidar_pts": 10, "num_radar_pts": 0})
    return t


def write_scene(root: Path, t: dict[str, list[dict]], files: bool = True, version: str = VERSION,
                allow_nan: bool = False) -> Path:
    d = root / version
    d.mkdir(parents=True, exist_ok=True)
    for name, recs in t.items():
        (d / f"{name}.json").write_text(json.dumps(recs, indent=0, allow_nan=allow_nan))
    if files:
        for sd in t["sample_data"]:
            if sd["is_key_frame"]:
                p = root / sd["filename"]
                p.parent.mkdir(parents=True, exist_ok=True)
                p.write_bytes(b"x")
    return root


@pytest.fixture()
def base() -> dict[str, list[dict]]:
    return scene_tables()


def test_scene_known_answer(tmp_path, base):
    t = reader().read(write_scene(tmp_path, base))
    assert len(t.quarantine) == 0, t.quarantine.to_string()
    s = t.sequences.iloc[0]
    assert (s["sequence"], s["source_split"], s["location"], s["n_frames"]) == \
        ("scene-0001", "train", "boston-seaport", 4)
    assert s["dt"] == pytest.approx(0.5) and s["has_ego"]
    assert t.frames["frame"].tolist() == [0, 1, 2, 3]
    np.testing.assert_allclose(t.frames["t"], [0.0, 0.5, 1.0, 1.5])
    np.testing.assert_allclose(t.frames["ego_x"], [100.0, 105.0, 110.0, 115.0])  # LIDAR_TOP pose
    np.testing.assert_allclose(t.frames["ego_yaw"], [0.0, 0.1, 0.2, 0.3], atol=1e-12)
    ped = t.agents[t.agents["instance"] == "i_ped"]
    np.testing.assert_allclose(ped["x"], [110.0, 110.7, 111.4, 112.1])
    np.testing.assert_allclose(ped["yaw"], 0.5)
    assert ped["frame"].tolist() == [0, 1, 2, 3]
    cls = t.agents.drop_duplicates("instance").set_index("instance")["cls"].to_dict()
    assert cls == {"ego": "ego", "i_ped": "ped", "i_bike": "bike", "i_parked": "other", "i_car": "vehicle"}
    assert len(t.agents) == 4 * 5
    assert len(t.sensors) == 8 and t.sensors["exists"].all()  # key frames only, sweeps left out
    assert set(t.sensors["sensor"]) == {"LIDAR_TOP", "CAM_FRONT"}
    cam = t.calibrations.set_index("calibration_id").loc["cs_cam"]
    assert cam["intrinsic"][0] == pytest.approx(1266.4) and cam["modality"] == "camera"
    cams = t.sensors[t.sensors["sensor"] == "CAM_FRONT"].sort_values("frame")
    # the camera's own ego pose (30 ms before the lidar: x = 100 + 5k - 0.3), not the frame's
    np.testing.assert_allclose([p[0] for p in cams["ego_translation"]], [99.7, 104.7, 109.7, 114.7])
    np.testing.assert_allclose([p[3] for p in cams["ego_rotation"]], [math.sin(0.05 * k) for k in range(4)])


def test_tiny_chunks_give_the_same_tables(tmp_path, base):
    """Chunks of ~200 bytes cut between (and inside strings containing '}, {') records."""
    root = write_scene(tmp_path, base)
    big = reader().read(root)
    small = reader(json_chunk_mb=200 / (1 << 20)).read(root)
    for name in Tables.names():
        a, b = getattr(big, name), getattr(small, name)
        assert a.astype(str).equals(b.astype(str)), name


def test_unknown_scene_name_is_unknown_split(tmp_path, base):
    base["scene"][0]["name"] = "my-own-scene"
    t = reader().read(write_scene(tmp_path, base))
    assert t.sequences["source_split"].tolist() == ["unknown"]
    q = t.quarantine  # one info row naming the scene and how to assign it; nothing dropped
    assert list(zip(q["field"], q["record"], q["action"], q["severity"])) == [("name", "my-own-scene", "kept", "info")]
    assert "split.split_file" in q["reason"].iloc[0]


def test_official_splits_and_classes():
    sp = official_splits("v1.0-trainval")
    assert len(sp) == 850 and sp["scene-0001"] == "train" and sp["scene-0003"] == "val"
    assert official_splits("v1.0-mini")["scene-0061"] == "mini_train"
    assert category_class("human.pedestrian.police_officer") == "ped"
    assert category_class("vehicle.bicycle") == "bike"
    assert category_class("vehicle.bicycle", without_rider=True) == "other"
    assert category_class("vehicle.motorcycle") == "vehicle"
    assert category_class("movable_object.barrier") == "other"


# ---- bad input -----------------------------------------------------------------------------------
def quarantine_of(t: Tables, action: str) -> list[tuple[str, str, str]]:
    q = t.quarantine[t.quarantine["action"] == action]
    return list(zip([Path(f).name for f in q["file"]], q["field"], q["record"]))


def test_missing_table(tmp_path, base):
    root = write_scene(tmp_path, base)
    (root / VERSION / "sample.json").unlink()
    with pytest.raises(IngestError, match=r"sample\.json.*missing nuScenes table"):
        reader().read(root)


def test_missing_version_folder(tmp_path, base):
    root = write_scene(tmp_path, base)
    with pytest.raises(IngestError, match=r"version.*v1.0-mini.*\['v1.0-trainval'\]"):
        reader("v1.0-mini").read(root)


def test_truncated_json(tmp_path, base):
    root = write_scene(tmp_path, base)
    p = root / VERSION / "sample_annotation.json"
    p.write_bytes(p.read_bytes()[:-200])
    with pytest.raises(IngestError, match=r"sample_annotation\.json.*truncated"):
        reader().read(root)


def test_invalid_json_inside(tmp_path, base):
    root = write_scene(tmp_path, base)
    p = root / VERSION / "instance.json"
    p.write_text(p.read_text().replace('"category_token"', '"category_token" ::', 1))
    with pytest.raises(IngestError, match=r"instance\.json.*invalid.*line \d+"):
        reader().read(root)


def test_missing_field(tmp_path, base):
    del base["sample"][2]["timestamp"]
    with pytest.raises(IngestError, match=r"sample\.json: field 'timestamp'.*record 2.*s2"):
        reader().read(write_scene(tmp_path, base))


def test_missing_sensor_files(tmp_path, base):
    root = write_scene(tmp_path, base)
    gone = [base["sample_data"][0]["filename"], base["sample_data"][4]["filename"]]
    for g in gone:
        (root / g).unlink()
    t = reader().read(root)
    assert quarantine_of(t, "missing_file") == [("sample_data.json", "filename", g) for g in gone]
    assert sorted(t.sensors.loc[~t.sensors["exists"], "path"]) == sorted(gone)
    assert len(t.agents) == 20  # trajectories never need the files


def test_annotation_of_missing_sample(tmp_path, base):
    base["sample_annotation"][5]["sample_token"] = "no-such-sample"
    t = reader().read(write_scene(tmp_path, base))
    tok = base["sample_annotation"][5]["token"]
    assert quarantine_of(t, "dropped_row") == [("sample_annotation.json", "sample_token", tok)]
    assert "sample_token not in sample table" in t.quarantine["reason"].iloc[0]
    assert len(t.agents) == 19


def test_duplicate_annotation_of_one_instance(tmp_path, base):
    extra = copy.deepcopy(base["sample_annotation"][0])
    extra["token"] = "a_dup"
    extra["translation"] = [0.0, 0.0, 0.0]
    base["sample_annotation"].append(extra)
    t = reader().read(write_scene(tmp_path, base))
    assert quarantine_of(t, "dropped_row") == [("sample_annotation.json", "instance_token", "a_dup")]
    first = t.agents[(t.agents["instance"] == "i_ped") & (t.agents["frame"] == 0)]
    assert len(first) == 1 and first["x"].iloc[0] == 110.0  # the first one is kept


def test_duplicate_sample_timestamp(tmp_path, base):
    base["sample"][2]["timestamp"] = base["sample"][1]["timestamp"]
    t = reader().read(write_scene(tmp_path, base))
    dropped = quarantine_of(t, "dropped_row")
    assert ("sample.json", "timestamp", "s2") in dropped
    assert {r for f, _, r in dropped if f == "sample_annotation.json"} == \
        {f"a_{i}_2" for i in ("i_ped", "i_bike", "i_parked", "i_car")}
    # s3 is 1 s after s1: the dropped sample leaves frame 2 out (dt stays 0.5 s)
    assert t.frames["frame"].tolist() == [0, 1, 3] and t.sequences["dt"].iloc[0] == 0.5
    assert quarantine_of(t, "kept")[0] == ("sample.json", "timestamp", f"scene-0001 @ {T0 + 3 * US // 2}")
    assert ("sample_data.json", "sample_token", "sd_LIDAR_TOP_2") in dropped


def test_chain_disagrees_with_timestamps(tmp_path, base):
    """Samples linked s0 -> s2 -> s1 -> s3 but timestamps in 0,1,2,3 order: sorted by time, noted."""
    s = {r["token"]: r for r in base["sample"]}
    s["s0"]["next"], s["s2"]["next"], s["s1"]["next"] = "s2", "s1", "s3"
    t = reader().read(write_scene(tmp_path, base))
    kept = t.quarantine[t.quarantine["action"] == "kept"]
    assert len(kept) == 1 and kept["reason"].iloc[0].startswith("unsorted timestamps")
    assert kept["record"].iloc[0] == "scene-0001"
    np.testing.assert_allclose(t.frames["ego_x"], [100.0, 105.0, 110.0, 115.0])


def test_nan_translation_is_dropped(tmp_path, base):
    base["sample_annotation"][1]["translation"] = [float("nan"), 1.0, 2.0]
    base["sample_annotation"][2]["translation"] = [1.0, float("inf"), 2.0]
    t = reader().read(write_scene(tmp_path, base, allow_nan=True))
    rows = t.quarantine[t.quarantine["action"] == "dropped_row"]
    assert rows["record"].tolist() == [base["sample_annotation"][i]["token"] for i in (1, 2)]
    assert rows["field"].unique().tolist() == ["translation"]
    assert rows["reason"].str.startswith("non-finite position").all()
    assert np.isfinite(t.agents[["x", "y", "z"]].to_numpy()).all()


def test_unknown_category_drops_the_track(tmp_path, base):
    base["instance"][3]["category_token"] = "no-such-category"  # i_car
    t = reader().read(write_scene(tmp_path, base))
    assert quarantine_of(t, "dropped_track") == [("instance.json", "category_token", "i_car")]
    assert "4 annotation(s) dropped" in t.quarantine["reason"].iloc[0]
    assert "i_car" not in set(t.agents["instance"])


def test_track_gap_is_kept_and_reported(tmp_path, base):
    base["sample_annotation"] = [a for a in base["sample_annotation"] if a["token"] != "a_i_ped_2"]
    t = reader().read(write_scene(tmp_path, base))
    kept = t.quarantine[t.quarantine["action"] == "kept"]
    assert kept["record"].tolist() == ["scene-0001/i_ped"]
    assert kept["reason"].iloc[0].startswith("track gap: 1 missing frame(s) (1 -> 3)")
    assert t.agents.loc[t.agents["instance"] == "i_ped", "frame"].tolist() == [0, 1, 3]


def test_dangling_calibrated_sensor(tmp_path, base):
    base["sample_data"][1]["calibrated_sensor_token"] = "no-such-calibration"  # CAM_FRONT of s0
    t = reader().read(write_scene(tmp_path, base))
    assert quarantine_of(t, "dropped_row") == [("sample_data.json", "calibrated_sensor_token", "sd_CAM_FRONT_0")]
    assert "calibrated_sensor token does not exist" in t.quarantine["reason"].iloc[0]
    assert len(t.sensors) == 7


def test_missing_ego_pose_keeps_the_frame(tmp_path, base):
    base["sample_data"] = [d for d in base["sample_data"] if d["token"] != "sd_LIDAR_TOP_1"]
    t = reader().read(write_scene(tmp_path, base))
    assert quarantine_of(t, "kept") == [("sample_data.json", "sample_token", "s1")]
    assert t.frames["ego_x"].isna().tolist() == [False, True, False, False]
    assert t.agents.loc[t.agents["instance"] == "ego", "frame"].tolist() == [0, 2, 3]


def test_dangling_camera_ego_pose_is_nan_and_reported(tmp_path, base):
    base["ego_pose"] = [p for p in base["ego_pose"] if p["token"] != "sd_CAM_FRONT_2"]
    t = reader().read(write_scene(tmp_path, base))
    assert quarantine_of(t, "kept") == [("sample_data.json", "ego_pose_token", "sd_CAM_FRONT_2")]
    cam = t.sensors[t.sensors["sensor"] == "CAM_FRONT"].set_index("frame")
    assert np.isnan(cam.loc[2, "ego_translation"]).all() and np.isnan(cam.loc[2, "ego_rotation"]).all()
    assert np.isfinite(cam.loc[1, "ego_translation"]).all()


def test_duplicate_token(tmp_path, base):
    base["instance"].append(dict(base["instance"][0], category_token="c_car"))
    t = reader().read(write_scene(tmp_path, base))
    assert quarantine_of(t, "dropped_row") == [("instance.json", "token", "i_ped")]
    assert t.agents.loc[t.agents["instance"] == "i_ped", "cls"].unique().tolist() == ["ped"]
