"""DVC stage `simulate`: write the embedded default raw logs of one dataset.

    python pipeline/simulate.py --dataset {europvi|nuscenes} --out data/raw/<dataset>

Reads params.yaml (`seed`, `simulate.<dataset>`, `datasets.<dataset>.source`, and for Euro-PVI
`datasets.europvi.val_ids`).  When the dataset's source is not `simulated`, only
`<out>/NOT_SIMULATED.txt` is written.  See `pvi.sim` for what is simulated and the formats; the
camera / lidar files (`simulate.<dataset>.sensors`) are written by the same per-sequence workers,
into a temporary folder beside `--out` that replaces it only when everything is written (a failed
or killed run leaves the earlier folder as it was).

The dose-response experiment's simulations (params ``dose``, ``pvi.experiments.dose``):

    python pipeline/simulate.py --dataset europvi --ego-reaction-gain G --params-section dose.simulate \
        --out data/raw/dose/europvi_gG

the Euro-PVI simulator with ``social_force.ego_reaction_gain`` G and the dotted overrides of
``simulate.europvi`` in ``dose.simulate``; always simulated, whatever ``datasets.europvi.source`` is.
"""
from __future__ import annotations

import argparse
import logging
import os
import sys
import time

from pvi.data.schema import atomic_output, die_with_parent, write_error_message
from pvi.experiments import dose
from pvi.params import load_params
from pvi.sim.generate import simulate_dataset


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--dataset", required=True, choices=["europvi", "nuscenes"])
    ap.add_argument("--out", required=True, help="output folder (data/raw/<dataset>)")
    ap.add_argument("--params", default="params.yaml")
    ap.add_argument("--workers", type=int, default=None, help="processes (default: simulate.workers)")
    ap.add_argument("--ego-reaction-gain", type=float, default=None,
                    help="the dose-response experiment: simulate with this social_force.ego_reaction_gain")
    ap.add_argument("--params-section", default="dose.simulate",
                    help="with --ego-reaction-gain: dotted overrides of simulate.<dataset> (default: dose.simulate)")
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s", stream=sys.stderr)
    t0 = time.perf_counter()
    os.register_at_fork(after_in_child=die_with_parent)  # the per-sequence workers die with this process
    try:
        params = load_params(args.params)
        if args.ego_reaction_gain is not None:
            if args.dataset != dose.DATASET:
                raise ValueError(f"--ego-reaction-gain: the dose-response experiment simulates {dose.DATASET}, "
                                 f"not {args.dataset}")
            params = dose.simulate_params(params, args.ego_reaction_gain, args.params_section)
        with atomic_output(args.out) as tmp:  # whole or not at all: a killed or failed run leaves the earlier folder
            summary = simulate_dataset(args.dataset, params, tmp, workers=args.workers)
    except (ValueError, FileNotFoundError) as e:
        print(f"simulate: error: {e}", file=sys.stderr)
        return 2
    except OSError as e:  # a full disk, a read-only --out, ...: the raw folder is incomplete
        print(f"simulate: error: {write_error_message(args.out, e)}", file=sys.stderr)
        return 2
    logging.getLogger("simulate").info("%s done in %.1f s: %s", args.dataset, time.perf_counter() - t0,
                                       {k: v for k, v in summary.items() if k != "table_bytes"})
    return 0


if __name__ == "__main__":
    sys.exit(main())
