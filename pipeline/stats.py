"""Stage `stats`: dataset statistics (paper Table 1 row, Fig. 3) -> JSON + figures (see pvi.data.stats)."""
from __future__ import annotations

import argparse
import json
import logging
import sys
from pathlib import Path

from pvi.data.schema import atomic_output, check_output, write_error_message
from pvi.data.stats import StatsConfig, data_source, run_stats, summary_text
from pvi.params import load_params

log = logging.getLogger("stats")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--interim", required=True, type=Path, help="folder holding data/interim/<dataset>/")
    ap.add_argument("--processed", required=True, type=Path, help="folder holding data/processed/<dataset>/")
    ap.add_argument("--out", required=True, type=Path, help="JSON to write")
    ap.add_argument("--figures", required=True, type=Path, help="folder for the PNG figures and CSV")
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(name)s: %(message)s")
    try:
        check_output(args.out, "file")  # before any input is read
        check_output(args.figures, "folder")
        params = load_params()
        cfg = StatsConfig.from_params(params)
        result = run_stats(args.interim, args.processed, args.figures, cfg)  # each figure written atomically
        for name, stats in result.items():  # provenance: simulated or the path of a real copy
            stats["data"] = data_source(params, name)
        with atomic_output(args.out) as tmp:
            tmp.write_text(json.dumps(result, indent=1, sort_keys=True) + "\n")
    except (FileNotFoundError, KeyError, ValueError) as e:
        log.error("%s", e)
        return 1
    except OSError as e:
        log.error("%s", write_error_message(e.filename or args.out, e))
        return 1
    print(summary_text(result))
    log.info("wrote %s and %s/{closest_approach_cdf.png, accel_vs_distance.png, accel_vs_distance.csv}", args.out, args.figures)
    return 0


if __name__ == "__main__":
    sys.exit(main())
