"""KDE NLL as in Trajectron++ (``compute_kde_nll`` of its evaluation code), vectorised and chunked.

Per agent and future timestep (a "cell"), a Gaussian KDE is fitted to the N samples of that
timestep (``scipy.stats.gaussian_kde``: kernel covariance = sample covariance (ddof=1) times
Scott's factor squared, factor = N^(-1/(d+4)) with d = 2); the log-density of the ground truth is
clipped below at ``log_pdf_min`` (-20 in Trajectron++), averaged over the timesteps up to the
horizon and negated; the reported number is the mean over agents.  Trajectron++ publishes it with
N = 2000 samples (params ``evaluate.nll_n_samples``).

How it is computed (same values as scipy to ~1e-13, bench/kde_nll.py; at N = 2000 tens of times
faster than Trajectron++'s scipy loop over agents and timesteps):

* cells are processed in chunks of about ``chunk_elements`` samples (N x cells per chunk), so the
  temporaries stay small (cache-sized) and memory is bounded whatever the number of agents;
* per cell (float64 throughout), the offsets d = ground truth - sample give the covariance (centred
  second moments, a batched 2 x 2 matrix product); d is whitened by the kernel's Cholesky factor
  (u = L^-1 d, so the quadratic form |u|^2 is a sum of squares, free of the cancellation that
  elongated, correlated kernels cause in a dx^2 + b dx dy + c dy^2); the log of the plain sum of
  exp(-|u|^2 / 2) is taken, and only a cell whose sum underflows to 0 (every sample further than
  ~38 kernel widths) is recomputed with the max-shifted log-sum-exp.

Departure: Trajectron++ returns NaN when a sample set is degenerate (singular covariance, e.g. a
deterministic model whose N samples are identical, or samples on a line).  Here a degenerate set
gives the clip value: log-density = ``log_pdf_min``, so a deterministic model scores NLL
``-log_pdf_min`` (20).  Degenerate means det(cov) <= SINGULAR_RTOL * trace(cov)^2 (det/trace^2 is
scale free and at most 1/4; 1e-10 is an axis ratio of about 1e-5).
"""
from __future__ import annotations

import math

import numpy as np
from scipy.special import logsumexp

SINGULAR_RTOL = 1e-10
# samples x cells per chunk: 2^17 float64 elements = 1 MB per temporary, about a core's L2 cache
CHUNK_ELEMENTS = 1 << 17
_DIM = 2


def kde_log_density(samples: np.ndarray, gt: np.ndarray, log_pdf_min: float,
                    chunk_elements: int = CHUNK_ELEMENTS) -> np.ndarray:
    """(A, T) clipped log-density of ``gt`` (A, T, 2) under the KDE of ``samples`` (N, A, T, 2)."""
    x = np.asarray(samples)
    n = x.shape[0]
    if n < 2:
        raise ValueError(f"KDE NLL needs at least 2 samples, got {n}")
    if x.shape[1:] != np.shape(gt) or x.shape[-1] != _DIM:
        raise ValueError(f"samples {x.shape} and ground truth {np.shape(gt)} do not match (N, A, T, 2) / (A, T, 2)")
    cells_shape = x.shape[1:-1]
    xs = x.reshape(n, -1, _DIM)  # (N, C, 2)
    ys = np.asarray(gt, dtype=np.float64).reshape(-1, _DIM)  # (C, 2)
    n_cells = ys.shape[0]
    out = np.empty(n_cells, dtype=np.float64)
    step = max(1, int(chunk_elements) // n)
    for start in range(0, n_cells, step):
        sl = slice(start, start + step)
        out[sl] = _chunk_log_density(xs[:, sl], ys[sl], n, log_pdf_min)
    return out.reshape(cells_shape)


def _chunk_log_density(x: np.ndarray, y: np.ndarray, n: int, log_pdf_min: float) -> np.ndarray:
    """(c,) clipped log-density of ``y`` (c, 2) under the KDE of ``x`` (N, c, 2)."""
    d = np.ascontiguousarray((y[None] - np.asarray(x, dtype=np.float64)).transpose(1, 2, 0))  # (c, 2, N)
    centred = d - d.mean(axis=-1, keepdims=True)  # (c, 2, N)
    k = centred @ centred.transpose(0, 2, 1) * (n ** (-2.0 / (_DIM + 4)) / (n - 1))  # (c, 2, 2) kernel covariance
    kxx, kyy, kxy = k[:, 0, 0], k[:, 1, 1], k[:, 0, 1]  # (c,)
    det = kxx * kyy - kxy * kxy  # (c,)
    singular = ~(det > SINGULAR_RTOL * (kxx + kyy) ** 2)  # (c,), also catches trace == 0 and NaN
    # Cholesky factor K = L L^T (safe values where singular); u = L^-1 d has |u|^2 = d^T K^-1 d
    l00 = np.sqrt(np.where(singular, 1.0, kxx))  # (c,)
    l10 = np.where(singular, 0.0, kxy) / l00
    l11 = np.sqrt(np.where(singular, 1.0, det) / l00**2)
    u0 = d[:, 0] / l00[:, None]  # (c, N)
    u1 = (d[:, 1] - l10[:, None] * u0) / l11[:, None]  # (c, N)
    e = u0 * u0  # (c, N)
    e += u1 * u1
    e *= -0.5
    log_norm = -math.log(n) - 0.5 * _DIM * math.log(2 * math.pi) - np.log(l00 * l11)  # (c,)
    total = np.exp(e).sum(axis=-1)  # (c,)
    under = (total == 0.0) & ~singular  # every term underflowed: the max-shifted log-sum-exp
    with np.errstate(divide="ignore"):
        logpdf = np.log(total) + log_norm  # (c,)
    if under.any():
        logpdf[under] = logsumexp(e[under], axis=-1) + log_norm[under]
    logpdf = np.where(singular, log_pdf_min, logpdf)
    return np.maximum(logpdf, log_pdf_min)  # (c,)


def kde_nll(log_density: np.ndarray, steps: int) -> np.ndarray:
    """(A,) NLL at horizon ``steps`` from ``kde_log_density`` (A, T): -mean over steps 1..h."""
    return -log_density[:, :steps].mean(axis=1)
