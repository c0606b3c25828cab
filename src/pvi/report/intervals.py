"""95 % intervals of the report's comparisons: a t interval over seeds with the target variance of
sequence clusters, from the evaluate stage's per-target errors.

Every comparison the report makes (the paper's claims, the sanity rows against sampled constant
velocity) is a statistic ``f`` of a few "arms": the mean error of one evaluation (all its seeds) over
a set of test targets, optionally restricted to a mask (a closest-approach bin).  Arms are read from
the per-target parquets (``pvi.train.evaluation``: one row per seed and target) and joined on the
target identity (``TARGET_KEYS``); arms that are compared paired must hold exactly the same targets
of the same test data (same ``test_data_hash`` of the windows and splits in the parquet's metadata: a
camera / lidar run's ``data_hash`` also covers its features), else the comparison is refused with a
clear error.

Two sources of error, estimated separately and added (``interval``; docs/results.md "Intervals"):

* **seeds** (training randomness, the targets held fixed).  Evaluation e has S_e seeds; m_{a,s} is arm
  a's mean over its targets under seed s, m_a = mean_s m_{a,s}.  With g_a = df/dm_a at the estimate
  (central differences: the delta method; exact for differences), evaluation e's contribution per
  seed is d_{e,s} = sum_{a in e} g_a m_{a,s} and its variance term v_e = var_s(d_{e,s}) / S_e
  (ddof 1, S_e - 1 degrees of freedom).  Evaluations are independent trainings; the arms of one
  evaluation (its distance bins) share its seeds.  A learned evaluation with one seed has no
  estimate of v_e: its interval is unbounded (inconclusive).  A parameter-free baseline (cv,
  cv_sampled) with one seed gets v_e = 0: its training does not depend on the seed.
* **targets** (which test sequences were drawn).  The same agent recurs in many overlapping windows
  of one sequence, so targets are not independent: sequences (scenes) are the sampling unit.  With
  xbar_{a,t} the seed-mean error of target t and n_a the targets in arm a's mask, target t's
  influence is h_t = sum_a g_a mask_{a,t} (xbar_{a,t} - m_a) / n_a (the arms of one population share
  the targets: paired), U_c = sum_{t in c} h_t the total of sequence c, and the population's term
  v_p = C_p / (C_p - 1) sum_c U_c^2 (C_p sequences, C_p - 1 degrees of freedom): the
  cluster-robust (sandwich) variance, which the bootstrap that resamples whole sequences
  approximates by simulation (tests/unit/test_intervals.py checks the two agree).  Populations
  (datasets) are independent.

V = sum_e v_e + sum_p v_p; the degrees of freedom are Welch-Satterthwaite's,
nu = V^2 / (sum_e v_e^2 / (S_e - 1) + sum_p v_p^2 / (C_p - 1)); the interval is
f(m) +- t_{nu, (1 + c) / 2} sqrt(V).  It is analytic: no random draws, so no verdict depends on an
RNG seed.  With 3 seeds a seed-dominated difference has nu ~ 2-4, t ~ 2.8-4.3: wide, as three
trainings allow.  tests/unit/test_intervals.py measures the coverage on simulated errors.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Mapping, Sequence

import numpy as np
import pandas as pd
from scipy import stats

from pvi.train.evaluation import TARGET_KEYS, TEST_HASH, read_targets

HOLDS, FAILS, INCONCLUSIVE = "holds", "does not hold", "inconclusive"
CLUSTER_KEY = "sequence"  # the sampling unit of the target term: a test sequence (scene)


@dataclass(frozen=True)
class IntervalConfig:
    """params ``report.claims.confidence``."""

    confidence: float  # e.g. 0.95 (two-sided; each side's error (1 - c) / 2)


@dataclass(frozen=True)
class Interval:
    estimate: float
    lo: float
    hi: float
    confidence: float
    se: float = math.nan  # sqrt(V)
    dof: float = math.nan  # Welch-Satterthwaite degrees of freedom
    seed_share: float = math.nan  # share of V from the seeds (the rest: the test sequences)
    n_targets: dict[str, int] = field(default_factory=dict)  # per population
    n_clusters: dict[str, int] = field(default_factory=dict)  # test sequences per population
    n_seeds: dict[str, int] = field(default_factory=dict)  # per evaluation
    note: str = ""  # why the interval is unbounded, when it is

    def verdict(self, claimed: str) -> str:
        """``holds`` when the interval excludes 0 on the ``claimed`` side ("negative": the
        statistic is claimed < 0, "positive": > 0), ``does not hold`` when it excludes 0 on the
        other side, else ``inconclusive``."""
        _check_side(claimed)
        if not (math.isfinite(self.lo) and math.isfinite(self.hi)):
            return INCONCLUSIVE
        below, above = self.hi < 0, self.lo > 0
        if claimed == "negative":
            return HOLDS if below else FAILS if above else INCONCLUSIVE
        return HOLDS if above else FAILS if below else INCONCLUSIVE

    def p_against(self, claimed: str) -> float:
        """One-sided p-value of "the statistic is 0" against the side opposite to ``claimed``
        (small: the data say the claim's opposite); ``verdict`` is "does not hold" exactly when
        this is < (1 - confidence) / 2.  NaN when the interval is unbounded."""
        _check_side(claimed)
        if not (math.isfinite(self.lo) and math.isfinite(self.hi)):
            return math.nan
        sign = 1.0 if claimed == "negative" else -1.0  # against "negative": evidence that it is > 0
        if self.se == 0:
            return 0.0 if sign * self.estimate > 0 else 1.0
        return float(stats.t.sf(sign * self.estimate / self.se, self.dof))

    def text(self, fmt: str = "{:+.3f}") -> str:
        pct = f"{100 * self.confidence:g} %"
        if not (math.isfinite(self.lo) and math.isfinite(self.hi)):
            return f"{fmt.format(self.estimate)} [unbounded: {self.note or 'no variance estimate'}] ({pct})"
        return f"{fmt.format(self.estimate)} [{fmt.format(self.lo)}, {fmt.format(self.hi)}] ({pct})"


def _check_side(claimed: str) -> None:
    if claimed not in ("negative", "positive"):
        raise ValueError(f"claimed: 'negative' or 'positive', got {claimed!r}")


@dataclass
class Arm:
    """One evaluation's per-target errors (S seeds x T targets) on a target population."""

    population: str  # arms on one population hold the same targets (paired)
    evaluation: str  # arms of one evaluation share its seeds
    errors: np.ndarray  # (S, T)
    clusters: np.ndarray  # (T,) int: the test sequence of each target (the same for every arm of a population)
    mask: np.ndarray | None = None  # (T,) bool: the targets this arm averages over (None: all)
    seed_free: bool = False  # a parameter-free baseline: with one seed its seed term is 0, not unknown


def interval(arms: Mapping[str, Arm], statistic: Callable[[Mapping[str, np.ndarray]], np.ndarray],
             cfg: IntervalConfig, key: str) -> Interval:
    """The statistic's estimate and t interval (module docstring).  ``statistic`` maps
    ``{arm name: (B,) values}`` to (B,) (called with (1,) arrays for the estimate and with one
    column per partial derivative for the gradient)."""
    pops: dict[str, Arm] = {}
    evals: dict[str, int] = {}
    for name, arm in arms.items():
        s, t = arm.errors.shape
        first = pops.setdefault(arm.population, arm)
        if first.errors.shape[1] != t or not np.array_equal(first.clusters, arm.clusters):
            raise ValueError(f"{key}: arm {name} does not hold the targets of population {arm.population}")
        if evals.setdefault(arm.evaluation, s) != s:
            raise ValueError(f"{key}: arm {name} has {s} seeds, evaluation {arm.evaluation} has {evals[arm.evaluation]}")
    names = list(arms)
    per_seed = {n: _seed_means(arms[n]) for n in names}  # (S,) each
    m = np.array([per_seed[n].mean() for n in names])  # (K,)
    estimate = float(np.asarray(statistic({n: m[i:i + 1] for i, n in enumerate(names)}))[0])
    g = _gradient(statistic, names, m)
    n_targets = {p: int(a.errors.shape[1]) for p, a in pops.items()}
    codes = {p: np.unique(a.clusters, return_inverse=True)[1] for p, a in pops.items()}  # (T,) 0..C-1
    n_clusters = {p: int(c.max()) + 1 if len(c) else 0 for p, c in codes.items()}
    terms: list[tuple[float, float]] = []  # (variance term, degrees of freedom)
    seed_v, unknown = 0.0, []
    for e, s in evals.items():
        members = [i for i, n in enumerate(names) if arms[n].evaluation == e and g[i] != 0]
        if not members:
            continue
        if s < 2:
            if not all(arms[names[i]].seed_free for i in members):
                unknown.append(e)
            continue
        d = sum(g[i] * per_seed[names[i]] for i in members)  # (S,)
        v = float(np.var(d, ddof=1)) / s
        terms.append((v, s - 1))
        seed_v += v
    for p, first in pops.items():
        c = n_clusters[p]
        h = np.zeros(first.errors.shape[1])
        for i, n in enumerate(names):
            arm = arms[n]
            if arm.population != p or g[i] == 0:
                continue
            xbar = arm.errors.mean(axis=0)
            mask = np.ones(len(xbar), bool) if arm.mask is None else arm.mask
            h[mask] += g[i] * (xbar[mask] - m[i]) / mask.sum()
        u = np.bincount(codes[p], weights=h, minlength=c)
        if c > 1:
            terms.append((c / (c - 1) * float(np.sum(u ** 2)), c - 1))
    total = sum(v for v, _ in terms)
    common = dict(confidence=cfg.confidence, n_targets=n_targets, n_clusters=n_clusters, n_seeds=dict(evals))
    if unknown or not math.isfinite(estimate) or not math.isfinite(total):
        note = (f"one seed of {', '.join(sorted(unknown))}: no seed variance" if unknown else "non-finite errors")
        return Interval(estimate, -math.inf, math.inf, se=math.inf, note=note, **common)
    se = math.sqrt(total)
    denom = sum(v ** 2 / k for v, k in terms if v > 0)
    dof = total ** 2 / denom if denom > 0 else math.inf
    half = float(stats.t.ppf((1 + cfg.confidence) / 2, dof)) * se if se > 0 else 0.0
    return Interval(estimate, estimate - half, estimate + half, se=se, dof=dof,
                    seed_share=seed_v / total if total > 0 else math.nan, **common)


def _seed_means(arm: Arm) -> np.ndarray:
    """(S,) the arm's mean over its (masked) targets under each seed."""
    e = arm.errors if arm.mask is None else arm.errors[:, arm.mask]
    return e.mean(axis=1) if e.shape[1] else np.full(e.shape[0], math.nan)


def _gradient(statistic: Callable[[Mapping[str, np.ndarray]], np.ndarray], names: Sequence[str],
              m: np.ndarray) -> np.ndarray:
    """(K,) df/dm at m by central differences (one call of the statistic on 2K columns); a
    difference's gradient is exact, a ratio's within 1e-6 relative (tests/unit/test_intervals.py)."""
    k = len(m)
    step = 1e-6 * np.maximum(1.0, np.abs(m))
    cols = np.repeat(m[:, None], 2 * k, axis=1)  # (K, 2K)
    cols[np.arange(k), np.arange(k)] += step
    cols[np.arange(k), k + np.arange(k)] -= step
    with np.errstate(invalid="ignore", divide="ignore"):
        f = np.asarray(statistic({n: cols[i] for i, n in enumerate(names)}), dtype=np.float64)
    return (f[:k] - f[k:]) / (2 * step)


def holm(parts: Sequence[tuple[Interval, str]], confidence: float) -> list[bool]:
    """Holm's step-down over the parts' ``p_against`` at level (1 - confidence) / 2: which parts
    are rejected in the direction against their claim, with the family-wise error of "any part
    does not hold" kept at that level (unbounded parts are never rejected)."""
    alpha = (1 - confidence) / 2
    p = np.array([iv.p_against(side) for iv, side in parts], dtype=np.float64)
    order = [i for i in np.argsort(np.where(np.isnan(p), np.inf, p), kind="stable") if not np.isnan(p[i])]
    out = [False] * len(parts)
    for rank, i in enumerate(order):
        if p[i] > alpha / (len(parts) - rank):
            break
        out[i] = True
    return out


# ---------------------------------------------------------------------------------------------
# per-target errors of the evaluations


class TargetStore:
    """Per-target errors of the evaluations of a results long table (``pvi.report.results``), read
    once per file."""

    def __init__(self, long: pd.DataFrame) -> None:
        first = long.drop_duplicates("group")
        self.paths = dict(zip(first["group"], first["targets"]))
        self.hashes = dict(zip(first["group"], first["data_hash"]))
        self._cache: dict[str, tuple[pd.DataFrame, dict[str, str]]] = {}

    def table(self, group: str) -> tuple[pd.DataFrame, dict[str, str]]:
        if group not in self._cache:
            path = self.paths.get(group)
            if not path:
                raise FileNotFoundError(f"{group}: no per-target errors (its metrics JSON names no 'targets' file; "
                                        "re-run the evaluate stage)")
            df, meta = read_targets(Path(path))
            if meta.get("data_hash") != self.hashes[group]:
                raise ValueError(f"{path}: data_hash {meta.get('data_hash')} is not the MLflow run's "
                                 f"{self.hashes[group]} (stale file: re-run the evaluate stage)")
            self._cache[group] = (df, meta)
        return self._cache[group]

    def matrix(self, group: str, metric: str) -> tuple[np.ndarray, pd.DataFrame]:
        """(S, T) per-target ``metric`` of every seed, and the (T,) target table (keys, cls,
        closest approach) in a canonical order (sorted by ``TARGET_KEYS``)."""
        df, _ = self.table(group)
        if metric not in df.columns:
            raise ValueError(f"{self.paths[group]}: column {metric!r} missing")
        keys = list(TARGET_KEYS)
        df = df.sort_values(["seed", *keys], kind="stable")
        seeds = sorted(df["seed"].unique())
        first = df[df["seed"] == seeds[0]]
        info = [c for c in ("cls", "closest_approach") if c in df.columns]
        rows = []
        for s in seeds:
            part = df[df["seed"] == s]
            if not part[keys].reset_index(drop=True).equals(first[keys].reset_index(drop=True)):
                raise ValueError(f"{self.paths[group]}: seed {s} has other targets than seed {seeds[0]}")
            rows.append(part[metric].to_numpy(dtype=np.float64))
        return np.stack(rows), first[keys + info].reset_index(drop=True)

    def paired(self, groups: Sequence[str], metric: str) -> tuple[list[np.ndarray], pd.DataFrame]:
        """The (S_i, T) matrices of evaluations on the SAME test targets (checked: same data hash,
        same target keys), and their common target table."""
        hashes = {g: self.table(g)[1].get(TEST_HASH, self.hashes[g]) for g in groups}
        if len(set(hashes.values())) != 1:
            raise ValueError(f"paired comparison of evaluations on different test data: {hashes}")
        mats, tables = zip(*(self.matrix(g, metric) for g in groups))
        keys = list(TARGET_KEYS)
        for g, t in zip(groups[1:], tables[1:]):
            if not t[keys].equals(tables[0][keys]):
                raise ValueError(f"{g} and {groups[0]}: not the same test targets (cannot pair per-target errors)")
        keep = np.logical_and.reduce([np.isfinite(m).all(axis=0) for m in mats])  # (T,) e.g. the NLL subset
        return [m[:, keep] for m in mats], tables[0][keep].reset_index(drop=True)


def cluster_codes(targets: pd.DataFrame) -> np.ndarray:
    """(T,) int: the test sequence (``CLUSTER_KEY``) of each target of a target table, as codes."""
    if CLUSTER_KEY not in targets.columns:
        raise ValueError(f"target table has no {CLUSTER_KEY!r} column (the clusters of the intervals)")
    return pd.factorize(targets[CLUSTER_KEY], sort=True)[0]


def interval_text(iv: Interval | None, fmt: str = "{:+.3f}") -> str:
    return "n/a" if iv is None else iv.text(fmt)
