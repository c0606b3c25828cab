"""Stage `combine@<train set>`: several datasets' windows + splits as one training set
(pvi.experiments.combine), for joint training.

    python pipeline/combine.py --part nuscenes data/processed/joint/nuscenes/windows data/processed/nuscenes/splits.parquet \
        --part europvi_2hz data/processed/joint/europvi_2hz/windows data/processed/europvi/splits.parquet \
        --out data/processed/joint/nuscenes+europvi

Writes <out>/windows/ and <out>/splits.parquet (sequence ids prefixed `<name>:`).  No params.
"""
from __future__ import annotations

import argparse
import logging
import sys
from pathlib import Path

from pvi.data.schema import atomic_output, check_output
from pvi.data.windows import Windows
from pvi.experiments.combine import combine_splits, combine_windows
from pvi.train.runs import read_splits

log = logging.getLogger("combine")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--part", nargs=3, action="append", required=True, metavar=("NAME", "WINDOWS", "SPLITS"))
    ap.add_argument("--out", required=True, type=Path)
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(name)s: %(message)s")
    try:
        check_output(args.out, "folder", "splits.parquet")
        windows = combine_windows({name: Windows.load(w) for name, w, _ in args.part})
        splits = combine_splits({name: read_splits(s) for name, _, s in args.part})
    except (FileNotFoundError, KeyError, ValueError) as e:
        log.error("%s", e)
        return 1
    with atomic_output(args.out) as tmp:  # whole or not at all
        windows.save(tmp / "windows")
        splits.to_parquet(tmp / "splits.parquet", index=False)
    log.info("wrote %s: %d windows, %d targets from %s", args.out, windows.n_windows, int(windows.is_target.sum()),
             ", ".join(name for name, _, _ in args.part))
    return 0


if __name__ == "__main__":
    sys.exit(main())
