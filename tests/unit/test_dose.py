"""The dose-response experiment's simulator side (issue 27 item 1): ``ego_reaction_gain`` 0 means
the pedestrians and bicyclists ignore the ego altogether, the counterfactual measures the dose
(0 at gain 0), the experiment's params and names."""
from __future__ import annotations

import copy
import json
import math
from pathlib import Path

import numpy as np
import pytest
from scipy import stats

from pvi.experiments import dose
from pvi.params import load_params
from pvi.sim import engine as eng
from pvi.sim.counterfactual import cluster_mean_interval, sequence_effects, summary
from pvi.sim.generate import build_scenario, jobs_from_params

REPO = Path(__file__).resolve().parents[2]
BASE = load_params(REPO / "params.yaml")
HORIZONS = [1.0, 2.0, 3.0]


def params_at(gain: float, n: int = 6) -> dict:
    p = copy.deepcopy(BASE)
    p["datasets"]["europvi"]["val_ids"] = str(REPO / "data" / "europvi_val_ids.json")
    p["dose"]["simulate"] = {"n_train": n, "n_valtest": 0, "sensors.enabled": False}
    return dose.simulate_params(p, gain)


def rollout(job, agent_step=None) -> np.ndarray:
    scn, _ = build_scenario(job)
    e = eng.Engine(scn, job.cfg)
    out = []
    for k in range(e.n_steps - 1):
        e.step(k, agent_step)
        out.append(e.pos.copy())
    return np.stack(out)


@pytest.fixture(scope="module")
def jobs() -> dict[float, list]:
    return {g: jobs_from_params("europvi", params_at(g)) for g in (0.0, 1.0)}


def test_gain_zero_is_the_ego_hidden_from_every_agent_step(jobs):
    """At gain 0 the agents move exactly as at gain 1 with the ego hidden from each of their steps
    (no force, gap judgement, stop or hurry sees it); before, gain 0 only scaled the forces and the
    decisions still saw the ego, so a crosser waiting for it moved differently."""
    differs = 0
    for j0, j1 in zip(jobs[0.0], jobs[1.0]):
        assert j0.cfg.social_force.ego_reaction_gain == 0.0 and j1.cfg.social_force.ego_reaction_gain == 1.0
        hidden = rollout(j0)
        np.testing.assert_array_equal(hidden, rollout(j1, eng.hide_ego))
        differs += not np.array_equal(hidden, rollout(j1))
    assert differs >= 2  # the ego moves the agents of most sequences at gain 1


def test_counterfactual_effect_is_zero_at_gain_zero_and_grows_with_the_gain():
    means = {}
    for g in (0.0, 1.0, 2.0):
        rows = [sequence_effects(job, HORIZONS, 0.5, 50.0) for job in jobs_from_params("europvi", params_at(g))]
        s = summary(rows, HORIZONS)
        means[g] = s["mean_m"][-1]
        assert s["agent_branches"] > 100
        if g == 0.0:
            assert all(np.all(r[:, 1:4] == 0.0) for r in rows)
            assert s["mean_m"] == [0.0, 0.0, 0.0] and s["share_above_0_5m"] == 0.0
    assert 0.0 < means[1.0] < means[2.0]


def test_visible_branches_have_no_effect(jobs):
    rows = sequence_effects(jobs[1.0][0], HORIZONS, 0.5, 50.0, hide=False)
    assert len(rows) and np.all(rows[:, 1:4] == 0.0)


def test_cluster_interval_known_answer():
    """Clusters [1, 1] and [3]: mean 5/3, cluster totals' residuals -4/3 and 4/3, variance
    2 / 1 * (32 / 9) / 3^2 = 64 / 81, half width t(0.975, 1) * 8 / 9."""
    mean, lo, hi = cluster_mean_interval([np.array([1.0, 1.0]), np.array([3.0])], 0.95)
    half = stats.t.ppf(0.975, 1) * 8 / 9
    assert mean == pytest.approx(5 / 3) and lo == pytest.approx(5 / 3 - half) and hi == pytest.approx(5 / 3 + half)
    assert cluster_mean_interval([np.array([2.0])], 0.95)[1:] == (-math.inf, math.inf)


def test_summary_is_valid_json_without_agents():
    s = summary([np.zeros((0, 7)), np.zeros((0, 7))], HORIZONS)
    text = json.dumps(s, allow_nan=False)  # no NaN / Infinity in the effect file
    assert json.loads(text)["agent_branches"] == 0 and s["mean_m"] == [None, None, None]


def test_simulate_params_overrides_and_names():
    p = copy.deepcopy(BASE)
    p["datasets"]["europvi"]["source"] = "real"
    out = dose.simulate_params(p, 2.0)
    sim = out["simulate"]["europvi"]
    assert sim["social_force"]["ego_reaction_gain"] == 2.0 and sim["sensors"]["enabled"] is False
    assert out["datasets"]["europvi"]["source"] == "simulated"
    assert BASE["simulate"]["europvi"]["sensors"]["enabled"] is True  # the input is left as it was
    assert dose.dataset_name(2.0) == "europvi_g2.0" and dose.dataset_name(0) == "europvi_g0.0"
    assert dose.gain_of("europvi_g0.5") == 0.5 and dose.gain_of("europvi") is None
    p["dose"]["simulate"] = {"sensors.no_such_key": 1}
    with pytest.raises(ValueError, match="dose.simulate.*sensors.no_such_key"):
        dose.simulate_params(p, 1.0)
    with pytest.raises(ValueError, match="dose.gains.*>= 0"):
        dose.dataset_name(-1.0)


def test_profile_gains_render_as_the_folder_names():
    """dvc.yaml names the folders europvi_g${item.gain}: the profile's gains are floats, so DVC
    writes them as dataset_name does (an int 0 would be the folder europvi_g0)."""
    import yaml
    gains = yaml.safe_load((REPO / "profiles" / "dose.yaml").read_text())["dose.gains"]
    assert gains and all(isinstance(g, float) for g in gains) and 0.0 in gains and max(gains) > 1.0


def test_dose_train_section_gives_the_dose_runs_their_own_seeds():
    """dvc.yaml's dose_train stages pass --train-section dose.train: params train overridden by it (the dose
    profile: 5 seeds), the default run's train untouched; a missing section or an unknown key is an error."""
    import yaml

    from pvi.params import with_train_section

    params = copy.deepcopy(BASE)
    assert with_train_section(params, "dose.train")["train"] == params["train"]  # params.yaml: no override
    assert with_train_section(params, None) is params
    profile = yaml.safe_load((REPO / "profiles" / "dose.yaml").read_text())
    params["dose"]["train"] = {"seeds": profile["dose.train.seeds"]}
    out = with_train_section(params, "dose.train")
    assert out["train"]["seeds"] == [0, 1, 2, 3, 4] and BASE["train"]["seeds"] == [0, 1, 2]
    assert {k: v for k, v in out["train"].items() if k != "seeds"} == {k: v for k, v in BASE["train"].items() if k != "seeds"}
    stage = yaml.safe_load((REPO / "dvc.yaml").read_text())["stages"]["dose_train"]
    assert "--train-section dose.train" in stage["cmd"] and "dose.train" in stage["params"]
    with pytest.raises(KeyError, match="dose.nothing missing"):
        with_train_section(params, "dose.nothing")
    params["dose"]["train"] = {"seed": [0]}
    with pytest.raises(ValueError, match="dose.train overrides seed, not keys of train"):
        with_train_section(params, "dose.train")


def test_agent_effects_are_per_agent_at_the_asked_frames(jobs):
    """agent_effects: a branch at each asked frame where 3 s remain, the agents' positions there as the
    simulate stage has them (its true boxes, before annotation noise), effects exactly 0 at gain 0 and
    the same numbers as sequence_effects' effect column at the same branch."""
    from pvi.sim.counterfactual import agent_effects
    from pvi.sim.generate import simulate_job

    job = jobs[1.0][0]
    log = simulate_job(job)
    nf = log.n_frames
    asked = [0, 5, 12, nf - 1]  # the last frame has no 3 s left
    out = agent_effects(job, asked)
    assert [f for f, _, _ in out] == [f for f in asked if f + 30 < nf]  # 10 Hz, one engine step per frame
    truth = log.meta["truth"]["center"]  # (F, moving candidates, 3): the agents first
    for f, xy, eff in out:
        np.testing.assert_allclose(xy, truth[f, : len(xy), :2], atol=1e-9)
        assert eff.shape == (len(xy),) and np.all(eff >= 0)
    assert any(np.any(e > 0.01) for _, _, e in out)
    rows = sequence_effects(job, [3.0], 0.5, 1e9)  # every agent of every 0.5 s branch: frames 0, 5, 10, ...
    first = next(e for f, _, e in out if f == 0)
    np.testing.assert_allclose(rows[: len(first), 1], first)
    assert all(np.all(e == 0.0) for _, _, e in agent_effects(jobs[0.0][0], asked))
