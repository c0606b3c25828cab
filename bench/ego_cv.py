"""How much of the ego's next seconds its observation shows: on each dose simulation's test windows, the
constant-velocity error of the ego's position at the end of the horizon (velocity from its last two observed
positions), how often its speed changes by more than 1 m/s over the horizon, and the same error of the
prediction targets for scale.  The dose experiment's reactions start from the ego's next seconds (time to
collision, yielding), so a large ego error says its observed motion carries little of what the agents react
to (docs/experiments.md "What if the model knew the ego's future?").  Exploratory: no verdicts.

    .venv/bin/python bench/ego_cv.py --root /path/to/dose/run [--gains 0.0 1.0 2.0]
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
import pandas as pd

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "src"))

from pvi.data.schema import CLASS_ID  # noqa: E402
from pvi.data.windows import Windows  # noqa: E402
from pvi.experiments import dose  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--root", type=Path, required=True, help="a dose run's folder (data/processed/dose/<dataset>/)")
    ap.add_argument("--gains", type=float, nargs="+", default=[0.0, 1.0, 2.0])
    ap.add_argument("--split", default="test")
    args = ap.parse_args()
    for g in args.gains:
        folder = args.root / "data/processed/dose" / dose.dataset_name(g)
        w = Windows.load(folder / "windows")
        split = pd.read_parquet(folder / "splits.parquet").set_index("sequence")["split"]
        rows = w.windows["sequence"].map(split).eq(args.split).to_numpy()[w.agent_window]  # (A,)
        horizon = w.pred_len * w.dt
        v = (w.hist[:, -1] - w.hist[:, -2]) / w.dt  # (A, 2) last observed velocity
        ok = w.hist_mask[:, -1] & w.hist_mask[:, -2] & w.fut_mask[:, -1] & rows
        err = np.linalg.norm(w.fut[:, -1] - (w.hist[:, -1] + v * horizon), axis=1)  # (A,)
        dspeed = np.linalg.norm((w.fut[:, -1] - w.fut[:, -2]) / w.dt, axis=1) - np.linalg.norm(v, axis=1)
        ego, tgt = ok & (w.cls == CLASS_ID["ego"]), ok & w.is_target
        print(f"gain {g:g} ({args.split}: {ego.sum()} ego rows, {tgt.sum()} targets): ego constant-velocity error at "
              f"{horizon:g} s mean {err[ego].mean():.2f} m, median {np.median(err[ego]):.2f} m, > 1 m in "
              f"{np.mean(err[ego] > 1):.0%}; its speed falls by > 1 m/s in {np.mean(dspeed[ego] < -1):.0%}, rises by "
              f"> 1 m/s in {np.mean(dspeed[ego] > 1):.0%}; the targets' error mean {err[tgt].mean():.2f} m")


if __name__ == "__main__":
    main()
