"""The report's intervals (pvi.report.intervals): coverage on simulated per-target errors with a known
difference, the analytic sequence-cluster variance against a bootstrap that resamples sequences,
Holm's rule for multi-part claims, and no dependence on any RNG seed.

The simulation (``simulate``): C test sequences of K targets each; two evaluations a and b of S seeds
each, on the same targets (paired).  Error of evaluation x, seed s, target t in sequence c:

    e_x[s, t] = base_t + delta_x + seed_x[s] + w_x[c] + u_x[t] + eps_x[s, t]

base_t: the target's difficulty, shared by both (cancels in the paired difference); seed_x: the
training seed's offset (N(0, sd_seed)); w_x: the evaluation's error on sequence c (N(0, sd_cluster):
targets of one sequence are correlated); u_x: per target (N(0, sd_target)); eps: seed x target
noise.  The statistic is mean(a) - mean(b), true value delta_a - delta_b.
"""
from __future__ import annotations

import math

import numpy as np
import pytest

from pvi.report.intervals import FAILS, HOLDS, INCONCLUSIVE, Arm, Interval, IntervalConfig, holm, interval

CFG = IntervalConfig(confidence=0.95)
N_REP = 800
MAX_FALSE = 0.035  # false "holds" and false "does not hold", each (nominal 0.025)
SCENARIOS = {  # sd_seed, sd_cluster, sd_target, sd_eps
    "seed-dominated": (0.02, 0.01, 0.02, 0.005),
    "target-dominated, correlated in sequences": (0.002, 0.05, 0.02, 0.005),
}


def simulate(rng: np.random.Generator, sd: tuple[float, float, float, float], delta: float = 0.0,
             c: int = 30, k: int = 8, s: int = 3) -> dict[str, Arm]:
    sd_seed, sd_cluster, sd_target, sd_eps = sd
    t = c * k
    clusters = np.repeat(np.arange(c), k)
    base = 0.5 + rng.normal(0, 0.1, c)[clusters] + rng.normal(0, 0.1, t)
    arms = {}
    for name, shift in (("a", -delta), ("b", 0.0)):
        e = (base + shift + rng.normal(0, sd_seed, (s, 1)) + rng.normal(0, sd_cluster, c)[clusters]
             + rng.normal(0, sd_target, t) + rng.normal(0, sd_eps, (s, t)))
        arms[name] = Arm("pop", name, e, clusters)
    return arms


def difference(v):
    return v["a"] - v["b"]


def rates(sd: tuple[float, float, float, float], delta: float, seed: int, interval_fn=interval) -> dict[str, float]:
    rng = np.random.default_rng(seed)
    verdicts = [interval_fn(simulate(rng, sd, delta), difference, CFG, "cov").verdict("negative") for _ in range(N_REP)]
    return {v: verdicts.count(v) / N_REP for v in (HOLDS, FAILS, INCONCLUSIVE)}


@pytest.mark.parametrize("scenario", list(SCENARIOS))
def test_coverage_at_a_zero_difference(scenario):
    """Over 800 replicates with a true difference of 0, the interval says "holds" (below 0) and
    "does not hold" (above 0) each in at most 3.5 % (nominal 2.5 %).  The percentile bootstrap
    that resampled 3 seeds and independent targets said 11-12 % and 9-11 % (seed-dominated)."""
    r = rates(SCENARIOS[scenario], 0.0, seed=11)
    assert r[HOLDS] <= MAX_FALSE and r[FAILS] <= MAX_FALSE, r


@pytest.mark.parametrize("scenario, delta, power", [
    ("seed-dominated", 0.06, 0.55),  # ~3.7 standard errors, 4 degrees of freedom: measured 0.67
    ("target-dominated, correlated in sequences", 0.05, 0.90),  # ~3.8 standard errors, ~58 dof: measured 0.97
])
def test_power_at_a_known_difference(scenario, delta, power):
    """A real difference of a few standard errors is found ("holds") at the stated power, and
    never reversed."""
    r = rates(SCENARIOS[scenario], delta, seed=12)
    assert r[HOLDS] >= power and r[FAILS] == 0, r


def test_cluster_variance_is_the_sequence_bootstrap_variance():
    """The analytic target term equals, to Monte Carlo error, the variance of the paired mean
    difference under a bootstrap that resamples whole sequences (the same sequences on both sides),
    and is far above what resampling independent targets gives when sequences are correlated."""
    rng = np.random.default_rng(3)
    arms = simulate(rng, (0.0, 0.05, 0.02, 0.0), c=40, k=10, s=1)
    arms = {n: Arm(a.population, a.evaluation, a.errors, a.clusters, seed_free=True) for n, a in arms.items()}
    iv = interval(arms, difference, CFG, "boot")
    d = (arms["a"].errors - arms["b"].errors)[0]  # (T,)
    clusters = arms["a"].clusters
    totals, sizes = np.bincount(clusters, weights=d), np.bincount(clusters)
    draws = rng.integers(0, 40, size=(20000, 40))
    boot = totals[draws].sum(1) / sizes[draws].sum(1)
    assert iv.se ** 2 == pytest.approx(boot.var(), rel=0.05)
    naive = d.var(ddof=1) / len(d)
    assert iv.se ** 2 > 3 * naive  # the design effect independent targets would miss


def test_seed_term_is_the_t_interval_of_seed_means():
    """Without target noise, the interval of a difference is the Welch t interval of the two
    evaluations' seed means (known answer)."""
    from scipy import stats

    rng = np.random.default_rng(5)
    clusters = np.repeat(np.arange(10), 4)
    a = 0.5 + rng.normal(0, 0.02, (3, 1)) + np.zeros((3, 40))
    b = 0.6 + rng.normal(0, 0.05, (4, 1)) + np.zeros((4, 40))
    iv = interval({"a": Arm("p", "A", a, clusters), "b": Arm("p", "B", b, clusters)}, difference, CFG, "t")
    ma, mb = a[:, 0], b[:, 0]
    va, vb = ma.var(ddof=1) / 3, mb.var(ddof=1) / 4
    dof = (va + vb) ** 2 / (va ** 2 / 2 + vb ** 2 / 3)
    half = stats.t.ppf(0.975, dof) * math.sqrt(va + vb)
    assert iv.dof == pytest.approx(dof) and iv.se == pytest.approx(math.sqrt(va + vb))
    assert (iv.lo, iv.hi) == pytest.approx((ma.mean() - mb.mean() - half, ma.mean() - mb.mean() + half))
    assert iv.seed_share == pytest.approx(1.0)


def test_a_ratio_uses_the_delta_method():
    """The relative gain (pp - pv) / pp: its seed term is the variance of the linearised gain,
    g_pp = pv / pp^2, g_pv = -1 / pp (central differences agree to 1e-6)."""
    clusters = np.arange(20)
    pp = np.array([[0.50], [0.52], [0.51]]) + np.zeros((3, 20))
    pv = np.array([[0.45], [0.44], [0.46]]) + np.zeros((3, 20))
    iv = interval({"pp": Arm("p", "PP", pp, clusters), "pv": Arm("p", "PV", pv, clusters)},
                  lambda v: (v["pp"] - v["pv"]) / v["pp"], CFG, "ratio")
    mpp, mpv = pp[:, 0].mean(), pv[:, 0].mean()
    v = (mpv / mpp ** 2) ** 2 * pp[:, 0].var(ddof=1) / 3 + (1 / mpp) ** 2 * pv[:, 0].var(ddof=1) / 3
    assert iv.estimate == pytest.approx((mpp - mpv) / mpp) and iv.se ** 2 == pytest.approx(v, rel=1e-6)


def test_one_seed_of_a_learned_run_is_unbounded_a_baseline_is_not():
    clusters = np.repeat(np.arange(10), 3)
    rng = np.random.default_rng(0)
    one = Arm("p", "learned", 0.4 + rng.normal(0, 0.01, (1, 30)), clusters)
    ref = Arm("p", "cv", 0.6 + rng.normal(0, 0.01, (1, 30)), clusters, seed_free=True)
    iv = interval({"a": one, "b": ref}, difference, CFG, "one")
    assert math.isinf(iv.lo) and math.isinf(iv.hi) and iv.verdict("negative") == INCONCLUSIVE
    assert "one seed of learned" in iv.note and "unbounded" in iv.text()
    learned3 = Arm("p", "learned", 0.4 + rng.normal(0, 0.01, (3, 30)), clusters)
    iv = interval({"a": learned3, "b": ref}, difference, CFG, "three")
    assert iv.hi < 0 and iv.verdict("negative") == HOLDS


def test_no_dependence_on_a_random_seed():
    """The interval is analytic: the same arms give the same interval whatever the generator state
    (the percentile bootstrap changed verdicts with its RNG seed)."""
    arms = simulate(np.random.default_rng(8), SCENARIOS["seed-dominated"], 0.03)
    np.random.seed(1)
    first = interval(arms, difference, CFG, "x")
    np.random.seed(2)
    assert interval(arms, difference, CFG, "another key") == first


def _iv(estimate: float, se: float, dof: float = 1e9) -> Interval:
    from scipy import stats

    half = stats.t.ppf(0.975, dof) * se
    return Interval(estimate, estimate - half, estimate + half, 0.95, se=se, dof=dof)


def test_holm_over_the_parts_of_a_claim():
    """Four parts claimed negative, one of them above 0 at z = 2.2 (p = 0.014 < 0.025, so that part
    alone "does not hold"), but not below 0.025 / 4: Holm rejects none; at z = 3.2 (p = 0.0007)
    it rejects that one; a second part at p = 0.006 < 0.025 / 3 is then rejected too."""
    null = _iv(0.0, 1.0)
    part = _iv(2.2, 1.0)
    assert part.verdict("negative") == FAILS
    assert holm([(part, "negative")] + [(null, "negative")] * 3, 0.95) == [False] * 4
    strong = _iv(3.2, 1.0)
    assert holm([(null, "negative"), (strong, "negative"), (null, "negative"), (null, "negative")], 0.95) == \
        [False, True, False, False]
    second = _iv(2.5, 1.0)  # p = 0.0062
    assert holm([(strong, "negative"), (second, "negative"), (null, "negative"), (null, "negative")], 0.95) == \
        [True, True, False, False]
    # a part claimed positive is rejected when it is clearly below 0
    assert holm([(_iv(-3.2, 1.0), "positive")], 0.95) == [True]
