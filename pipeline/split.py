"""Stage `split`: the interim sequences table of one dataset -> splits.parquet (see pvi.data.splits)."""
from __future__ import annotations

import argparse
import logging
import sys
from pathlib import Path

import pandas as pd

from pvi.data.schema import atomic_output, check_output
from pvi.data.splits import make_splits
from pvi.params import load_params

log = logging.getLogger("split")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--dataset", required=True)
    ap.add_argument("--interim", required=True, type=Path, help="folder with sequences.parquet")
    ap.add_argument("--out", required=True, type=Path, help="splits parquet to write")
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(name)s: %(message)s")
    src = args.interim / "sequences.parquet"
    try:
        check_output(args.out, "file")
        if not src.exists():
            raise FileNotFoundError(f"{src}: interim table missing (run the ingest stage)")
        table, info = make_splits(args.dataset, pd.read_parquet(src), load_params(), source=str(src))
    except (FileNotFoundError, KeyError, ValueError) as e:
        log.error("%s", e)
        return 1
    with atomic_output(args.out) as tmp:
        table.to_parquet(tmp, index=False)
    log.info("%s: wrote %s (%d sequences): %s", args.dataset, args.out, len(table), info)
    return 0


if __name__ == "__main__":
    sys.exit(main())
