"""Best-of-N displacement errors (ADE, FDE) at horizons given in seconds.

For one agent and one sample, ADE at horizon ``h`` steps is the mean L2 error over future steps
``1..h`` and FDE the L2 error at step ``h``.  Best-of-N takes, per target agent, the minimum over
the N samples (Trajectron++'s and the paper's protocol), or, with ``window`` given, Social-GAN's
scene-joint minimum: the one sample index that minimises the sum of the errors over a window's
targets is used for all of them.  The reported number is the mean over target agents.
"""
from __future__ import annotations

from typing import Sequence

import numpy as np

# Default tolerance (fraction of a step): float noise of h / dt only.  Real clocks need more: the
# windows carry the stated one (params extract.clock_tolerance_steps, ``Windows.clock_tolerance_steps``).
STEP_TOLERANCE = 1e-3


def whole_steps(duration_s: float, dt: float, tolerance: float | None = None) -> int | None:
    """``duration_s`` as a positive whole number of ``dt``-second steps, or None if it is not one.

    ``dt`` is a measured frame step (real keyframe periods are 0.499896 s, not 0.5 s): a duration
    within ``tolerance`` of a step (``None``: ``STEP_TOLERANCE``) of a whole number k >= 1 of steps
    is k.  Raises ValueError for a non-positive ``dt`` or a tolerance outside [0, 0.5).
    """
    if not dt > 0:
        raise ValueError(f"dt must be positive, got {dt}")
    tol = STEP_TOLERANCE if tolerance is None else float(tolerance)
    if not 0 <= tol < 0.5:
        raise ValueError(f"clock tolerance {tol} steps must be in [0, 0.5) (beyond, the rounding is ambiguous)")
    k = duration_s / dt
    kr = int(round(k))
    return kr if kr >= 1 and abs(k - kr) <= tol else None


def horizon_steps(horizons_s: Sequence[float], dt: float, pred_len: int,
                  tolerance: float | None = None) -> list[int]:
    """Each horizon in seconds as a number of future steps of ``dt`` seconds (``whole_steps``).

    Raises ValueError naming the horizon if it is not a positive whole number of steps within the
    tolerance, or beyond the predicted ``pred_len * dt`` seconds.
    """
    tol = STEP_TOLERANCE if tolerance is None else float(tolerance)
    steps = []
    for h in horizons_s:
        kr = whole_steps(h, dt, tol)
        if kr is None:
            raise ValueError(f"horizon {h} s is not a positive whole number of {dt} s steps "
                             f"({h / dt:.4f} steps; clock tolerance {tol} of a step)")
        if kr > pred_len:
            raise ValueError(f"horizon {h} s is beyond the predicted {pred_len} steps x {dt} s = {pred_len * dt:g} s")
        steps.append(kr)
    return steps


def distances(samples: np.ndarray, gt: np.ndarray) -> np.ndarray:
    """L2 error of every sample at every future step: (N, A, T).

    ``samples`` (N, A, T, 2), ``gt`` (A, T, 2).
    """
    if samples.ndim != 4 or gt.ndim != 3 or samples.shape[1:] != gt.shape:
        raise ValueError(f"samples {samples.shape} and ground truth {gt.shape} do not match (N, A, T, 2) / (A, T, 2)")
    return np.linalg.norm(samples - gt[None], axis=-1)  # (N, A, T)


def ade_fde(dist: np.ndarray, steps: int) -> tuple[np.ndarray, np.ndarray]:
    """Per-sample ADE and FDE at horizon ``steps`` from ``distances``: two (N, A) arrays."""
    return dist[..., :steps].mean(axis=-1), dist[..., steps - 1]


def best_of_n(err: np.ndarray, window: np.ndarray | None = None) -> np.ndarray:
    """(A,) the error of the best sample per agent, from per-sample errors ``err`` (N, A).

    ``window`` (A,) int: the scene-joint minimum (one sample index per window, minimising the sum
    of the errors of the window's agents), as Social-GAN's evaluation does.
    """
    if window is None:
        return err.min(axis=0)  # (A,)
    _, inverse = np.unique(window, return_inverse=True)  # (A,) dense window ids
    per_window = np.zeros((err.shape[0], inverse.max(initial=-1) + 1))  # (N, W)
    np.add.at(per_window.T, inverse, err.T)  # sums over each window's agents
    best = per_window.argmin(axis=0)  # (W,)
    return err[best[inverse], np.arange(err.shape[1])]  # (A,)
