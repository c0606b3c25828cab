"""The `paper` profile's CI smoke run (docs/results.md "The paper profile"): profiles `mini` + `paper`
+ `paper-smoke` (CPU, a 4-step budget, a small NLL pass; everything else of `paper`: 5 seeds, the
plateau rule, selection on the whole validation split, the bootstrap) on the session's mini data.

1. dvc.yaml expands under the composed params (`dvc stage list` in a scratch DVC repo);
2. the train, evaluate and report stage scripts run end to end, in this process, on one run of
   every kind of training (sampled CV, Joint-beta-cVAE, Trajectron++, Social-GAN; Euro-PVI), and
   REPORT.md's first screen states the budget, seeds and NLL protocol the profile asks for.

The data stages are the session's (the paper profile changes no data param).
"""
from __future__ import annotations

import importlib.util
import json
import subprocess
import sys
from pathlib import Path

import pytest
import yaml

from pvi.profiles import apply, load_profile

pytestmark = pytest.mark.slow

REPO = Path(__file__).resolve().parents[2]
SMOKE_RUNS = ["cv_sampled", "jbcvae_pppv", "tpp_pppv", "sgan_pppv"]


def _script(name: str):
    spec = importlib.util.spec_from_file_location(f"pipeline_{name}_paper", REPO / "pipeline" / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def _paper_params(work: Path) -> dict:
    params = yaml.safe_load((work / "params.yaml").read_text())  # the mini profile
    for name in ("paper", "paper-smoke"):
        apply(params, load_profile(name, REPO / "profiles"))
    return params


def test_paper_profile_expands_the_pipeline(mini_run_session, tmp_path):
    work, env = mini_run_session.work, mini_run_session.env
    params = _paper_params(work)
    for key in ("paper", "paper-smoke"):  # every key of the profiles exists in params.yaml (apply checks parents)
        assert load_profile(key, REPO / "profiles")
    root = tmp_path / "dvc"
    root.mkdir()
    (root / "dvc.yaml").write_text((work / "dvc.yaml").read_text())
    (root / "params.yaml").write_text(yaml.safe_dump(params, sort_keys=False))
    dvc = str(Path(sys.executable).with_name("dvc"))
    subprocess.run([dvc, "init", "--no-scm", "-q"], cwd=root, env=env, check=True, capture_output=True)
    out = subprocess.run([dvc, "stage", "list", "--name-only"], cwd=root, env=env, capture_output=True, text=True)
    assert out.returncode == 0, out.stderr[-2000:]
    stages = out.stdout.split()
    assert "train@europvi-jbcvae_pppv" in stages and "evaluate_transfer@europvi_2hz-cv_sampled" in stages


def test_paper_profile_smoke_run_end_to_end(mini_run_session, tmp_path, monkeypatch):
    work = mini_run_session.work
    params = _paper_params(work)
    assert params["train"]["seeds"] == [0, 1, 2, 3, 4] and params["evaluate"]["nll_max_windows"] == 4
    params["runs"] = {r: params["runs"][r] for r in SMOKE_RUNS}  # one run of every kind of training
    params["scene_runs"] = {}  # SoPhie with its scene raster needs the render stage's features (tests/unit/test_visual.py)
    root = tmp_path / "repo"
    (root / "data/processed").mkdir(parents=True)
    (root / "data/processed/europvi").symlink_to(work / "data/processed/europvi")
    (root / "reports").mkdir()
    (root / "reports/dataset_stats.json").write_text((work / "reports/dataset_stats.json").read_text())
    (root / "dvc.yaml").write_text("stages: {}\n")
    (root / "params.yaml").write_text(yaml.safe_dump(params, sort_keys=False))
    monkeypatch.chdir(root)
    monkeypatch.setenv("MLFLOW_TRACKING_URI", f"sqlite:///{root / 'mlflow.db'}")
    train, evaluate, report = _script("train"), _script("evaluate"), _script("report")
    data = ["--windows=data/processed/europvi/windows", "--splits=data/processed/europvi/splits.parquet"]
    for run in SMOKE_RUNS:
        assert train.main(["--dataset=europvi", f"--run={run}", *data, f"--out=models/europvi/{run}"]) == 0, run
        assert evaluate.main(["--dataset=europvi", f"--run={run}", f"--model=models/europvi/{run}", *data,
                              f"--out=reports/metrics/europvi/{run}.json"]) == 0, run
    assert report.main(["--metrics=reports/metrics", "--stats=reports/dataset_stats.json", "--interim=data/interim",
                        "--processed=data/processed", "--tables=reports/tables", "--figures=reports/figures/report",
                        "--plots=reports/plots", "--report=reports/REPORT.md"]) == 0
    for run in SMOKE_RUNS:
        assert sorted(p.name for p in (root / f"models/europvi/{run}").iterdir()) == [f"seed_{s}" for s in range(5)]
        config = json.loads((root / f"models/europvi/{run}/seed_4/config.json").read_text())
        assert config["steps_done"] <= (4 if run != "cv_sampled" else 0)
        assert json.loads((root / f"reports/metrics/europvi/{run}.json").read_text())["seeds"] == [0, 1, 2, 3, 4]
    text = (root / "reports/REPORT.md").read_text()
    first = text.split("## Sanity")[0]
    assert "at most 4 optimiser steps" in first and "over the last 10 validations" in first
    assert "| Seeds | 5 per learned run (0, 1, 2, 3, 4)" in first and "Welch-Satterthwaite" in first
    assert "KDE NLL from 50 samples per target" in first and "seeded subset of 4 test windows" in first
    assert "**NOT plateaued (budget ran out)" in first  # 4 steps never reach a plateau of 10 validations
