"""The ingest stage's library side: reader options from params, the raw-folder check, one run.

``pipeline/ingest.py`` only parses arguments and prints; everything it does is here (testable).
"""
from __future__ import annotations

import shutil
import sys
from pathlib import Path
from typing import Any

import pandas as pd

from pvi.formats import build_reader
from pvi.data.schema import OutputError, check_output
from pvi.formats.common import (
    DEFECT,
    SHARED_OPTIONS,
    IngestError,
    Tables,
    loss_budget,
    read_error,
    summarise,
    write_tables,
)

PIPELINE_KEYS = ("source", "raw", "val_ids")  # keys of datasets.<D> that are not reader options
MARKER = "sequences.parquet"  # what makes a folder an earlier output of this stage
SIM_MARKER = "NOT_SIMULATED.txt"  # what the simulate stage leaves when source is real


def reader_options(params: dict[str, Any], dataset: str) -> dict[str, Any]:
    """Options of dataset ``dataset``'s reader: ``ingest.<dataset>`` (defaults for formats not in
    ``datasets``), overridden by ``datasets.<dataset>`` without the pipeline keys, plus the shared
    ``ingest`` keys (``SHARED_OPTIONS``: frame-step and clock tolerances, plausibility bounds)."""
    ingest = params.get("ingest") or {}
    opts = dict(ingest.get(dataset) or {})
    ds = (params.get("datasets") or {}).get(dataset) or {}
    opts.update({k: v for k, v in ds.items() if k not in PIPELINE_KEYS})
    missing = [k for k in SHARED_OPTIONS if k not in ingest]
    if missing:
        raise ValueError(f"params.yaml: ingest lacks {missing}")
    opts.update({k: ingest[k] for k in SHARED_OPTIONS})
    opts["max_speed_mps"] = {str(k): float(v) for k, v in ingest["max_speed_mps"].items()}
    if "auto_step_range_s" in opts:
        opts["auto_step_range_s"] = tuple(opts["auto_step_range_s"])
    return opts


def check_raw(raw: str | Path, dataset: str) -> Path:
    """The raw path, or ``IngestError`` when it is missing or only holds the simulator's marker."""
    raw = Path(raw)
    if not raw.exists():
        raise IngestError(raw, f"datasets.{dataset}.raw", "raw data path not found")
    if raw.is_dir() and (raw / SIM_MARKER).exists() and [p.name for p in raw.iterdir()] == [SIM_MARKER]:
        raise IngestError(raw, f"datasets.{dataset}.raw",
                          f"datasets.{dataset}.raw points at the simulator's folder but source is real "
                          f"(only {SIM_MARKER} is there): set datasets.{dataset}.raw to your copy of "
                          f"the data")
    return raw


def read(dataset: str, raw: str | Path, out: str | Path, params: dict[str, Any]) -> Tables:
    """Read ``raw`` with the reader of ``dataset`` (``out`` is checked before anything is read).
    A file that cannot be read (a symbolic link loop, a folder where a file is expected, no
    permission) is an ``IngestError`` naming that path, never taken for a write error."""
    reader = build_reader(dataset, **reader_options(params, dataset))
    check_output(out, "folder", MARKER)
    raw = check_raw(raw, dataset)
    try:
        return reader.read(raw)
    except OSError as e:
        raise read_error(e.filename or raw, e) from None


def run(dataset: str, raw: str | Path, out: str | Path, params: dict[str, Any]) -> tuple[Tables, list[Path]]:
    """Read ``raw`` with the reader of ``dataset`` and write the tables under ``out`` (checked
    before anything is read; written whole or not at all, see ``write_tables``)."""
    tables = read(dataset, raw, out, params)
    return tables, write_tables(tables, out)


def remove_stale(out: str | Path) -> str:
    """After a failed ingest: remove the tables an earlier run left in ``out`` (they do not describe
    this input, and extract would run on them without a word); returns a note for the message."""
    out = Path(out)
    if not (out.is_dir() and (out / MARKER).exists()):
        return ""
    shutil.rmtree(out)
    return f"\n  the earlier tables in {out} were removed: they do not describe this input"


def format_summary(dataset: str, tables: Tables, written: list[Path]) -> str:
    """A readable summary: counts per class, sequences, dt, quarantine counts by reason."""
    s = summarise(tables)
    lines = [f"ingest {dataset}: {s['sequences']} sequences {s['source_splits']}, {s['frames']} frames"]
    if s["dt_s"]:
        lines.append("  dt [s]: min {min:.4g}  median {median:.4g}  max {max:.4g}".format(**s["dt_s"]))
    lines.append(f"  agent rows per class: {s['agent_rows_per_class']}")
    lines.append(f"  tracks per class:     {s['tracks_per_class']}")
    lines.append(f"  sensors: {s['sensor_rows']} rows ({s['sensor_files_existing']} files exist), "
                 f"{s['calibrations']} calibrations")
    lines.append(f"  quarantine: {s['quarantine_rows']} rows, {s['quarantine_defects']} of them defects "
                 f"(severity / action / kind):")
    lines += [f"    {n:8d}  {k}" for k, n in s["quarantine_by_reason"].items()]
    lines += [f"  wrote {p} ({p.stat().st_size} bytes)" for p in written]
    return "\n".join(lines)


def format_rows(q: pd.DataFrame, limit: int) -> str:
    """The first ``limit`` quarantine rows, one per line."""
    rows = [f"  {r.file} | {r.field} | {r.record} | {r.action} ({r.severity}) | {r.reason}"
            for r in q.head(limit).itertuples(index=False)]
    if len(q) > limit:
        rows.append(f"  ... and {len(q) - limit} more (see {q.attrs.get('csv', 'quarantine.csv')})")
    return "\n".join(rows)


def main(dataset: str, raw: str, out: str, params: dict[str, Any], strict: bool) -> int:
    """Run the stage; exit code 0 ok, 1 strict and defect rows or the loss budget exceeded (no
    tables written: an earlier run's are removed), 2 a data, output or params error."""
    try:
        tables = read(dataset, raw, out, params)
        failure = _failure(dataset, tables, params, strict)
        if failure:
            print(format_summary(dataset, tables, []))
            print(f"{failure}{remove_stale(out)}", file=sys.stderr)
            return 1
        written = write_tables(tables, out)
    except OutputError as e:
        print(f"ingest {dataset}: error: {e}", file=sys.stderr)
        return 2
    except IngestError as e:
        print(f"ingest {dataset}: error: {e}{remove_stale(out)}", file=sys.stderr)
        return 2
    except OSError as e:  # writing the tables (disk full, permissions)
        print(f"ingest {dataset}: error writing {out}: {e}{remove_stale(out)}", file=sys.stderr)
        return 2
    except ValueError as e:  # unknown format / reader options: a params problem
        print(f"ingest {dataset}: error in params: {e}{remove_stale(out)}", file=sys.stderr)
        return 2
    print(format_summary(dataset, tables, written))
    return 0


def _failure(dataset: str, tables: Tables, params: dict[str, Any], strict: bool) -> str:
    """Why the tables must not be written ('' when they may): strict mode with defect rows, or more
    lost than ``ingest.max_drop_share`` (``loss_budget``)."""
    q = tables.quarantine
    defects = q[q["severity"] == DEFECT]
    if strict and len(defects):
        defects.attrs["csv"] = "the quarantine (not written; rerun without strict to write it)"
        return (f"ingest {dataset}: strict mode: {len(defects)} quarantine row(s) of severity {DEFECT} "
                f"({len(q) - len(defects)} info rows do not count); no tables were written:\n"
                f"{format_rows(defects, int(params['ingest']['max_rows_printed']))}")
    share = params["ingest"].get("max_drop_share")
    if share is None:
        raise ValueError("params.yaml: ingest.max_drop_share is missing (the share of annotation rows / "
                         "tracks ingest may drop, e.g. 0.05)")
    budget = loss_budget(tables, float(share))
    return f"ingest {dataset}: {budget}" if budget else ""
