"""Time simulate + ingest + extract (+ split) of the default profile, per dataset.

Runs the stage scripts exactly as dvc.yaml does, into a temporary folder (data/ is left alone), and
prints wall time per step, peak RSS per step and output sizes.  Usage:

    .venv/bin/python bench/data_pipeline.py [--datasets europvi nuscenes] [--keep DIR]
"""
from __future__ import annotations

import argparse
import resource
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path


def du(path: Path) -> int:
    return sum(p.stat().st_size for p in path.rglob("*") if p.is_file()) if path.exists() else 0


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--datasets", nargs="+", default=["europvi", "nuscenes"])
    ap.add_argument("--keep", help="write into this folder and keep it")
    args = ap.parse_args()
    root = Path(args.keep) if args.keep else Path(tempfile.mkdtemp(prefix="pvi-bench-"))
    py = sys.executable
    total = 0.0
    rows = []
    for ds in args.datasets:
        raw, interim, win = root / "raw" / ds, root / "interim" / ds, root / "processed" / ds / "windows"
        steps = [
            ("simulate", [py, "pipeline/simulate.py", "--dataset", ds, "--out", str(raw)], raw),
            ("ingest", [py, "pipeline/ingest.py", "--dataset", ds, "--raw", str(raw), "--out", str(interim)], interim),
            ("extract", [py, "pipeline/extract.py", "--dataset", ds, "--interim", str(interim), "--out", str(win)], win),
            ("split", [py, "pipeline/split.py", "--dataset", ds, "--interim", str(interim),
                       "--out", str(root / "processed" / ds / "splits.parquet")], root / "processed" / ds / "splits.parquet"),
        ]
        for name, cmd, out in steps:
            before = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss
            t0 = time.perf_counter()
            proc = subprocess.run(cmd, capture_output=True, text=True)
            dt = time.perf_counter() - t0
            if proc.returncode:
                print(proc.stdout[-2000:], proc.stderr[-3000:], file=sys.stderr)
                raise SystemExit(f"{name}@{ds} failed")
            peak = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss
            size = du(out) if out.is_dir() else out.stat().st_size
            total += dt
            rows.append((f"{name}@{ds}", dt, max(peak, before) / 1024, size / 2**20))
    print(f"{'step':<20}{'seconds':>10}{'peak RSS MiB':>14}{'output MiB':>12}")
    for r in rows:
        print(f"{r[0]:<20}{r[1]:>10.1f}{r[2]:>14.0f}{r[3]:>12.1f}")
    print(f"{'total':<20}{total:>10.1f}   (target: under 600 s for simulate+ingest+extract on 2 cores)")
    print("note: peak RSS is the maximum over child processes so far (ru_maxrss of children)")
    if not args.keep:
        shutil.rmtree(root)


if __name__ == "__main__":
    main()
