"""Does P-V help where the ego acts? The ego's counterfactual effect on every test target of a
dose-response run, against the paired P-V gain of a method's P-P / P-P+P-V pair on those targets.

For each gain of a finished dose run (``make repro PROFILE=dose`` in ``--root``): every test
sequence is simulated again from its params (``pvi.sim.counterfactual.agent_effects``: a branch
with the ego hidden at each window's last observed frame; the simulator must be the code that wrote
the data), each annotated pedestrian / bicyclist row at that frame is matched to its agent by
position (annotation noise is centimetres; a row further than 0.3 m from every agent is counted
as unmatched), and the per-target errors of ``<root>/reports/metrics/dose/<dataset>-<run>.targets.parquet``
(the mean over the run's seeds) are split by that effect at ``--horizon`` (3 s): <= 0.1 m, 0.1-0.5 m,
> 0.5 m.  Printed per stratum: targets, the P-P error, the P-V gain (P-P - P-P+P-V) with a 95 %
cluster t interval over the test sequences (``cluster_mean_interval``, the effect stage's; the seeds
averaged first: their spread is not in it).  The runs at gain 0 are split by the effect of the SAME (sequence, frame, instance) in the
stronger gain's simulation (the same plan and agents; the ego's reaction changes their paths): the
difference between a stratum's gain there and at the stronger gain is the interaction part on the
targets the ego moves.  Exploratory: not a stage, no verdicts.

    .venv/bin/python bench/pv_where.py --root /path/to/dose/run [--gains 1.0 2.0] [--pair jbcvae_pp jbcvae_pppv]
"""
from __future__ import annotations

import argparse
import sys
import time
from functools import lru_cache
from pathlib import Path

import numpy as np
import pandas as pd

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "src"))

from pvi.experiments import dose  # noqa: E402
from pvi.params import load_params  # noqa: E402
from pvi.sim.counterfactual import agent_effects, cluster_mean_interval  # noqa: E402
from pvi.sim.generate import jobs_from_params  # noqa: E402

KEYS = ["sequence", "frame", "instance"]
STRATA = [(-1.0, 0.1, "effect <= 0.1 m"), (0.1, 0.5, "0.1-0.5 m"), (0.5, np.inf, "> 0.5 m")]
MATCH_M = 0.3


def target_effects(root: Path, params: dict, gain: float, run: str, horizon_s: float) -> pd.DataFrame:
    """(sequence, frame, instance, effect) of every matched pedestrian / bicyclist test row of ``gain``'s windows."""
    ds = dose.dataset_name(gain)
    jobs = {f"{j.split}/{j.seq_id}": j for j in jobs_from_params(dose.DATASET, dose.simulate_params(params, gain))}
    targets = pd.read_parquet(root / f"reports/metrics/dose/{ds}-{run}.targets.parquet", columns=KEYS)
    anchors = targets.groupby("sequence")["frame"].unique()
    rows = pd.read_parquet(root / f"data/interim/dose/{ds}/agents.parquet", columns=[*KEYS, "x", "y", "cls"])
    rows = rows[rows["sequence"].isin(anchors.index) & rows["cls"].isin(["ped", "bike"])]
    at = dict(tuple(rows.groupby(["sequence", "frame"])))
    out, unmatched, t0 = [], 0, time.perf_counter()
    for seq, frames in anchors.items():
        for f, xy, eff in agent_effects(jobs[seq], frames, horizon_s):
            g = at.get((seq, f))
            if g is None or not len(xy):
                continue
            d = np.linalg.norm(g[["x", "y"]].to_numpy()[:, None] - xy[None], axis=-1)  # (rows, agents)
            j, ok = d.argmin(1), d.min(1) < MATCH_M
            unmatched += int((~ok).sum())
            out += [(seq, f, inst, float(eff[jj])) for inst, jj, o in zip(g["instance"], j, ok) if o]
    print(f"{ds}: {len(out)} test rows matched to their agent, {unmatched} unmatched "
          f"({time.perf_counter() - t0:.0f} s)", flush=True)
    return pd.DataFrame(out, columns=[*KEYS, "effect"])


@lru_cache(maxsize=None)
def seed_means(root: Path, gain: float, run: str) -> pd.DataFrame:
    """Every per-target metric of a dose evaluation, the mean over its seeds (read once)."""
    t = pd.read_parquet(root / f"reports/metrics/dose/{dose.dataset_name(gain)}-{run}.targets.parquet")
    return t.groupby(KEYS).mean(numeric_only=True)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--root", type=Path, required=True, help="the folder of a finished dose run (its params.yaml, data, reports)")
    ap.add_argument("--gains", type=float, nargs="+", default=[1.0, 2.0], help="the gains whose effects split the targets")
    ap.add_argument("--pair", nargs=2, default=["jbcvae_pp", "jbcvae_pppv"], metavar=("PP", "PPPV"))
    ap.add_argument("--metrics", nargs="+", default=["fde_3s_n20", "fde_3s_n3"])
    ap.add_argument("--horizon", type=float, default=3.0)
    args = ap.parse_args()
    params = load_params(args.root / "params.yaml")
    for gain in args.gains:
        eff = target_effects(args.root, params, gain, args.pair[0], args.horizon).set_index(KEYS)["effect"]
        for runs_gain in dict.fromkeys((0.0, gain)):
            print(f"\nruns of gain {runs_gain:g}, targets split by their effect in the gain-{gain:g} simulation "
                  f"({args.pair[0]} vs {args.pair[1]}; P-V gain = P-P - P-P+P-V, 95 % t interval, test sequences as clusters)")
            for metric in args.metrics:
                d = pd.concat({"pp": seed_means(args.root, runs_gain, args.pair[0])[metric],
                               "pv": seed_means(args.root, runs_gain, args.pair[1])[metric]}, axis=1).join(eff, how="inner")
                d = d.reset_index()
                for lo, hi, name in STRATA:
                    s = d[(d["effect"] > lo) & (d["effect"] <= hi)]
                    gain_pv = (s["pp"] - s["pv"]).to_numpy()
                    m, a, b = cluster_mean_interval([gain_pv[i] for i in s.groupby("sequence").indices.values()], 0.95)
                    print(f"  {metric:11s} {name:16s} targets {len(s):5d}  P-P {s['pp'].mean():.3f}  "
                          f"P-V gain {m:+.3f} [{a:+.3f}, {b:+.3f}]", flush=True)


if __name__ == "__main__":
    main()
