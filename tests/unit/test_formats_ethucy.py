"""ETH/UCY reader: hand-written leave-one-out folder with a known answer, and bad input."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from pvi.formats import build_reader
from pvi.formats.common import IngestError
from pvi.formats.ingest import reader_options
from pvi.params import load_params

REPO = Path(__file__).resolve().parents[2]
FIX = REPO / "tests" / "fixtures" / "formats" / "ethucy"
PARAMS = load_params(REPO / "params.yaml")


def reader(**over):
    return build_reader("ethucy", **(reader_options(PARAMS, "ethucy") | over))


def test_leave_one_out_folder_known_answer():
    t = reader().read(FIX)
    s = t.sequences
    assert s["sequence"].tolist() == ["zara1/test/crowds_zara01", "zara1/train/students001_train"]
    assert s["source_split"].tolist() == ["zara1/test", "zara1/train"]
    assert s["location"].tolist() == ["zara1", "zara1"]
    np.testing.assert_allclose(s["dt"], 0.4)  # 10 frame ids x 0.04 s
    assert not s["has_ego"].any() and s["n_frames"].tolist() == [3, 4]
    a = t.agents[t.agents["sequence"] == "zara1/test/crowds_zara01"]
    assert (a["cls"] == "ped").all() and a["instance"].tolist() == ["1", "2", "1", "2", "1"]
    np.testing.assert_allclose(a[["x", "y"]].to_numpy(), [[1, 2], [5, 5], [1.5, 2], [5, 4.5], [2, 2]])
    assert a["frame"].tolist() == [0, 0, 1, 1, 2] and (a["z"] == 0).all()
    assert t.frames["ego_x"].isna().all()
    f = t.frames[t.frames["sequence"] == "zara1/train/students001_train"]
    assert f["frame"].tolist() == [0, 1, 2, 4] and f["timestamp"].tolist() == [4_000_000, 4_400_000,
                                                                              4_800_000, 5_600_000]
    q = t.quarantine
    assert q["record"].tolist() == ["zara1/train/students001_train @ 140", "zara1/train/students001_train/7"]
    assert q["reason"].str.split(":").str[0].tolist() == ["frame gap", "track gap"]
    assert (q["action"] == "kept").all()


def test_single_file_and_flat_folder(tmp_path):
    p = tmp_path / "walk.txt"
    p.write_text("0 1 0.0 0.0\n10 1 0.4 0.0\n20 1 0.8 0.0\n")
    t = reader().read(p)
    assert t.sequences[["sequence", "source_split"]].values.tolist() == [["walk", "unknown"]]
    assert reader().read(tmp_path).agents.equals(t.agents)


def test_frame_period_override(tmp_path):
    (tmp_path / "biwi_eth.txt").write_text("780 1 0 0\n786 1 0.5 0\n792 1 1.0 0\n")
    (tmp_path / "biwi_hotel.txt").write_text("0 1 0 0\n10 1 0.5 0\n")
    t = reader(frame_period_overrides={"biwi_eth": 1 / 15}).read(tmp_path)
    np.testing.assert_allclose(t.sequences["dt"], [0.4, 0.4])  # 6 x 1/15 s and 10 x 0.04 s
    assert reader().read(tmp_path / "biwi_eth.txt").sequences["dt"].round(6).tolist() == [0.24]  # measured


def test_file_on_another_frame_clock_is_dropped_and_named(tmp_path):
    """The original ETH obsmat (ids step 6 at 15 fps) beside 0.4 s files, without its override: it
    used to pass ingest and then block extraction of every file with an unnamed dt error."""
    (tmp_path / "biwi_eth.txt").write_text("780 1 0 0\n786 1 0.5 0\n792 1 1.0 0\n")
    (tmp_path / "biwi_hotel.txt").write_text("0 1 0 0\n10 1 0.5 0\n")
    (tmp_path / "crowds_zara01.txt").write_text("0 1 0 0\n10 1 0.5 0\n20 1 1.0 0\n")
    t = reader().read(tmp_path)
    q = t.quarantine
    assert list(zip(q["file"], q["field"], q["record"], q["action"])) == [
        (str(tmp_path / "biwi_eth.txt"), "frame", "biwi_eth", "dropped_sequence")]
    assert "0.24 s" in q["reason"].iloc[0] and "frame_period_overrides" in q["reason"].iloc[0]
    assert t.sequences["sequence"].tolist() == ["biwi_hotel", "crowds_zara01"]  # the good files intact
    assert len(t.frames) == 5 and len(t.agents) == 5 and t.agents["sequence"].nunique() == 2
    np.testing.assert_allclose(t.sequences["dt"], 0.4)


def test_not_numbers_is_an_error(tmp_path):
    (tmp_path / "a.txt").write_text("0 1 0 0\n10 1 zero 0\n")
    with pytest.raises(IngestError, match=r"a\.txt: field 'line 2': not numbers"):
        reader().read(tmp_path)


def test_too_few_columns_is_an_error(tmp_path):
    (tmp_path / "a.txt").write_text("0 1 0\n")
    with pytest.raises(IngestError, match=r"line 1.*expected 4 columns"):
        reader().read(tmp_path)


def test_no_files(tmp_path):
    with pytest.raises(IngestError, match="no .txt files"):
        reader().read(tmp_path)


def test_bad_rows_quarantined(tmp_path):
    (tmp_path / "a.txt").write_text(
        "0\t1\t0.0\t0.0\n"
        "0\t2\tnan\t1.0\n"       # NaN: dropped
        "10\t1\t0.4\t0.0\n"
        "10\t1\t9.9\t9.9\n"      # duplicate (frame, ped): dropped
        "5.5\t3\t1.0\t1.0\n"     # non-integer frame id: dropped
        "30\t1\t1.2\t0.0\n"
        "20\t1\t0.8\t0.0\n")     # unsorted: sorted, noted
    t = reader().read(tmp_path)
    q = t.quarantine
    assert list(zip(q["record"], q["action"])) == [
        ("a line 2", "dropped_row"), ("a line 5", "dropped_row"), ("a line 4", "dropped_row"),
        ("a line 7", "kept")]
    assert q["reason"].str.split(":").str[0].tolist() == [
        "non-finite position", "non-integer id", "duplicate annotation", "unsorted frames"]
    np.testing.assert_allclose(t.agents["x"], [0.0, 0.4, 0.8, 1.2])
    assert t.agents["frame"].tolist() == [0, 1, 2, 3]
