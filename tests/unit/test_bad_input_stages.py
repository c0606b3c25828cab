"""Hostile and careless input to the data stages after ingest (issue 26): extract, split, stats,
render.  Each case goes through the stage script and asserts the message or the quarantine row AND
the good data's counts; no traceback reaches the user, the message names the file and the record.

The releases are the small hand-made ones of ``test_bad_input`` (``real_data``): 10 Euro-PVI
sequences of 50 frames, 3 pedestrians each.
"""
from __future__ import annotations

import copy
import errno
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
import yaml
from real_data import REPO, Clock, europvi_release

from pvi.data.windows import Windows
from pvi.formats.ingest import main as ingest_main
from pvi.params import load_params

PARAMS = load_params(REPO / "params.yaml")
EU_CLOCK = Clock(period_s=0.1)


def stage(name: str, *args, cwd: Path = REPO, env: dict | None = None) -> subprocess.CompletedProcess:
    """``pipeline/<name>.py args`` in a subprocess (the user's view: exit code and stderr)."""
    return subprocess.run([sys.executable, str(REPO / "pipeline" / f"{name}.py"), *map(str, args)], cwd=cwd,
                          capture_output=True, text=True, env=env)


def load(root: Path, stem: str) -> dict:
    return json.loads((root / f"{stem}.json").read_text())


def save(root: Path, stem: str, doc: dict) -> None:
    (root / f"{stem}.json").write_text(json.dumps(doc))


def ingested(tmp: Path, edit=None, params: dict | None = None) -> Path:
    """A Euro-PVI release (``edit(root)`` applied) through ingest: the interim folder."""
    w = europvi_release(tmp / "eu", EU_CLOCK, seed=5)
    if edit is not None:
        edit(w.root)
    out = tmp / "interim"
    assert ingest_main("europvi", str(w.root), str(out), params or PARAMS, strict=False) == 0
    return out


def windows_of(out: Path) -> tuple[Windows, dict, pd.DataFrame]:
    q = out / "quarantine.csv"  # (written since issue 26: the fixture runs on the code before too)
    return (Windows.load(out), json.loads((out / "summary.json").read_text()),
            pd.read_csv(q) if q.exists() else pd.DataFrame(columns=["file", "field", "record", "reason", "action"]))


@pytest.fixture(scope="module")
def clean(tmp_path_factory):
    """The clean release's windows (the counts every case compares with)."""
    tmp = tmp_path_factory.mktemp("clean")
    r = stage("extract", "--dataset", "europvi", "--interim", ingested(tmp), "--out", tmp / "windows")
    assert r.returncode == 0, r.stderr
    w, summary, q = windows_of(tmp / "windows")
    assert summary["n_sequences"] == 10 and len(q) == 0
    return w, summary


def per_sequence(w: Windows) -> dict[str, int]:
    return w.windows.groupby("sequence").size().to_dict()


# ---- 1. bounded allocations ----------------------------------------------------------------------
def _extra_digit(root: Path) -> None:
    """One timestamp of train/2 (its last) with an extra digit: ingest keeps it (an info row)."""
    doc = load(root, "train")
    old = doc["seq_ts_dict"]["2"][-1]
    doc["seq_ts_dict"]["2"][-1] = old + "0"
    doc["ts_anno_dict"][old + "0"] = doc["ts_anno_dict"].pop(old)
    save(root, "train", doc)


def test_timestamp_with_an_extra_digit_drops_its_sequence_with_a_row(tmp_path, clean):
    """Extract asked numpy for a ~1 TiB frame grid (ArrayMemoryError traceback) before."""
    w_clean, s_clean = clean
    interim = ingested(tmp_path, _extra_digit)
    r = stage("extract", "--dataset", "europvi", "--interim", interim, "--out", tmp_path / "windows")
    assert r.returncode == 0 and "Traceback" not in r.stderr, r.stderr
    w, summary, q = windows_of(tmp_path / "windows")
    assert list(zip(q["file"], q["field"], q["record"], q["action"], q["severity"])) == [
        (str(interim / "agents.parquet"), "frame", "train/2", "dropped_sequence", "defect")]
    reason = q["reason"].iloc[0]
    assert "exceeds extract.max_sequence_frames = 1000000" in reason and "extra or missing digit" in reason
    assert "train/2" in r.stderr and "dropped" in r.stderr
    good = {k: v for k, v in per_sequence(w_clean).items() if k != "train/2"}
    assert per_sequence(w) == good and summary["n_sequences"] == 9  # the other nine whole
    assert summary["n_targets"] == s_clean["n_targets"] - int(
        w_clean.is_target[w_clean.agent_window[np.isin(w_clean.agent_window, np.flatnonzero(
            w_clean.windows["sequence"] == "train/2"))]].sum())


def test_too_many_instances_for_the_memory_bound_drop_that_sequence(tmp_path, clean):
    """A sequence whose ids change every frame (a careless export): 50 frames x 150 'instances';
    with a small extract.max_sequence_mib it is dropped, named, and the rest extracted."""
    w_clean, _ = clean

    def new_ids(root: Path) -> None:
        doc = load(root, "train")
        for f, ts in enumerate(doc["seq_ts_dict"]["4"]):
            for a in doc["ts_anno_dict"][ts]["annotations"]:
                if a["class"] != "ego":
                    a["inst_id"] = 1000 * (f + 1) + a["inst_id"]
        save(root, "train", doc)

    interim = ingested(tmp_path, new_ids)
    params = copy.deepcopy(PARAMS)
    params["extract"]["max_sequence_mib"] = 1.2  # the clean sequences need ~1.07 MiB, train/4 ~1.36
    (tmp_path / "params.yaml").write_text(yaml.safe_dump(params))
    r = stage("extract", "--dataset", "europvi", "--interim", interim, "--out", tmp_path / "windows", cwd=tmp_path)
    assert r.returncode == 0 and "Traceback" not in r.stderr, r.stderr
    w, summary, q = windows_of(tmp_path / "windows")
    assert list(zip(q["record"], q["action"])) == [("train/4", "dropped_sequence")]
    assert "instances x 50 frames" in q["reason"].iloc[0] and "extract.max_sequence_mib = 1.2" in q["reason"].iloc[0]
    assert per_sequence(w) == {k: v for k, v in per_sequence(w_clean).items() if k != "train/4"}


def test_every_sequence_too_large_is_a_clear_error(tmp_path):
    interim = ingested(tmp_path)
    params = copy.deepcopy(PARAMS)
    params["extract"]["max_sequence_frames"] = 10  # every sequence spans 50
    (tmp_path / "params.yaml").write_text(yaml.safe_dump(params))
    r = stage("extract", "--dataset", "europvi", "--interim", interim, "--out", tmp_path / "windows", cwd=tmp_path)
    assert r.returncode == 1 and "Traceback" not in r.stderr
    assert f"{interim / 'agents.parquet'}: every sequence is too large to extract (10)" in r.stderr
    assert "extract.max_sequence_frames = 10" in r.stderr and not (tmp_path / "windows").exists()
