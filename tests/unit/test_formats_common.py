"""Shared reader machinery: frame steps, gaps, chunked JSON, registry, table files, the ingest stage."""
from __future__ import annotations

import json
import math
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from pvi.formats import READERS, build_reader, read_tables, write_tables
from pvi.formats.common import (
    SHARED_OPTIONS,
    IngestError,
    Quarantine,
    Tables,
    files_exist,
    float_matrix,
    frame_numbers,
    frame_step,
    iter_json_array,
    later_duplicates,
    load_json,
    summarise,
    track_gaps,
    yaw_from_quaternion,
)
from pvi.formats.ingest import check_raw, main, reader_options
from pvi.params import load_params

REPO = Path(__file__).resolve().parents[2]
FIX = REPO / "tests" / "fixtures" / "formats"
PARAMS = load_params(REPO / "params.yaml")


# ---- frame steps and gaps -----------------------------------------------------------------------
def test_frame_step_is_measured():
    assert frame_step(np.array([0, 100_000, 200_000, 300_000])) == 0.1
    assert frame_step(np.array([0, 200_000, 400_000])) == 0.2
    # unsorted, duplicated input; a gap does not move the (lower) median
    assert frame_step(np.array([400_000, 0, 100_000, 100_000, 500_000])) == 0.1
    assert frame_step(np.array([0, 500_000, 1_500_000])) == 0.5
    with pytest.raises(ValueError, match="fewer than two"):
        frame_step(np.array([7, 7]))


def test_frame_numbers_jitter_and_gaps():
    rng = np.random.default_rng(0)
    ts = np.arange(40) * 500_000 + rng.integers(-40_000, 40_000, 40)  # 2 Hz with +-40 ms jitter
    frames, steps = frame_numbers(np.sort(ts), 0.5)
    assert frames.tolist() == list(range(40))  # jitter never accumulates
    frames, steps = frame_numbers(np.array([0, 100_000, 400_000, 500_000]), 0.1)
    assert frames.tolist() == [0, 1, 4, 5]
    np.testing.assert_allclose(steps, [1, 3, 1])


def test_track_gaps():
    a = pd.DataFrame({"sequence": ["s"] * 5 + ["t"] * 2, "instance": ["1", "1", "1", "2", "2", "1", "1"],
                      "frame": [0, 1, 4, 2, 3, 0, 2]})
    g = track_gaps(a.sample(frac=1, random_state=1))
    assert g.values.tolist() == [["s", "1", 1, 4, 2], ["t", "1", 0, 2, 1]]


def test_helpers():
    assert later_duplicates(np.array([1, 2, 1, 1]), np.array([0, 0, 0, 1])).tolist() == [False, False, True, False]
    arr, bad = float_matrix([[1, 2, 3], [4, None, 6], [7, 8]], 3)
    assert bad.tolist() == [False, False, True]
    assert arr[0].tolist() == [1, 2, 3] and math.isnan(arr[1, 1]) and np.isnan(arr[2]).all()
    arr, bad = float_matrix([[1, 2, 3, 4]], 3)
    assert arr.tolist() == [[1, 2, 3]] and not bad.any()
    q = np.array([[1, 0, 0, 0], [math.cos(0.4), 0, 0, math.sin(0.4)], [0, 0, 0, 1]])
    np.testing.assert_allclose(yaw_from_quaternion(q), [0.0, 0.8, math.pi])


def test_files_exist(tmp_path):
    (tmp_path / "a").mkdir()
    (tmp_path / "a" / "x.jpg").write_bytes(b"")
    (tmp_path / "top.bin").write_bytes(b"")
    assert files_exist(tmp_path, ["a/x.jpg", "a/y.jpg", "b/x.jpg", "top.bin", "a"]).tolist() == \
        [True, False, False, True, False]


def test_quarantine_rejects_unknown_action():
    q = Quarantine()
    with pytest.raises(ValueError, match="action"):
        q.add("f", "x", "r", "why", "deleted")
    q.add_many("f", "x", ["r1", "r2"], "kind: detail", "kept")
    assert len(q) == 2 and q.to_frame()["record"].tolist() == ["r1", "r2"]


# ---- JSON ---------------------------------------------------------------------------------------
def test_iter_json_array_chunks_equal_whole_parse(tmp_path):
    recs = [{"token": f"t{i}", "note": "x }, { y" * (i % 3), "v": [i, i + 0.5]} for i in range(200)]
    p = tmp_path / "t.json"
    p.write_text(json.dumps(recs, indent=0))
    for chunk in (1, 50, 333, 10_000, 1 << 20):
        got = [r for part in iter_json_array(p, chunk, progress=False) for r in part]
        assert got == recs, chunk
    p.write_text("  [ ]\n")
    assert [r for part in iter_json_array(p, 10) for r in part] == []


def test_iter_json_array_errors(tmp_path):
    p = tmp_path / "t.json"
    p.write_text(json.dumps([{"a": 1}, {"a": 2}], indent=0)[:-3])
    with pytest.raises(IngestError, match=r"t\.json.*truncated"):
        list(iter_json_array(p, 4))
    p.write_text('[\n{"a": 1},\n{"a": 2 3},\n{"a": 4}\n]')
    with pytest.raises(IngestError, match=r"t\.json.*line 3"):
        list(iter_json_array(p, 4))
    p.write_text('{"a": 1}')
    with pytest.raises(IngestError, match="JSON array"):
        list(iter_json_array(p, 4))
    p.write_text("")
    with pytest.raises(IngestError, match="empty"):
        list(iter_json_array(p, 4))
    with pytest.raises(IngestError, match="not found"):
        list(iter_json_array(tmp_path / "nope.json", 4))


def test_nan_literals_are_read(tmp_path):
    p = tmp_path / "t.json"
    p.write_text('[{"v": [NaN, Infinity, 1]}]')
    assert np.isnan(load_json(p)[0]["v"][0])
    assert [r for c in iter_json_array(p, 2) for r in c][0]["v"][1] == math.inf


# ---- registry -----------------------------------------------------------------------------------
def test_registry():
    assert sorted(READERS) == ["ethucy", "europvi", "nuscenes"]
    with pytest.raises(ValueError, match="unknown dataset format 'nusc'"):
        build_reader("nusc")
    shared = {k: v for k, v in reader_options(PARAMS, "nuscenes").items() if k in SHARED_OPTIONS}
    with pytest.raises(ValueError, match=r"unknown option\(s\) \['verison'\]"):
        build_reader("nuscenes", verison="v1.0-mini", version="v1.0-mini", json_chunk_mb=1, category_map={},
                     **shared)
    with pytest.raises(ValueError, match=r"missing option\(s\) \['json_chunk_mb'\]"):
        build_reader("nuscenes", version="v1.0-mini", category_map={}, **shared)


def test_reader_options_from_params():
    eu = reader_options(PARAMS, "europvi")
    assert "raw" not in eu and "source" not in eu and "val_ids" not in eu
    assert eu["frame_step_tolerance"] == PARAMS["ingest"]["frame_step_tolerance"]
    assert reader_options(PARAMS, "ethucy")["frame_period_s"] == 0.04
    for name in READERS:
        build_reader(name, **reader_options(PARAMS, name))  # params hold every option


# ---- table files --------------------------------------------------------------------------------
def test_write_read_round_trip_and_bytes(tmp_path):
    t = build_reader("ethucy", **reader_options(PARAMS, "ethucy")).read(FIX / "ethucy")
    a, b = write_tables(t, tmp_path / "a"), write_tables(t, tmp_path / "b")
    assert [p.read_bytes() for p in a] == [p.read_bytes() for p in b]
    back = read_tables(tmp_path / "a")
    for name in Tables.names():
        pd.testing.assert_frame_equal(getattr(back, name), getattr(t, name), check_dtype=True)
    csv = pd.read_csv(tmp_path / "a" / "quarantine.csv")
    assert csv["reason"].tolist() == t.quarantine["reason"].tolist()
    with pytest.raises(IngestError, match="agents"):
        (tmp_path / "a" / "agents.parquet").unlink()
        read_tables(tmp_path / "a")


def test_summary_counts():
    t = build_reader("ethucy", **reader_options(PARAMS, "ethucy")).read(FIX / "ethucy")
    s = summarise(t)
    assert s["tracks_per_class"] == {"ped": 3} and s["sequences"] == 2
    assert s["quarantine_by_reason"] == {"info / kept / frame gap": 1, "info / kept / track gap": 1}
    assert s["quarantine_defects"] == 0 and s["quarantine_rows"] == 2


# ---- the stage ----------------------------------------------------------------------------------
def test_main_strict_and_errors(tmp_path, capsys):
    assert main("ethucy", str(FIX / "ethucy"), str(tmp_path / "o1"), PARAMS, strict=False) == 0
    assert "tracks per class" in capsys.readouterr().out
    # strict fails on defects only: the fixture's frame gap and track gap are info rows
    assert main("ethucy", str(FIX / "ethucy"), str(tmp_path / "o2"), PARAMS, strict=True) == 0
    bad = tmp_path / "bad_eth"
    shutil.copytree(FIX / "ethucy", bad)
    with open(bad / "zara1" / "test" / "crowds_zara01.txt", "a") as f:
        f.write("90\t1\tnan\t2.0\n")  # a NaN position: a defect (dropped row)
    assert main("ethucy", str(bad), str(tmp_path / "o2b"), PARAMS, strict=True) == 1
    err = capsys.readouterr().err
    assert "strict mode: 1 quarantine row(s) of severity defect (2 info rows do not count)" in err
    assert "non-finite position" in err and "track gap" not in err
    assert main("europvi", str(FIX / "europvi" / "basic"), str(tmp_path / "o3"), PARAMS, strict=True) == 0
    (tmp_path / "sim").mkdir()
    (tmp_path / "sim" / "NOT_SIMULATED.txt").write_text("source is real\n")
    assert main("europvi", str(tmp_path / "sim"), str(tmp_path / "o4"), PARAMS, strict=False) == 2
    assert "datasets.europvi.raw points at the simulator's folder but source is real" in capsys.readouterr().err
    assert main("unknown", str(tmp_path), str(tmp_path / "o5"), PARAMS, strict=False) == 2


def test_check_raw(tmp_path):
    with pytest.raises(IngestError, match="not found"):
        check_raw(tmp_path / "nope", "nuscenes")
    (tmp_path / "NOT_SIMULATED.txt").write_text("")
    (tmp_path / "train.json").write_text("{}")
    assert check_raw(tmp_path, "europvi") == tmp_path  # real data beside the marker is fine


def test_pipeline_script_no_traceback(tmp_path):
    bad = tmp_path / "raw"
    shutil.copytree(FIX / "europvi" / "basic", bad)
    (bad / "train.json").write_text('{"seq_ts_dict": {"0": ["1", "2"]')
    r = subprocess.run([sys.executable, "pipeline/ingest.py", "--dataset", "europvi", "--raw", str(bad),
                        "--out", str(tmp_path / "out")], cwd=REPO, capture_output=True, text=True)
    assert r.returncode == 2
    assert "Traceback" not in r.stderr and "train.json" in r.stderr and "truncated" in r.stderr
