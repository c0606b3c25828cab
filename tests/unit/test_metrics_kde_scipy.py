"""KDE NLL against scipy.stats.gaussian_kde on random, strongly correlated (rotated, elongated)
sample sets of many agents and timesteps at once (issue 5, section 1: to 1e-4)."""
from __future__ import annotations

import numpy as np
import pytest
from scipy.stats import gaussian_kde

from pvi.metrics.kde import kde_log_density, kde_nll


def test_kde_matches_scipy_on_correlated_random_sets():
    rng = np.random.default_rng(2021)
    n_agents, n_steps = 7, 6
    for n in (3, 20, 50):  # (2 points in 2-D are always degenerate: see test_metrics.py)
        angle = rng.uniform(0, np.pi, size=(n_agents, n_steps))
        rot = np.stack([np.stack([np.cos(angle), -np.sin(angle)], -1), np.stack([np.sin(angle), np.cos(angle)], -1)], -2)
        scale = rng.uniform(0.05, 3.0, size=(n_agents, n_steps, 2)) * np.array([1.0, 0.1])  # 10:1 ellipses
        z = rng.normal(size=(n, n_agents, n_steps, 2)) * scale
        samples = np.einsum("atij,natj->nati", rot, z) + rng.normal(size=(n_agents, n_steps, 2)) * 5
        gt = samples.mean(axis=0) + rng.normal(size=(n_agents, n_steps, 2)) * 0.5
        ours = kde_log_density(samples, gt, log_pdf_min=-20.0)
        ref = np.array([[max(gaussian_kde(samples[:, a, t].T).logpdf(gt[a, t])[0], -20.0) for t in range(n_steps)]
                        for a in range(n_agents)])
        np.testing.assert_allclose(ours, ref, atol=1e-4)
        # NLL at horizon h: -mean over the first h steps of the clipped log-density
        np.testing.assert_allclose(kde_nll(ours, 4), -ref[:, :4].mean(axis=1), atol=1e-4)


def test_kde_at_the_published_2000_samples_matches_scipy():
    """N = 2000 (Trajectron++'s protocol; the kernel terms in float32) on a few correlated cells, to
    1e-5 (the metric's JSON precision is 1e-4)."""
    rng = np.random.default_rng(5)
    n, a, t = 2000, 2, 3
    cov = np.array([[0.5, 0.3], [0.3, 0.25]])
    samples = rng.multivariate_normal([0.0, 0.0], cov, size=(n, a, t)) + rng.normal(size=(a, t, 2))
    gt = samples.mean(axis=0) + rng.normal(size=(a, t, 2)) * 0.7
    ours = kde_log_density(samples, gt, log_pdf_min=-1e9)
    ref = np.array([[gaussian_kde(samples[:, i, j].T).logpdf(gt[i, j])[0] for j in range(t)] for i in range(a)])
    np.testing.assert_allclose(ours, ref, atol=1e-5)
    from pvi.metrics import kde

    assert n >= kde.FLOAT32_FROM_SAMPLES  # this test covers the float32 path


def test_kde_far_ground_truth_uses_the_shifted_log_sum_exp():
    """Every kernel term underflows (ground truth ~100 kernel widths away): the float64 sum is 0,
    the max-shifted log-sum-exp still gives scipy's (finite) log-density."""
    rng = np.random.default_rng(9)
    samples = rng.normal(size=(50, 1, 1, 2)) * 0.01
    gt = np.full((1, 1, 2), 1.0)
    ours = kde_log_density(samples, gt, log_pdf_min=-1e12)
    ref = gaussian_kde(samples[:, 0, 0].T).logpdf(gt[0, 0])[0]
    assert np.isfinite(ours[0, 0]) and ours[0, 0] < -745  # below where exp underflows
    np.testing.assert_allclose(ours[0, 0], ref, rtol=1e-9)
    assert kde_log_density(samples, gt, log_pdf_min=-20.0)[0, 0] == -20.0


def test_kde_chunking_does_not_change_a_bit():
    """The cell chunks bound memory; each cell's value does not depend on them."""
    rng = np.random.default_rng(3)
    samples = rng.normal(size=(40, 6, 5, 2)) * rng.uniform(0.1, 2.0, size=(1, 6, 5, 2))
    gt = rng.normal(size=(6, 5, 2))
    whole = kde_log_density(samples, gt, log_pdf_min=-20.0)
    for chunk in (1, 40, 41, 999):  # 1, 40, 41: the smallest chunks (2 cells); 999: 24 cells per chunk
        assert np.array_equal(kde_log_density(samples, gt, log_pdf_min=-20.0, chunk_elements=chunk), whole)
    # a lone cell (padded to a chunk of two), and an odd number of cells (a last chunk of one)
    assert np.array_equal(kde_log_density(samples[:, :1, :1], gt[:1, :1], log_pdf_min=-20.0), whole[:1, :1])
    assert np.array_equal(kde_log_density(samples[:, :1], gt[:1], log_pdf_min=-20.0, chunk_elements=80), whole[:1])


def test_kde_chunking_does_not_change_a_bit_over_several_sample_blocks():
    """More samples than one block (kde.ROW_BLOCK) on both paths (float64 below
    FLOAT32_FROM_SAMPLES, float32 from it): the blocks of cells change, each cell's value does not."""
    from pvi.metrics import kde

    rng = np.random.default_rng(4)
    for n in (2 * kde.ROW_BLOCK + 7, kde.FLOAT32_FROM_SAMPLES + 45):
        samples = rng.normal(size=(n, 7, 5, 2)) * rng.uniform(0.1, 2.0, size=(1, 7, 5, 2))
        gt = rng.normal(size=(7, 5, 2))
        whole = kde_log_density(samples, gt, log_pdf_min=-20.0)
        for chunk in (1, 3 * kde.ROW_BLOCK, 10_000):  # 2 cells, 3 cells, every cell in one block
            assert np.array_equal(kde_log_density(samples, gt, log_pdf_min=-20.0, chunk_elements=chunk), whole)
        ref = np.array([[max(gaussian_kde(samples[:, a, t].T).logpdf(gt[a, t])[0], -20.0) for t in range(5)]
                        for a in range(7)])
        np.testing.assert_allclose(whole, ref, atol=1e-5)


def test_kde_float32_terms_below_the_smallest_normal_float_are_recomputed_exactly():
    """A narrow kernel (samples spread 1e-21 m) and the ground truth so far out that the largest
    kernel term is exp(-95), below the smallest normal float32 (exp(-87.3), where float32 keeps few
    bits or none), yet the log-density is far above the clip (the tiny kernel's normaliser is
    ~e^91). It must still be scipy's."""
    from pvi.metrics import kde

    rng = np.random.default_rng(11)
    n = kde.FLOAT32_FROM_SAMPLES + 44
    samples = rng.normal(size=(n, 1, 2, 2)) * 1e-21
    gt = np.empty((1, 2, 2))
    for t, (axis, q_min) in enumerate(((0, 95.0), (1, 100.0))):
        cell = samples[:, 0, t]
        kernel_var = np.cov(cell.T)[axis, axis] * n ** (-1 / 3)  # Scott's factor squared
        gt[0, t] = cell.mean(axis=0)
        gt[0, t, axis] = cell[:, axis].max() + np.sqrt(2 * q_min * kernel_var)  # nearest term ~exp(-q_min)
    ours = kde_log_density(samples, gt, log_pdf_min=-20.0)
    ref = np.array([gaussian_kde(samples[:, 0, t].T).logpdf(gt[0, t])[0] for t in range(2)])
    assert (ref > -15).all()  # above the clip
    np.testing.assert_allclose(ours[0], ref, atol=1e-6)


FLOOR = 0.01


def test_identical_samples_get_the_bandwidth_floor_not_nan():
    """A deterministic model's N identical samples: the moment covariance is round-off (possibly
    negative, which gave NaN: 297 of 400 such sets at 30 m offsets); with the floor the kernel is
    floor^2 I around the sample, a known Gaussian log-density (clipped at -20)."""
    rng = np.random.default_rng(0)
    for n in (50, 2000):
        p = rng.normal(0, 30, (1, 40, 12, 2))
        samples = np.repeat(p, n, axis=0)
        gt = p[0] + rng.normal(0, 0.02, (40, 12, 2))
        got = kde_log_density(samples, gt, -20.0, bandwidth_floor_m=FLOOR)
        d2 = ((gt - p[0]) ** 2).sum(-1)
        want = np.maximum(-np.log(2 * np.pi * FLOOR ** 2) - d2 / (2 * FLOOR ** 2), -20.0)
        assert np.isfinite(got).all()
        np.testing.assert_allclose(got, want, rtol=1e-4, atol=1e-4)


def test_collinear_samples_keep_their_spread_along_the_line():
    """Samples on a line: along it the kernel keeps scipy's variance, across it the floor."""
    from scipy.stats import multivariate_normal

    n = 50
    samples = np.zeros((n, 1, 1, 2))
    samples[:, 0, 0, 0] = np.linspace(0.0, 1.0, n)
    gt = np.array([[[0.5, 0.003]]])
    got = kde_log_density(samples, gt, -20.0, bandwidth_floor_m=FLOOR)[0, 0]
    kxx = np.var(samples[:, 0, 0, 0], ddof=1) * n ** (-2 / 6)  # Scott's factor squared, d = 2
    cov = np.diag([kxx + FLOOR ** 2, FLOOR ** 2])
    want = np.log(np.mean([multivariate_normal(samples[i, 0, 0], cov).pdf(gt[0, 0]) for i in range(n)]))
    assert got == pytest.approx(want, abs=1e-9)


def test_the_floor_does_not_change_a_wide_sample_set():
    rng = np.random.default_rng(1)
    samples = rng.normal(0, 0.5, (300, 7, 6, 2))
    gt = rng.normal(0, 0.5, (7, 6, 2))
    assert np.array_equal(kde_log_density(samples, gt, -20.0, bandwidth_floor_m=FLOOR),
                          kde_log_density(samples, gt, -20.0))
