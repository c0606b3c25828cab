"""Ablation runs (issue 27): a run whose tags equal a paper row's (jbcvae_pppv_egoctx: Joint-beta-cVAE
P-P+P-V without the ego's future as a loss target) is never what a paper row, claim or figure selects;
the tables with extra_runs list it under its label."""
from __future__ import annotations

import pandas as pd
import pytest

from pvi.params import load_params
from pvi.report.paper import ablations, paper_numbers, paper_table, select_run
from pvi.train.runs import RUN_SECTIONS

ABL = "jbcvae_pppv_egoctx"
JB = {"method": "joint_beta_cvae", "pp": "true", "pv": "true", "visual": "none"}


def hand_long(runs: dict[str, tuple[dict[str, str], float]]) -> pd.DataFrame:
    """A seed-aggregated in-domain long table (Euro-PVI) with one metric per run, in the given order."""
    rows = []
    for run, (tags, fde) in runs.items():
        group = f"in_domain:europvi>europvi/{run}"
        rows.append({"experiment": "in_domain", "dataset": "europvi", "group": group, "run": run, **tags,
                     "metric": "test/fde_3s_n20", "value": fde, "spread": 0.0})
    return pd.DataFrame(rows)


def test_an_ablation_run_is_never_selected_by_tags_even_when_first():
    long = hand_long({ABL: (JB, 0.40), "jbcvae_pppv": (JB, 0.51)})  # the ablation first: "first match" would take it
    assert select_run(long, JB) == "in_domain:europvi>europvi/jbcvae_pppv"
    assert select_run(hand_long({ABL: (JB, 0.40)}), JB) is None  # alone it is no paper run either
    assert select_run(long, {**JB, "run": ABL}) == f"in_domain:europvi>europvi/{ABL}"  # named: selected


def test_table3_lists_the_ablation_under_its_label():
    long = hand_long({ABL: (JB, 0.40), "jbcvae_pppv": (JB, 0.51)})
    t = paper_table(long, "table3")
    jb = t[(t["label"] == "Joint-beta-cVAE") & (t["P-V"] == "yes")].iloc[0]
    assert jb["run"] == "jbcvae_pppv" and jb["fde_3s_n20"] == pytest.approx(0.51)
    extra = t[t["run"] == ABL]
    assert extra["label"].tolist() == [ablations()[ABL]] and "not in paper" in ablations()[ABL]
    assert extra["fde_3s_n20"].tolist() == pytest.approx([0.40])
    assert (extra["P-P"].tolist(), extra["P-V"].tolist()) == (["yes"], ["yes"])


def test_every_ablation_is_a_run_and_no_two_paper_runs_share_their_tags():
    """Two runs of params with the same (method, pp, pv, visual) would make a paper row pick one by
    order: all but one of them must be ablations."""
    params = load_params()
    runs = {k: v for s in RUN_SECTIONS for k, v in (params.get(s) or {}).items()}
    assert set(ablations()) <= set(runs), set(ablations()) - set(runs)
    assert ABL in ablations() and runs[ABL]["model"]["loss_classes"] == ["ped", "bike"]
    assert "ego" in runs["jbcvae_pppv"]["model"]["loss_classes"]
    seen: dict[tuple, str] = {}
    for run, spec in runs.items():
        if run in ablations():
            continue
        tags = (spec["method"], spec["pp"], spec["pv"], spec["visual"])
        assert tags not in seen, f"runs {seen[tags]} and {run} share the tags {tags}: list one in paper_numbers.json ablations"
        seen[tags] = run
    assert "_doc" in paper_numbers()["ablations"] and "_doc" not in ablations()
