"""Carry the default-profile run's finished stages between sessions of the project's machine.

The default profile takes ~11 h on the project's 2-core machine; a working session there is
3 h and the machine's untracked files are not always kept between sessions.  So the run is
done in parts, each part a ``dvc repro <targets>`` of whole train + evaluate stages in a
checkout of one fixed commit (``RUN_COMMIT``), and what a later part and the report need is
carried here, in git:

* ``dvc.lock``: the lock entries of every stage run so far (data stages are rerun in each
  part; their outputs are byte-identical for the same params, which ``restore`` lets DVC check);
* ``metrics/``: ``reports/metrics``: each evaluation's metrics JSON, and its per-target parquet
  with only the columns the report reads (seed, target keys, class, closest approach, the
  claims metric ``report.claims.metric`` and the KDE NLL at the last horizon, ``nll_<h>s``, where
  the file has it; the per-target files hold 15 metrics, ~5 MB per nuScenes evaluation, ~120 MB for
  the profile);
* ``mlflow.db.gz``: the MLflow store (train and evaluate runs, params, metrics, tags);
* ``mlartifacts/``: its artifacts **without the model weights**, except those of the runs the
  report's qualitative figure samples (in-domain Trajectron++ and Joint-beta-cVAE P-P + P-V,
  first seed),
  so the repository does not grow by ~90 MB of weights;
* ``stages-<part>.tsv``: when each stage started (UTC), per part;
* ``report/``: once the report stage has run, what it wrote for readers (``REPORT.md``,
  ``tables/``, ``figures/``, ``dataset_stats.json``; not ``plots/``, the figures' data), so the
  finished run's results can be read in git; ``restore`` does not put it back (the report stage
  rewrites it).

    python reports/default-run/carry.py save    RUN_DIR   # after a part: RUN_DIR -> here
    python reports/default-run/carry.py restore RUN_DIR   # before the next part: here -> RUN_DIR

Not for users: ``make repro`` on a machine that keeps its files runs the whole profile in one go.
"""
from __future__ import annotations

import argparse
import gzip
import shutil
import sqlite3
import subprocess
import sys
import tempfile
from pathlib import Path

import pyarrow.parquet as pq
import yaml

from pvi.train.evaluation import TARGET_KEYS, TARGETS_SUFFIX as TARGETS
from pvi.train.loop import MODEL_FILE

HERE = Path(__file__).resolve().parent
RUN_COMMIT = (HERE / "RUN_COMMIT").read_text().split()[0]
RUN_DIR = "/work/run"  # MLflow stores absolute artifact paths: every part runs in this folder
KEEP_WEIGHTS = {"tpp_pppv", "jbcvae_pppv"}  # the qualitative figure's runs (pvi.report.figures)
IN_DOMAIN = {"europvi", "nuscenes"}
KEY_COLUMNS = ("seed", *TARGET_KEYS, "cls", "closest_approach")  # + the claims metric: what the report reads


def _fail(msg: str) -> None:
    sys.exit(f"carry: {msg}")


def _check_run_dir(run: Path) -> None:
    if str(run.resolve()) != RUN_DIR:
        _fail(f"the run folder must be {RUN_DIR} (MLflow's artifact paths are absolute), got {run}")
    head = subprocess.run(["git", "-C", str(run), "rev-parse", "HEAD"], capture_output=True, text=True).stdout.strip()
    if head != RUN_COMMIT:
        _fail(f"{run} is at {head or '(not a git checkout)'}, the run's code is {RUN_COMMIT}: "
              f"git worktree add {RUN_DIR} {RUN_COMMIT}")


def _kept_runs(db: Path, seed: str) -> set[str]:
    """Run ids whose weights are carried: the in-domain train runs of KEEP_WEIGHTS with the first
    seed of ``train.seeds`` (the one the qualitative figure samples)."""
    con = sqlite3.connect(db)
    try:
        tags: dict[str, dict[str, str]] = {}
        for run_id, key, value in con.execute("select run_uuid, key, value from tags"):
            tags.setdefault(run_id, {})[key] = value
    finally:
        con.close()
    return {r for r, t in tags.items()
            if t.get("stage") == "train" and t.get("run") in KEEP_WEIGHTS and t.get("dataset") in IN_DOMAIN
            and t.get("seed") == seed}


def _copy_tree(src: Path, dst: Path, skip=lambda p: False) -> int:
    if dst.exists():
        shutil.rmtree(dst)
    n = 0
    for f in sorted(src.rglob("*")):
        if f.is_file() and not skip(f):
            out = dst / f.relative_to(src)
            out.parent.mkdir(parents=True, exist_ok=True)
            shutil.copyfile(f, out)
            n += 1
    return n


def _carry_targets(src: Path, dst: Path, metric: str, nll: str) -> None:
    """The per-target parquet ``src`` with the report's columns only (its metadata kept)."""
    names = pq.read_schema(src).names
    cols = [*KEY_COLUMNS, metric] + ([nll] if nll in names else [])
    missing = [c for c in cols if c not in names]
    if missing:
        _fail(f"{src}: columns {missing} missing")
    table = pq.read_table(src, columns=cols).replace_schema_metadata(pq.read_schema(src).metadata)
    pq.write_table(table, dst, compression="zstd", compression_level=19)


def save(run: Path) -> None:
    _check_run_dir(run)
    db = run / "mlflow.db"
    for need in (run / "dvc.lock", db, run / "mlartifacts", run / "reports" / "metrics"):
        if not need.exists():
            _fail(f"{need} is missing: nothing to save")
    shutil.copyfile(run / "dvc.lock", HERE / "dvc.lock")
    params = yaml.safe_load((run / "params.yaml").read_text())
    metric, first_seed = params["report"]["claims"]["metric"], str(params["train"]["seeds"][0])
    nll = f"nll_{params['evaluate']['horizons_s'][-1]:g}s"  # the report's "KDE NLL with intervals"
    n_metrics = _copy_tree(run / "reports" / "metrics", HERE / "metrics", skip=lambda f: f.name.endswith(TARGETS))
    for f in sorted((run / "reports" / "metrics").rglob("*" + TARGETS)):
        out = HERE / "metrics" / f.relative_to(run / "reports" / "metrics")
        out.parent.mkdir(parents=True, exist_ok=True)
        _carry_targets(f, out, metric, nll)
        n_metrics += 1
    with tempfile.TemporaryDirectory() as tmp:  # a consistent copy even if a stage is writing
        snap = Path(tmp) / "mlflow.db"
        src, dst = sqlite3.connect(db), sqlite3.connect(snap)
        src.backup(dst)
        src.close()
        dst.close()
        with open(snap, "rb") as f, gzip.GzipFile(HERE / "mlflow.db.gz", "wb", mtime=0) as g:
            shutil.copyfileobj(f, g)
        kept = _kept_runs(snap, first_seed)
    art = run / "mlartifacts"
    n_art = _copy_tree(art, HERE / "mlartifacts",
                       skip=lambda f: f.name == MODEL_FILE and f.relative_to(art).parts[0] not in kept)
    reports = run / "reports"
    n_report = 0
    if (reports / "REPORT.md").exists():  # the report stage has run: what it wrote for readers
        n_report = _copy_tree(reports / "tables", HERE / "report" / "tables")
        n_report += _copy_tree(reports / "figures", HERE / "report" / "figures")
        for name in ("REPORT.md", "dataset_stats.json"):
            shutil.copyfile(reports / name, HERE / "report" / name)
            n_report += 1
    print(f"saved: dvc.lock, {n_metrics} metrics files, mlflow.db.gz, {n_art} artifacts "
          f"(weights of {len(kept)} train runs), {n_report} report files -> {HERE}")


def restore(run: Path) -> None:
    _check_run_dir(run)
    for need in (HERE / "dvc.lock", HERE / "mlflow.db.gz", HERE / "mlartifacts", HERE / "metrics"):
        if not need.exists():
            _fail(f"{need} is missing: nothing to restore")
    for out in (run / "mlflow.db", run / "mlartifacts", run / "reports" / "metrics"):
        if out.exists():
            _fail(f"{out} exists: restore into a fresh checkout only")
    shutil.copyfile(HERE / "dvc.lock", run / "dvc.lock")
    _copy_tree(HERE / "metrics", run / "reports" / "metrics")
    _copy_tree(HERE / "mlartifacts", run / "mlartifacts")
    with gzip.open(HERE / "mlflow.db.gz", "rb") as g, open(run / "mlflow.db", "wb") as f:
        shutil.copyfileobj(g, f)
    print(f"restored into {run}: dvc.lock, reports/metrics, mlflow.db, mlartifacts")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("action", choices=["save", "restore"])
    ap.add_argument("run_dir", type=Path)
    args = ap.parse_args()
    (save if args.action == "save" else restore)(args.run_dir)


if __name__ == "__main__":
    main()
