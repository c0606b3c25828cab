"""DVC stage dose_effect@<dataset>: the ego's counterfactual effect in one dose-response simulation.

    python pipeline/effect.py --ego-reaction-gain G --out reports/dose/effect_europvi_gG.json

The first ``dose.effect.sequences`` sequences of the Euro-PVI simulation that the dose_simulate stage
writes for gain G (params ``seed``, ``simulate.europvi`` with ``dose.simulate`` and the gain) are
re-run with branches that hide the ego from the pedestrians and bicyclists (``pvi.sim.counterfactual``);
the JSON holds, per horizon of ``dose.effect.horizons_s``, the mean / median / 90th percentile of how
far the ego moved them, the share moved more than 0.5 m at the last horizon, their constant-velocity
error, and the last horizon's mean with its interval (sequences as clusters, ``report.claims.confidence``).
At gain 0 every effect is exactly 0.
"""
from __future__ import annotations

import argparse
import logging
import sys
import time
from pathlib import Path

from pvi.experiments import dose
from pvi.params import load_params
from pvi.sim.counterfactual import sequence_effects, summary
from pvi.sim.generate import jobs_from_params
from pvi.train.runs import write_json

log = logging.getLogger("effect")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--ego-reaction-gain", type=float, required=True)
    ap.add_argument("--out", required=True, type=Path, help="effect JSON to write")
    ap.add_argument("--params", default="params.yaml")
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s", stream=sys.stderr)
    t0 = time.perf_counter()
    try:
        params = load_params(args.params)
        cfg = params.get("dose", {}).get("effect")
        if not isinstance(cfg, dict):
            raise ValueError(f"{args.params}: missing key dose.effect (the counterfactual's settings)")
        missing = [k for k in ("sequences", "horizons_s", "branch_every_s", "radius_m") if k not in cfg]
        if missing:
            raise ValueError(f"{args.params}: dose.effect lacks {missing}")
        sim = dose.simulate_params(params, args.ego_reaction_gain)
        jobs = jobs_from_params(dose.DATASET, sim)[: int(cfg["sequences"])]
        per_seq = []
        for i, job in enumerate(jobs):
            per_seq.append(sequence_effects(job, [float(h) for h in cfg["horizons_s"]], float(cfg["branch_every_s"]),
                                            float(cfg["radius_m"])))
            if (i + 1) % 25 == 0 or i + 1 == len(jobs):
                log.info("%d / %d sequences (%.0f s)", i + 1, len(jobs), time.perf_counter() - t0)
        confidence = float(params.get("report", {}).get("claims", {}).get("confidence", 0.95))
        out = {"gain": float(dose.gain_text(args.ego_reaction_gain)), "dataset": dose.dataset_name(args.ego_reaction_gain),
               **summary(per_seq, cfg["horizons_s"], confidence)}
    except (ValueError, KeyError) as e:
        print(f"effect: error: {e}", file=sys.stderr)
        return 2
    write_json(args.out, out)
    log.info("gain %s: %d agent-branches of %d sequences, mean effect @%gs %.3f m (%.0f s)", out["gain"],
             out["agent_branches"], out["sequences"], out["horizons_s"][-1], out["mean_m"][-1], time.perf_counter() - t0)
    return 0


if __name__ == "__main__":
    sys.exit(main())
