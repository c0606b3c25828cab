"""Stage `extract`: interim tables of one dataset -> windows folder (see pvi.data.extract)."""
from __future__ import annotations

import argparse
import json
import logging
import sys
from dataclasses import replace
from pathlib import Path

import pandas as pd

from pvi.data import schema
from pvi.data.extract import ExtractConfig, extract_windows
from pvi.data.schema import OutputError, atomic_output, check_free_space, check_output, write_error_message
from pvi.data.tracks import read_interim
from pvi.params import load_params

log = logging.getLogger("extract")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--dataset", required=True)
    ap.add_argument("--interim", required=True, type=Path, help="folder with the interim parquet tables")
    ap.add_argument("--out", required=True, type=Path, help="windows folder to write")
    ap.add_argument("--params-section", help="dotted params key of the window settings to use instead of "
                    "extract.<dataset> (experiments: transfer.extract, joint.extract)")
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(name)s: %(message)s")

    params = load_params()
    try:
        if args.params_section:
            section = params
            for key in args.params_section.split("."):
                section = section[key]
            params["extract"] = {**params["extract"], args.dataset: section}
        cfg = ExtractConfig.from_params(params, args.dataset)
        if args.params_section:
            cfg = replace(cfg, params_key=args.params_section)
        check_output(args.out, "folder", "meta.json")
        tables = read_interim(args.interim)
        if tables["sequences"].empty:
            raise ValueError(f"{args.interim / 'sequences.parquet'}: no sequences (ingest kept none: see "
                             f"{args.interim / 'quarantine.csv'}); nothing to extract")
        windows, summary = extract_windows(
            tables["sequences"], tables["frames"], tables["agents"], cfg, source=str(args.interim / "agents.parquet")
        )
    except KeyError as e:
        log.error("params.yaml or interim tables: missing key %s", e)
        return 1
    except (FileNotFoundError, ValueError) as e:
        log.error("%s", e)
        return 1
    except MemoryError as e:  # a safety net: the sizes are bounded by extract.max_sequence_* first
        log.error("%s: out of memory while extracting (%s); lower extract.max_sequence_mib to drop the "
                  "largest sequences, or give the stage more memory", args.interim, e)
        return 1
    dropped = pd.DataFrame(summary["sequences_dropped_too_large"], columns=list(schema.QUARANTINE))
    try:
        check_free_space(args.out, windows.nbytes(), "the windows")
        with atomic_output(args.out) as tmp:  # replaces a previous windows folder whole, or leaves it as it was
            windows.save(tmp)
            dropped.to_csv(tmp / "quarantine.csv", index=False, lineterminator="\n")
            (tmp / "summary.json").write_text(json.dumps(summary, indent=1, sort_keys=True) + "\n")
    except OutputError as e:
        log.error("%s", e)
        return 1
    except OSError as e:
        log.error("%s", write_error_message(args.out, e))
        return 1
    if len(dropped):
        log.warning("%d sequence(s) dropped as too large to extract (%s/quarantine.csv): %s", len(dropped),
                    args.out, ", ".join(dropped["record"].head(5)) + (", ..." if len(dropped) > 5 else ""))
    log.info(
        "%s: wrote %d windows, %d agent rows, %d targets (%s) to %s; dropped %d of %d candidate windows without a target",
        args.dataset, summary["n_windows"], summary["n_agent_rows"], summary["n_targets"],
        summary["targets_per_class"], args.out, summary["windows_dropped_no_target"], summary["candidate_windows"],
    )  # fmt: skip
    if summary["agent_rows_excluded_by_class"]:
        log.info("agent rows of classes outside extract.keep_classes: %s", summary["agent_rows_excluded_by_class"])
    return 0


if __name__ == "__main__":
    sys.exit(main())
