"""Euro-PVI reader: hand-written files with known answers (10 Hz, 5 Hz, ms timestamps) and bad input."""
from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from pvi.formats import build_reader
from pvi.formats.common import IngestError, Tables
from pvi.formats.ingest import reader_options
from pvi.params import load_params

REPO = Path(__file__).resolve().parents[2]
FIX = REPO / "tests" / "fixtures" / "formats" / "europvi"
PARAMS = load_params(REPO / "params.yaml")
T0 = 1546300800000000  # first timestamp of train/0 in the fixture (us)


def reader(**over):
    return build_reader("europvi", **(reader_options(PARAMS, "europvi") | over))


def doc(name: str) -> dict:
    return json.loads((FIX / "basic" / f"{name}.json").read_text())


def write(root: Path, train: dict, valtest: dict | None = None) -> Path:
    root.mkdir(parents=True, exist_ok=True)
    (root / "train.json").write_text(json.dumps(train))  # NaN/inf written as NaN/Infinity literals
    (root / "valtest.json").write_text(json.dumps(valtest if valtest is not None else doc("valtest")))
    return root


def rows(t: Tables, action: str) -> list[tuple[str, str]]:
    q = t.quarantine[t.quarantine["action"] == action]
    return list(zip(q["field"], q["record"]))


# ---- known answers ------------------------------------------------------------------------------
def test_basic_known_answer():
    t = reader().read(FIX / "basic")
    assert len(t.quarantine) == 0, t.quarantine.to_string()
    assert t.sequences["sequence"].tolist() == ["train/0", "train/1", "valtest/3"]
    assert t.sequences["source_split"].tolist() == ["train", "train", "valtest"]
    np.testing.assert_allclose(t.sequences["dt"], 0.1)
    assert t.sequences["n_frames"].tolist() == [3, 2, 3] and t.sequences["has_ego"].all()
    f = t.frames[t.frames["sequence"] == "train/0"]
    assert f["timestamp"].tolist() == [T0, T0 + 100_000, T0 + 200_000]
    np.testing.assert_allclose(f["t"], [0.0, 0.1, 0.2])
    np.testing.assert_allclose(f["ego_x"], [0.0, 1.0, 2.0])
    np.testing.assert_allclose(f["ego_yaw"], [0.0, math.pi / 2, math.pi])  # from pose.json
    assert t.frames.loc[t.frames["sequence"] == "train/1", "ego_yaw"].isna().all()  # no pose file
    a = t.agents
    tracks = a.drop_duplicates(["sequence", "instance"])
    assert sorted(zip(tracks["sequence"], tracks["instance"], tracks["cls"])) == [
        ("train/0", "1", "ped"), ("train/0", "2", "bike"), ("train/0", "ego", "ego"),
        ("train/1", "5", "ped"), ("train/1", "ego", "ego"), ("valtest/3", "7", "ped"),
        ("valtest/3", "ego", "ego")]
    bike = a[(a["sequence"] == "train/0") & (a["instance"] == "2")]
    assert bike["frame"].tolist() == [0, 1]
    np.testing.assert_allclose(bike[["x", "y", "z"]].to_numpy(), [[10.0, -1.0, 0.5], [10.5, -1.0, 0.5]])
    ego1 = a[(a["sequence"] == "train/1") & (a["instance"] == "ego")]
    np.testing.assert_allclose(ego1[["x", "y", "z"]].to_numpy(), [[100.0, 50.0, 0.0], [100.8, 50.0, 0.0]])
    assert a.loc[a["instance"] != "ego", "yaw"].isna().all()
    assert len(t.sensors) == 0 and len(t.calibrations) == 0


def test_5hz():
    t = reader().read(FIX / "hz5")
    np.testing.assert_allclose(t.sequences["dt"], 0.2)
    f = t.frames[t.frames["sequence"] == "train/0"]
    assert f["frame"].tolist() == [0, 1, 2, 3]
    np.testing.assert_allclose(f["t"], [0.0, 0.2, 0.4, 0.6])
    ped = t.agents[t.agents["instance"] == "4"]
    np.testing.assert_allclose(ped["y"], [1.0, 1.2, 1.4, 1.6])
    assert t.agents.loc[t.agents["sequence"] == "valtest/0", "cls"].tolist() == ["bike", "ego", "bike", "ego"]


def test_ms_timestamps_auto_unit():
    t = reader().read(FIX / "ms")
    assert t.frames["timestamp"].tolist() == [T0, T0 + 100_000, T0 + 200_000]
    assert t.sequences["dt"].tolist() == [0.1]
    # the explicit unit gives the same answer; a wrong one is taken at its word
    assert reader(timestamp_unit="ms").read(FIX / "ms").frames.equals(t.frames)
    assert reader(timestamp_unit="us").read(FIX / "ms").sequences["dt"].tolist() == [0.0001]


def test_auto_unit_fits_nothing(tmp_path):
    train = doc("train")
    train["seq_ts_dict"] = {"0": ["0", "30", "60"]}  # 30 s, 30 ms, 30 us, 30 ns: none in [0.02, 2] s...
    train["ts_anno_dict"] = {k: {"annotations": []} for k in ("0", "30", "60")}
    with pytest.raises(IngestError, match=r"seq_ts_dict.*timestamp unit fits no unit.*timestamp_unit"):
        reader(auto_step_range_s=(0.5, 2.0)).read(write(tmp_path, train, {"seq_ts_dict": {}, "ts_anno_dict": {}}))


def test_unknown_unit_param():
    with pytest.raises(ValueError, match="timestamp_unit"):
        reader(timestamp_unit="minutes")


# ---- bad input ----------------------------------------------------------------------------------
def test_missing_train_json(tmp_path):
    write(tmp_path, doc("train"))
    (tmp_path / "train.json").unlink()
    with pytest.raises(IngestError, match=r"train\.json.*file not found"):
        reader().read(tmp_path)


def test_truncated_json(tmp_path):
    write(tmp_path, doc("train"))
    p = tmp_path / "valtest.json"
    p.write_text(p.read_text()[:-40])
    with pytest.raises(IngestError, match=r"valtest\.json.*invalid or truncated JSON at line 1"):
        reader().read(tmp_path)


def test_missing_seq_ts_dict(tmp_path):
    train = doc("train")
    del train["seq_ts_dict"]
    with pytest.raises(IngestError, match=r"train\.json: field 'seq_ts_dict'"):
        reader().read(write(tmp_path, train))


def test_non_integer_timestamp(tmp_path):
    train = doc("train")
    train["seq_ts_dict"]["1"][1] = "15463009001e5"
    with pytest.raises(IngestError, match=r"seq_ts_dict/1.*'15463009001e5' is not an integer"):
        reader().read(write(tmp_path, train))


def test_missing_ego_keeps_the_frame(tmp_path):
    train = doc("train")
    ts = str(T0 + 100_000)
    train["ts_anno_dict"][ts]["annotations"] = [a for a in train["ts_anno_dict"][ts]["annotations"]
                                                if a["inst_id"] != 0]
    t = reader().read(write(tmp_path, train))
    assert rows(t, "kept") == [("ts_anno_dict", f"train/0 @ {ts}")]
    assert t.quarantine["reason"].iloc[0].startswith("missing ego")
    f = t.frames[t.frames["sequence"] == "train/0"]
    assert f["ego_x"].isna().tolist() == [False, True, False]
    a = t.agents[t.agents["sequence"] == "train/0"]
    assert a.loc[a["instance"] == "ego", "frame"].tolist() == [0, 2]
    assert a.loc[a["instance"] == "1", "frame"].tolist() == [0, 1, 2]  # others keep the frame


@pytest.mark.parametrize("bad", [float("nan"), float("inf"), None])
def test_non_finite_position_dropped(tmp_path, bad):
    train = doc("train")
    train["ts_anno_dict"][str(T0)]["annotations"][1]["pos"] = [5.0, bad]
    t = reader().read(write(tmp_path, train))
    field = "pos" if bad is not None else f"ts_anno_dict/{T0}/annotations/pos"
    assert rows(t, "dropped_row") == [(field, f"train/0 @ {T0} #1")]
    a = t.agents
    assert a.loc[(a["sequence"] == "train/0") & (a["instance"] == "1"), "frame"].tolist() == [1, 2]


def test_duplicate_timestamp_dropped(tmp_path):
    train = doc("train")
    train["seq_ts_dict"]["0"].insert(1, str(T0))
    t = reader().read(write(tmp_path, train))
    assert rows(t, "dropped_row") == [("seq_ts_dict/0", f"train/0 @ {T0}")]
    assert t.sequences["n_frames"].tolist() == [3, 2, 3]


def test_unsorted_timestamps_sorted_and_noted(tmp_path):
    train = doc("train")
    train["seq_ts_dict"]["0"] = train["seq_ts_dict"]["0"][::-1]
    t = reader().read(write(tmp_path, train))
    assert rows(t, "kept") == [("seq_ts_dict/0", f"train/0 @ {T0 + 100_000}")]
    assert t.quarantine["reason"].iloc[0].startswith("unsorted timestamps")
    expected = reader().read(FIX / "basic").frames  # same frames (this copy has no pose file)
    assert t.frames.drop(columns="ego_yaw").equals(expected.drop(columns="ego_yaw"))


def test_unknown_class_dropped(tmp_path):
    train = doc("train")
    train["ts_anno_dict"][str(T0)]["annotations"].append({"inst_id": 9, "pos": [1.0, 1.0], "class": "car"})
    t = reader().read(write(tmp_path, train))
    assert rows(t, "dropped_row") == [("class", f"train/0 @ {T0} #3")]
    assert "unknown class: 'car'" in t.quarantine["reason"].iloc[0]
    assert "9" not in set(t.agents["instance"])


def test_duplicate_annotation_dropped(tmp_path):
    train = doc("train")
    train["ts_anno_dict"][str(T0)]["annotations"].append({"inst_id": 1, "pos": [0.0, 0.0], "class": "ped"})
    t = reader().read(write(tmp_path, train))
    assert rows(t, "dropped_row") == [("inst_id", f"train/0 @ {T0} #3")]
    a = t.agents[(t.agents["sequence"] == "train/0") & (t.agents["instance"] == "1")]
    assert a["x"].tolist() == [5.0, 5.1, 5.2]


def test_track_gap_kept_and_noted(tmp_path):
    train = doc("train")
    train["seq_ts_dict"]["0"].append(str(T0 + 300_000))
    train["ts_anno_dict"][str(T0 + 300_000)] = {"annotations": [
        {"inst_id": 0, "pos": [3.0, 0.0], "class": "ego"}, {"inst_id": 2, "pos": [11.5, -1.0], "class": "bike"}]}
    t = reader().read(write(tmp_path, train))
    assert rows(t, "kept") == [("frame", "train/0/2")]
    assert t.quarantine["reason"].iloc[0].startswith("track gap: 1 missing frame(s) (1 -> 3)")


def test_frame_gap_noted(tmp_path):
    train = doc("train")
    train["seq_ts_dict"]["1"].append(str(T0 + 100_000_000 + 300_000))
    train["ts_anno_dict"][str(T0 + 100_000_000 + 300_000)] = {"annotations": [
        {"inst_id": 0, "pos": [101.6, 50.0], "class": "ego"}]}
    t = reader().read(write(tmp_path, train))
    assert t.frames.loc[t.frames["sequence"] == "train/1", "frame"].tolist() == [0, 1, 3]
    kinds = t.quarantine["reason"].str.split(":").str[0].tolist()
    assert kinds == ["frame gap"]


def test_unreferenced_timestamp_noted(tmp_path):
    train = doc("train")
    train["ts_anno_dict"]["999"] = {"annotations": [{"inst_id": 0, "pos": [0.0, 0.0], "class": "ego"}]}
    t = reader().read(write(tmp_path, train))
    assert rows(t, "dropped_row") == [("ts_anno_dict", "999")]


def test_corrupt_pose_file(tmp_path):
    write(tmp_path, doc("train"))
    pose = tmp_path / "sensors" / "train" / "0" / "pose.json"
    pose.parent.mkdir(parents=True)
    pose.write_text('{"frame": "vehicle", "poses": {}}')
    t = reader().read(tmp_path)  # one unusable pose file no longer stops the dataset
    q = t.quarantine
    assert list(zip(q["file"], q["field"], q["record"], q["action"])) == [(str(pose), "frame", "train/0", "kept")]
    assert "unreadable pose file" in q["reason"].iloc[0] and "field 'frame'" in q["reason"].iloc[0] \
        and "'world'" in q["reason"].iloc[0]
    assert t.frames.loc[t.frames["sequence"] == "train/0", "ego_yaw"].isna().all()
    clean = reader().read(FIX / "basic")
    assert t.sequences["sequence"].tolist() == clean.sequences["sequence"].tolist()
    assert len(t.agents) == len(clean.agents) and len(t.frames) == len(clean.frames)


def test_empty_and_single_frame_sequences(tmp_path):
    train = doc("train")
    train["seq_ts_dict"]["7"] = []
    train["seq_ts_dict"]["8"] = [str(T0 + 10**9)]  # one frame (its own): dt from the rest of the dataset
    train["ts_anno_dict"][str(T0 + 10**9)] = {"annotations": [{"inst_id": 0, "pos": [0.0, 0.0], "class": "ego"}]}
    t = reader().read(write(tmp_path, train))
    assert rows(t, "dropped_sequence") == [("seq_ts_dict/7", "train/7")]
    assert rows(t, "kept") == [("seq_ts_dict", "train/8")]
    s = t.sequences.set_index("sequence")
    assert "train/7" not in s.index and s.loc["train/8", "dt"] == 0.1 and s.loc["train/8", "n_frames"] == 1


# ---- sensors (calibration.json, camera/<ts>.jpg, lidar/<ts>.pcd next to pose.json) ---------------
@pytest.fixture(scope="module")
def sim_root(tmp_path_factory):
    """A tiny simulated Euro-PVI release with sensor files (2 sequences, small images)."""
    import copy

    from pvi.sim.generate import simulate_dataset

    p = copy.deepcopy(PARAMS)
    eu = p["simulate"]["europvi"]
    eu["n_train"], eu["n_valtest"] = 1, 1
    eu["sensors"]["camera"].update(width=96, height=61)
    eu["sensors"]["lidar"].update(azimuth_step_deg=6.0)
    root = tmp_path_factory.mktemp("eu") / "raw"
    simulate_dataset("europvi", p, root, workers=1)
    return root


@pytest.fixture
def sim_copy(sim_root, tmp_path):
    import shutil

    return Path(shutil.copytree(sim_root, tmp_path / "raw"))


def _seq_dir(root: Path) -> Path:
    return root / "sensors" / "train" / "0"


def test_sensors_and_calibrations_known_answer(sim_root):
    t = reader().read(sim_root)
    assert len(t.quarantine[t.quarantine["field"] != "frame"]) == 0, t.quarantine.to_string()  # track gaps only
    s = t.sensors
    seq = _seq_dir(sim_root)
    jpgs = sorted(p.stem for p in (seq / "camera").glob("*.jpg"))
    mine = s[(s["sequence"] == "train/0") & (s["sensor"] == "camera")]
    assert [str(v) for v in mine["path"]] == [f"sensors/train/0/camera/{ts}.jpg" for ts in jpgs]
    assert mine["exists"].all() and (mine["calibration_id"] == "train/0/camera").all()
    assert set(s["sensor"]) == {"camera", "lidar"} and len(s[s["sensor"] == "lidar"]) == len(s[s["sensor"] == "camera"])
    frames = t.frames[t.frames["sequence"] == "train/0"].set_index("timestamp")["frame"]
    assert mine["frame"].tolist() == frames.loc[mine["timestamp"]].tolist() and mine["frame"].iloc[0] == 4
    pose = json.loads((seq / "pose.json").read_text())["poses"]
    for _, r in mine.iterrows():
        key = jpgs[list(mine["timestamp"]).index(r["timestamp"])]
        assert r["ego_translation"] == pose[key]["translation"] and r["ego_rotation"] == pose[key]["rotation"]
    cal = json.loads((seq / "calibration.json").read_text())
    c = t.calibrations.set_index("calibration_id")
    assert c.loc["train/0/camera", "intrinsic"] == np.asarray(cal["camera"]["intrinsic"]).ravel().tolist()
    assert (c.loc["train/0/camera", "width"], c.loc["train/0/camera", "height"]) == (96, 61)
    assert c.loc["train/0/lidar", "modality"] == "lidar" and c.loc["train/0/lidar", "intrinsic"] == []
    assert c.loc["train/0/lidar", "translation"] == cal["lidar"]["translation"]


@pytest.mark.parametrize("damage, field, reason", [
    ("missing", "-", "missing calibration"),
    ("corrupt", "-", "corrupt calibration JSON"),
])
def test_missing_or_corrupt_calibration_drops_that_sequences_records(sim_copy, damage, field, reason):
    cal = _seq_dir(sim_copy) / "calibration.json"
    if damage == "missing":
        cal.unlink()
    else:
        cal.write_text('{"camera": {"modality": ')
    t = reader().read(sim_copy)
    assert not (t.sensors["sequence"] == "train/0").any() and (t.sensors["sequence"] == "valtest/0").any()
    assert "train/0/camera" not in set(t.calibrations["calibration_id"])
    q = t.quarantine[t.quarantine["file"] == str(cal)]
    assert sorted(q["record"]) == ["train/0 camera", "train/0 lidar"]
    assert (q["action"] == "dropped_row").all() and q["reason"].str.contains(reason).all()


def test_malformed_and_unknown_calibration_entries(sim_copy):
    cal_path = _seq_dir(sim_copy) / "calibration.json"
    cal = json.loads(cal_path.read_text())
    cal["camera"]["intrinsic"] = [[1.0, 0.0], [0.0, 1.0]]
    cal["radar"] = {"modality": "radar"}
    cal_path.write_text(json.dumps(cal))
    t = reader().read(sim_copy)
    mine = t.sensors[t.sensors["sequence"] == "train/0"]
    assert set(mine["sensor"]) == {"lidar"}  # the lidar is still usable
    q = t.quarantine[t.quarantine["file"] == str(cal_path)]
    assert sorted(zip(q["field"], q["action"])) == [("camera/intrinsic", "dropped_row"), ("radar", "kept")]


def test_missing_and_empty_sensor_files(sim_copy):
    seq = _seq_dir(sim_copy)
    jpgs = sorted((seq / "camera").glob("*.jpg"))
    pcds = sorted((seq / "lidar").glob("*.pcd"))
    jpgs[0].unlink()
    pcds[1].write_bytes(b"")
    (seq / "lidar" / "not-a-timestamp.pcd").write_bytes(b"x")
    t = reader().read(sim_copy)
    s = t.sensors[t.sensors["sequence"] == "train/0"].set_index(["sensor", "path"])["exists"]
    rel = lambda p: str(p.relative_to(sim_copy))  # noqa: E731
    assert not s[("camera", rel(jpgs[0]))] and s[("lidar", rel(pcds[0]))]  # row kept, exists false
    assert not s[("lidar", rel(pcds[1]))] and s[("camera", rel(jpgs[1]))]
    q = t.quarantine.set_index("file")
    assert q.loc[str(jpgs[0]), "action"] == "missing_file"
    assert q.loc[str(pcds[1]), "action"] == "kept" and "empty file" in q.loc[str(pcds[1]), "reason"]
    assert q.loc[str(seq / "lidar" / "not-a-timestamp.pcd"), "action"] == "dropped_row"
