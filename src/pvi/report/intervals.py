"""95 % bootstrap intervals over test targets and seeds, from the evaluate stage's per-target errors.

Every comparison the report makes (the paper's claims, the sanity rows against sampled constant
velocity) is a statistic of a few "arms": the mean error of one evaluation (all its seeds) over a
set of test targets, optionally restricted to a mask (a closest-approach bin).  Arms are read from
the per-target parquets (``pvi.train.evaluation``: one row per seed and target) and joined on the
target identity (``TARGET_KEYS``); arms that are compared paired must hold exactly the same targets
of the same test data (same ``test_data_hash`` of the windows and splits in the parquet's
metadata: a camera / lidar run's ``data_hash`` also covers its features), else the comparison is
refused with a clear error.

The bootstrap (``bootstrap``; B = ``report.claims.bootstrap_samples`` replicates, seeded from params
``seed`` and a stable hash of the comparison's name, so every interval is reproducible and does not
depend on which other comparisons exist):

* targets: each target population (one dataset's test targets) is resampled with replacement,
  the SAME resample for every arm on it (paired);
* seeds: each evaluation's seeds are resampled with replacement, independently between
  evaluations (they are independent trainings) and jointly for arms of the same evaluation (e.g.
  its distance bins);
* an arm's replicate value is the mean over its resampled seeds of the per-seed mean over its
  resampled targets (inside its mask); the statistic of the replicate arm values gives the
  replicate statistic; the interval is its (1 - c)/2 and (1 + c)/2 percentiles (percentile
  bootstrap), the estimate the statistic of the full-sample arm means.

With 3 seeds the seed resampling is coarse (it captures between-seed spread, not a smooth
distribution); with 1 seed it does nothing.
"""
from __future__ import annotations

import hashlib
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Mapping, Sequence

import numpy as np
import pandas as pd

from pvi.train.evaluation import TARGET_KEYS, TEST_HASH, read_targets
from pvi.train.seeding import PURPOSE_BOOTSTRAP, derive_seed

HOLDS, FAILS, INCONCLUSIVE = "holds", "does not hold", "inconclusive"
CHUNK_ELEMENTS = 1 << 22  # replicates x targets per resampling chunk (32 MB of float64)


@dataclass(frozen=True)
class BootstrapConfig:
    """params ``report.claims`` (bootstrap part) and the base ``seed``."""

    n_boot: int  # replicates
    confidence: float  # e.g. 0.95
    seed: int  # params seed


@dataclass(frozen=True)
class Interval:
    estimate: float
    lo: float
    hi: float
    confidence: float
    n_targets: dict[str, int] = field(default_factory=dict)  # per population
    n_seeds: dict[str, int] = field(default_factory=dict)  # per evaluation

    def verdict(self, claimed: str) -> str:
        """``holds`` when the interval excludes 0 on the ``claimed`` side ("negative": the
        statistic is claimed < 0, "positive": > 0), ``does not hold`` when it excludes 0 on the
        other side, else ``inconclusive``."""
        if claimed not in ("negative", "positive"):
            raise ValueError(f"claimed: 'negative' or 'positive', got {claimed!r}")
        if not (math.isfinite(self.lo) and math.isfinite(self.hi)):
            return INCONCLUSIVE
        below, above = self.hi < 0, self.lo > 0
        if claimed == "negative":
            return HOLDS if below else FAILS if above else INCONCLUSIVE
        return HOLDS if above else FAILS if below else INCONCLUSIVE

    def text(self, fmt: str = "{:+.3f}") -> str:
        pct = f"{100 * self.confidence:g} %"
        return f"{fmt.format(self.estimate)} [{fmt.format(self.lo)}, {fmt.format(self.hi)}] ({pct})"


@dataclass
class Arm:
    """One evaluation's per-target errors (S seeds x T targets) on a target population."""

    population: str  # arms on one population are resampled with the same targets
    evaluation: str  # arms of one evaluation are resampled with the same seeds
    errors: np.ndarray  # (S, T)
    mask: np.ndarray | None = None  # (T,) bool: the targets this arm averages over (None: all)


def _stable_int(text: str) -> int:
    return int.from_bytes(hashlib.sha256(text.encode()).digest()[:4], "little")


def bootstrap(arms: Mapping[str, Arm], statistic: Callable[[Mapping[str, np.ndarray]], np.ndarray],
              cfg: BootstrapConfig, key: str) -> Interval:
    """The statistic's estimate and percentile interval (module docstring).  ``statistic`` maps
    ``{arm name: (B,) values}`` to (B,) (it is also called with (1,) arrays for the estimate)."""
    pops: dict[str, int] = {}
    evals: dict[str, int] = {}
    for name, arm in arms.items():
        s, t = arm.errors.shape
        if pops.setdefault(arm.population, t) != t:
            raise ValueError(f"{key}: arm {name} has {t} targets, population {arm.population} has {pops[arm.population]}")
        if evals.setdefault(arm.evaluation, s) != s:
            raise ValueError(f"{key}: arm {name} has {s} seeds, evaluation {arm.evaluation} has {evals[arm.evaluation]}")
    full = {name: np.array([_arm_mean(arm, np.ones((1, pops[arm.population])), np.arange(arm.errors.shape[0])[None])[0]])
            for name, arm in arms.items()}
    estimate = float(np.asarray(statistic(full))[0])
    rng = np.random.default_rng(derive_seed(cfg.seed, PURPOSE_BOOTSTRAP, _stable_int(key)))
    chunk = max(1, CHUNK_ELEMENTS // max(pops.values()))
    values = []
    for start in range(0, cfg.n_boot, chunk):
        b = min(chunk, cfg.n_boot - start)
        counts = {p: _resample_counts(rng, b, t) for p, t in sorted(pops.items())}  # (b, T) each
        seeds = {e: rng.integers(0, s, size=(b, s)) for e, s in sorted(evals.items())}  # (b, S) each
        reps = {name: _arm_mean(arm, counts[arm.population], seeds[arm.evaluation]) for name, arm in arms.items()}
        values.append(np.asarray(statistic(reps), dtype=np.float64))
    v = np.concatenate(values)  # (B,)
    alpha = (1 - cfg.confidence) / 2
    finite = v[np.isfinite(v)]
    lo, hi = (np.percentile(finite, [100 * alpha, 100 * (1 - alpha)]) if len(finite) else (math.nan, math.nan))
    return Interval(estimate, float(lo), float(hi), cfg.confidence, dict(pops), dict(evals))


def _resample_counts(rng: np.random.Generator, b: int, t: int) -> np.ndarray:
    """(b, t) how often each target is drawn in each of b resamples of t targets with replacement."""
    idx = rng.integers(0, t, size=(b, t))
    return np.stack([np.bincount(row, minlength=t) for row in idx]).astype(np.float64)


def _arm_mean(arm: Arm, counts: np.ndarray, seeds: np.ndarray) -> np.ndarray:
    """(b,) the arm's value per replicate: mean over the drawn seeds (b, S) of the count-weighted
    mean over the masked targets (b, T)."""
    w = counts if arm.mask is None else counts * arm.mask[None]  # (b, T)
    with np.errstate(invalid="ignore", divide="ignore"):
        per_seed = (w @ arm.errors.T) / w.sum(axis=1, keepdims=True)  # (b, S)
    return np.take_along_axis(per_seed, seeds, axis=1).mean(axis=1)  # (b,)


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


def interval_text(iv: Interval | None, fmt: str = "{:+.3f}") -> str:
    return "n/a" if iv is None else iv.text(fmt)
