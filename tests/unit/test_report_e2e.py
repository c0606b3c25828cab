"""The report stage end to end: the session's `dvc repro` of the mini profile in a temporary copy
(tests/conftest.py, fixture ``mini_run_session``), checked through its outputs: REPORT.md, the
paper tables, the figures and `dvc plots show`."""
from __future__ import annotations

import json
import re

import pandas as pd
import pytest
import yaml

from pvi.report.paper import table_keys

pytestmark = pytest.mark.slow

VERDICT = re.compile(r"\| \*\*(holds|does not hold|inconclusive|not evaluated)(?: \(missing runs: [^*]+\))?\*\* \|")


def test_report_md_says_data_protocol_and_a_verdict_per_claim(mini_run_session):
    work = mini_run_session.work
    text = (work / "reports/REPORT.md").read_text()
    params = yaml.safe_load((work / "params.yaml").read_text())
    for ds in params["datasets"]:
        assert f"- **{ds}**: simulated by the built-in simulator" in text
    assert f"- Protocol `{params['protocol']}`" in text
    claims = text.split("## Claims of the paper, checked")[1].split("##")[0]
    rows = [line for line in claims.splitlines() if line.startswith("| ") and not line.startswith("| Claim")]
    assert len(rows) == 6 and all(VERDICT.search(r) for r in rows), rows
    # the mini profile trains no Trajectron++ / Joint-beta-cVAE: that claim names the missing runs
    jb = next(r for r in rows if r.startswith("| Joint-beta-cVAE beats Trajectron++"))
    if not any(v["method"] == "joint_beta_cvae" for v in params["runs"].values()):
        assert "not evaluated (missing runs: in_domain:europvi/joint_beta_cvae(pp=true,pv=true,visual=none)" in jb
    assert "## leak_free vs paper protocol" in text
    first = text.split("## Sanity")[0]  # the first screen: data, protocol, budget, seeds, intervals, verdicts
    for row in ("| Data |", "| Protocol |", "| Budget |", "| Code |", "| Seeds |", "| Intervals |", "### Verdicts", "**Sanity**"):
        assert row in first, row
    assert "distinct trainings (seeds) stopped on the plateau" in first and f"| Seeds | {len(params['train']['seeds'])} per learned run" in first


def test_tables_match_the_mlflow_numbers_of_the_metrics_json(mini_run_session):
    work = mini_run_session.work
    tables = work / "reports/tables"
    for key in ["table1", *table_keys()]:
        for ext in ("md", "tex", "csv"):
            assert (tables / f"{key}.{ext}").stat().st_size > 0, (key, ext)
    t3 = pd.read_csv(tables / "table3.csv")
    cv = t3[t3["run"] == "cv"].iloc[0]
    metrics = json.loads((work / "reports/metrics/europvi/cv.json").read_text())
    assert cv["fde_3s_n20"] == pytest.approx(metrics["test/fde_3s_n20"], abs=1e-4)
    assert cv["label"] == "cv (not in paper)"
    assert "| cv (not in paper) | cv | -- | -- |" in (tables / "table3.md").read_text()


def test_figures_and_dvc_plots(mini_run_session):
    work = mini_run_session.work
    for name in ("error_vs_distance", "kinematics", "qualitative", "training_curves"):
        png = work / f"reports/figures/report/{name}.png"
        assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and png.stat().st_size > 1000, name
    evd = pd.read_csv(work / "reports/plots/error_vs_distance.csv")
    assert evd.columns[:2].tolist() == ["distance_m", "bin"]
    curves = sorted((work / "reports/plots/training").glob("*.csv"))
    assert curves and all(pd.read_csv(c).columns.tolist() == ["step", "train_loss", "select_metric"] for c in curves)
    seeds = yaml.safe_load((work / "params.yaml").read_text())["train"]["seeds"]
    assert {c.stem.rsplit("_seed", 1)[1] for c in curves} == {str(s) for s in seeds}  # a curve per seed
    import mini_run  # tests/mini_run.py (on sys.path through tests/conftest.py)

    mini_run.run(["dvc", "plots", "show", "-o", str(work / "dvc_plots")], work, mini_run_session.env)
    html = (work / "dvc_plots/index.html").read_text()
    # dvc draws one plot per curve file with data (runs without training, cv / cv_sampled, have none)
    with_data = [c for c in curves if len(pd.read_csv(c))]
    assert html.count("Training curves (train loss, selection val FDE) per run") == len(with_data)
    assert "vegaEmbed('#error_vs_distance'" in html
    if len(evd):  # runs of Joint-beta-cVAE / beta-cVAE exist (not in the plain mini profile): a drawn plot
        assert "Fig. 6 -- Best-of-20 FDE at 3 s vs closest approach to the ego" in html
