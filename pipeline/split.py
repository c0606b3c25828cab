"""Stage `split`: the interim sequences table of one dataset -> splits.parquet (see pvi.data.splits)."""
from __future__ import annotations

import argparse
import logging
import sys
from pathlib import Path

import pandas as pd

from pvi.data.schema import atomic_output, check_output, write_error_message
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
        sequences = pd.read_parquet(src)
        if sequences.empty:
            raise ValueError(f"{src}: no sequences (ingest kept none: see {args.interim / 'quarantine.csv'}); "
                             f"nothing to split")
        table, info = make_splits(args.dataset, sequences, load_params(), source=str(src))
    except (FileNotFoundError, KeyError, ValueError) as e:
        log.error("%s", e)
        return 1
    try:
        with atomic_output(args.out) as tmp:
            table.to_parquet(tmp, index=False)
    except OSError as e:
        log.error("%s", write_error_message(args.out, e))
        return 1
    log.info("%s: wrote %s (%d sequences): %s", args.dataset, args.out, len(table), info)
    return 0


if __name__ == "__main__":
    sys.exit(main())
