"""Round trip: simulator -> files on disk (real formats) -> reader -> the same agents.

The simulator can hand back its annotations as normalised tables directly (``simulate_tables``);
writing them in the Euro-PVI / nuScenes format and reading them back with the readers must give the
same sequences, instances, frames and positions.
"""
from __future__ import annotations

import copy

import numpy as np
import pandas as pd
import pytest

from pvi.formats.ingest import run as ingest_run
from pvi.params import load_params
from pvi.sim.generate import simulate_dataset, simulate_tables

from pathlib import Path

REPO = Path(__file__).resolve().parents[2]
TINY = {
    "europvi": {"n_train": 2, "n_valtest": 2},
    "nuscenes": {"n_train": 2, "n_val": 1},
}


def tiny_params(dataset: str) -> dict:
    params = copy.deepcopy(load_params(REPO / "params.yaml"))
    params["simulate"][dataset].update(TINY[dataset])
    params["datasets"]["europvi"]["val_ids"] = str(REPO / params["datasets"]["europvi"]["val_ids"])
    params["datasets"][dataset]["source"] = "simulated"
    return params


@pytest.mark.parametrize("dataset", ["europvi", "nuscenes"])
def test_simulated_files_read_back_to_the_same_agents(dataset, tmp_path):
    params = tiny_params(dataset)
    raw = tmp_path / "raw"
    simulate_dataset(dataset, params, raw, workers=1)
    tables, _ = ingest_run(dataset, raw, tmp_path / "interim", params)
    exp_seq, exp_agents = simulate_tables(dataset, params, workers=1)

    key = ["sequence", "instance", "frame"]
    got = tables.agents.sort_values(key).reset_index(drop=True)
    exp = exp_agents.sort_values(key).reset_index(drop=True)
    assert len(got) > 0
    # same (sequence, instance, frame) rows: nothing lost, nothing invented
    pd.testing.assert_frame_equal(got[key], exp[key], check_dtype=False)
    assert (got["cls"].astype(str).to_numpy() == exp["cls"].astype(str).to_numpy()).all()
    # positions survive the text format (written with enough digits)
    np.testing.assert_allclose(got[["x", "y"]].to_numpy(), exp[["x", "y"]].to_numpy(), atol=1e-6)
    assert (got["timestamp"].to_numpy() == exp["timestamp"].to_numpy()).all()
    assert set(tables.sequences["sequence"]) == set(exp_seq["sequence"])
    np.testing.assert_allclose(
        tables.sequences.sort_values("sequence")["dt"].to_numpy(),
        exp_seq.sort_values("sequence")["dt"].to_numpy(),
        rtol=1e-9,
    )
    # the only quarantine rows the simulated data may produce: missing sensor files (nuScenes
    # sensors are rendered by a later stage) and gaps from simulated occlusion dropouts
    actions = set(tables.quarantine["action"])
    assert actions <= {"missing_file", "kept"}, tables.quarantine.head(20)
