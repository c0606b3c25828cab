"""Stage evaluate@<dataset>-<run>: test-split metrics of one trained run.

    python pipeline/evaluate.py --dataset D --run R --model models/D/R --windows DIR --splits FILE \
        --out reports/metrics/D/R.json

Params: seed, protocol (``--protocol`` overrides it), evaluate, runs.R (or visual_runs.R, with --features DIR: the render stage's
folder).  Evaluates every seed of the model folder; writes the metrics JSON (DVC metrics: the mean
over seeds, seed_std), the per-target parquet beside it (<out stem>.targets.parquet: one row per
seed and test target) and logs one MLflow run <D>/<method>[+variant] per seed (stage evaluate,
tag seed) with its metrics and the JSON as an artifact.

Transfer / joint experiments (README "Experiments"): the model trained on D evaluated on another
dataset's windows, e.g. the nuScenes model on Euro-PVI resampled to 2 Hz:

    python pipeline/evaluate.py --dataset nuscenes --run R --model models/nuscenes/R \
        --windows data/processed/europvi_2hz/windows --splits data/processed/europvi/splits.parquet \
        --experiment transfer --eval-dataset europvi_2hz --out reports/metrics/transfer/R.json

(params section <experiment> is then read too).
"""
from __future__ import annotations

import argparse
import logging
import sys

from pvi.params import load_params, with_protocol
from pvi.train.evaluation import evaluate_run
from pvi.train.runs import DATA_ERRORS

log = logging.getLogger("evaluate")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--dataset", required=True)
    ap.add_argument("--run", required=True)
    ap.add_argument("--model", required=True, help="model folder (train stage)")
    ap.add_argument("--windows", required=True)
    ap.add_argument("--splits", required=True)
    ap.add_argument("--out", required=True, help="metrics JSON")
    ap.add_argument("--experiment", default="in_domain", help="MLflow tag experiment: in_domain | transfer | joint")
    ap.add_argument("--eval-dataset", help="dataset of --windows when it is not --dataset (tag eval_dataset)")
    ap.add_argument("--features", help="the render stage's features folder (runs with visual input only)")
    ap.add_argument("--protocol", choices=("leak_free", "paper"),
                    help="this stage's protocol instead of params protocol (the paper_protocol stages: --protocol paper)")
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    try:
        evaluate_run(args.dataset, args.run, args.model, args.windows, args.splits, args.out,
                     with_protocol(load_params(), args.protocol),
                     experiment=args.experiment, eval_dataset=args.eval_dataset,
                     features_dir=args.features)
    except DATA_ERRORS as exc:  # a data / params problem: one clear line, no traceback
        log.error("%s", exc)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
