"""Damaged and unusual input (issue 10): each case asserts the quarantine row (file, field, record,
reason) or the error text, AND that the good data is intact (sequences, tracks, frames).

The releases are small hand-made ones in the real formats (``real_data``): pedestrians walking
straight lines around an ego, so every count is known.
"""
from __future__ import annotations

import copy
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from real_data import REPO, Clock, europvi_release, nuscenes_release

from pvi.data import schema
from pvi.data.splits import make_splits, split_ethucy
from pvi.data.tracks import read_interim
from pvi.formats import build_reader
from pvi.formats.common import IngestError
from pvi.formats.europvi import EuroPVIReader
from pvi.formats.ingest import main as ingest_main
from pvi.formats.ingest import reader_options
from pvi.params import load_params

PARAMS = load_params(REPO / "params.yaml")
EU_CLOCK = Clock(period_s=0.1)
NU_CLOCK = Clock(period_s=0.5)


def read(ds: str, root: Path, **over):
    return build_reader(ds, **(reader_options(PARAMS, ds) | over)).read(root)


def rows(t, action: str | None = None) -> pd.DataFrame:
    q = t.quarantine
    return q if action is None else q[q["action"] == action]


def counts(t) -> tuple[int, int, int]:
    """(sequences, tracks without the ego, frames)."""
    a = t.agents[t.agents["instance"] != "ego"]
    return len(t.sequences), a.groupby(["sequence", "instance"]).ngroups, len(t.frames)


def load(root: Path, stem: str) -> dict:
    return json.loads((root / f"{stem}.json").read_text())


def save(root: Path, stem: str, doc: dict) -> None:
    (root / f"{stem}.json").write_text(json.dumps(doc))


@pytest.fixture
def eu(tmp_path):
    """A clean release (6 train, 2 val + 2 test sequences of 50 frames, 3 pedestrians each) and its
    counts as read."""
    w = europvi_release(tmp_path / "eu", EU_CLOCK, seed=5)
    t = read("europvi", w.root)
    assert counts(t) == (10, 30, 500) and (rows(t)["severity"] == "info").all()
    return w, t


def annotations(doc: dict, seq_idx: str, frame: int) -> list[dict]:
    return doc["ts_anno_dict"][doc["seq_ts_dict"][seq_idx][frame]]["annotations"]


def one_annotation(doc: dict, seq_idx: str, frame: int, inst_id: int) -> tuple[str, int, dict]:
    """(timestamp string, index in the frame's list, the annotation) of one instance in one frame."""
    ts = doc["seq_ts_dict"][seq_idx][frame]
    ann = doc["ts_anno_dict"][ts]["annotations"]
    k = next(i for i, a in enumerate(ann) if a["inst_id"] == inst_id)
    return ts, k, ann[k]


# ---- Euro-PVI: tracebacks before ---------------------------------------------------------------
def test_inst_id_beyond_64_bits_is_kept_exactly(eu):
    w, clean = eu
    doc = load(w.root, "train")
    big = 2**64 + 5  # OverflowError in the int64 conversion before
    for f in range(50):
        for a in annotations(doc, "0", f):
            if a["inst_id"] == 2:
                a["inst_id"] = big
    save(w.root, "train", doc)
    t = read("europvi", w.root)
    assert (rows(t)["severity"] == "info").all() and counts(t) == counts(clean)
    track = t.agents[(t.agents["sequence"] == "train/0") & (t.agents["instance"] == str(big))]
    assert len(track) == 50 and (track["cls"] == "ped").all()


def test_sequence_id_too_long_for_a_sensor_folder(eu):
    w, clean = eu
    doc = load(w.root, "train")
    long_id = "9" * 300  # > 255 bytes: OSError "File name too long" before
    doc["seq_ts_dict"][long_id] = doc["seq_ts_dict"].pop("5")
    save(w.root, "train", doc)
    (w.root / "sensors" / "train" / "0").mkdir(parents=True)  # a sensors folder exists
    t = read("europvi", w.root)
    q = rows(t, "kept")
    assert list(zip(q["file"], q["field"], q["record"])) == [(str(w.root / "train.json"), "seq_ts_dict",
                                                              f"train/{long_id}")]
    assert "sensor folder name impossible" in q["reason"].iloc[0] and "too long" in q["reason"].iloc[0]
    assert counts(t) == counts(clean) and f"train/{long_id}" in set(t.sequences["sequence"])


# ---- Euro-PVI: silent before --------------------------------------------------------------------
def test_boolean_coordinate_is_not_a_number(eu):
    w, clean = eu
    doc = load(w.root, "train")
    ts, k, a = one_annotation(doc, "1", 7, 1)
    a["pos"] = [True, a["pos"][1], 0.9]  # was read as x = 1.0
    save(w.root, "train", doc)
    t = read("europvi", w.root)
    q = rows(t, "dropped_row")
    assert list(zip(q["file"], q["field"], q["record"])) == [
        (str(w.root / "train.json"), f"ts_anno_dict/{ts}/annotations/pos", f"train/1 @ {ts} #{k}")]
    assert "malformed annotation" in q["reason"].iloc[0]
    assert counts(t) == counts(clean) and len(t.agents) == len(clean.agents) - 1


def test_implausible_jumps_spike_dropped_teleport_cut(eu):
    w, clean = eu
    doc = load(w.root, "train")
    for f in range(50):
        for a in annotations(doc, "2", f):
            if a["inst_id"] == 1 and f == 20:
                a["pos"][0] += 500.0  # one frame 500 m off (5000 m/s at 10 Hz), then back
            if a["inst_id"] == 2 and f >= 30:
                a["pos"][1] += 500.0  # jumps 500 m and stays: a lost track
    save(w.root, "train", doc)
    t = read("europvi", w.root)
    q = rows(t)
    spike, cut = q[q["action"] == "dropped_row"].iloc[0], q[q["record"] == "train/2/2 @ frame 30"].iloc[0]
    assert len(q) == 3 and q["reason"].iloc[2].startswith("track gap: 1 missing frame(s) (19 -> 21)")  # info
    assert (spike["file"], spike["field"], spike["record"]) == (str(w.root / "train.json"), "pos", "train/2/1 @ frame 20")
    assert "implausible jump: 500" in spike["reason"] and "and back" in spike["reason"] and "ped = 15" in spike["reason"]
    assert (cut["file"], cut["field"], cut["action"]) == (str(w.root / "train.json"), "pos", "kept")
    assert "the track is cut" in cut["reason"] and "'2#1'" in cut["reason"]
    a = t.agents[t.agents["sequence"] == "train/2"]
    assert len(a[a["instance"] == "1"]) == 49  # the spike row only
    assert len(a[a["instance"] == "2"]) == 30 and len(a[a["instance"] == "2#1"]) == 20
    s, tracks, frames = counts(t)
    assert (s, tracks, frames) == (10, 31, 500) and len(t.agents) == len(clean.agents) - 1


def test_two_sequences_listing_the_same_timestamps(eu):
    """A val and a test sequence listing the same frames: they stay in the first one only."""
    w, clean = eu
    doc = load(w.root, "valtest")
    val_idx, test_idx = list(doc["seq_ts_dict"])[0], list(doc["seq_ts_dict"])[2]
    doc["seq_ts_dict"][test_idx] = doc["seq_ts_dict"][test_idx][:10] + doc["seq_ts_dict"][val_idx][:20]
    save(w.root, "valtest", doc)
    t = read("europvi", w.root)
    first, later = sorted([val_idx, test_idx], key=int)
    q = rows(t, "dropped_row")
    q = q[q["field"].str.startswith("seq_ts_dict")]  # (+ the later one's own timestamps, now unreferenced)
    assert list(zip(q["file"], q["field"], q["record"])) == [
        (str(w.root / "valtest.json"), f"seq_ts_dict/{later}", f"valtest/{later}")]
    n_later = len(doc["seq_ts_dict"][later])
    assert f"20 of its {n_later} timestamps are also listed by valtest/{first}" in q["reason"].iloc[0]
    n = t.frames.groupby("sequence").size()
    assert n[f"valtest/{first}"] == len(doc["seq_ts_dict"][first]) and n[f"valtest/{later}"] == n_later - 20
    assert not t.frames.duplicated("timestamp").any()
    assert len(t.sequences) == 10


def test_train_and_valtest_listing_the_same_timestamps(eu):
    """The same frames in train.json and in a test sequence of valtest.json (a train/test leak):
    kept in train only, the row names both files."""
    w, clean = eu
    train, valtest = load(w.root, "train"), load(w.root, "valtest")
    test_idx = list(valtest["seq_ts_dict"])[3]
    leaked = train["seq_ts_dict"]["0"][:20]
    valtest["seq_ts_dict"][test_idx] = leaked + valtest["seq_ts_dict"][test_idx][20:]
    valtest["ts_anno_dict"].update({t: train["ts_anno_dict"][t] for t in leaked})
    save(w.root, "valtest", valtest)
    t = read("europvi", w.root)
    q = rows(t, "dropped_row")
    q = q[q["field"].str.startswith("seq_ts_dict")]  # (+ the 20 unreferenced own timestamps it no longer lists)
    assert list(zip(q["file"], q["field"], q["record"], q["severity"])) == [
        (str(w.root / "valtest.json"), f"seq_ts_dict/{test_idx}", f"valtest/{test_idx}", "defect")]
    assert f"20 of its 50 timestamps are also listed by train/0 of {w.root / 'train.json'}" in q["reason"].iloc[0]
    n = t.frames.groupby("sequence").size()
    assert n["train/0"] == 50 and n[f"valtest/{test_idx}"] == 30 and not t.frames.duplicated("timestamp").any()
    assert len(t.sequences) == 10 and len(t.frames) == len(clean.frames) - 20


def test_sequence_on_another_time_unit_is_dropped_and_named(eu):
    w, clean = eu
    doc = load(w.root, "train")
    old = doc["seq_ts_dict"]["3"]
    new = [str(int(x) // 1000) for x in old]  # this one sequence in milliseconds
    for o, n in zip(old, new):
        doc["ts_anno_dict"][n] = doc["ts_anno_dict"].pop(o)
    doc["seq_ts_dict"]["3"] = new
    save(w.root, "train", doc)
    t = read("europvi", w.root)
    q = rows(t, "dropped_sequence")
    assert list(zip(q["file"], q["field"], q["record"])) == [(str(w.root / "train.json"), "seq_ts_dict", "train/3")]
    assert "other clock: measured frame step 0.0001 s is 0.001 x the dataset's 0.1 s" in q["reason"].iloc[0]
    assert len(rows(t)) == 1  # one row says it all: no jump or unreferenced-timestamp rows of it
    assert counts(t) == (9, 27, 450) and "train/3" not in set(t.agents["sequence"])


def test_frame_without_annotations_list_keeps_the_dataset(eu):
    w, clean = eu
    doc = load(w.root, "train")
    ts = doc["seq_ts_dict"]["4"][10]
    doc["ts_anno_dict"][ts]["annotations"] = None  # stopped the whole dataset before
    save(w.root, "train", doc)
    t = read("europvi", w.root)
    q = rows(t)
    bad = q[q["field"] == f"ts_anno_dict/{ts}/annotations"].iloc[0]
    assert (bad["file"], bad["record"], bad["action"]) == (str(w.root / "train.json"), f"train/4 @ {ts}", "kept")
    assert "annotations is null" in bad["reason"]
    assert counts(t) == counts(clean) and len(t.agents) == len(clean.agents) - 4  # ego + 3 peds of one frame


def test_truncated_pose_file_keeps_the_dataset(eu):
    w, clean = eu
    pose = w.root / "sensors" / "train" / "1" / "pose.json"
    pose.parent.mkdir(parents=True)
    pose.write_text('{"frame": "world", "poses": {"1": {"translation": [0, 0')  # truncated
    t = read("europvi", w.root)
    q = rows(t)
    assert list(zip(q["file"], q["field"], q["record"], q["action"])) == [
        (str(pose), "-", "train/1", "kept")]  # field "-": the whole file
    assert "unreadable pose file" in q["reason"].iloc[0] and "truncated JSON" in q["reason"].iloc[0]
    assert counts(t) == counts(clean) and t.frames.loc[t.frames["sequence"] == "train/1", "ego_yaw"].isna().all()


def test_malformed_pose_entry_is_nan_at_that_timestamp(eu):
    w, clean = eu
    stamps = load(w.root, "train")["seq_ts_dict"]["1"]
    poses = {t: {"translation": [0.0, 0.0, 0.0], "rotation": [1.0, 0.0, 0.0, 0.0]} for t in stamps}
    poses[stamps[7]]["rotation"] = [1.0, 0.0]  # not a quaternion
    pose = w.root / "sensors" / "train" / "1" / "pose.json"
    pose.parent.mkdir(parents=True)
    pose.write_text(json.dumps({"frame": "world", "poses": poses}))
    t = read("europvi", w.root, pose_tolerance_m=1e9)  # poses at the origin: not the annotations' frame
    q = rows(t)
    assert list(zip(q["file"], q["field"], q["record"], q["action"], q["severity"])) == [
        (str(pose), f"poses/{stamps[7]}", f"train/1 @ {stamps[7]}", "kept", "defect"),
        (str(pose), "poses", f"train/1 @ {stamps[7]}", "kept", "defect")]  # (then: no pose at that timestamp)
    assert "malformed pose: rotation: not a quaternion" in q["reason"].iloc[0]
    assert q["reason"].iloc[1].startswith("missing ego pose: no pose for this timestamp")
    yaw = t.frames.loc[t.frames["sequence"] == "train/1", "ego_yaw"].to_numpy()
    assert np.isnan(yaw[7]) and (np.delete(yaw, 7) == 0.0).all() and counts(t) == counts(clean)


def test_irregular_frame_step_is_an_info_row(eu):
    w, clean = eu
    doc = load(w.root, "train")
    old, after = doc["seq_ts_dict"]["0"][10:12]
    new = str(int(old) + 45_000)  # 0.45 of the 0.1 s step late (ingest.frame_step_tolerance 0.3)
    doc["seq_ts_dict"]["0"][10] = new
    doc["ts_anno_dict"][new] = doc["ts_anno_dict"].pop(old)
    save(w.root, "train", doc)
    t = read("europvi", w.root)
    q = rows(t)
    assert list(zip(q["file"], q["field"], q["record"], q["action"], q["severity"])) == [
        (str(w.root / "train.json"), "seq_ts_dict/0", f"train/0 @ {ts}", "kept", "info") for ts in (new, after)]
    assert "irregular frame step: 1.450 x dt" in q["reason"].iloc[0] and "0.550 x dt" in q["reason"].iloc[1]
    assert counts(t) == counts(clean)
    assert t.frames.loc[t.frames["sequence"] == "train/0", "frame"].tolist() == list(range(50))


def test_null_z_keeps_x_and_y(eu):
    w, clean = eu
    doc = load(w.root, "train")
    ts, k, a = one_annotation(doc, "0", 3, 3)
    x, y = a["pos"][:2]
    a["pos"] = [x, y, None]  # the whole annotation was dropped before
    save(w.root, "train", doc)
    t = read("europvi", w.root)
    q = rows(t, "kept")
    assert list(zip(q["file"], q["field"], q["record"])) == [(str(w.root / "train.json"), "pos", f"train/0 @ {ts} #{k}")]
    assert "unknown z" in q["reason"].iloc[0]
    r = t.agents[(t.agents["sequence"] == "train/0") & (t.agents["instance"] == "3") & (t.agents["frame"] == 3)]
    assert r[["x", "y", "z"]].to_numpy().tolist() == [[x, y, 0.0]]
    assert len(t.agents) == len(clean.agents)


def test_unrepresentable_and_out_of_range_positions(eu):
    w, clean = eu
    doc = load(w.root, "train")
    for f in range(50):
        for a in annotations(doc, "1", f):
            if a["inst_id"] == 1 and f == 5:
                a["pos"][0] = 1e39  # became inf with only a numpy warning
            if a["inst_id"] == 3:
                a["pos"][0] += 5000.0  # a whole track 5 km from the ego (another frame?)
    save(w.root, "train", doc)
    t = read("europvi", w.root)
    q = rows(t, "dropped_row")
    huge = q[q["reason"].str.startswith("unrepresentable")]
    assert list(zip(huge["file"], huge["field"], huge["record"])) == [
        (str(w.root / "train.json"), "pos", "train/1/1 @ frame 5")]
    assert "8.8e+12" in huge["reason"].iloc[0]
    far = q[q["reason"].str.startswith("out of range")]
    assert len(far) == 50 and (far["record"].str.startswith("train/1/3 @ frame")).all()
    assert (far["file"] == str(w.root / "train.json")).all()
    assert "from the ego" in far["reason"].iloc[0] and "max_range_m = 1000" in far["reason"].iloc[0]
    assert counts(t) == (10, 29, 500) and len(t.agents) == len(clean.agents) - 51


# ---- the ingest stage: outputs -----------------------------------------------------------------
def test_bad_out_is_reported_before_any_input_is_read(eu, tmp_path, capsys, monkeypatch):
    w, _ = eu
    monkeypatch.setattr(EuroPVIReader, "read", lambda self, root: pytest.fail("input read before --out was checked"))
    (tmp_path / "a_file").write_text("x")
    foreign = tmp_path / "mine"
    foreign.mkdir()
    (foreign / "notes.txt").write_text("keep me")
    for out, msg in ((tmp_path / "a_file", "output folder expected, but a file is there"),
                     (tmp_path / "a_file" / "sub", "is a file, not a folder"),
                     (foreign, "no earlier output of this stage")):
        assert ingest_main("europvi", str(w.root), str(out), PARAMS, strict=False) == 2
        err = capsys.readouterr().err
        assert str(out) in err and msg in err and "Traceback" not in err
    assert (foreign / "notes.txt").read_text() == "keep me"


def test_failed_ingest_leaves_no_stale_tables(eu, tmp_path, capsys):
    w, clean = eu
    out = tmp_path / "interim"
    assert ingest_main("europvi", str(w.root), str(out), PARAMS, strict=False) == 0
    assert len(read_interim(out)["sequences"]) == 10
    (w.root / "train.json").write_text('{"seq_ts_dict": {"0": ["1"')  # now corrupt
    assert ingest_main("europvi", str(w.root), str(out), PARAMS, strict=False) == 2
    err = capsys.readouterr().err
    assert "train.json" in err and "truncated" in err and f"the earlier tables in {out} were removed" in err
    assert not out.exists()
    with pytest.raises(FileNotFoundError, match="run the ingest stage"):
        read_interim(out)  # extract stops instead of running on the old tables


def test_atomic_output_is_whole_or_not_at_all(tmp_path):
    out = tmp_path / "out"
    out.mkdir()
    (out / "old.txt").write_text("old")
    with pytest.raises(OSError, match="No space left"):
        with schema.atomic_output(out) as tmp:
            tmp.mkdir()
            (tmp / "half.txt").write_text("half")
            raise OSError(28, "No space left on device")  # a failure while writing
    assert [p.name for p in tmp_path.iterdir()] == ["out"]  # no temporary left beside it
    assert [p.name for p in out.iterdir()] == ["old.txt"] and (out / "old.txt").read_text() == "old"
    with schema.atomic_output(out) as tmp:
        tmp.mkdir()
        (tmp / "new.txt").write_text("new")
        assert [p.name for p in out.iterdir()] == ["old.txt"]  # nothing of it visible before the end
    assert [p.name for p in tmp_path.iterdir()] == ["out"]
    assert [p.name for p in out.iterdir()] == ["new.txt"]  # replaced whole: no mix of old and new
    with schema.atomic_output(tmp_path / "new" / "splits.parquet") as tmp:  # a file; parent created
        tmp.write_text("x")
    assert (tmp_path / "new" / "splits.parquet").read_text() == "x" and len(list((tmp_path / "new").iterdir())) == 1


def _ingested(ds: str, root: Path, out: Path) -> None:
    assert ingest_main(ds, str(root), str(out), PARAMS, strict=False) == 0
    assert (out / "sequences.parquet").exists()


def test_failure_while_writing_the_tables_leaves_no_tables(eu, tmp_path, capsys, monkeypatch):
    """The OSError branch (disk full): no half-written folder, and the earlier tables removed."""
    from pvi.formats import common

    w, _ = eu
    out = tmp_path / "interim"
    _ingested("europvi", w.root, out)
    real, written = common.pq.write_table, []

    def disk_full_at_the_third(table, where, **kw):
        written.append(Path(where).name)
        if len(written) == 3:
            raise OSError(28, "No space left on device")
        real(table, where, **kw)

    monkeypatch.setattr(common.pq, "write_table", disk_full_at_the_third)
    assert ingest_main("europvi", str(w.root), str(out), PARAMS, strict=False) == 2
    err = capsys.readouterr().err
    assert f"ingest europvi: error writing {out}: [Errno 28] No space left on device" in err
    assert f"the earlier tables in {out} were removed" in err and "Traceback" not in err
    assert len(written) == 3 and list(tmp_path.iterdir()) == [tmp_path / "eu"]  # nothing half-written left
    with pytest.raises(FileNotFoundError, match="run the ingest stage"):
        read_interim(out)


def test_params_error_removes_the_earlier_tables(nu, tmp_path, capsys):
    """The ValueError branch ("params"): the old tables do not describe this run's settings."""
    w, _ = nu
    out = tmp_path / "interim"
    _ingested("nuscenes", w.root, out)
    p = copy.deepcopy(PARAMS)
    p["datasets"]["nuscenes"]["category_map"] = {"pedestrian.adult": "human.adult"}
    assert ingest_main("nuscenes", str(w.root), str(out), p, strict=False) == 2
    err = capsys.readouterr().err
    assert "ingest nuscenes: error in params: datasets.nuscenes.category_map: ['human.adult'] are not official" in err
    assert f"the earlier tables in {out} were removed" in err and "Traceback" not in err
    assert not out.exists()


def test_missing_parents_of_out_are_created(eu, tmp_path):
    """On purpose (a fresh clone has no data/interim/): the parents are created, the tables written."""
    w, clean = eu
    out = tmp_path / "new" / "deeper" / "interim"
    assert ingest_main("europvi", str(w.root), str(out), PARAMS, strict=False) == 0
    assert len(read_interim(out)["sequences"]) == len(clean.sequences) == 10


def test_unwritable_parent_of_out_is_reported_before_reading(eu, tmp_path, capsys, monkeypatch):
    w, _ = eu
    monkeypatch.setattr(EuroPVIReader, "read", lambda self, root: pytest.fail("input read before --out was checked"))
    ro = tmp_path / "ro"
    ro.mkdir()
    ro.chmod(0o555)
    real = os.access  # root may write anywhere: report what the mode says
    monkeypatch.setattr(os, "access", lambda p, mode: False if Path(p) == ro else real(p, mode))
    out = ro / "new" / "interim"
    assert ingest_main("europvi", str(w.root), str(out), PARAMS, strict=False) == 2
    err = capsys.readouterr().err
    assert f"{out}: cannot create the output folder: {ro} is not writable" in err and "Traceback" not in err
    assert list(ro.iterdir()) == []


IS_A_FILE = "output folder expected, but a file is there"


@pytest.mark.parametrize("stage, args, bad, msg", [
    ("extract", ["--dataset", "europvi", "--interim", "{none}"], "{file}", IS_A_FILE),
    ("split", ["--dataset", "europvi", "--interim", "{none}"], "{folder}", "output file expected, but a folder is there"),
    ("split", ["--dataset", "europvi", "--interim", "{none}"], "{file}/splits.parquet",
     "cannot create the output file: {file} is a file, not a folder"),
    ("combine", ["--part", "eu", "{none}/windows", "{none}/splits.parquet"], "{file}", IS_A_FILE),
    ("resample", ["--interim", "{none}"], "{file}", IS_A_FILE),
])
def test_data_stages_check_out_before_reading_input(tmp_path, stage, args, bad, msg):
    """The input does not exist: an error about it would mean it was read first."""
    (tmp_path / "a_file").write_text("x")
    (tmp_path / "a_folder").mkdir()
    names = {"none": tmp_path / "no_input", "file": tmp_path / "a_file", "folder": tmp_path / "a_folder"}
    out = bad.format(**names)
    r = subprocess.run([sys.executable, f"pipeline/{stage}.py", *(a.format(**names) for a in args), "--out", out],
                       cwd=REPO, capture_output=True, text=True)
    assert r.returncode == 1 and "Traceback" not in r.stderr
    assert f"{stage}: {out}: {msg.format(**names)}" in r.stderr, r.stderr
    assert "no_input" not in r.stderr  # (the input's own error names it)
    assert (tmp_path / "a_file").read_text() == "x" and list((tmp_path / "a_folder").iterdir()) == []


def test_strict_passes_on_the_simulators_clean_data(tmp_path, capsys):
    from pvi.sim.generate import simulate_dataset

    p = copy.deepcopy(PARAMS)
    p["simulate"]["europvi"].update(n_train=4, n_valtest=2)
    p["simulate"]["nuscenes"].update(n_train=2, n_val=1)
    for ds in ("europvi", "nuscenes"):
        p["simulate"][ds]["sensors"]["enabled"] = False  # nuScenes: every sensor file absent (info rows)
        simulate_dataset(ds, p, tmp_path / ds, workers=1)
        assert ingest_main(ds, str(tmp_path / ds), str(tmp_path / f"i_{ds}"), p, strict=True) == 0, capsys.readouterr().err
        q = pd.read_csv(tmp_path / f"i_{ds}" / "quarantine.csv")
        assert (q["severity"] == "info").all()
    q = pd.read_csv(tmp_path / "i_nuscenes" / "quarantine.csv")
    assert len(q) > 0 and set(q["action"]) >= {"missing_file"}  # strict failed on these before


# ---- nuScenes -----------------------------------------------------------------------------------
@pytest.fixture
def nu(tmp_path):
    w = nuscenes_release(tmp_path / "nu", NU_CLOCK, seed=6)
    t = read("nuscenes", w.root)
    assert counts(t) == (6, 18, 96) and (rows(t)["severity"] == "info").all()
    return w, t


def test_category_outside_the_taxonomy_is_reported_and_can_be_mapped(tmp_path):
    w = nuscenes_release(tmp_path / "nu", NU_CLOCK, seed=6, category="pedestrian.adult")  # renamed
    t = read("nuscenes", w.root)
    q = rows(t, "kept")
    assert list(zip(q["file"], q["field"], q["record"], q["severity"])) == [
        (str(w.root / "v1.0-trainval" / "category.json"), "name", "c_ped", "defect")]
    assert "'pedestrian.adult' is not in the nuScenes taxonomy; its 288 annotation(s) read as class 'other'" \
        in q["reason"].iloc[0] and "category_map" in q["reason"].iloc[0]
    assert counts(t) == (6, 18, 96) and set(t.agents.loc[t.agents["instance"] != "ego", "cls"]) == {"other"}
    fixed = read("nuscenes", w.root, category_map={"pedestrian.adult": "human.pedestrian.adult"})
    assert (rows(fixed)["severity"] == "info").all()
    assert set(fixed.agents.loc[fixed.agents["instance"] != "ego", "cls"]) == {"ped"}
    assert (fixed.agents.loc[fixed.agents["instance"] != "ego", "category"] == "pedestrian.adult").all()
    with pytest.raises(ValueError, match="not official nuScenes category names"):
        read("nuscenes", w.root, category_map={"pedestrian.adult": "human.adult"})


def test_scene_on_another_clock_is_dropped_and_named(nu):
    w, clean = nu
    d = w.root / "v1.0-trainval"
    for table in ("sample", "sample_data", "ego_pose"):
        recs = json.loads((d / f"{table}.json").read_text())
        for r in recs:
            if r["token"].startswith("scene-0004"):
                r["timestamp"] *= 1000  # nanoseconds in one scene
        (d / f"{table}.json").write_text(json.dumps(recs))
    t = read("nuscenes", w.root)
    q = rows(t, "dropped_sequence")
    assert list(zip(q["file"], q["field"], q["record"])) == [(str(d / "sample.json"), "timestamp", "scene-0004")]
    assert "is 1000 x the dataset's 0.5 s" in q["reason"].iloc[0]
    assert counts(t) == (5, 15, 80) and "scene-0004" not in set(t.sensors["sequence"])


def test_nuscenes_boolean_translation_is_not_a_number(nu):
    w, clean = nu
    path = w.root / "v1.0-trainval" / "sample_annotation.json"
    recs = json.loads(path.read_text())
    recs[7]["translation"] = [True, recs[7]["translation"][1], 0.9]
    path.write_text(json.dumps(recs))
    t = read("nuscenes", w.root)
    q = rows(t, "dropped_row")
    assert list(zip(q["file"], q["field"], q["record"])) == [(str(path), "translation", recs[7]["token"])]
    assert "non-finite position: malformed" in q["reason"].iloc[0]
    assert counts(t) == counts(clean) and len(t.agents) == len(clean.agents) - 1


@pytest.mark.parametrize("big", [2**63, 2**64 - 1, 2**64 + 5, -(2**63) - 1])
def test_nuscenes_timestamp_beyond_64_bits_names_the_file_and_the_integer(nu, big):
    """2**63 .. 2**64-1 were wrapped to negative int64 timestamps (NumPy reads them as uint64);
    beyond, a TypeError traceback (or, parsed by orjson, "expected an integer, got 1.8e19")."""
    w, clean = nu
    path = w.root / "v1.0-trainval" / "sample.json"
    recs = json.loads(path.read_text())
    recs[3]["timestamp"] = big
    path.write_text(json.dumps(recs))
    with pytest.raises(IngestError, match=rf"sample.json: field 'timestamp': record 3: integer {big} is outside "
                                          r"the 64-bit range"):
        read("nuscenes", w.root)


# ---- splits --------------------------------------------------------------------------------------
def test_empty_val_or_test_split_is_an_error(eu, nu):
    _, t_eu = eu
    _, t_nu = nu
    p = copy.deepcopy(PARAMS)
    p["split"]["europvi_require_all_val_ids"] = False
    ok, info = make_splits("europvi", t_eu.sequences, p)
    assert info["counts"] == {"train": 6, "val": 2, "test": 2}
    only_test = t_eu.sequences[~t_eu.sequences["sequence"].isin(ok.loc[ok["split"] == "val", "sequence"])]
    with pytest.raises(ValueError, match=r"split\(s\) \['val'\] would be empty.*datasets.europvi.val_ids"):
        make_splits("europvi", only_test, p)
    p["split"]["nuscenes_val_fraction"] = 0.1  # 0.1 x 4 train scenes rounds to 0
    with pytest.raises(ValueError, match=r"\['val'\] would be empty.*nuscenes_val_fraction"):
        make_splits("nuscenes", t_nu.sequences, p)


def test_empty_test_split_is_an_error_naming_the_setting(eu, nu, tmp_path):
    _, t_eu = eu
    _, t_nu = nu
    p = copy.deepcopy(PARAMS)
    p["split"]["europvi_require_all_val_ids"] = False
    valtest = t_eu.sequences.loc[t_eu.sequences["source_split"] == "valtest", "sequence"]
    ids = tmp_path / "all_val_ids.json"  # every valtest sequence an official validation id
    ids.write_text(json.dumps({"val_seq_ids": sorted(int(s.split("/")[1]) for s in valtest)}))
    p["datasets"]["europvi"]["val_ids"] = str(ids)
    with pytest.raises(ValueError, match=r"split\(s\) \['test'\] would be empty \(\{'train': 6, 'val': 4, 'test': 0\}\)"
                                         r": test: every valtest sequence is an official validation id "
                                         r"\(datasets.europvi.val_ids\)"):
        make_splits("europvi", t_eu.sequences, p)
    p["split"]["nuscenes_val_fraction"] = 0.25
    assert make_splits("nuscenes", t_nu.sequences, p)[1]["counts"] == {"train": 3, "val": 1, "test": 2}
    no_official_val = t_nu.sequences[t_nu.sequences["source_split"] == "train"]
    with pytest.raises(ValueError, match=r"\['test'\] would be empty \(\{'train': 3, 'val': 1, 'test': 0\}\)"
                                         r": test: no scene of the official val list"):
        make_splits("nuscenes", no_official_val, p)
    own = tmp_path / "splits.csv"  # the user's split file sends the official val scenes to train
    own.write_text("sequence,split\nscene-0003,train\nscene-0012,train\n")
    p["split"]["split_file"] = str(own)
    with pytest.raises(ValueError, match=r"\['test'\] would be empty.*or assign sequences in split.split_file \("
                                         + str(own).replace(".", r"\.") + r"\)"):
        make_splits("nuscenes", t_nu.sequences, p)


def test_unofficial_scene_is_named_and_a_split_file_assigns_it(tmp_path, nu):
    _, t = nu
    seqs = t.sequences.copy()
    seqs.loc[seqs["sequence"] == "scene-0012", ["sequence", "source_split"]] = ["my-own-scene", "unknown"]
    p = copy.deepcopy(PARAMS)
    p["split"]["nuscenes_val_fraction"] = 0.25
    with pytest.raises(ValueError, match=r"for 1 sequence\(s\): \['my-own-scene'\].*split.split_file"):
        make_splits("nuscenes", seqs, p)
    f = tmp_path / "splits.csv"
    f.write_text("sequence,split\nmy-own-scene,test\nnot-in-data,train\n")
    p["split"]["split_file"] = str(f)
    table, info = make_splits("nuscenes", seqs, p)
    assert table.set_index("sequence")["split"]["my-own-scene"] == "test" and len(table) == 6
    assert info["split_file"] == {"path": str(f), "assigned": 1, "listed_not_in_data": 1}
    assert info["counts"] == {"train": 3, "val": 1, "test": 2}
    f.write_text("sequence,split\nmy-own-scene,holdout\n")
    with pytest.raises(ValueError, match="field 'split' must be one of"):
        make_splits("nuscenes", seqs, p)


# ---- ETH/UCY --------------------------------------------------------------------------------------
def _eth_file(path: Path, seed: int, n: int = 24) -> None:
    rng = np.random.default_rng(seed)
    lines = []
    for ped in range(2):
        start, vel = rng.uniform(0, 10, 2), rng.normal(size=2)
        lines += [(k * 10, ped + 1, *(start + vel * 0.4 * k)) for k in range(n)]
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text("".join(f"{f}\t{p}\t{x:.3f}\t{y:.3f}\n" for f, p, x, y in sorted(lines)))


def test_trajectron_raw_folder_layout(tmp_path, caplog):
    """Trajectron++'s experiments/pedestrians/raw/: five scene folders and a raw/ folder (all_data,
    train, val) holding the same data; it stopped the split naming no file before."""
    import logging

    scenes = ["eth", "hotel", "univ", "zara1", "zara2"]
    root = tmp_path / "pedestrians"  # (not "raw": the log must name the raw/ folder itself)
    for i, s in enumerate(scenes):
        for sub in ("train", "val", "test"):
            _eth_file(root / s / sub / f"{s}_{sub}.txt", seed=10 * i + len(sub))
    for sub in ("all_data", "train", "val"):
        _eth_file(root / "raw" / sub / "biwi_eth.txt", seed=99)
    (root / "README.md").write_text("not data\n")
    reader = build_reader("ethucy", **reader_options(PARAMS, "ethucy"))
    with caplog.at_level(logging.INFO, logger="pvi.formats.ethucy"):
        t = reader.read(root, scenes=scenes)
    assert sorted(set(t.sequences["source_split"])) == sorted(f"{s}/{sub}" for s in scenes for sub in ("train", "val", "test"))
    assert len(t.sequences) == 15 and len(t.agents) == 15 * 48 and len(t.quarantine) == 0
    logged = [r.getMessage() for r in caplog.records if "ignored" in r.getMessage()]
    assert len(logged) == 1 and logged[0].startswith(f"{root}: read the scene folders {scenes}")
    assert sorted(logged[0].split("ignored (not <scene>/{train,val,test}): ")[1].split(", ")) == ["README.md", "raw"]
    for s in scenes:
        table, _ = split_ethucy(t.sequences, s, source=str(root))
        assert sorted(table["split"]) == ["test", "train", "val"]
    everything = reader.read(root)  # without scenes: every .txt, raw/ included
    with pytest.raises(ValueError, match=r"1 file\(s\) are not in such a folder: \[.*pedestrians/raw/all_data/biwi_eth\.txt"):
        split_ethucy(everything.sequences, "eth", source=str(root))
    with pytest.raises(Exception, match=r"zara3: field 'scene': scene folder not found"):
        reader.read(root, scenes=["zara3"])


def test_zero_byte_eth_file_is_quarantined(tmp_path):
    _eth_file(tmp_path / "zara1" / "test" / "a.txt", seed=1)
    _eth_file(tmp_path / "zara1" / "train" / "b.txt", seed=2)
    (tmp_path / "zara1" / "train" / "empty.txt").write_bytes(b"")
    t = read("ethucy", tmp_path)
    q = rows(t)
    assert list(zip(q["file"], q["field"], q["record"], q["action"])) == [
        (str(tmp_path / "zara1" / "train" / "empty.txt"), "-", "zara1/train/empty", "dropped_sequence")]
    assert "empty file: 0 bytes" in q["reason"].iloc[0]
    assert counts(t) == (2, 4, 48)


# ---- the contact sheet --------------------------------------------------------------------------
def _simulated_keyframes(root: Path) -> None:
    """A tiny nuScenes release with sensor files, from the simulator (runs on a fresh clone): two
    3 s scenes with CAM_FRONT and LIDAR_TOP at every key frame."""
    from pvi.sim.generate import simulate_dataset

    p = copy.deepcopy(PARAMS)
    p["simulate"]["nuscenes"].update(n_train=1, n_val=1, duration_s=[3.0, 3.0])
    p["simulate"]["nuscenes"]["sensors"]["scenes_per_split"] = 1
    p["simulate"]["nuscenes"]["sensors"]["lidar"]["azimuth_step_deg"] = 4.0  # a sparse, quick sweep
    simulate_dataset("nuscenes", p, root, workers=1)


@pytest.mark.parametrize("source", ["simulated", "real"])
def test_contact_sheet_names_a_corrupt_image(tmp_path, source):
    from pvi.sensors.sheet import real_keyframe_panel

    root = tmp_path / "kf"
    if source == "simulated":
        _simulated_keyframes(root)
    else:
        keyframe = REPO.parent / "shared" / "data" / "real" / "nuscenes-keyframe"
        if not (keyframe / "expected.json").exists():
            pytest.skip(f"real nuScenes keyframe fixture not found at {keyframe}")
        shutil.copytree(keyframe, root)
    assert not isinstance(real_keyframe_panel(root, PARAMS), str)  # intact: a pedestrian in view
    fronts = sorted((root / "samples" / "CAM_FRONT").glob("*.jpg"))
    for front in fronts:
        front.write_bytes(front.read_bytes()[:200])  # truncated JPEG
    msg = real_keyframe_panel(root, PARAMS)
    assert isinstance(msg, str) and "unusable sensor file" in msg and "no pedestrian" not in msg
    named = msg.split(", e.g. ")[1].split(": ")[0]
    assert named in map(str, fronts) and msg.endswith(f"{named}: truncated JPEG (no end-of-image marker)")


# ---- the pipeline script: no traceback for any of the above --------------------------------------
def test_ingest_script_reports_a_bad_out_without_traceback(eu, tmp_path):
    w, _ = eu
    (tmp_path / "f").write_text("x")
    r = subprocess.run([sys.executable, "pipeline/ingest.py", "--dataset", "europvi", "--raw", str(w.root),
                        "--out", str(tmp_path / "f" / "interim")], cwd=REPO, capture_output=True, text=True)
    assert r.returncode == 2 and "Traceback" not in r.stderr and "is a file, not a folder" in r.stderr
