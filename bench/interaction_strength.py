"""How much the ego changes where the simulator's pedestrians and bicyclists go: a counterfactual.

For each simulated sequence (the default profile's Euro-PVI and nuScenes simulator settings), the
engine is run as the simulate stage runs it; every ``--branch-every-s`` (after the burn-in, while
``--horizon-s`` remains) a copy of the whole state is continued for ``--horizon-s`` with the ego
hidden from the pedestrians and bicyclists (for their step only: the ego is moved 1e7 m along the
street and stopped, so no force, gap judgement, hurry, stop or slow-down sees it; the ego still
drives and still yields to them).  The effect of the ego on an agent is the distance between its
factual and its counterfactual position 1, 2, 3 s after the branch: what a model that knows the
ego's influence (P-V) could explain at most, beyond a P-P model; compared with the agent's
constant-velocity error over the same horizon (the scale of the whole prediction problem).

Agents counted: pedestrians / bicyclists within ``--radius-m`` of the ego's reference point at
the branch (the windows' targets are within the annotation range, ~30-50 m).  Printed per
dataset and per distance-to-ego bin at the branch: agent-branches, mean / median / 90th percentile
of the effect at each horizon, the share with an effect above 0.5 m, and the mean CV error.

    .venv/bin/python bench/interaction_strength.py                      # 60 sequences per dataset
    .venv/bin/python bench/interaction_strength.py --sequences 200 --datasets europvi
"""
from __future__ import annotations

import argparse
import copy
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "src"))

from pvi.params import load_params  # noqa: E402
from pvi.sim.engine import Engine  # noqa: E402
from pvi.sim.generate import build_scenario, jobs_from_params  # noqa: E402

BINS = (0.0, 5.0, 8.0, 12.0, 20.0, 30.0, 50.0)
FAR_M = 1e7


def hidden_ego_agent_step(eng: Engine, t: float) -> None:
    """The agents' step with the ego (vehicle 0) out of their sight."""
    vs, vv = eng.vs, eng.vv
    eng.vs, eng.vv = vs.copy(), vv.copy()
    eng.vs[0], eng.vv[0] = FAR_M, 0.0
    try:
        eng._agent_step(t)
    finally:
        eng.vs, eng.vv = vs, vv


def sequence_effects(job, horizons_s: list[float], branch_every_s: float, radius_m: float,
                     hide: bool = True) -> list[np.ndarray]:
    """Rows (distance to ego, effect at each horizon..., CV error at each horizon...) of one sequence."""
    scn, _ = build_scenario(job)
    eng = Engine(scn, job.cfg)
    dt = scn.dt
    h_steps = [int(round(h / dt)) for h in horizons_s]
    every = int(round(branch_every_s / dt))
    pos_hist: dict[int, np.ndarray] = {}
    branches: list[tuple[int, np.ndarray, np.ndarray, np.ndarray, np.ndarray]] = []
    for k in range(eng.n_steps):
        pos_hist[k] = eng.pos.copy()
        rec = k - eng.n_burn
        if eng.n and rec >= 0 and rec % every == 0 and k + h_steps[-1] < eng.n_steps:
            ego = np.array([eng.vs[0], eng.vd[0]])
            dist = np.hypot(*(eng.pos - ego).T)
            keep = dist < radius_m
            if keep.any():
                cf = copy.deepcopy(eng, memo={id(scn): scn, id(job.cfg): job.cfg})
                cf_pos = []
                for j in range(1, h_steps[-1] + 1):
                    cf.step(k + j - 1, hidden_ego_agent_step if hide else None)
                    if j in h_steps:
                        cf_pos.append(cf.pos[keep].copy())
                branches.append((k, keep, dist[keep], eng.vel[keep].copy(), np.stack(cf_pos, 1)))
        if k < eng.n_steps - 1:
            eng.step(k)
    rows = []
    for k, keep, dist, vel, cf_pos in branches:
        fact = np.stack([pos_hist[k + h][keep] for h in h_steps], 1)  # (A, H, 2)
        effect = np.linalg.norm(fact - cf_pos, axis=-1)  # (A, H)
        cv = pos_hist[k][keep][:, None] + vel[:, None] * (np.array(h_steps) * dt)[None, :, None]
        cv_err = np.linalg.norm(fact - cv, axis=-1)
        rows.append(np.column_stack([dist, effect, cv_err]))
    return rows


def summarise(name: str, rows: np.ndarray, horizons_s: list[float]) -> None:
    nh = len(horizons_s)
    dist, eff, cv = rows[:, 0], rows[:, 1: 1 + nh], rows[:, 1 + nh:]
    head = " | ".join(f"effect@{h:g}s mean / median / p90" for h in horizons_s)
    print(f"\n{name}: {len(rows)} agent-branches")
    print(f"| distance to ego at t | n | {head} | share effect@{horizons_s[-1]:g}s > 0.5 m | "
          f"CV error@{horizons_s[-1]:g}s mean | mean effect / mean CV error @{horizons_s[-1]:g}s |")
    print("|---" * (4 + nh + 1) + "|")
    edges = list(zip(BINS[:-1], BINS[1:])) + [(BINS[0], BINS[-1])]
    for lo, hi in edges:
        m = (dist >= lo) & (dist < hi)
        if not m.any():
            continue
        cells = " | ".join(f"{eff[m, i].mean():.3f} / {np.median(eff[m, i]):.3f} / {np.percentile(eff[m, i], 90):.3f}"
                           for i in range(nh))
        label = f"{lo:g}-{hi:g} m" if (lo, hi) != (BINS[0], BINS[-1]) else "all"
        print(f"| {label} | {int(m.sum())} | {cells} | {100 * (eff[m, -1] > 0.5).mean():.1f} % | {cv[m, -1].mean():.3f} | "
              f"{eff[m, -1].mean() / max(cv[m, -1].mean(), 1e-9):.2f} |")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--datasets", nargs="+", default=["europvi", "nuscenes"])
    ap.add_argument("--sequences", type=int, default=60, help="first N sequences (train split) per dataset")
    ap.add_argument("--horizons-s", type=float, nargs="+", default=[1.0, 2.0, 3.0])
    ap.add_argument("--branch-every-s", type=float, default=0.5)
    ap.add_argument("--radius-m", type=float, default=50.0)
    ap.add_argument("--no-hide", action="store_true",
                    help="check: the branches keep the ego visible, so every effect must be exactly 0")
    args = ap.parse_args()
    params = load_params(REPO / "params.yaml")
    for ds in args.datasets:
        jobs = jobs_from_params(ds, params)[: args.sequences]
        t0 = time.perf_counter()
        rows = [r for job in jobs for r in sequence_effects(job, args.horizons_s, args.branch_every_s, args.radius_m,
                                                            hide=not args.no_hide)]
        summarise(f"{ds} (simulator, default profile, {len(jobs)} sequences, {time.perf_counter() - t0:.0f} s)",
                  np.concatenate(rows), args.horizons_s)
    return 0


if __name__ == "__main__":
    sys.exit(main())
