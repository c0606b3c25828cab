"""How much the ego changes where the simulator's pedestrians and bicyclists go: a counterfactual.

For each simulated sequence (the default profile's Euro-PVI and nuScenes simulator settings), the
engine is run as the simulate stage runs it (``pvi.sim.counterfactual``); every ``--branch-every-s`` (after the burn-in, while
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
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "src"))

from pvi.params import load_params  # noqa: E402
from pvi.sim.counterfactual import sequence_effects  # noqa: E402
from pvi.sim.generate import jobs_from_params  # noqa: E402

BINS = (0.0, 5.0, 8.0, 12.0, 20.0, 30.0, 50.0)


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
        rows = [sequence_effects(job, args.horizons_s, args.branch_every_s, args.radius_m, hide=not args.no_hide)
                for job in jobs]
        summarise(f"{ds} (simulator, default profile, {len(jobs)} sequences, {time.perf_counter() - t0:.0f} s)",
                  np.concatenate(rows), args.horizons_s)
    return 0


if __name__ == "__main__":
    sys.exit(main())
