"""The evaluate stage's pieces for seeds and the KDE NLL pass: hand-computed batches of whole windows,
the seeded NLL subset, the per-seed mean / spread of the metrics JSON, and per-target NLL only inside
the subset."""
from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

from pvi.data.features import SOURCE_ROW
from pvi.models import build_model
from pvi.train.evaluation import EvaluateConfig, combine_seeds, evaluate_targets, nll_windows, target_batches
from synth_windows import straight_windows


def _windows_with_targets(counts: list[int]):
    """Windows whose target counts are ``counts`` (each window also has its ego row)."""
    w = straight_windows(n_windows=len(counts), agents_per_window=max(counts), seed=1)
    per = max(counts) + 1
    is_target = np.zeros(w.n_agents, dtype=bool)
    for i, c in enumerate(counts):
        is_target[i * per + 1: i * per + 1 + c] = True
    w.is_target = is_target
    return w


def test_target_batches_keep_windows_whole_hand_computed():
    w = _windows_with_targets([2, 0, 3, 4, 1])
    ids = np.arange(5)
    assert [b.tolist() for b in target_batches(w, ids, 4)] == [[0], [2], [3], [4]]
    assert [b.tolist() for b in target_batches(w, ids, 6)] == [[0, 2], [3, 4]]
    assert [b.tolist() for b in target_batches(w, ids, 1)] == [[0], [2], [3], [4]]  # a window with more is alone
    assert [b.tolist() for b in target_batches(w, np.array([3, 0]), 100)] == [[3, 0]]


def _ecfg(**kw) -> EvaluateConfig:
    base = dict(n_samples=[5, 2], horizons_s=[1.0, 3.0], best_of="agent", nll_n_samples=30, nll_max_windows=None,
                nll_batch_targets=4, nll_log_pdf_min=-20.0, distance_bins_m=[0, 5], batch_size=2, device="cpu")
    return EvaluateConfig(**{**base, **kw})


def test_nll_subset_is_seeded_and_shared():
    w = straight_windows(n_windows=9)
    assert nll_windows(w, _ecfg(), seed=1).tolist() == list(range(9))
    sub = nll_windows(w, _ecfg(nll_max_windows=4), seed=1)
    assert len(sub) == 4 and (np.diff(sub) > 0).all()
    np.testing.assert_array_equal(sub, nll_windows(w, _ecfg(nll_max_windows=4), seed=1))  # every run: the same
    assert not np.array_equal(sub, nll_windows(w, _ecfg(nll_max_windows=4), seed=2))


def test_combine_seeds_mean_spread_and_counts():
    out = combine_seeds({0: {"test/a": 1.0, "test/n_targets": 5}, 1: {"test/a": 2.0, "test/n_targets": 5}})
    assert out["test/a"] == 1.5 and out["test/n_targets"] == 5
    assert out["seed_std"] == {"test/a": pytest.approx(0.7071, abs=1e-4)}
    assert "seed_std" not in combine_seeds({3: {"test/a": 1.0, "test/n_targets": 5}})
    with pytest.raises(ValueError, match="test/n_targets: differs between seeds"):
        combine_seeds({0: {"test/n_targets": 5}, 1: {"test/n_targets": 6}})


def test_nll_only_inside_the_subset_and_best_of_n_everywhere():
    w = straight_windows(n_windows=6, seed=4)
    w.agents[SOURCE_ROW] = np.arange(w.n_agents)
    model = build_model("cv_sampled", {"speed_sigma": 0.2, "heading_sigma_rad": 0.2, "min_speed_mps": 0.3}, False, False)
    ecfg = _ecfg(nll_max_windows=2)
    subset = nll_windows(w, ecfg, seed=0)
    values = evaluate_targets(model, w, "leak_free", ecfg, seed=7, device="cpu", nll_ids=subset)
    window_of_target = w.agents["window"].to_numpy()[w.is_target]
    inside = np.isin(window_of_target, subset)
    assert np.isfinite(values["nll_3s"][inside]).all() and np.isnan(values["nll_3s"][~inside]).all()
    assert np.isfinite(values["fde_3s_n5"]).all() and (values["fde_3s_n5"] <= values["fde_3s_n2"]).all()
    again = evaluate_targets(model, w, "leak_free", ecfg, seed=7, device="cpu", nll_ids=subset)
    assert all(np.array_equal(values[k], again[k], equal_nan=True) for k in values)  # seeded
    other = evaluate_targets(model, w, "leak_free", ecfg, seed=8, device="cpu", nll_ids=subset)
    assert not np.array_equal(values["fde_3s_n5"], other["fde_3s_n5"])  # another seed, other samples
    assert isinstance(pd.Series(values["nll_1s"]).dropna().iloc[0], float)
