"""Stage report: result tables from the MLflow evaluate runs, and the dataset statistics table.

    python pipeline/report.py --metrics reports/metrics --stats reports/dataset_stats.json --out reports/tables

Params: runs, evaluate.  Writes <out>/results.{md,csv,tex} (rows = runs, columns = Best-of-N ADE/FDE
per horizon and dataset, N = max(evaluate.n_samples)) and, when the stats file exists,
<out>/dataset_stats.{md,csv} (the paper's Table 1).
"""
from __future__ import annotations

import argparse
import json
import logging
import sys
from pathlib import Path

from pvi.params import load_params
from pvi.report.results import collect_results
from pvi.report.tables import dataset_stats_table, results_table, write_dataset_stats, write_results
from pvi.train.runs import DATA_ERRORS

log = logging.getLogger("report")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--metrics", required=True, help="folder of <dataset>/<run>.json (evaluate stages)")
    ap.add_argument("--stats", required=True, help="dataset_stats.json (stats stage)")
    ap.add_argument("--out", required=True, help="tables folder")
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    try:
        params = load_params()
        runs = list(params["runs"])
        horizons, n = params["evaluate"]["horizons_s"], max(params["evaluate"]["n_samples"])
        wide = results_table(collect_results(args.metrics, runs), runs, horizons, n)
        written = write_results(wide, args.out, horizons, n)
        stats_path = Path(args.stats)
        if stats_path.exists():
            try:
                stats = json.loads(stats_path.read_text())
            except json.JSONDecodeError as exc:
                raise ValueError(f"{stats_path}: not valid JSON ({exc})") from exc
            written += write_dataset_stats(dataset_stats_table(stats), args.out)
        else:
            log.warning("%s not found: no dataset_stats table", stats_path)
        for path in written:
            log.info("wrote %s", path)
    except DATA_ERRORS as exc:  # a data / params problem: one clear line, no traceback
        log.error("%s", exc)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
