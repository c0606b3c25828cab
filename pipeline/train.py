"""Stage train@<dataset>-<run>: train (or, for the CV baselines, just validate) one run of the matrix.

    python pipeline/train.py --dataset D --run R --windows DIR --splits FILE --out models/D/R

Params: protocol (``--protocol`` overrides it: the paper_protocol stages), train (overridden by the mapping at
``--train-section KEY``: the dose_train stages' ``dose.train``), runs.R (or visual_runs.R, with --features DIR: the render stage's
folder).  Trains once per seed of train.seeds (train.parallel_seeds at a time, one process each): writes
<out>/seed_<k>/model.pt and <out>/seed_<k>/config.json and logs one MLflow run <D>/<method> per
seed (stage train, tag seed; metrics steps, wall_time_s, plateaued).  A killed run resumes from
<checkpoints>/seed_<k>/checkpoint.pt (--checkpoints, default <out>; dvc.yaml passes
checkpoints/<D>/<R>, a folder DVC does not delete) when run again with the same params and data
(finished seeds are restored, not retrained); other params or data start afresh (the checkpoint's
fingerprint).

Several processes (CPU/gloo or one GPU each/nccl, pvi.train.distributed); the ``--`` is needed
because torchrun would read ``--run`` as an abbreviation of its own ``--run-path``:

    torchrun --nproc_per_node=2 pipeline/train.py -- --dataset D --run R --windows DIR --splits FILE --out DIR
"""
from __future__ import annotations

import argparse
import logging
import sys

from pvi.params import load_params, with_protocol, with_train_section
from pvi.train.runs import DATA_ERRORS, SeedProcessDied, train_run

log = logging.getLogger("train")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--dataset", required=True)
    ap.add_argument("--run", required=True)
    ap.add_argument("--windows", required=True, help="windows folder (extract stage)")
    ap.add_argument("--splits", required=True, help="splits parquet (split stage)")
    ap.add_argument("--out", required=True, help="model folder")
    ap.add_argument("--checkpoints", help="folder of the resumable checkpoint (default: --out); under dvc repro a "
                                          "folder that is not a stage output, since DVC deletes outputs first")
    ap.add_argument("--features", help="the render stage's features folder (runs with visual input only)")
    ap.add_argument("--stop-after-steps", type=int, default=None,
                    help="testing aid: stop (as if killed) at the first validation after this many optimiser "
                         "steps of the stage (all seeds counted), leaving the checkpoints")
    ap.add_argument("--protocol", choices=("leak_free", "paper"),
                    help="this stage's protocol instead of params protocol (the paper_protocol stages: --protocol paper)")
    ap.add_argument("--train-section", help="dotted params key whose entries override params train for this stage "
                                            "(the dose_train stages: --train-section dose.train)")
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    try:
        train_run(args.dataset, args.run, args.windows, args.splits, args.out,
                  with_train_section(with_protocol(load_params(), args.protocol), args.train_section),
                  stop_after=args.stop_after_steps, checkpoint_dir=args.checkpoints, features_dir=args.features)
    except (*DATA_ERRORS, SeedProcessDied) as exc:  # a data / params problem, a killed seed process: one clear line
        log.error("%s", exc)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
