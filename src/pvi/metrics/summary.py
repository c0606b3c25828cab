"""All metrics of one split as a flat ``{name: value}`` dict (MLflow metric names, DVC metrics).

Names (``<p>`` = prefix, the split; ``<h>`` = horizon in seconds, ``%g``; ``<N>`` = samples):

* ``<p>/ade_<h>s_n<N>``, ``<p>/fde_<h>s_n<N>``: Best-of-N over the first N samples, mean over targets;
* ``<p>/nll_<h>s``: KDE NLL over all samples given (the evaluate stage draws ``evaluate.nll_n_samples``
  for it, separately from the Best-of-N samples), mean over the targets that have one;
* ``<p>/n_targets``: number of target agent rows (an agent present in several windows counts once
  per window, as in Trajectron++ and Social-GAN);
* the same under ``<p>/<cls>/...`` for each target class (``ped``, ``bike``) and under
  ``<p>/<bin>/...`` for bins of the agent's closest approach to the ego (``ca_0-5m``, ...,
  ``ca_ge50m`` for the last open bin, ``ca_lt<e0>m`` below the first edge, ``ca_unknown`` (count
  only) where there is no ego).  Groups without targets report only their count.
"""
from __future__ import annotations

from typing import Sequence

import numpy as np

from pvi.data.schema import CLASS_ID, TARGET_CLASSES
from pvi.metrics.displacement import ade_fde, best_of_n, distances, horizon_steps
from pvi.metrics.kde import kde_log_density, kde_nll

BEST_OF = ("agent", "scene")


def approach_bins(closest_approach: np.ndarray, edges: Sequence[float]) -> list[tuple[str, np.ndarray]]:
    """(label, (A,) bool) for each bin of the closest approach in metres: [e_i, e_i+1), the open
    last bin [e_last, inf), below the first edge, and unknown (NaN)."""
    edges = [float(e) for e in edges]
    if not edges or any(b <= a for a, b in zip(edges, edges[1:])):
        raise ValueError(f"distance bin edges must be increasing, got {edges}")
    ca = np.asarray(closest_approach, dtype=np.float64)
    known = np.isfinite(ca)
    bins: list[tuple[str, np.ndarray]] = []
    if edges[0] > 0:
        bins.append((f"ca_lt{edges[0]:g}m", known & (ca < edges[0])))
    for lo, hi in zip(edges, edges[1:]):
        bins.append((f"ca_{lo:g}-{hi:g}m", known & (ca >= lo) & (ca < hi)))
    bins.append((f"ca_ge{edges[-1]:g}m", known & (ca >= edges[-1])))
    bins.append(("ca_unknown", ~known))
    return bins


def _check(samples: np.ndarray, gt: np.ndarray, *, dt: float, n_samples: Sequence[int], horizons_s: Sequence[float],
           best_of: str, clock_tolerance_steps: float | None = None) -> list[int]:
    """Validate the arguments; the horizons as steps."""
    if best_of not in BEST_OF:
        raise ValueError(f"best_of: unknown value {best_of!r} (known: {', '.join(BEST_OF)})")
    n_have = samples.shape[0]
    too_many = [n for n in n_samples if n > n_have or n < 1]
    if too_many:
        raise ValueError(f"n_samples {too_many} not in 1..{n_have} (the samples drawn)")
    return horizon_steps(horizons_s, dt, np.shape(gt)[1], clock_tolerance_steps)


def per_target_errors(
    samples: np.ndarray,
    gt: np.ndarray,
    window: np.ndarray,
    *,
    dt: float,
    n_samples: Sequence[int],
    horizons_s: Sequence[float],
    best_of: str = "agent",
    clock_tolerance_steps: float | None = None,
) -> dict[str, np.ndarray]:
    """Best-of-N ADE / FDE of each target: ``{"ade_<h>s_n<N>": (A,), "fde_<h>s_n<N>": (A,)}``.

    samples (N, A, T, 2) and gt (A, T, 2) of the A target rows; window (A,) window index (for
    ``best_of="scene"``: whole windows must be given together).  Best-of-N uses the first N samples.
    """
    steps = _check(samples, gt, dt=dt, n_samples=n_samples, horizons_s=horizons_s, best_of=best_of,
                   clock_tolerance_steps=clock_tolerance_steps)
    gt = np.asarray(gt, dtype=np.float64)
    out: dict[str, np.ndarray] = {}
    dist = distances(samples, gt)  # (N, A, T)
    joint = np.asarray(window) if best_of == "scene" else None
    for n in n_samples:
        for h, k in zip(horizons_s, steps):
            ade, fde = ade_fde(dist[:n], k)  # (n, A) each
            out[f"ade_{h:g}s_n{n}"] = best_of_n(ade, joint)
            out[f"fde_{h:g}s_n{n}"] = best_of_n(fde, joint)
    return out


def per_target_nll(samples: np.ndarray, gt: np.ndarray, *, dt: float, horizons_s: Sequence[float],
                   log_pdf_min: float, clock_tolerance_steps: float | None = None,
                   bandwidth_floor_m: float = 0.0) -> dict[str, np.ndarray]:
    """KDE NLL of each target over all the samples given: ``{"nll_<h>s": (A,)}`` (``bandwidth_floor_m``:
    ``pvi.metrics.kde``)."""
    gt = np.asarray(gt, dtype=np.float64)
    steps = horizon_steps(horizons_s, dt, gt.shape[1], clock_tolerance_steps)
    logpdf = kde_log_density(samples, gt, log_pdf_min, bandwidth_floor_m=bandwidth_floor_m)  # (A, T)
    return {f"nll_{h:g}s": kde_nll(logpdf, k) for h, k in zip(horizons_s, steps)}


def aggregate(
    per_agent: dict[str, np.ndarray],
    cls: np.ndarray,
    *,
    prefix: str,
    closest_approach: np.ndarray | None = None,
    distance_bins_m: Sequence[float] | None = None,
) -> dict[str, float]:
    """Means over targets of every per-target metric, overall, per class and per closest-approach
    bin (module docstring).  NaN entries (e.g. the KDE NLL of targets outside the NLL subset) are
    left out of a mean; a metric with no finite value in a group is not reported for it."""
    cls = np.asarray(cls)
    n_agents = len(cls)
    groups: list[tuple[str, np.ndarray]] = [("", np.ones(n_agents, dtype=bool))]
    groups += [(f"{c}/", cls == CLASS_ID[c]) for c in TARGET_CLASSES]
    if closest_approach is not None and distance_bins_m is not None:
        groups += [(f"{label}/", mask) for label, mask in approach_bins(closest_approach, distance_bins_m)]
    out: dict[str, float] = {}
    for group, mask in groups:
        count = int(mask.sum())
        out[f"{prefix}/{group}n_targets"] = count
        if count == 0 or group == "ca_unknown/":
            continue
        for name, values in per_agent.items():
            v = np.asarray(values, dtype=np.float64)[mask]
            finite = np.isfinite(v)
            if finite.any():
                out[f"{prefix}/{group}{name}"] = float(v[finite].mean())
    return out


def summarize(
    samples: np.ndarray,
    gt: np.ndarray,
    cls: np.ndarray,
    window: np.ndarray,
    *,
    dt: float,
    n_samples: Sequence[int],
    horizons_s: Sequence[float],
    prefix: str,
    best_of: str = "agent",
    clock_tolerance_steps: float | None = None,
    log_pdf_min: float | None = None,
    closest_approach: np.ndarray | None = None,
    distance_bins_m: Sequence[float] | None = None,
) -> dict[str, float]:
    """Metrics of target agents (``per_target_errors`` [+ ``per_target_nll`` over all samples] ->
    ``aggregate``).

    samples (N, A, T, 2) and gt (A, T, 2) of the A target rows; cls (A,) class ids; window (A,)
    window index (for ``best_of="scene"``).  NLL is computed when ``log_pdf_min`` is given, the
    closest-approach breakdown when ``closest_approach`` (A,) and ``distance_bins_m`` are given.
    """
    _check(samples, gt, dt=dt, n_samples=n_samples, horizons_s=horizons_s, best_of=best_of,
           clock_tolerance_steps=clock_tolerance_steps)
    per_agent: dict[str, np.ndarray] = {}
    if np.shape(gt)[0]:
        per_agent = per_target_errors(samples, gt, window, dt=dt, n_samples=n_samples, horizons_s=horizons_s,
                                      best_of=best_of, clock_tolerance_steps=clock_tolerance_steps)
        if log_pdf_min is not None:
            per_agent.update(per_target_nll(samples, gt, dt=dt, horizons_s=horizons_s, log_pdf_min=log_pdf_min,
                                            clock_tolerance_steps=clock_tolerance_steps))
    return aggregate(per_agent, cls, prefix=prefix, closest_approach=closest_approach, distance_bins_m=distance_bins_m)
