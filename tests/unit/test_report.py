"""Report tables (Markdown / CSV / LaTeX) from a hand-made long results table and metrics-JSON
checks.  Reading from MLflow: test_train.py and test_report_paper.py (which also tests Table 1)."""
from __future__ import annotations

import json
import math

import pandas as pd
import pytest

from pvi.report.results import RESULT_COLUMNS, read_metrics_json
from pvi.report.tables import (
    column_label, results_table, results_to_latex, to_markdown, value_columns, write_results,
)

HORIZONS = [1.0, 2.0, 3.0]
META = ["in_domain", "", "leak_free", "unknown", "d", 0]  # experiment .. seed


def _long() -> pd.DataFrame:
    rows = []
    for ds, base in (("europvi", 1.0), ("nuscenes", 2.0)):
        for run, method, off in (("cv", "cv", 0.0), ("cv_sampled", "cv_sampled", 0.5)):
            for m, mult in (("ade", 0.1), ("fde", 0.2)):
                for h in HORIZONS:
                    rows.append([ds, run, method, "false", "false", "none", f"test/{m}_{h:g}s_n20",
                                 base + off + mult * h, f"id-{ds}-{run}", *META, f"in_domain:{ds}>{ds}/{run}", "",
                                 0.01 * h, 3])
            rows.append([ds, run, method, "false", "false", "none", "test/fde_3s_n3", 99.0, f"id-{ds}-{run}", *META,
                         f"in_domain:{ds}>{ds}/{run}", "", 0.5, 3])
    long = pd.DataFrame(rows, columns=RESULT_COLUMNS)
    # nuscenes/cv_sampled lacks its 2 s ADE: shown as n/a
    return long[~((long["dataset"] == "nuscenes") & (long["run"] == "cv_sampled") & (long["metric"] == "test/ade_2s_n20"))]


def test_results_table_places_each_value():
    wide = results_table(_long(), ["cv_sampled", "cv"], HORIZONS, 20)
    assert wide["run"].tolist() == ["cv_sampled", "cv"]  # params order, not alphabetical
    assert list(wide.columns[:4]) == ["run", "method", "pp", "pv"]
    assert len(value_columns(wide)) == 2 * 2 * 3 and list(wide.columns[4:16]) == value_columns(wide)
    assert wide.columns[16:].tolist() == [f"sd:{c}" for c in value_columns(wide)] + ["sanity:europvi", "sanity:nuscenes"]
    assert wide.at[1, "europvi/fde_3s_n20"] == pytest.approx(1.0 + 0.6)
    assert wide.at[1, "sd:europvi/fde_3s_n20"] == pytest.approx(0.03)  # the spread over seeds
    assert wide.at[1, "sanity:europvi"] == ""
    assert wide.at[0, "nuscenes/ade_1s_n20"] == pytest.approx(2.5 + 0.1)
    assert math.isnan(wide.at[0, "nuscenes/ade_2s_n20"])
    assert "europvi/fde_3s_n3" not in wide.columns  # only the N of the table


def test_markdown_and_latex_text():
    wide = results_table(_long(), ["cv", "cv_sampled"], HORIZONS, 20)
    md = to_markdown(wide.iloc[:, :6], ["Run", "Method", "P-P", "P-V", column_label("europvi/ade_1s_n20"), "x"])
    lines = md.splitlines()
    assert lines[0] == "| Run | Method | P-P | P-V | europvi ADE 1s | x |"
    assert lines[1] == "|---|---|---|---|---|---|"
    assert lines[2] == "| cv | cv | false | false | 1.10 | 1.20 |"
    tex = results_to_latex(wide, HORIZONS, 20)
    assert tex.startswith(r"\begin{tabular}{l" + "c" * 15 + "}")
    assert r"\multicolumn{6}{c}{europvi (Best of $N\!=\!20$)}" in tex and r"\multicolumn{6}{c}{nuscenes" in tex
    assert r"cv\_sampled & cv\_sampled & false & false & 1.60 & 1.70 & 1.80" in tex
    assert r"n/a" in tex and tex.rstrip().endswith(r"\end{tabular}")


def test_write_results_is_deterministic(tmp_path):
    wide = results_table(_long(), ["cv", "cv_sampled"], HORIZONS, 20)
    paths = write_results(wide, tmp_path / "a", HORIZONS, 20)
    write_results(wide, tmp_path / "b", HORIZONS, 20)
    assert [p.name for p in paths] == ["results.md", "results.csv", "results.tex"]
    for p in paths:
        assert p.read_bytes() == (tmp_path / "b" / p.name).read_bytes()
    csv = pd.read_csv(paths[1])
    assert csv.at[0, "europvi/fde_1s_n20"] == pytest.approx(1.2)
    assert "Best of N=20 ADE / FDE (m) on the test split at t+1, 2, 3 s, mean±sd over seeds" in paths[0].read_text()
    assert "| cv | cv | false | false | 1.10±0.01 | 1.20±0.02 | 1.30±0.03 |" in paths[0].read_text()


def test_rows_that_do_not_beat_sampled_cv_are_marked(tmp_path):
    wide = results_table(_long(), ["cv", "cv_sampled"], HORIZONS, 20, flags={("nuscenes", "cv_sampled"): "worse"})
    assert wide.at[1, "sanity:nuscenes"] == "worse" and wide.at[1, "sanity:europvi"] == ""
    md, _, tex = write_results(wide, tmp_path, HORIZONS, 20)
    row = next(line for line in md.read_text().splitlines() if line.startswith("| cv_sampled"))
    cells = row.split(" | ")
    assert all(c.endswith("†") for c in cells[-6:-1]) and cells[-1].endswith("† |")  # the nuScenes cells only
    assert not any(c.endswith("†") for c in cells[4:10])
    assert "† = does not beat sampled constant velocity" in md.read_text()
    assert r"$^\dagger$" in tex.read_text()


def test_metrics_json_errors_name_the_file(tmp_path):
    bad = tmp_path / "cv.json"
    bad.write_text("{not json")
    with pytest.raises(ValueError, match=r"cv.json: not valid JSON"):
        read_metrics_json(bad)
    bad.write_text(json.dumps({"test/fde_3s_n20": 1.0, "data_hash": "abc"}))
    with pytest.raises(ValueError, match=r"cv.json: field 'params_hash' missing"):
        read_metrics_json(bad)
