"""KDE NLL as in Trajectron++ (``compute_kde_nll`` of its evaluation code), vectorised.

Per agent and future timestep, a Gaussian KDE is fitted to the N samples of that timestep
(``scipy.stats.gaussian_kde``: kernel covariance = sample covariance (ddof=1) times Scott's factor
squared, factor = N^(-1/(d+4)) with d = 2); the log-density of the ground truth is clipped below
at ``log_pdf_min`` (-20 in Trajectron++), averaged over the timesteps up to the horizon and negated;
the reported number is the mean over agents.

Departure: Trajectron++ returns NaN when a sample set is degenerate (singular covariance, e.g. a
deterministic model whose N samples are identical, or samples on a line).  Here a degenerate set
gives the clip value: log-density = ``log_pdf_min``, so a deterministic model scores NLL
``-log_pdf_min`` (20).  Degenerate means det(cov) <= SINGULAR_RTOL * trace(cov)^2 (det/trace^2 is
scale free and at most 1/4; 1e-10 is an axis ratio of about 1e-5).
"""
from __future__ import annotations

import numpy as np
from scipy.special import logsumexp

SINGULAR_RTOL = 1e-10
_DIM = 2


def kde_log_density(samples: np.ndarray, gt: np.ndarray, log_pdf_min: float) -> np.ndarray:
    """(A, T) clipped log-density of ``gt`` (A, T, 2) under the KDE of ``samples`` (N, A, T, 2)."""
    x = np.asarray(samples, dtype=np.float64)  # (N, A, T, 2)
    y = np.asarray(gt, dtype=np.float64)  # (A, T, 2)
    n = x.shape[0]
    if n < 2:
        raise ValueError(f"KDE NLL needs at least 2 samples, got {n}")
    centred = x - x.mean(axis=0)  # (N, A, T, 2)
    cov = np.einsum("natI,natJ->atIJ", centred, centred) / (n - 1)  # (A, T, 2, 2)
    factor2 = n ** (-2.0 / (_DIM + 4))  # Scott's factor squared
    k = cov * factor2  # (A, T, 2, 2) kernel covariance
    det = k[..., 0, 0] * k[..., 1, 1] - k[..., 0, 1] * k[..., 1, 0]  # (A, T)
    trace = k[..., 0, 0] + k[..., 1, 1]  # (A, T)
    singular = ~(det > SINGULAR_RTOL * trace**2)  # (A, T), also catches trace == 0 and NaN
    safe_det = np.where(singular, 1.0, det)  # (A, T)
    d = y[None] - x  # (N, A, T, 2)
    maha = (
        d[..., 0] ** 2 * k[..., 1, 1] - 2.0 * d[..., 0] * d[..., 1] * k[..., 0, 1] + d[..., 1] ** 2 * k[..., 0, 0]
    ) / safe_det  # (N, A, T)
    log_norm = -np.log(n) - 0.5 * _DIM * np.log(2 * np.pi) - 0.5 * np.log(safe_det)  # (A, T)
    logpdf = logsumexp(-0.5 * maha, axis=0) + log_norm  # (A, T)
    logpdf = np.where(singular, log_pdf_min, logpdf)
    return np.maximum(logpdf, log_pdf_min)  # (A, T)


def kde_nll(log_density: np.ndarray, steps: int) -> np.ndarray:
    """(A,) NLL at horizon ``steps`` from ``kde_log_density`` (A, T): -mean over steps 1..h."""
    return -log_density[:, :steps].mean(axis=1)
