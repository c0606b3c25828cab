"""`make baseline`: run the mini profile end to end in a temporary copy and (re)write
tests/regression/mini_baseline.json with every metric and data statistic; prints the diff
against the previous baseline.

    python tests/regression/make_baseline.py [--keep DIR]
"""
from __future__ import annotations

import argparse
import json
import sys
import tempfile
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # tests/: mini_run, regression.compare
import mini_run  # noqa: E402
from regression.compare import BASELINE, diff_lines, write_baseline  # noqa: E402


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--keep", type=Path, help="run in this (new) folder and keep it, instead of a temporary one")
    args = ap.parse_args(argv)
    with tempfile.TemporaryDirectory(prefix="pvi-baseline-") as tmp:
        work = args.keep or Path(tmp) / "repo"
        print(f"mini profile: dvc repro in {work} ...", flush=True)
        server = mini_run.start_forkserver(work, mini_run.make_copy(work))  # as the test session does
        try:
            mini_run.repro(work, server.env)
        finally:
            server.stop()
        snap = mini_run.snapshot(work)
    old = json.loads(BASELINE.read_text()) if BASELINE.exists() else {}
    write_baseline(snap)
    lines = diff_lines(old, snap)
    print(f"wrote {BASELINE} ({len(snap['metrics'])} metrics, {len(snap['stats'])} statistics)")
    print(f"{len(lines)} changed values against the previous baseline" + (":" if lines else ""))
    for line in lines:
        print("  " + line)
    return 0


if __name__ == "__main__":
    sys.exit(main())
