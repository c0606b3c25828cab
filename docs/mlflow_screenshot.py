"""Screenshot of the MLflow UI's run comparison view (README "MLflow"), by headless Chromium.

    python docs/mlflow_screenshot.py --store sqlite:///<copy>/mlflow-test.db --out docs/mlflow_compare.png

Starts `mlflow server` on 127.0.0.1 at a free port over the given store, selects the evaluate runs
of one dataset exactly as the README's filter string does (``tags.dataset = '<dataset>' and
tags.stage = 'evaluate'``), opens the compare page of those runs
(``/#/compare-runs?runs=[...]&experiments=[...]``, the page the UI's "Compare" button opens) in
``chromium --headless`` and writes the PNG.  Needs the `chromium` package (`apt-get install chromium`).
"""
from __future__ import annotations

import argparse
import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
import urllib.parse
import urllib.request
from pathlib import Path

BIN = Path(sys.executable).parent
START_TIMEOUT_S = 120
RENDER_BUDGET_MS = 20000  # virtual time Chromium gives the single-page app to load and render
WINDOW = "1600,2600"  # tall enough for the compare view's parameter and metric tables


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--store", required=True, help="backend store URI holding the mini profile's runs")
    ap.add_argument("--dataset", default="europvi")
    ap.add_argument("--out", type=Path, default=Path("docs/mlflow_compare.png"))
    ap.add_argument("--list-out", type=Path, default=Path("docs/mlflow_runs_filtered.png"),
                    help="screenshot of the experiment's runs list with the filter string typed in")
    args = ap.parse_args(argv)
    browser = shutil.which("chromium") or shutil.which("chromium-browser") or shutil.which("google-chrome")
    if browser is None:
        sys.exit("no chromium / chromium-browser / google-chrome on PATH (apt-get install chromium)")
    import mlflow

    client = mlflow.MlflowClient(tracking_uri=args.store)
    exp = client.get_experiment_by_name("pvi")
    if exp is None:
        sys.exit(f"{args.store}: no experiment 'pvi' (run the mini profile first)")
    filt = f"tags.dataset = '{args.dataset}' and tags.stage = 'evaluate'"
    runs = client.search_runs([exp.experiment_id], filt, order_by=["attributes.run_name ASC"])
    if not runs:
        sys.exit(f"{args.store}: no run matches {filt!r}")
    port = free_port()
    url = f"http://127.0.0.1:{port}"
    with tempfile.TemporaryDirectory() as tmp:
        proc = subprocess.Popen([str(BIN / "mlflow"), "server", "--host", "127.0.0.1", "--port", str(port),
                                 "--workers", "1", "--backend-store-uri", args.store],
                                stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
        try:
            deadline = time.monotonic() + START_TIMEOUT_S
            while True:
                try:
                    with urllib.request.urlopen(f"{url}/health", timeout=2):
                        break
                except OSError:
                    if proc.poll() is not None or time.monotonic() > deadline:
                        sys.exit(f"mlflow server did not start on {url}")
                    time.sleep(0.5)
            query = urllib.parse.urlencode({
                "runs": json.dumps([r.info.run_id for r in runs]), "experiments": json.dumps([exp.experiment_id])})
            page = f"{url}/#/compare-runs?{query}"
            listing = f"{url}/#/experiments/{exp.experiment_id}/runs?" + urllib.parse.urlencode({"searchFilter": filt})
            for target, out, window in ((page, args.out, WINDOW), (listing, args.list_out, "1600,900")):
                out.parent.mkdir(parents=True, exist_ok=True)
                subprocess.run([browser, "--headless", "--no-sandbox", "--disable-gpu", "--hide-scrollbars",
                                f"--user-data-dir={tmp}/profile", f"--window-size={window}",
                                f"--virtual-time-budget={RENDER_BUDGET_MS}", f"--screenshot={out.resolve()}", target],
                               check=True, capture_output=True, timeout=180)
        finally:
            os.killpg(proc.pid, signal.SIGTERM)
            proc.wait(timeout=30)
    print(f"wrote {args.out}: compare view of {len(runs)} runs ({', '.join(r.info.run_name for r in runs)})")
    print(f"wrote {args.list_out}: runs list with the filter {filt!r}")
    print(f"pages: {page}\n       {listing}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
