"""ETH/UCY leave-one-out experiment, one command (pvi.experiments.ethucy; README "Experiments").

    python pipeline/ethucy.py --root /data/ethucy --out reports/ethucy

--root: the Social-GAN / Trajectron++ layout <root>/{eth,hotel,univ,zara1,zara2}/{train,val,test}/*.txt.
Params: ethucy_experiment (scenes, runs, n_samples, best_of, frame_step_s, method_settings: each
method's published ETH/UCY settings merged into its runs), extract.ethucy,
ingest.ethucy, runs.<run>, train, evaluate, seed, protocol.  Writes <out>/ethucy.md and
<out>/ethucy.csv (ADE / FDE Best-of-20 per held-out scene and their mean), the windows, models and
metrics JSON of each scene under <out>/work/<scene>/, and MLflow runs ethucy-<scene>/<method>.
"""
from __future__ import annotations

import argparse
import logging
import sys
from pathlib import Path

from pvi.experiments.ethucy import run_leave_one_out
from pvi.formats import IngestError
from pvi.params import load_params
from pvi.train.runs import DATA_ERRORS

log = logging.getLogger("ethucy")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--root", required=True, type=Path, help="ETH/UCY leave-one-out folders")
    ap.add_argument("--out", required=True, type=Path, help="output folder")
    ap.add_argument("--params", default="params.yaml", help="params file")
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    try:
        table = run_leave_one_out(args.root, args.out, load_params(args.params))
    except (IngestError, *DATA_ERRORS) as exc:
        log.error("%s", exc)
        return 1
    log.info("wrote %s and %s (%d scene x run rows)", args.out / "ethucy.md", args.out / "ethucy.csv", len(table))
    return 0


if __name__ == "__main__":
    sys.exit(main())
