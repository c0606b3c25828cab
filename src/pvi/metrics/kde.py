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

* the samples are read in their own layout (N, cells, 2), in blocks of ``ROW_BLOCK`` samples x up
  to ``chunk_elements / ROW_BLOCK`` cells: every block is one contiguous run of rows of the
  samples array, small enough to stay in a core's L2 cache, and wide enough (hundreds of cells) that
  NumPy's per-row overhead is amortised (a block of all N samples x a few cells was a strided gather
  of short rows, 2-3x slower); memory stays bounded whatever the number of agents or samples;
* pass 1 over the blocks: the offsets d = ground truth - sample per coordinate in float64, their
  sums and second moments (the sample covariance); pass 2: d again, whitened by the kernel's
  Cholesky factor in float64 (u = L^-1 d, so the quadratic form |u|^2 is a sum of squares, free of
  the cancellation that elongated, correlated kernels cause in a dx^2 + b dx dy + c dy^2); from
  ``FLOAT32_FROM_SAMPLES`` samples on, u, its squares and the exp are stored in float32 (~1e-6
  nats), with the exponent floored at the smallest normal float32 (a subnormal exp costs ~6x a
  normal one), summed in float64; the log of the plain sum of exp(-|u|^2 / 2) is taken; a cell whose
  sum is too small to be exact (0 in float64; in float32, below ``2^24`` x N x the floor) is
  recomputed with the max-shifted float64 log-sum-exp only when its log-density could reach the clip;
* every sum over the samples runs one sample row after the other, in blocks of the same
  ``ROW_BLOCK`` rows whatever the number of cells, so a cell's value does not depend on the other
  cells computed beside it (bit for bit).

Departure: Trajectron++ (scipy) fails or returns NaN when a sample set is degenerate (singular
covariance: a deterministic model whose N samples are identical, or samples on a line); and the
covariance of identical samples computed from moments is round-off, possibly negative, which gave NaN
here too (297 of 400 identical sample sets at 30 m offsets, ~12 % of a deterministic model's test
targets).  Here the kernel has a **bandwidth floor** (``bandwidth_floor_m``, params
``evaluate.nll_bandwidth_floor_m``): where the kernel covariance's smaller eigenvalue is below
floor^2 it is lifted to floor^2 (K + (floor^2 - lambda_min) I), so a degenerate set is a sharp
Gaussian of standard deviation ``floor`` around its samples (its direction along a line kept), and
every other set is exactly scipy's.  With floor 0 a degenerate set (det(K) <= SINGULAR_RTOL *
trace(K)^2, or a non-positive variance) gives the clip value ``log_pdf_min``.
"""
from __future__ import annotations

import math

import numpy as np
from scipy.special import logsumexp

SINGULAR_RTOL = 1e-10
# samples x cells per block: 2^15 elements, float64 temporaries of 256 KB, inside a core's L2 cache
CHUNK_ELEMENTS = 1 << 15
# samples per block; fixed, so that the summation order over the samples is the same for every cell
ROW_BLOCK = 64
# from this many samples on, the kernel terms (|u|^2 and exp, after the float64 whitening) are
# evaluated in float32: 2x faster, and exact to ~1e-6 nats (the terms that matter are within a few
# units of the largest; bench/kde_nll.py measures the difference to scipy); below it, float64 (~1e-13)
FLOAT32_FROM_SAMPLES = 256
_DIM = 2
_HALF_SQRT = math.sqrt(0.5)
_LOG_SMALLEST = math.log(float(np.finfo(np.float64).smallest_subnormal))  # -744.4: exp of less is 0
_LOG_TINY32 = math.log(float(np.finfo(np.float32).tiny))  # -87.3: exp of less is a (slow) subnormal float32
# a float32-path sum below this many floors may be off by more than 6e-8 relative (2^-24): recomputed exactly
_FLOOR_MARGIN = 2.0**24


def kde_log_density(samples: np.ndarray, gt: np.ndarray, log_pdf_min: float,
                    chunk_elements: int = CHUNK_ELEMENTS, bandwidth_floor_m: float = 0.0) -> np.ndarray:
    """(A, T) clipped log-density of ``gt`` (A, T, 2) under the KDE of ``samples`` (N, A, T, 2);
    ``bandwidth_floor_m``: the kernel's smallest standard deviation (module docstring)."""
    if not (bandwidth_floor_m >= 0 and math.isfinite(bandwidth_floor_m)):
        raise ValueError(f"bandwidth_floor_m: a finite number >= 0, got {bandwidth_floor_m}")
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
    step = max(2, int(chunk_elements) // min(n, ROW_BLOCK))  # cells per block
    for start in range(0, n_cells, step):
        sl = slice(start, start + step)
        xc, yc = xs[:, sl], ys[sl]
        if yc.shape[0] == 1:  # NumPy sums a lone column pairwise, several columns row by row: pad to two
            xc, yc = np.repeat(xc, 2, axis=1), np.repeat(yc, 2, axis=0)
        out[sl] = _cells_log_density(xc, yc, log_pdf_min, bandwidth_floor_m)[: out[sl].shape[0]]
    return out.reshape(cells_shape)


def _offsets(x: np.ndarray, y: np.ndarray, d0: np.ndarray, d1: np.ndarray) -> None:
    """d0, d1 (rows, c) <- ground truth - sample per coordinate, in float64."""
    np.subtract(y[:, 0], x[:, :, 0], out=d0)
    np.subtract(y[:, 1], x[:, :, 1], out=d1)


def _cells_log_density(x: np.ndarray, y: np.ndarray, log_pdf_min: float, floor: float = 0.0) -> np.ndarray:
    """(c,) clipped log-density of ``y`` (c, 2) under the KDE of ``x`` (N, c, 2), c >= 2."""
    n, c = x.shape[0], y.shape[0]
    rows = min(n, ROW_BLOCK)
    blocks = [slice(r, min(r + rows, n)) for r in range(0, n, rows)]
    d0, d1, tmp = (np.empty((rows, c)) for _ in range(3))  # float64 work arrays of one block
    # pass 1: sums and second moments of the offsets. Every sum runs down the leading axis, one sample
    # row after the other for all cells at once (c >= 2: kde_log_density), block after block
    s0, s1, s00, s11, s01 = (np.zeros(c) for _ in range(5))
    for b in blocks:
        k = b.stop - b.start
        e0, e1, t = d0[:k], d1[:k], tmp[:k]
        _offsets(x[b], y, e0, e1)
        s0 += e0.sum(axis=0)
        s1 += e1.sum(axis=0)
        s00 += np.multiply(e0, e0, out=t).sum(axis=0)
        s11 += np.multiply(e1, e1, out=t).sum(axis=0)
        s01 += np.multiply(e0, e1, out=t).sum(axis=0)
    m0, m1 = s0 / n, s1 / n  # (c,)
    # sample covariance (ddof 1) from the second moments; the offsets are relative to the ground truth,
    # so the mean is small unless the cell is far off (then the log-density is clipped anyway)
    scale = n / (n - 1) * n ** (-2.0 / (_DIM + 4))  # ddof 1 and Scott's factor squared
    kxx = (s00 / n - m0 * m0) * scale  # (c,) kernel covariance
    kyy = (s11 / n - m1 * m1) * scale
    kxy = (s01 / n - m0 * m1) * scale
    if floor > 0:  # lift the smaller eigenvalue to floor^2 where it is below (round-off negatives included)
        lam_min = 0.5 * (kxx + kyy) - np.hypot(0.5 * (kxx - kyy), kxy)  # (c,)
        lift = np.maximum(floor * floor - lam_min, 0.0)
        kxx, kyy = kxx + lift, kyy + lift
    det = kxx * kyy - kxy * kxy  # (c,)
    # (c,) also catches trace == 0, NaN and a negative variance (det > 0 with kxx, kyy < 0)
    singular = ~(det > SINGULAR_RTOL * (kxx + kyy) ** 2) | ~(kxx > 0)
    # Cholesky factor K = L L^T (safe values where singular); u = L^-1 d / sqrt(2): |u|^2 = d^T K^-1 d / 2
    l00 = np.sqrt(np.where(singular, 1.0, kxx))  # (c,)
    l10 = np.where(singular, 0.0, kxy) / l00
    l11 = np.sqrt(np.where(singular, 1.0, det) / l00**2)
    a0, a1, a10 = _HALF_SQRT / l00, _HALF_SQRT / l11, -_HALF_SQRT * l10 / (l00 * l11)
    fast = n >= FLOAT32_FROM_SAMPLES
    work = np.float32 if fast else np.float64
    u0, u1 = np.empty((rows, c), dtype=work), np.empty((rows, c), dtype=work)
    # pass 2: the kernel terms exp(-|u|^2 / 2), summed in float64
    total = np.zeros(c)
    for b in blocks:
        k = b.stop - b.start
        e0, e1, t, v0, v1 = d0[:k], d1[:k], tmp[:k], u0[:k], u1[:k]
        if len(blocks) > 1:  # (one block: pass 1 left its offsets in d0, d1)
            _offsets(x[b], y, e0, e1)
        np.multiply(e0, a0, out=v0, casting="same_kind")  # whitened in float64, stored in `work`
        np.multiply(e1, a1, out=e1)
        np.multiply(e0, a10, out=t)
        np.add(e1, t, out=v1, casting="same_kind")
        np.square(v0, out=v0)
        np.square(v1, out=v1)
        v0 += v1
        np.negative(v0, out=v0)  # (k, c) log kernel terms -d^T K^-1 d / 2
        if fast:
            np.maximum(v0, _LOG_TINY32, out=v0)
        total += np.exp(v0, out=v0).sum(axis=0, dtype=np.float64)
    log_norm = -math.log(n) - 0.5 * _DIM * math.log(2 * math.pi) - np.log(l00 * l11)  # (c,)
    # a sum too small to be exact (every term below the smallest double; in float32, near the floor's
    # n terms): the max-shifted log-sum-exp, unless even the largest such sum stays below the clip
    # (then the clip is the exact answer)
    if fast:
        bound = _FLOOR_MARGIN * n * math.exp(_LOG_TINY32)
        under = (total < bound) & ~singular & (math.log(bound) + log_norm >= log_pdf_min)
    else:
        under = (total == 0.0) & ~singular & (math.log(n) + _LOG_SMALLEST + log_norm >= log_pdf_min)
    with np.errstate(divide="ignore"):
        logpdf = np.log(total) + log_norm  # (c,)
    if under.any():
        du0 = np.subtract(y[under, 0], x[:, under, 0], dtype=np.float64)  # (N, u)
        du1 = np.subtract(y[under, 1], x[:, under, 1], dtype=np.float64)
        v0 = du0 / l00[under]
        v1 = (du1 - l10[under] * v0) / l11[under]
        logpdf[under] = logsumexp(-0.5 * (v0**2 + v1**2), axis=0) + log_norm[under]
    logpdf = np.where(singular, log_pdf_min, logpdf)
    return np.maximum(logpdf, log_pdf_min)  # (c,)


def kde_nll(log_density: np.ndarray, steps: int) -> np.ndarray:
    """(A,) NLL at horizon ``steps`` from ``kde_log_density`` (A, T): -mean over steps 1..h."""
    return -log_density[:, :steps].mean(axis=1)
