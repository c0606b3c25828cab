"""Stage `resample`: interim tables of one dataset at a coarser frame step (pvi.experiments.resample).

    python pipeline/resample.py --interim data/interim/europvi --out data/interim/europvi_2hz

Params: transfer.resample (target_dt_s, rel_tolerance).  Writes the resampled sequences / frames /
agents tables and copies every other file of the interim folder (sensors, calibrations,
quarantine report) unchanged; logs the kept / total frame and agent-row counts.
"""
from __future__ import annotations

import argparse
import json
import logging
import shutil
import sys
from pathlib import Path

from pvi.data.schema import atomic_output, check_output
from pvi.data.tracks import INTERIM_TABLES, read_interim
from pvi.experiments.resample import resample_interim
from pvi.params import load_params

log = logging.getLogger("resample")
SUMMARY_FILE = "resample.json"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--interim", required=True, type=Path, help="interim folder of the source dataset")
    ap.add_argument("--out", required=True, type=Path, help="interim folder to write")
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(name)s: %(message)s")
    cfg = load_params()["transfer"]["resample"]
    try:
        check_output(args.out, "folder", "sequences.parquet")
        tables = read_interim(args.interim)
        out, summary = resample_interim(tables, float(cfg["target_dt_s"]), float(cfg["rel_tolerance"]),
                                        source=str(args.interim))
    except (FileNotFoundError, KeyError, ValueError) as e:
        log.error("%s", e)
        return 1
    with atomic_output(args.out) as tmp:  # whole or not at all
        tmp.mkdir()
        for path in sorted(args.interim.iterdir()):
            if path.is_file() and path.stem not in INTERIM_TABLES:
                shutil.copy2(path, tmp / path.name)
        for name in INTERIM_TABLES:
            out[name].to_parquet(tmp / f"{name}.parquet", index=False)
        (tmp / SUMMARY_FILE).write_text(json.dumps(summary, indent=1, sort_keys=True) + "\n")
    log.info("wrote %s: dt %s s (x%s), kept %d of %d frames and %d of %d agent rows", args.out,
             summary["target_dt"], summary["factors"], summary["frames_kept"], summary["frames_in"],
             summary["agent_rows_kept"], summary["agent_rows_in"])
    return 0


if __name__ == "__main__":
    sys.exit(main())
