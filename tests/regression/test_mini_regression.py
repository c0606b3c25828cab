"""CI regression check: the session's mini `dvc repro` against tests/regression/mini_baseline.json.

Fails when any metric of reports/metrics/**.json is worse than the baseline by more than the
tolerance of tolerances.yaml, when a count or a statistic of reports/dataset_stats.json drifts, or
when a baseline metric is missing; the message names metric, baseline, new value and tolerance.
`make baseline` regenerates the baseline (README, "Regression check").
"""
from __future__ import annotations

import json
import warnings

import pytest

from regression.compare import BASELINE, compare, diff_lines, load_tolerances

pytestmark = pytest.mark.slow


def test_mini_run_matches_baseline(mini_run_session):
    baseline = json.loads(BASELINE.read_text())
    assert baseline["metrics"] and baseline["stats"], f"{BASELINE}: empty baseline (run `make baseline`)"
    failures, notes = compare(baseline, mini_run_session.snapshot, load_tolerances())
    if notes:
        warnings.warn(f"{len(notes)} values not in {BASELINE.name} (run `make baseline`): {notes[:5]}")
    assert not failures, f"{len(failures)} regressions against {BASELINE}:\n" + "\n".join(failures)


def test_compare_flags_a_worse_metric_and_a_drifting_statistic():
    """The check can fail: hand-made baseline / new values around the tolerance."""
    tol = {"metrics": {"abs": 1e-3, "rel": 0.0, "count_suffix": "n_targets"}, "stats": {"abs": 0.0, "rel": 0.01}}
    base = {"metrics": {"a.json:test/fde_3s_n20": 1.0, "a.json:test/ade_1s_n3": 1.0, "a.json:test/n_targets": 5,
                        "a.json:test/nll_2s": 2.0},
            "stats": {"europvi.tracks": 100.0, "nuscenes.speed": 1.0}}
    new = {"metrics": {"a.json:test/fde_3s_n20": 1.0011, "a.json:test/ade_1s_n3": 0.5, "a.json:test/n_targets": 6,
                       "b.json:test/fde_3s_n20": 9.0},
           "stats": {"europvi.tracks": 101.5, "nuscenes.speed": 0.995}}
    failures, notes = compare(base, new, tol)
    text = "\n".join(failures)
    assert "metric a.json:test/fde_3s_n20: baseline 1.0, new 1.0011" in text and "tolerance 0.001" in text
    assert "ade_1s_n3" not in text  # better: passes
    assert "n_targets: baseline 5, new 6" in text
    assert "nll_2s: in the baseline (2.0) but missing" in text
    assert "statistic europvi.tracks: baseline 100.0, new 101.5" in text and "tolerance 1 " in text
    assert "nuscenes.speed" not in text  # drift 0.005 < 1 % of 1.0
    assert len(failures) == 4
    assert notes == ["metrics b.json:test/fde_3s_n20: new (9.0), not in the baseline"]
    assert diff_lines(base, new)[0] == "~ metrics a.json:test/ade_1s_n3: 1.0 -> 0.5"
