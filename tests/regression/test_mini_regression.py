"""CI regression check: the session's mini `dvc repro` against tests/regression/mini_baseline.json.

Fails when any metric of reports/metrics/**.json moves either way (worse, or better: a leak makes
errors drop) beyond the tolerance of tolerances.yaml, when a count or a statistic of
reports/dataset_stats.json drifts, or when a baseline metric is missing; the message names metric,
baseline, new value, direction and tolerance, and says how to rebaseline on purpose (`make
baseline`; README / docs "Regression check").
"""
from __future__ import annotations

import json
import warnings

import pytest

from regression.compare import BASELINE, REBASELINE, compare, diff_lines, load_tolerances



@pytest.mark.slow
def test_mini_run_matches_baseline(mini_run_session):
    baseline = json.loads(BASELINE.read_text())
    assert baseline["metrics"] and baseline["stats"] and baseline.get("report"), \
        f"{BASELINE}: empty baseline or no report section (run `make baseline`)"
    failures, notes = compare(baseline, mini_run_session.snapshot, load_tolerances())
    if notes:
        warnings.warn(f"{len(notes)} values not in {BASELINE.name} (run `make baseline`): {notes[:5]}")
    assert not failures, f"{len(failures)} moves against {BASELINE}:\n" + "\n".join(failures) + "\n" + REBASELINE


def test_compare_flags_a_worse_metric_and_a_drifting_statistic():
    """The check can fail: hand-made baseline / new values around the tolerance."""
    tol = {"metrics": {"abs": 1e-3, "rel": 0.0, "count_suffix": "n_targets"}, "stats": {"abs": 0.0, "rel": 0.01}}
    base = {"metrics": {"a.json:test/fde_3s_n20": 1.0, "a.json:test/ade_1s_n3": 1.0, "a.json:test/n_targets": 5,
                        "a.json:test/nll_2s": 2.0},
            "stats": {"europvi.tracks": 100.0, "nuscenes.speed": 1.0}}
    new = {"metrics": {"a.json:test/fde_3s_n20": 1.0011, "a.json:test/ade_1s_n3": 0.9995, "a.json:test/n_targets": 6,
                       "b.json:test/fde_3s_n20": 9.0},
           "stats": {"europvi.tracks": 101.5, "nuscenes.speed": 0.995}}
    failures, notes = compare(base, new, tol)
    text = "\n".join(failures)
    assert "metric a.json:test/fde_3s_n20: baseline 1.0, new 1.0011 (worse by 0.0011)" in text and "tolerance 0.001" in text
    assert "ade_1s_n3" not in text  # better, but within the tolerance: passes
    assert "n_targets: baseline 5, new 6" in text
    assert "nll_2s: in the baseline (2.0) but missing" in text
    assert "statistic europvi.tracks: baseline 100.0, new 101.5" in text and "tolerance 1 " in text
    assert "nuscenes.speed" not in text  # drift 0.005 < 1 % of 1.0
    assert len(failures) == 4
    assert notes == ["metrics b.json:test/fde_3s_n20: new (9.0), not in the baseline"]
    assert diff_lines(base, new)[0] == "~ metrics a.json:test/ade_1s_n3: 1.0 -> 0.9995"


def test_an_improvement_beyond_the_tolerance_fails_and_says_how_to_rebaseline():
    """A future leak makes errors DROP: an improvement beyond the tolerance is a failure too."""
    tol = {"metrics": {"abs": 2e-4, "rel": 1e-3, "count_suffix": "n_targets"}, "stats": {"abs": 2e-4, "rel": 1e-3}}
    base = {"metrics": {"europvi/jbcvae_pppv.json:test/fde_3s_n20": 0.7700}, "stats": {}}
    leak = {"metrics": {"europvi/jbcvae_pppv.json:test/fde_3s_n20": 0.5100}, "stats": {}}
    failures, _ = compare(base, leak, tol)
    assert failures == ["metric europvi/jbcvae_pppv.json:test/fde_3s_n20: baseline 0.77, new 0.51 "
                        "(better by 0.26: an unexplained improvement), tolerance 0.00077 = max(abs 0.0002, rel 0.001 x |baseline|)"]
    assert "`make baseline`" in REBASELINE and "mini_baseline.json" in REBASELINE
    within = {"metrics": {"europvi/jbcvae_pppv.json:test/fde_3s_n20": 0.7695}, "stats": {}}
    assert compare(base, within, tol) == ([], [])  # 0.0005 < 0.00077


@pytest.mark.slow
def test_mini_profile_tells_cvae_from_beta_cvae(mini_run_session):
    """The KL weights of cvae (1 / pred_len: 1/30 on Euro-PVI, 1/6 on nuScenes) and beta_cvae (0.1)
    must reach the models: the two runs differ on every dataset (losing the weight makes them
    identical), and beyond the tolerance on at least one (after the mini run's 4 steps the 3x
    apart Euro-PVI weights move FDE by ~3e-4 only; the weights themselves: test_models_cvae.py)."""
    snap, tol = mini_run_session.snapshot["metrics"], load_tolerances()["metrics"]
    gaps = {}
    for ds in ("europvi", "nuscenes"):
        a, b = (snap[f"{ds}/{run}.json:test/fde_3s_n20"] for run in ("cvae", "beta_cvae"))
        assert a != b, (ds, a, b)
        gaps[ds] = abs(a - b) / max(tol["abs"], tol["rel"] * abs(a))
    assert max(gaps.values()) > 1, gaps


def test_nan_and_report_values_fail():
    """NaN fails (abs(nan - b) > tol is False, so it used to pass), in the baseline too; the report's
    verdicts must be equal and its bounds move within the tolerance, either way."""
    tol = {"metrics": {"abs": 1e-3, "rel": 0.0, "count_suffix": "n_targets"}, "stats": {"abs": 1e-3, "rel": 0.0},
           "report": {"abs": 1e-3, "rel": 0.0}}
    base = {"metrics": {"a.json:test/nll_1s": 1.0, "a.json:test/nll_2s": float("nan")}, "stats": {"s": 1.0},
            "report": {"claims.k.verdict": "holds", "claims.k.parts.p.lo": -0.05, "claims.k.parts.p.hi": None,
                       "sanity.g.estimate": 0.1}}
    new = {"metrics": {"a.json:test/nll_1s": float("nan"), "a.json:test/nll_2s": 2.0}, "stats": {"s": float("nan")},
           "report": {"claims.k.verdict": "inconclusive", "claims.k.parts.p.lo": -0.0489, "claims.k.parts.p.hi": 0.3,
                      "sanity.g.estimate": 0.1005}}
    failures, _ = compare(base, new, tol)
    text = "\n".join(failures)
    assert "metrics a.json:test/nll_1s: baseline 1.0, new nan (not a finite number" in text
    assert "metrics a.json:test/nll_2s: baseline nan, new 2.0 (not a finite number" in text
    assert "stats s: baseline 1.0, new nan" in text
    assert "report claims.k.verdict: baseline 'holds', new 'inconclusive' (must be equal)" in text
    assert "report claims.k.parts.p.lo: baseline -0.05, new -0.0489 (drift +0.0011)" in text
    assert "report claims.k.parts.p.hi: baseline None, new 0.3 (must be equal)" in text
    assert "sanity.g.estimate" not in text and len(failures) == 6
