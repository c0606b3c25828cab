"""`dvc repro` with a raw folder whose path holds a space (dvc.yaml quotes the user's paths).

Before the quoting, the ingest stage's command became ``--raw raw data/europvi`` and argparse
stopped with "unrecognized arguments: data/europvi".
"""
from __future__ import annotations

import copy
import sys
from pathlib import Path

import pandas as pd
import pytest
import yaml

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "unit"))
import mini_run  # noqa: E402  (tests/mini_run.py)
from real_data import Clock, europvi_release  # noqa: E402

pytestmark = pytest.mark.slow  # runs dvc


def test_ingest_stage_reads_a_raw_folder_with_a_space(tmp_path):
    work = tmp_path / "repo"
    params = yaml.safe_load((mini_run.REPO / "params.yaml").read_text())
    datasets = copy.deepcopy(params["datasets"])
    datasets["europvi"].update(source="real", raw="my data/euro pvi")
    env = mini_run.make_copy(work, {"datasets": datasets})
    written = europvi_release(work / "my data" / "euro pvi", Clock(0.1), n_frames=20, seed=3)
    out = mini_run.run(["dvc", "repro", "--single-item", "ingest@europvi"], work, env)
    assert "ingest europvi: 10 sequences" in out
    interim = work / "data" / "interim" / "europvi"
    assert len(pd.read_csv(interim / "quarantine.csv")) == 0
    s = pd.read_parquet(interim / "sequences.parquet")
    assert sorted(s["sequence"]) == sorted(written.tracks)
    lock = yaml.safe_load((work / "dvc.lock").read_text())
    assert any(d["path"] == "my data/euro pvi" for d in lock["stages"]["ingest@europvi"]["deps"])
