"""KDE NLL against scipy.stats.gaussian_kde on random, strongly correlated (rotated, elongated)
sample sets of many agents and timesteps at once (issue 5, section 1: to 1e-4)."""
from __future__ import annotations

import numpy as np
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
