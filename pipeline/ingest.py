"""Stage `ingest`: raw logs of one dataset -> normalised tables under data/interim/<dataset>.

    python pipeline/ingest.py --dataset D --raw PATH --out data/interim/D [--strict]

Reads params `datasets.D` and `ingest`; checks --out before reading anything, writes one parquet per
table plus quarantine.csv (into a temporary folder renamed over --out when complete) and prints a
summary.  `--strict` (or ingest.strict) makes any quarantine row of severity `defect` a non-zero exit;
so does a loss beyond `ingest.max_drop_share` (annotation rows or tracks kept vs read: the message
names the main causes and their fixes).  Either way no tables are written, and an earlier run's
tables in --out are removed, so extract cannot run on them.  Exit codes: 0 ok, 1 strict / loss
budget, 2 an unreadable input, an output or a params error (the message names the file and field).
"""
from __future__ import annotations

import argparse
import sys

from pvi.formats.ingest import main
from pvi.params import load_params


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--dataset", required=True, help="format / dataset name (europvi, nuscenes, ethucy)")
    p.add_argument("--raw", required=True, help="raw data folder")
    p.add_argument("--out", required=True, help="output folder for the tables")
    p.add_argument("--strict", action="store_true", help="fail on any quarantine row of severity defect")
    p.add_argument("--params", default="params.yaml", help="params file (default: params.yaml)")
    return p.parse_args(argv)


if __name__ == "__main__":
    args = parse_args()
    params = load_params(args.params)
    sys.exit(main(args.dataset, args.raw, args.out, params,
                  strict=args.strict or bool(params["ingest"]["strict"])))
