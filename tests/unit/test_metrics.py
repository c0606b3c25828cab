"""Hand-computed cases for pvi.metrics (ADE/FDE, Best-of-N, scene-joint minimum, KDE NLL, breakdowns)."""
from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.stats import gaussian_kde

from pvi.data.schema import CLASS_ID
from pvi.metrics import (
    ade_fde, approach_bins, best_of_n, distances, horizon_steps, kde_log_density, kde_nll, summarize,
)
from pvi.metrics.displacement import whole_steps

PED, BIKE = CLASS_ID["ped"], CLASS_ID["bike"]


# -- horizons ----------------------------------------------------------------------------------
def test_horizon_steps_converts_seconds_with_dt():
    assert horizon_steps([1.0, 2.0, 3.0], 0.1, 30) == [10, 20, 30]
    assert horizon_steps([1.0, 2.0, 3.0], 0.5, 6) == [2, 4, 6]
    assert horizon_steps([0.5], 0.5, 6) == [1]


def test_whole_steps_known_answers():
    """The one whole-steps rule of horizons and extract lengths: k >= 1 within the tolerance, else None."""
    assert whole_steps(3.0, 0.1) == 30
    assert whole_steps(3.0, 0.499896, 0.01) == 6      # a real nuScenes keyframe period: 6.0012 steps
    assert whole_steps(3.0, 0.499896) is None         # beyond the default 1e-3 of a step
    assert whole_steps(0.5, 0.2) is None              # 2.5 steps
    assert whole_steps(0.04, 0.1, 0.45) is None       # 0.4 steps rounds to 0: not positive
    with pytest.raises(ValueError, match="dt must be positive"):
        whole_steps(1.0, 0.0)
    with pytest.raises(ValueError, match=r"must be in \[0, 0.5\)"):
        whole_steps(1.0, 0.1, 0.5)


@pytest.mark.parametrize("h, dt, pred_len, match", [
    (3.5, 0.5, 6, "3.5 s is beyond"),      # 7 steps > 6
    (3.1, 0.1, 30, "3.1 s is beyond"),
    (0.25, 0.1, 30, "0.25 s is not a positive whole number"),
    (0.0, 0.1, 30, "0 s is not a positive whole number"),
])
def test_horizon_steps_errors_name_the_horizon(h, dt, pred_len, match):
    with pytest.raises(ValueError, match=match):
        horizon_steps([1.0, h], dt, pred_len)


# -- ADE / FDE / Best-of-N -----------------------------------------------------------------------
def test_ade_fde_best_of_n_hand_computed():
    gt = np.array([[[1.0, 0.0], [2.0, 0.0]]])  # (A=1, T=2, 2)
    samples = np.array([
        [[[1.0, 0.0], [2.0, 3.0]]],  # errors 0, 3
        [[[1.0, 1.0], [2.0, 1.0]]],  # errors 1, 1
    ])  # (N=2, A=1, T=2, 2)
    dist = distances(samples, gt)
    np.testing.assert_allclose(dist[:, 0], [[0, 3], [1, 1]])
    ade, fde = ade_fde(dist, 2)
    np.testing.assert_allclose(ade[:, 0], [1.5, 1.0])
    np.testing.assert_allclose(fde[:, 0], [3.0, 1.0])
    assert best_of_n(ade)[0] == 1.0 and best_of_n(fde)[0] == 1.0
    ade1, fde1 = ade_fde(dist, 1)  # at step 1 the other sample wins
    assert best_of_n(ade1)[0] == 0.0 and best_of_n(fde1)[0] == 0.0


def test_distances_shape_mismatch_is_an_error():
    with pytest.raises(ValueError, match="do not match"):
        distances(np.zeros((2, 3, 4, 2)), np.zeros((3, 5, 2)))


def test_scene_joint_minimum_hand_computed():
    err = np.array([[1.0, 5.0, 2.0],
                    [3.0, 2.0, 4.0]])  # (N=2, A=3)
    window = np.array([7, 7, 9])  # agents 0, 1 share a window
    np.testing.assert_allclose(best_of_n(err), [1.0, 2.0, 2.0])  # per agent
    # window 7: sums 6 (sample 0) vs 5 (sample 1) -> sample 1 for both; window 9: sample 0
    np.testing.assert_allclose(best_of_n(err, window), [3.0, 2.0, 2.0])


# -- summarize: names, N prefixes, per class, closest-approach bins ------------------------------
def _offset_samples(offsets: np.ndarray, t: int = 2) -> tuple[np.ndarray, np.ndarray]:
    """Samples displaced by offsets[s, a] metres along x at every step (error = |offset|)."""
    n, a = offsets.shape
    samples = np.zeros((n, a, t, 2))
    samples[..., 0] = offsets[:, :, None]
    return samples, np.zeros((a, t, 2))


def test_summarize_hand_computed_per_class_and_bins():
    samples, gt = _offset_samples(np.array([[1.0, 2.0, 4.0], [3.0, 1.0, 5.0]]))
    cls = np.array([PED, PED, BIKE])
    m = summarize(samples, gt, cls, np.array([0, 1, 2]), dt=0.5, n_samples=[2, 1], horizons_s=[0.5, 1.0],
                  prefix="test", closest_approach=np.array([3.0, 10.0, np.nan]), distance_bins_m=[0, 5, 8])
    # best of 2 = [1, 1, 4]; first sample only = [1, 2, 4]
    assert m["test/n_targets"] == 3
    assert m["test/fde_1s_n2"] == pytest.approx(2.0) and m["test/ade_0.5s_n2"] == pytest.approx(2.0)
    assert m["test/fde_1s_n1"] == pytest.approx(7 / 3)
    assert m["test/ped/n_targets"] == 2 and m["test/ped/ade_1s_n2"] == pytest.approx(1.0)
    assert m["test/ped/fde_1s_n1"] == pytest.approx(1.5)
    assert m["test/bike/fde_1s_n2"] == pytest.approx(4.0)
    assert m["test/ca_0-5m/fde_1s_n1"] == pytest.approx(1.0)
    assert m["test/ca_ge8m/fde_1s_n1"] == pytest.approx(2.0)
    assert m["test/ca_5-8m/n_targets"] == 0 and "test/ca_5-8m/fde_1s_n1" not in m
    assert m["test/ca_unknown/n_targets"] == 1 and "test/ca_unknown/fde_1s_n1" not in m
    assert not any("nll" in k for k in m)  # no log_pdf_min given


def test_summarize_scene_option_and_bad_args():
    samples, gt = _offset_samples(np.array([[1.0, 5.0], [3.0, 2.0]]))
    args = dict(dt=0.5, n_samples=[2], horizons_s=[1.0], prefix="val")
    window = np.array([0, 0])
    assert summarize(samples, gt, np.array([PED, PED]), window, **args)["val/fde_1s_n2"] == pytest.approx(1.5)
    scene = summarize(samples, gt, np.array([PED, PED]), window, best_of="scene", **args)
    assert scene["val/fde_1s_n2"] == pytest.approx(2.5)  # sample 1 for both: (3 + 2) / 2
    with pytest.raises(ValueError, match="best_of"):
        summarize(samples, gt, np.array([PED, PED]), window, best_of="oracle", **args)
    with pytest.raises(ValueError, match=r"n_samples \[3\]"):
        summarize(samples, gt, np.array([PED, PED]), window, **{**args, "n_samples": [3]})


def test_approach_bins_cover_every_agent_once():
    ca = np.array([0.0, 4.99, 5.0, 49.0, 50.0, 1e3, np.nan, 0.5])
    bins = approach_bins(ca, [1, 5, 50])
    labels = [b[0] for b in bins]
    assert labels == ["ca_lt1m", "ca_1-5m", "ca_5-50m", "ca_ge50m", "ca_unknown"]
    member = np.stack([b[1] for b in bins])
    assert (member.sum(0) == 1).all()
    assert member[1].tolist() == [False, True, False, False, False, False, False, False]
    with pytest.raises(ValueError, match="increasing"):
        approach_bins(ca, [5, 5])


# -- KDE NLL -----------------------------------------------------------------------------------
def test_kde_matches_scipy_on_random_cases():
    rng = np.random.default_rng(7)
    for n in (3, 20):
        samples = rng.normal(size=(n, 5, 4, 2)) * rng.uniform(0.1, 2.0, size=(1, 5, 4, 2))
        gt = rng.normal(size=(5, 4, 2)) * 1.5
        ours = kde_log_density(samples, gt, log_pdf_min=-1e9)
        ref = np.array([[gaussian_kde(samples[:, a, t].T).logpdf(gt[a, t])[0] for t in range(4)] for a in range(5)])
        np.testing.assert_allclose(ours, ref, atol=1e-4)
        clipped = kde_log_density(samples, gt, log_pdf_min=-20.0)
        np.testing.assert_allclose(clipped, np.maximum(ref, -20.0), atol=1e-4)


def test_kde_hand_computed_cross():
    """4 samples (+-a, 0), (0, +-a): mean 0, cov = diag(2a^2/3) (ddof 1), Scott factor^2 = 4^(-1/3),
    so every kernel is isotropic with variance s2 and at the origin log p = -a^2/(2 s2) - log(2 pi s2)."""
    a = 1.0
    pts = np.array([[a, 0], [-a, 0], [0, a], [0, -a]])
    samples = np.zeros((4, 1, 2, 2))
    samples[:, 0, 0] = pts
    samples[:, 0, 1] = pts
    gt = np.array([[[0.0, 0.0], [1e3, 1e3]]])  # step 2 far away: clipped
    s2 = (2 * a * a / 3) * 4 ** (-1 / 3)
    expected = -a * a / (2 * s2) - math.log(2 * math.pi * s2)
    logpdf = kde_log_density(samples, gt, log_pdf_min=-20.0)
    assert logpdf[0, 0] == pytest.approx(expected, abs=1e-9)
    assert logpdf[0, 1] == -20.0
    nll = kde_nll(logpdf, 1), kde_nll(logpdf, 2)
    assert nll[0][0] == pytest.approx(-expected) and nll[1][0] == pytest.approx((20.0 - expected) / 2)


def test_kde_degenerate_sets_give_the_clip_value():
    samples = np.ones((20, 2, 3, 2))  # all equal: singular covariance
    samples[:, 1, :, 0] = np.linspace(0, 1, 20)[:, None]  # agent 1: collinear (rank 1)
    gt = np.ones((2, 3, 2))
    logpdf = kde_log_density(samples, gt, log_pdf_min=-20.0)
    assert (logpdf == -20.0).all()
    np.testing.assert_allclose(kde_nll(logpdf, 3), [20.0, 20.0])
    with pytest.raises(np.linalg.LinAlgError):  # where Trajectron++'s scipy call gives up (NaN there)
        gaussian_kde(samples[:, 1, 0].T)


def test_summarize_nll_of_a_deterministic_model_is_twenty():
    samples, gt = _offset_samples(np.array([[1.0], [1.0], [1.0]]))
    m = summarize(samples, gt, np.array([PED]), np.array([0]), dt=0.5, n_samples=[3], horizons_s=[1.0],
                  prefix="test", log_pdf_min=-20.0)
    assert m["test/nll_1s"] == 20.0 and m["test/ped/nll_1s"] == 20.0
