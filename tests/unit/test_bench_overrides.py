"""``bench/learning_curves.py --set``: an A/B override reaches the run it names and no other run,
even where params.yaml's anchors make several runs share one mapping."""
from __future__ import annotations

import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "bench"))
from learning_curves import set_param  # noqa: E402

from pvi.params import load_params  # noqa: E402
from pvi.train.runs import run_spec  # noqa: E402


def test_an_override_of_an_aliased_model_changes_only_the_named_run():
    params = load_params()
    assert params["runs"]["tpp_pp"]["model"] is params["runs"]["tpp_pppv"]["model"]  # one *trajectron_pp mapping
    before = run_spec(params, "tpp_pppv").model["q_z_xy_hidden"]
    set_param(params, "runs.tpp_pp.model.q_z_xy_hidden=0")
    assert run_spec(params, "tpp_pp").model["q_z_xy_hidden"] == 0
    assert run_spec(params, "tpp_pppv").model["q_z_xy_hidden"] == before != 0
    set_param(params, "runs.beta_cvae.model.sigma_param=exp")  # a YAML value, parsed
    assert run_spec(params, "beta_cvae").model["sigma_param"] == "exp"
    assert run_spec(params, "cvae").model["sigma_param"] == "softplus"


@pytest.mark.parametrize("item", ["runs.nope.model.x=1", "runs.cvae.model", "=1"])
def test_a_bad_override_names_itself(item):
    with pytest.raises(SystemExit, match="--set"):
        set_param(load_params(), item)
