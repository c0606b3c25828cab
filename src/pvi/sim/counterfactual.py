"""How much the ego changes where the simulator's pedestrians and bicyclists go: a counterfactual.

For a simulated sequence the engine is run as the simulate stage runs it; every ``branch_every_s``
(after the burn-in, while ``horizons_s[-1]`` remains) a copy of the whole state is continued for
the last horizon with the ego hidden from the pedestrians and bicyclists (``engine.hide_ego``, for
their step only: the ego still drives and still yields to them).  The effect of the ego on an agent
is the distance between its factual and its counterfactual position at each horizon after the
branch: what a model that knows the ego's influence (P-V) could explain at most, beyond a P-P model;
beside it the agent's constant-velocity error over the same horizon (the scale of the whole
prediction problem).  Agents counted: pedestrians / bicyclists within ``radius_m`` of the ego's
reference point at the branch.  At ``ego_reaction_gain`` 0 every effect is exactly 0.

Used by the dose-response experiment's effect stage (pipeline/effect.py) and
bench/interaction_strength.py (``sequence_effects``: a branch every ``branch_every_s``), and per
prediction target by bench/pv_where.py (``agent_effects``: a branch at each window's last observed
frame, every agent's effect with its position, to find the target it is).
"""
from __future__ import annotations

import copy
from typing import Any, Callable, Iterable, Iterator, Sequence

import numpy as np
from scipy import stats

from pvi.sim.engine import Engine, hide_ego
from pvi.sim.generate import SeqJob, build_scenario


def _branches(scn: Any, job: SeqJob, h_steps: Sequence[int], branch_at: Callable[[int, Engine], bool],
              hide: bool = True) -> Iterator[tuple[int, np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]]:
    """Run scenario ``scn`` of ``job`` as the simulate stage does; at every recorded step ``rec`` (steps
    after the burn-in) with ``branch_at(rec, engine)``, while the last of ``h_steps`` remains, continue a copy of
    the whole state with the ego hidden from the agents (``hide``; False: visible, a check).  Yields per
    branch, in order: ``rec``, the agents' positions and velocities at it (N, 2), the ego's (s, d), and
    the factual and counterfactual positions at each of ``h_steps`` after it (N, H, 2); the engine's
    street frame."""
    eng = Engine(scn, job.cfg)
    pos_hist: dict[int, np.ndarray] = {}
    branches = []
    for k in range(eng.n_steps):
        pos_hist[k] = eng.pos.copy()
        rec = k - eng.n_burn
        if eng.n and rec >= 0 and k + h_steps[-1] < eng.n_steps and branch_at(rec, eng):
            cf = copy.deepcopy(eng, memo={id(scn): scn, id(job.cfg): job.cfg})
            cf_pos = []
            for j in range(1, h_steps[-1] + 1):
                cf.step(k + j - 1, hide_ego if hide else None)
                if j in h_steps:
                    cf_pos.append(cf.pos.copy())
            branches.append((k, eng.pos.copy(), eng.vel.copy(), np.array([eng.vs[0], eng.vd[0]]), np.stack(cf_pos, 1)))
        if k < eng.n_steps - 1:
            eng.step(k)
    for k, pos, vel, ego, cf_pos in branches:
        yield k - eng.n_burn, pos, vel, ego, np.stack([pos_hist[k + h] for h in h_steps], 1), cf_pos


def sequence_effects(job: SeqJob, horizons_s: Sequence[float], branch_every_s: float, radius_m: float,
                     hide: bool = True) -> np.ndarray:
    """Rows (distance to ego, effect at each horizon..., CV error at each horizon...) of one
    sequence, one per (branch, agent within ``radius_m``); ``hide=False`` continues the branches
    with the ego visible (a check: every effect is then exactly 0)."""
    scn, _ = build_scenario(job)
    dt = scn.dt
    h_steps = [int(round(h / dt)) for h in horizons_s]
    every = max(int(round(branch_every_s / dt)), 1)

    def branch_at(rec: int, e: Engine) -> bool:  # no branch (no copy) without an agent within radius_m
        return rec % every == 0 and bool((np.hypot(*(e.pos - np.array([e.vs[0], e.vd[0]])).T) < radius_m).any())

    rows = []
    for _, pos, vel, ego, fact, cf_pos in _branches(scn, job, h_steps, branch_at, hide):
        dist = np.hypot(*(pos - ego).T)
        keep = dist < radius_m
        effect = np.linalg.norm(fact[keep] - cf_pos[keep], axis=-1)  # (A, H)
        cv = pos[keep][:, None] + vel[keep][:, None] * (np.array(h_steps) * dt)[None, :, None]
        cv_err = np.linalg.norm(fact[keep] - cv, axis=-1)
        rows.append(np.column_stack([dist[keep], effect, cv_err]))
    return np.concatenate(rows) if rows else np.zeros((0, 1 + 2 * len(horizons_s)))


def agent_effects(job: SeqJob, frames: Iterable[int], horizon_s: float = 3.0
                  ) -> list[tuple[int, np.ndarray, np.ndarray]]:
    """The ego's effect on every agent of one sequence from each recorded frame of ``frames`` (e.g.
    the last observed frames of its windows) at which ``horizon_s`` remains: (frame, the agents' world
    positions at it (N, 2) -- the positions the simulate stage writes, before the annotation noise --,
    each agent's factual-counterfactual distance ``horizon_s`` later (N,)).  What P-V could explain
    of each prediction target at most (module docstring); match a target to its agent by position."""
    scn, _ = build_scenario(job)
    spf, want = scn.steps_per_frame, {int(f) for f in frames}
    h = [int(round(horizon_s / scn.dt))]
    out = []
    for rec, pos, _, _, fact, cf_pos in _branches(scn, job, h, lambda rec, _: rec % spf == 0 and rec // spf in want):
        xy = scn.world.frame.to_world(pos[:, 0], pos[:, 1])
        out.append((rec // spf, np.asarray(xy, dtype=np.float64).reshape(-1, 2),
                    np.linalg.norm(fact[:, 0] - cf_pos[:, 0], axis=-1)))
    return out


def cluster_mean_interval(values: Sequence[np.ndarray], confidence: float) -> tuple[float, float, float]:
    """Mean of all values and its two-sided t interval with each array as one cluster (a sequence:
    its branches and agents are not independent): the cluster-robust variance of a ratio mean."""
    sums = np.array([float(np.sum(v)) for v in values])
    counts = np.array([len(v) for v in values], dtype=float)
    keep = counts > 0
    sums, counts = sums[keep], counts[keep]
    c = len(counts)
    if c == 0:
        return float("nan"), float("nan"), float("nan")
    mean = float(sums.sum() / counts.sum())
    if c < 2:
        return mean, float("-inf"), float("inf")
    resid = sums - mean * counts
    var = c / (c - 1) * float(np.sum(resid ** 2)) / counts.sum() ** 2
    half = float(stats.t.ppf((1 + confidence) / 2, c - 1)) * var ** 0.5
    return mean, mean - half, mean + half


def summary(per_sequence: Sequence[np.ndarray], horizons_s: Sequence[float], confidence: float = 0.95,
            above_m: float = 0.5) -> dict[str, Any]:
    """The effect file's numbers from ``sequence_effects`` rows of each sequence (non-finite
    values, e.g. the interval of fewer than two sequences with agents, as None: valid JSON)."""
    nh = len(horizons_s)
    rows = np.concatenate([r for r in per_sequence if len(r)]) if any(len(r) for r in per_sequence) \
        else np.zeros((0, 1 + 2 * nh))
    eff, cv = rows[:, 1: 1 + nh], rows[:, 1 + nh:]
    mean, lo, hi = cluster_mean_interval([r[:, nh] for r in per_sequence], confidence)
    none = [float("nan")] * nh
    def clean(x: Any) -> Any:
        if isinstance(x, dict):
            return {k: clean(v) for k, v in x.items()}
        if isinstance(x, list):
            return [clean(v) for v in x]
        return None if isinstance(x, float) and not np.isfinite(x) else x

    return clean({
        "sequences": len(per_sequence), "agent_branches": int(len(rows)), "horizons_s": [float(h) for h in horizons_s],
        "mean_m": eff.mean(0).tolist() if len(rows) else none,
        "median_m": np.median(eff, 0).tolist() if len(rows) else none,
        "p90_m": np.percentile(eff, 90, axis=0).tolist() if len(rows) else none,
        f"share_above_{above_m:g}m".replace(".", "_"): float((eff[:, -1] > above_m).mean()) if len(rows) else float("nan"),
        "cv_error_mean_m": cv.mean(0).tolist() if len(rows) else none,
        "mean_m_ci": [lo, hi], "confidence": confidence,
    })
