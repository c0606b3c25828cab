"""KDE NLL as in Trajectron++ (``compute_kde_nll`` of its evaluation code), vectorised and chunked.

Per agent and future timestep (a "cell"), a Gaussian KDE is fitted to the N samples of that
timestep (``scipy.stats.gaussian_kde``: kernel covariance = sample covariance (ddof=1) times
Scott's factor squared, factor = N^(-1/(d+4)) with d = 2); the log-density of the ground truth is
clipped below at ``log_pdf_min`` (-20 in Trajectron++), averaged over the timesteps up to the
horizon and negated; the reported number is the mean over agents.  Trajectron++ publishes it with
N = 2000 samples (params ``evaluate.nll_n_samples``).

How it is computed (the same values as scipy to ~1e-13 below 256 samples and ~1e-6 from 256 on,
bench/kde_nll.py; at N = 2000 tens of times faster than Trajectron++'s scipy loop over agents and
timesteps):

* cells are processed in chunks of about ``chunk_elements`` samples (N x cells per chunk), so the
  temporaries stay small (cache-sized) and memory is bounded whatever the number of agents;
* per cell, the offsets d = ground truth - sample are computed once in float64 per coordinate,
  in the samples' own layout (samples, cells) (no transposed copy: a strided gather cost more than
  everything else); their means and second moments (reductions over the samples) give the
  covariance; d is whitened by the kernel's Cholesky factor in float64 (u = L^-1 d, so the quadratic
  form |u|^2 is a sum of squares, free of the cancellation that elongated, correlated kernels cause
  in a dx^2 + b dx dy + c dy^2); from ``FLOAT32_FROM_SAMPLES`` samples on, u, its squares and the
  exp are stored in float32 (~1e-6 nats), summed in float64; the log of the plain sum of exp(-|u|^2 / 2)
  is taken; a cell whose sum underflows to 0 (every sample further than ~38 kernel widths) is
  recomputed with the max-shifted log-sum-exp only when its log-density could reach the clip.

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
# samples x cells per chunk: 2^16 elements, temporaries of 0.25-1 MB, inside a core's L2 cache
CHUNK_ELEMENTS = 1 << 16
# from this many samples on, the kernel terms (|u|^2 and exp, after the float64 whitening) are
# evaluated in float32: 2x faster, and exact to ~1e-6 nats (the terms that matter are within a few
# units of the largest; bench/kde_nll.py measures the difference to scipy); below it, float64 (~1e-13)
FLOAT32_FROM_SAMPLES = 256
_DIM = 2
_HALF_SQRT = math.sqrt(0.5)
_LOG_SMALLEST = math.log(float(np.finfo(np.float64).smallest_subnormal))  # -744.4: exp of less is 0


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
    step = max(2, int(chunk_elements) // n)
    for start in range(0, n_cells, step):
        sl = slice(start, start + step)
        xc, yc = xs[:, sl], ys[sl]
        if yc.shape[0] == 1:  # NumPy sums a lone column pairwise, several columns row by row: pad to two
            xc, yc = np.repeat(xc, 2, axis=1), np.repeat(yc, 2, axis=0)
        out[sl] = _chunk_log_density(xc, yc, n, log_pdf_min)[: out[sl].shape[0]]
    return out.reshape(cells_shape)


def _chunk_log_density(x: np.ndarray, y: np.ndarray, n: int, log_pdf_min: float) -> np.ndarray:
    """(c,) clipped log-density of ``y`` (c, 2) under the KDE of ``x`` (N, c, 2)."""
    # offsets ground truth - sample per coordinate, (N, c) each, in the samples' own layout (the
    # reductions below run over the leading axis: no transposed copy of the samples)
    d0 = np.subtract(y[:, 0], x[:, :, 0], dtype=np.float64)
    d1 = np.subtract(y[:, 1], x[:, :, 1], dtype=np.float64)
    # every sum over the samples runs down the leading axis, one sample row after the other for all
    # cells at once (chunks of >= 2 cells: kde_log_density), so a cell's value does not depend on the
    # other cells of its chunk (einsum's summation order does depend on the chunk's width)
    m0, m1 = d0.sum(axis=0) / n, d1.sum(axis=0) / n  # (c,)
    # sample covariance (ddof 1) from the second moments; the offsets are relative to the ground truth,
    # so the mean is small unless the cell is far off (then the log-density is clipped anyway)
    scale = n / (n - 1) * n ** (-2.0 / (_DIM + 4))  # ddof 1 and Scott's factor squared
    kxx = ((d0 * d0).sum(axis=0) / n - m0 * m0) * scale  # (c,) kernel covariance
    kyy = ((d1 * d1).sum(axis=0) / n - m1 * m1) * scale
    kxy = ((d0 * d1).sum(axis=0) / n - m0 * m1) * scale
    det = kxx * kyy - kxy * kxy  # (c,)
    singular = ~(det > SINGULAR_RTOL * (kxx + kyy) ** 2)  # (c,), also catches trace == 0 and NaN
    # Cholesky factor K = L L^T (safe values where singular); u = L^-1 d / sqrt(2): |u|^2 = d^T K^-1 d / 2
    l00 = np.sqrt(np.where(singular, 1.0, kxx))  # (c,)
    l10 = np.where(singular, 0.0, kxy) / l00
    l11 = np.sqrt(np.where(singular, 1.0, det) / l00**2)
    work = np.float32 if n >= FLOAT32_FROM_SAMPLES else np.float64
    u0 = np.multiply(d0, _HALF_SQRT / l00, dtype=work, casting="same_kind")  # (N, c) whitened in float64,
    d1 *= _HALF_SQRT / l11                                                     # stored in `work`
    d1 -= d0 * (_HALF_SQRT * l10 / (l00 * l11))
    u1 = d1.astype(work, copy=False)
    np.square(u0, out=u0)
    np.square(u1, out=u1)
    u0 += u1
    np.negative(u0, out=u0)  # (N, c) log kernel terms -d^T K^-1 d / 2
    log_norm = -math.log(n) - 0.5 * _DIM * math.log(2 * math.pi) - np.log(l00 * l11)  # (c,)
    total = np.exp(u0, out=u0).sum(axis=0, dtype=np.float64)  # (c,) summed in float64
    # every term underflowed (each below the smallest double): the max-shifted log-sum-exp, unless
    # even n such terms stay below the clip (then the clip is the exact answer)
    under = (total == 0.0) & ~singular & (math.log(n) + _LOG_SMALLEST + log_norm >= log_pdf_min)
    with np.errstate(divide="ignore"):
        logpdf = np.log(total) + log_norm  # (c,)
    if under.any():
        du0 = d0[:, under]  # (N, u)
        du1 = np.subtract(y[under, 1], x[:, under, 1], dtype=np.float64)  # recomputed: d1 was whitened in place
        v0 = du0 / l00[under]
        v1 = (du1 - l10[under] * v0) / l11[under]
        logpdf[under] = logsumexp(-0.5 * (v0**2 + v1**2), axis=0) + log_norm[under]
    logpdf = np.where(singular, log_pdf_min, logpdf)
    return np.maximum(logpdf, log_pdf_min)  # (c,)


def kde_nll(log_density: np.ndarray, steps: int) -> np.ndarray:
    """(A,) NLL at horizon ``steps`` from ``kde_log_density`` (A, T): -mean over steps 1..h."""
    return -log_density[:, :steps].mean(axis=1)
