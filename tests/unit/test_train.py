"""Training loop (selection, checkpoints, resume), seeding, tracking helpers, and the train ->
evaluate -> report stages end to end on tiny synthetic windows into a temporary MLflow store."""
from __future__ import annotations

import importlib.util
import json
import math
import os
import random
import shutil
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
import torch
import yaml
from torch import nn

from pvi.models import build_model
from pvi.models.base import masked_ade
from pvi.models.cv import CVConfig, ConstantVelocity
from pvi.train import tracking
from pvi.train.loop import CHECKPOINT, MODEL_FILE, TrainConfig, fit, peek_checkpoint, resolve_train_config
from pvi.train.seeding import derive_seed, get_rng_state, seed_everything, set_rng_state
from synth_windows import splits_for, straight_windows

REPO = Path(__file__).resolve().parents[2]
SPLIT_OF = {"s0": "train", "s1": "val", "s2": "test"}
DATASETS = {"europvi": dict(dt=0.1, obs_len=5, pred_len=30, seed=1), "nuscenes": dict(dt=0.5, obs_len=4, pred_len=6, seed=2)}
RUNS = ("cv", "cv_sampled")


def _cfg(**kw) -> TrainConfig:
    base = dict(device="cpu", max_steps=4, batch_size=2, lr=0.05, grad_clip_norm=1.0, val_n_samples=5,
                val_horizons_s=[1.0, 3.0], val_every_steps=1)
    return TrainConfig(**{**base, **kw})


class NoisyGain(ConstantVelocity):
    """A trainable toy: CV with a learnable velocity gain and RNG-dependent loss noise (so a resume
    that lost the RNG state or the optimizer state would end elsewhere)."""

    def __init__(self, *args, **kw) -> None:
        super().__init__(*args, **kw)
        self.gain = nn.Parameter(torch.rand(()))  # drawn from the seeded global RNG

    def predict(self, batch):
        last = batch.hist[:, -1:]  # (A, 1, 2)
        return last + self.gain * (super().predict(batch) - last)  # (A, pred_len, 2)

    def _loss(self, batch):
        ade = masked_ade(self.predict(batch) + 0.05 * torch.randn(batch.n_agents, batch.pred_len, 2), batch)
        return {"loss": ade, "ade": ade.detach()}


def _windows():
    w = straight_windows(n_windows=9, seed=5)
    splits = splits_for(w, SPLIT_OF)
    return w.split("train", splits), w.split("val", splits)


def _fit(out, fingerprint="fp", **kw):
    seed_everything(11)
    model = NoisyGain(CVConfig(), pp=False, pv=True)
    train_w, val_w = _windows()
    res = fit(model, train_w, val_w, _cfg(**{k: v for k, v in kw.items() if k != "stop_after"}), protocol="leak_free",
              select_split="val", seed=3, out_dir=out, fingerprint=fingerprint, stop_after=kw.get("stop_after"))
    return model, res


# -- seeding ----------------------------------------------------------------------------------
def test_derive_seed_is_stable_and_distinct():
    assert derive_seed(1, 2) == derive_seed(1, 2)
    assert len({derive_seed(1, k) for k in range(20)} | {derive_seed(2, 0)}) == 21
    assert 0 <= derive_seed(123456789, 7) < 2**31


def test_rng_state_round_trip_through_a_weights_only_file(tmp_path):
    seed_everything(5)
    state = get_rng_state()
    expected = (random.random(), np.random.rand(), torch.rand(()).item())
    torch.save(state, tmp_path / "rng.pt")
    seed_everything(99)
    set_rng_state(torch.load(tmp_path / "rng.pt", weights_only=True))
    assert (random.random(), np.random.rand(), torch.rand(()).item()) == expected


# -- loop ---------------------------------------------------------------------------------------
def test_cv_with_zero_steps_validates_once_and_writes_the_model(tmp_path):
    train_w, val_w = _windows()
    model = build_model("cv", {}, False, False)
    res = fit(model, train_w, val_w, _cfg(max_steps=0), protocol="leak_free", select_split="val", seed=3,
              out_dir=tmp_path, fingerprint="fp")
    assert res.finished and res.best_step == 0 and res.select_metric == "val/fde_3s_n5"
    assert res.steps_done == 0 and not res.plateaued
    assert [h["step"] for h in res.history] == [0]
    assert res.history[0]["val/fde_3s_n5"] == pytest.approx(0.0, abs=1e-5)
    assert res.history[0]["val/n_targets"] == int(val_w.is_target.sum())
    assert torch.load(tmp_path / MODEL_FILE, weights_only=True) == {}
    assert not (tmp_path / CHECKPOINT).exists()


def test_training_improves_and_selects_the_best_epoch(tmp_path):
    model, res = _fit(tmp_path)
    values = [h["val/fde_3s_n5"] for h in res.history]
    assert [h["step"] for h in res.history] == [1, 2, 3, 4]
    assert res.best_value == min(values) and res.best_step == 1 + values.index(min(values))
    assert values[-1] < values[0]  # the gain moves towards 1
    assert set(res.history[0]) >= {"train/loss", "train/ade", "val/ade_1s_n5", "val/fde_1s_n5"}
    saved = torch.load(tmp_path / MODEL_FILE, weights_only=True)
    torch.testing.assert_close(saved["gain"], model.gain.detach())


def test_each_validation_logs_where_the_seed_is(tmp_path, caplog):
    """One progress line per validation (no progress bar: the seeds' worker processes share a terminal):
    the step of the budget, the selection metric now and at its best, the times; values from the history."""
    import logging

    with caplog.at_level(logging.INFO, logger="pvi.train.loop"):
        _, res = _fit(tmp_path)
    lines = [r.getMessage() for r in caplog.records if r.getMessage().startswith("seed ")]
    assert len(lines) == len(res.history) == 4
    values = [h["val/fde_3s_n5"] for h in res.history]
    for k, (line, h) in enumerate(zip(lines, res.history)):
        best = min(range(k + 1), key=lambda i: values[i])
        assert line.startswith(f"seed 3: step {h['step']} of 4, val/fde_3s_n5 {values[k]:.4f} "
                               f"(best {values[best]:.4f} at step {res.history[best]['step']}), ")
        assert " s/step, validation " in line and " min so far, up to ~" in line
    assert lines[-1].endswith("up to ~0 min of steps left")
    from pvi.train.loop import progress_line
    assert progress_line(0, 100, 1500, "val/fde_3s_n20", 0.5, {"value": 0.45, "step": 50}, 0.6, 2.0, 90.0) == (
        "seed 0: step 100 of 1500, val/fde_3s_n20 0.5000 (best 0.4500 at step 50), 0.600 s/step, validation 2.0 s, "
        "1.5 min so far, up to ~14 min of steps left")


def test_killed_run_resumes_to_the_same_weights(tmp_path):
    full_model, full = _fit(tmp_path / "full")
    _, part = _fit(tmp_path / "resumed", stop_after=2)
    assert not part.finished and part.steps_done == 2
    assert (tmp_path / "resumed" / CHECKPOINT).exists() and not (tmp_path / "resumed" / MODEL_FILE).exists()
    ckpt = torch.load(tmp_path / "resumed" / CHECKPOINT, weights_only=True)
    assert ckpt["step"] == 2 and ckpt["optimizer"] is not None and "rng" in ckpt
    resumed_model, resumed = _fit(tmp_path / "resumed")
    assert resumed.finished and resumed.history == full.history
    assert torch.equal(resumed_model.gain, full_model.gain)
    assert torch.equal(torch.load(tmp_path / "resumed" / MODEL_FILE, weights_only=True)["gain"],
                       torch.load(tmp_path / "full" / MODEL_FILE, weights_only=True)["gain"])


def test_checkpoint_of_other_params_is_ignored(tmp_path):
    _, full = _fit(tmp_path / "full")
    _fit(tmp_path / "other", fingerprint="old", stop_after=1)
    assert peek_checkpoint(tmp_path / "other", "old") == {}
    assert peek_checkpoint(tmp_path / "other", "new") is None
    _, fresh = _fit(tmp_path / "other", fingerprint="new")
    assert fresh.history == full.history  # started afresh, not from the stale epoch


def test_empty_selection_split_keeps_the_last_weights(tmp_path, caplog):
    train_w, val_w = _windows()
    empty = val_w.select(np.zeros(0, dtype=np.int64))
    res = fit(build_model("cv", {}, False, False), train_w, empty, _cfg(max_steps=2), protocol="leak_free",
              select_split="val", seed=3, out_dir=tmp_path, fingerprint="fp")
    assert res.finished and res.best_step == 2 and math.isnan(res.best_value)
    assert res.history[-1]["val/n_targets"] == 0
    assert "selection split 'val' has no target" in caplog.text


def test_read_splits_errors_name_file_and_field(tmp_path):
    from pvi.train.runs import read_splits

    path = tmp_path / "splits.parquet"
    pd.DataFrame({"sequence": ["a", "b"], "split": ["train", "holdout"]}).to_parquet(path)
    with pytest.raises(ValueError, match=r"splits.parquet: field 'split' has unknown values \['holdout'\]"):
        read_splits(path)
    pd.DataFrame({"sequence": ["a", "a"], "split": ["train", "test"]}).to_parquet(path)
    with pytest.raises(ValueError, match="field 'sequence' repeats"):
        read_splits(path)
    pd.DataFrame({"seq": ["a"], "split": ["train"]}).to_parquet(path)
    with pytest.raises(ValueError, match="column 'sequence' missing"):
        read_splits(path)
    with pytest.raises(FileNotFoundError, match="run the split stage"):
        read_splits(tmp_path / "none.parquet")


def test_train_config_overrides_and_errors():
    base = dict(device="cpu", max_steps=100, batch_size=64, lr=1e-3, grad_clip_norm=None, val_n_samples=20,
                val_horizons_s=[1.0, 2.0, 3.0], val_every_steps=10)
    cfg = resolve_train_config(base, {"max_steps": 0})
    assert cfg.max_steps == 0 and cfg.lr == 1e-3 and cfg.grad_clip_norm is None and cfg.seeds == [0]
    with pytest.raises(ValueError, match=r"train: unknown config field\(s\) \['epochs'\]"):
        resolve_train_config(base, {"epochs": 0})
    with pytest.raises(ValueError, match="train.max_steps: expected an integer"):
        resolve_train_config(base, {"max_steps": 1.5})
    with pytest.raises(ValueError, match="train.val_every_steps: must be >= 1"):
        resolve_train_config(base, {"val_every_steps": 0})
    with pytest.raises(ValueError, match="train.seeds: expected a non-empty list of distinct integers"):
        resolve_train_config(base, {"seeds": [1, 1]})


# -- tracking helpers ---------------------------------------------------------------------------
def test_repo_root_uri_and_artifacts(tmp_path, monkeypatch):
    (tmp_path / "dvc.yaml").write_text("stages: {}\n")
    (tmp_path / "a" / "b").mkdir(parents=True)
    monkeypatch.chdir(tmp_path / "a" / "b")
    assert tracking.repo_root() == tmp_path.resolve()
    monkeypatch.delenv("MLFLOW_TRACKING_URI", raising=False)
    assert tracking.tracking_uri() == f"sqlite:///{tmp_path.resolve()}/mlflow.db"
    assert tracking.artifact_location(tracking.tracking_uri()) == (tmp_path.resolve() / "mlartifacts").as_uri()
    monkeypatch.setenv("MLFLOW_TRACKING_URI", f"sqlite:///{tmp_path}/x/store.db")
    assert tracking.tracking_uri() == f"sqlite:///{tmp_path}/x/store.db"
    assert tracking.artifact_location(tracking.tracking_uri()) == (tmp_path.resolve() / "x" / "mlartifacts").as_uri()
    assert tracking.artifact_location("http://127.0.0.1:5000") is None
    monkeypatch.chdir("/")
    with pytest.raises(FileNotFoundError, match="no dvc.yaml"):
        tracking.repo_root()


def test_flatten_and_data_hash(tmp_path):
    assert tracking.flatten({"b": {"y": [1, 2], "x": True}, "a": 1.5}) == {"a": "1.5", "b.x": "True", "b.y": "[1, 2]"}
    w = straight_windows(n_windows=3)
    w.save(tmp_path / "win")
    splits_for(w, SPLIT_OF).to_parquet(tmp_path / "splits.parquet")
    h1 = tracking.data_hash(tmp_path / "win", tmp_path / "splits.parquet")
    assert len(h1) == 16 and h1 == tracking.data_hash(tmp_path / "win", tmp_path / "splits.parquet")
    w.fut[0, 0, 0] += 1.0  # data change that meta.json does not see
    w.save(tmp_path / "win")
    assert tracking.data_hash(tmp_path / "win", tmp_path / "splits.parquet") != h1
    with pytest.raises(FileNotFoundError, match="empty or missing"):
        tracking.data_hash(tmp_path / "nothing", tmp_path / "splits.parquet")


# -- end to end through MLflow ----------------------------------------------------------------
def _script(name: str):
    spec = importlib.util.spec_from_file_location(f"pipeline_{name}", REPO / "pipeline" / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


STATS = {ds: {"table1": {"sequences": 3, "hours": 0.0125, "ped_tracks": 12, "bike_tracks": 6,
                         "sensors": {"camera": {"rows": True, "files": True}, "lidar": {"rows": True, "files": False}}}}
         for ds in DATASETS}


@pytest.fixture(scope="module")
def repo(tmp_path_factory):
    root = tmp_path_factory.mktemp("repo")
    shutil.copy(REPO / "dvc.yaml", root / "dvc.yaml")
    params = yaml.safe_load((REPO / "params.yaml").read_text())
    params["evaluate"]["batch_size"] = params["train"]["batch_size"] = 4
    params["runs"] = {r: params["runs"][r] for r in RUNS}  # the report reads every run of params
    params["scene_runs"] = {}  # (SoPhie's scene runs need the render stage's features)
    (root / "params.yaml").write_text(yaml.safe_dump(params, sort_keys=False))
    for ds, kw in DATASETS.items():
        w = straight_windows(n_windows=9, **kw)
        w.save(root / f"data/processed/{ds}/windows")
        splits_for(w, SPLIT_OF).to_parquet(root / f"data/processed/{ds}/splits.parquet")
    (root / "reports").mkdir()
    (root / "reports/dataset_stats.json").write_text(json.dumps(STATS))
    mp = pytest.MonkeyPatch()
    mp.chdir(root)
    mp.setenv("MLFLOW_TRACKING_URI", f"sqlite:///{root / 'store' / 'mlflow.db'}")
    (root / "store").mkdir()
    train, evaluate, report = _script("train"), _script("evaluate"), _script("report")
    for ds in DATASETS:
        data = [f"--windows=data/processed/{ds}/windows", f"--splits=data/processed/{ds}/splits.parquet"]
        for run in RUNS:
            assert train.main([f"--dataset={ds}", f"--run={run}", *data, f"--out=models/{ds}/{run}"]) == 0
            assert evaluate.main([f"--dataset={ds}", f"--run={run}", f"--model=models/{ds}/{run}", *data,
                                  f"--out=reports/metrics/{ds}/{run}.json"]) == 0
    assert report.main(["--metrics=reports/metrics", "--stats=reports/dataset_stats.json", "--interim=data/interim",
                        "--processed=data/processed", "--tables=reports/tables", "--figures=reports/figures/report",
                        "--plots=reports/plots", "--report=reports/REPORT.md"]) == 0
    import mlflow

    yield {"root": root, "params": params, "client": mlflow.MlflowClient(), "exp": tracking.setup_experiment(),
           "train": train, "evaluate": evaluate, "report": report}
    mp.undo()


def _runs(repo, stage):
    """``{(run name, seed): run}`` of one stage."""
    runs = repo["client"].search_runs([repo["exp"]], filter_string=f"tags.stage = '{stage}'")
    return {(r.data.tags["mlflow.runName"], int(r.data.tags["seed"])): r for r in runs}


def _seeds(repo, run):
    params = repo["params"]
    return (params["runs"][run].get("train") or {}).get("seeds", params["train"]["seeds"])


def test_train_runs_are_logged_with_tags_params_metrics_artifacts(repo):
    runs = _runs(repo, "train")
    assert set(runs) == {(f"{ds}/{r}", s) for ds in DATASETS for r in RUNS for s in _seeds(repo, r)}
    assert _seeds(repo, "cv") == [0] and len(_seeds(repo, "cv_sampled")) == 3  # params.yaml: cv is deterministic
    run = runs[("europvi/cv_sampled", 1)]
    tags = run.data.tags
    assert {k: tags[k] for k in ("dataset", "method", "run", "pp", "pv", "visual", "protocol", "seed", "stage")} == {
        "dataset": "europvi", "method": "cv_sampled", "run": "cv_sampled", "pp": "false", "pv": "false",
        "visual": "none", "protocol": "leak_free", "seed": "1", "stage": "train"}
    assert tags["git_commit"] == "unknown" and len(tags["data_hash"]) == 16 and len(tags["params_hash"]) == 16
    assert run.data.params["cfg.speed_sigma"] == "0.15" and run.data.params["train.max_steps"] == "0"
    assert run.data.params["dt"] == "0.1" and run.info.status == "FINISHED"
    assert "val/fde_3s_n20" in run.data.metrics and run.data.metrics["selected_step"] == 0
    assert run.data.metrics["steps"] == 0 and run.data.metrics["plateaued"] == 0 and run.data.metrics["wall_time_s"] > 0
    assert tags["plateaued"] == "false"
    assert runs[("europvi/cv", 0)].data.metrics["val/fde_3s_n20"] == pytest.approx(0.0, abs=1e-5)
    artifacts = {a.path for a in repo["client"].list_artifacts(run.info.run_id)}
    assert artifacts == {"config.json", "model.pt"}
    out = repo["root"] / "models/europvi/cv_sampled"
    assert sorted(p.name for p in out.iterdir()) == ["seed_0", "seed_1", "seed_2"]
    assert sorted(p.name for p in (out / "seed_1").iterdir()) == ["config.json", "model.pt"]
    config = json.loads((out / "seed_1/config.json").read_text())
    assert {"method", "cfg", "pp", "pv", "visual", "protocol", "seed", "dataset", "dt", "data_hash"} <= set(config)
    assert config["seed"] == 1 and config["steps_done"] == 0 and config["plateaued"] is False
    assert config["data_hash"] == tags["data_hash"] and config["selection"]["metric"] == "val/fde_3s_n20"
    torch.load(out / "seed_1/model.pt", weights_only=True)
    assert not any((repo["root"] / "models").rglob("checkpoint.pt"))  # removed once every seed finished


def test_metrics_json_and_evaluate_runs(repo):
    root, train_runs, eval_runs = repo["root"], _runs(repo, "train"), _runs(repo, "evaluate")
    assert set(eval_runs) == set(train_runs)
    for (name, seed), run in eval_runs.items():
        ds, r = name.split("/")
        data = json.loads((root / f"reports/metrics/{ds}/{r}.json").read_text())
        keys = {f"test/{m}_{h}s_n{n}" for m in ("ade", "fde") for h in (1, 2, 3) for n in (20, 3)}
        keys |= {f"test/nll_{h}s" for h in (1, 2, 3)} | {"test/n_targets", "test/ped/fde_3s_n20", "test/bike/nll_3s",
                                                       "test/ca_0-5m/fde_3s_n3", "test/ca_unknown/n_targets",
                                                       "test/nll_n_targets"}
        assert keys <= set(data), name
        assert data["seeds"] == _seeds(repo, r) and data["targets"] == f"{r}.targets.parquet"
        assert (data["run"], data["train_dataset"], data["eval_dataset"], data["experiment"]) == (r, ds, ds, "in_domain")
        assert data["data_hash"] == run.data.tags["data_hash"] and data["params_hash"] == run.data.tags["params_hash"]
        assert run.data.tags["train_run_id"] == train_runs[(name, seed)].info.run_id
        assert {a.path for a in repo["client"].list_artifacts(run.info.run_id)} == {f"{r}.json"}
        numbers = {k: v for k, v in data.items() if isinstance(v, (int, float))}
        assert all(round(v, 4) == v for v in numbers.values())
        # the JSON holds the mean over seeds of the MLflow runs' metrics (and their spread)
        per_seed = [eval_runs[(name, s)].data.metrics for s in data["seeds"]]
        assert numbers == pytest.approx({k: float(np.mean([m[k] for m in per_seed])) for k in numbers}, abs=1e-4)
        if len(data["seeds"]) > 1:
            assert data["seed_std"]["test/fde_3s_n20"] == pytest.approx(
                float(np.std([m["test/fde_3s_n20"] for m in per_seed], ddof=1)), abs=1e-4)
    cv = json.loads((root / "reports/metrics/nuscenes/cv.json").read_text())
    # one seed; its identical samples hit the straight-line truth exactly: the KDE of the bandwidth floor f
    # (evaluate.nll_bandwidth_floor_m) gives log-density -log(2 pi f^2) at every step (was the clip, 20)
    floor = repo["params"]["evaluate"]["nll_bandwidth_floor_m"]
    assert cv["test/fde_3s_n20"] == 0.0 and "seed_std" not in cv
    assert cv["test/nll_3s"] == pytest.approx(math.log(2 * math.pi * floor ** 2), abs=1e-4)
    assert cv["test/n_targets"] == 9 and cv["test/ped/n_targets"] + cv["test/bike/n_targets"] == 9
    assert cv["test/nll_n_targets"] == 9  # 9 test windows < evaluate.nll_max_windows: every target
    sampled = json.loads((root / "reports/metrics/nuscenes/cv_sampled.json").read_text())
    assert 0 < sampled["test/fde_3s_n20"] < sampled["test/fde_3s_n3"]  # more samples, closer best
    assert sampled["seed_std"]["test/fde_3s_n3"] > 0  # the seeds draw different samples


def test_per_target_parquet_joins_and_matches_the_json(repo):
    from pvi.train.evaluation import TARGET_KEYS, read_targets

    root = repo["root"]
    df, meta = read_targets(root / "reports/metrics/europvi/cv_sampled.targets.parquet")
    data = json.loads((root / "reports/metrics/europvi/cv_sampled.json").read_text())
    # + the test data's own hash (windows + splits), which is the data_hash of a run without features
    assert meta == {**{k: data[k] for k in ("run", "train_dataset", "eval_dataset", "experiment", "data_hash", "params_hash")},
                    "test_data_hash": data["data_hash"]}
    assert sorted(df["seed"].unique()) == data["seeds"] and len(df) == 3 * data["test/n_targets"]
    assert not df.duplicated(["seed", *TARGET_KEYS]).any()
    for seed, g in df.groupby("seed"):  # per seed, the parquet's mean is that seed's MLflow metric
        run = _runs(repo, "evaluate")[("europvi/cv_sampled", seed)]
        assert g["fde_3s_n20"].mean() == pytest.approx(run.data.metrics["test/fde_3s_n20"], abs=1e-4)
        assert g["nll_2s"].mean() == pytest.approx(run.data.metrics["test/nll_2s"], abs=1e-4)
    cv, _ = read_targets(root / "reports/metrics/europvi/cv.targets.parquet")
    joined = cv.merge(df[df["seed"] == 0], on=list(TARGET_KEYS), suffixes=("_cv", "_s"))
    assert len(joined) == data["test/n_targets"]  # the same targets, joined exactly


def test_report_tables_come_from_mlflow(repo):
    tables = repo["root"] / "reports/tables"
    from pvi.report.paper import table_keys

    assert sorted(p.name for p in tables.iterdir()) == sorted(
        [f"{t}.{ext}" for t in ["results", "table1", *table_keys()] for ext in ("md", "csv", "tex")] + ["claims.json", "dose_response.json", "dose_response.md"])
    csv = pd.read_csv(tables / "results.csv")
    assert csv["run"].tolist() == list(RUNS)
    eval_runs = _runs(repo, "evaluate")
    for ds in DATASETS:
        for i, r in enumerate(RUNS):
            for m in ("ade", "fde"):
                for h in (1, 2, 3):
                    per_seed = [eval_runs[(f"{ds}/{r}", s)].data.metrics[f"test/{m}_{h}s_n20"] for s in _seeds(repo, r)]
                    assert csv.at[i, f"{ds}/{m}_{h}s_n20"] == pytest.approx(float(np.mean(per_seed)), abs=1e-4)
    assert csv.at[1, "sd:europvi/fde_3s_n20"] == pytest.approx(
        float(np.std([eval_runs[("europvi/cv_sampled", s)].data.metrics["test/fde_3s_n20"] for s in (0, 1, 2)],
                     ddof=1)), abs=1e-4)
    md = (tables / "results.md").read_text()
    assert "| cv_sampled | cv_sampled | false | false |" in md and "europvi FDE 3s" in md and "mean±sd over seeds" in md
    assert r"\multicolumn{6}{c}{europvi" in (tables / "results.tex").read_text()
    stats = pd.read_csv(tables / "table1.csv")
    assert stats["Dataset"].tolist() == ["europvi", "nuscenes"] and stats["Pedestrians"].tolist() == [12, 12]
    assert "| europvi | n/a (Europe) | 3 (1077) | 0.01 (2.20) | 12 (6177) | 6 (1581) | yes (yes) | no (yes) |" in (
        tables / "table1.md").read_text()
    assert "cv (not in paper)" in (tables / "table3.md").read_text()
    report = (repo["root"] / "reports/REPORT.md").read_text()
    assert "## Claims of the paper, checked" in report and "### Verdicts" in report
    assert "| Data | europvi: **SIMULATED**; nuscenes: **SIMULATED** |" in report
    assert "| Seeds | 3 per learned run (0, 1, 2)" in report


def test_report_uses_the_latest_matching_run_and_fails_without_one(repo, tmp_path):
    from pvi.report.results import collect_results

    root = repo["root"]
    data = ["--windows=data/processed/nuscenes/windows", "--splits=data/processed/nuscenes/splits.parquet"]
    assert repo["evaluate"].main(["--dataset=nuscenes", "--run=cv", "--model=models/nuscenes/cv", *data,
                                  "--out=reports/metrics/nuscenes/cv.json"]) == 0
    latest = repo["client"].search_runs([repo["exp"]], "tags.stage = 'evaluate' and tags.run = 'cv' and tags.dataset = 'nuscenes'",
                                        order_by=["attributes.start_time DESC"])
    assert len(latest) == 2
    long = collect_results(root / "reports/metrics", list(RUNS))
    used = long[(long["dataset"] == "nuscenes") & (long["run"] == "cv")]["mlflow_run_id"].unique().tolist()
    assert used == [latest[0].info.run_id]
    sampled = long[(long["dataset"] == "nuscenes") & (long["run"] == "cv_sampled")]
    assert sorted(sampled["seed"].unique()) == [0, 1, 2] and sampled["mlflow_run_id"].nunique() == 3
    stale = tmp_path / "metrics"
    shutil.copytree(root / "reports/metrics", stale)
    path = stale / "europvi/cv.json"
    path.write_text(json.dumps({**json.loads(path.read_text()), "params_hash": "0" * 16}))
    with pytest.raises(LookupError, match="no finished MLflow evaluate run"):
        collect_results(stale, list(RUNS))
    path.write_text(json.dumps({k: v for k, v in json.loads((root / "reports/metrics/europvi/cv.json").read_text()).items()
                                if k != "seeds"}))
    with pytest.raises(ValueError, match="europvi/cv.json: field 'seeds' missing"):
        collect_results(stale, list(RUNS))
    (stale / "europvi/cv.json").unlink()
    with pytest.raises(FileNotFoundError, match=r"metrics of runs \['cv'\] missing"):
        collect_results(stale, list(RUNS))


def test_killed_training_resumes_in_the_same_mlflow_run(repo):
    from pvi.train.runs import train_run

    root, params = repo["root"], json.loads(json.dumps(repo["params"]))
    params["runs"]["cv"]["train"] = {"max_steps": 3, "seeds": [0, 1]}
    params["train"].update(val_every_steps=1, plateau_patience=None)
    args = ("nuscenes", "cv", root / "data/processed/nuscenes/windows", root / "data/processed/nuscenes/splits.parquet",
            root / "models/resume")
    part = train_run(*args, params, stop_after=1)
    assert len(part) == 1 and not part[0].finished
    ckpt = root / "models/resume/seed_0"
    assert (ckpt / CHECKPOINT).exists()
    run_id = peek_checkpoint(ckpt, _fingerprint_of(ckpt))["mlflow_run_id"]
    assert repo["client"].get_run(run_id).info.status == "KILLED"
    done = train_run(*args, params)
    assert [r.finished for r in done] == [True, True] and [h["step"] for h in done[0].history] == [1, 2, 3]
    run = repo["client"].get_run(run_id)
    assert run.info.status == "FINISHED" and run.data.metrics["steps"] == 3
    assert [m.step for m in repo["client"].get_metric_history(run_id, "val/fde_3s_n20")] == [1, 2, 3]
    assert json.loads((ckpt / "config.json").read_text())["selection"]["step"] == 1
    assert not (ckpt / CHECKPOINT).exists()  # removed when every seed finished


def test_parallel_seeds_train_the_same_weights_as_one_after_the_other(repo):
    """train.parallel_seeds 2 (two spawned worker processes) gives, per seed, the model.pt bytes,
    history and MLflow metrics of the serial stage at the same thread count."""
    from pvi.train.runs import train_run

    root = repo["root"]
    params = json.loads(json.dumps(repo["params"]))
    params["runs"]["cvae"] = {**yaml.safe_load((REPO / "params.yaml").read_text())["runs"]["cvae"],
                              "train": {"max_steps": 3, "seeds": [0, 1]}}  # a learned run: the weights move
    params["train"].update(val_every_steps=1, plateau_patience=None, threads=1)
    data = (root / "data/processed/nuscenes/windows", root / "data/processed/nuscenes/splits.parquet")
    out = {}
    for parallel in (1, 2):
        params["train"]["parallel_seeds"] = parallel
        out[parallel] = train_run("nuscenes", "cvae", *data, root / f"models/par{parallel}", params)
        assert [r.finished for r in out[parallel]] == [True, True]
    for a, b in zip(out[1], out[2]):
        assert a.history == b.history and (a.best_step, a.best_value, a.steps_done) == (b.best_step, b.best_value, b.steps_done)
    assert out[1][0].history != out[1][1].history  # the seeds differ
    for seed in (0, 1):
        one, two = (root / f"models/par{p}/seed_{seed}" for p in (1, 2))
        assert (one / MODEL_FILE).read_bytes() == (two / MODEL_FILE).read_bytes()
        c1, c2 = (json.loads((d / "config.json").read_text()) for d in (one, two))
        assert c1["train"].pop("parallel_seeds") == 1 and c2["train"].pop("parallel_seeds") == 2
        assert c1.pop("params_hash") != c2.pop("params_hash") and c1 == c2  # (the params differ in parallel_seeds)
    runs = repo["client"].search_runs([repo["exp"]], filter_string="tags.run = 'cvae' and params.`train.parallel_seeds` = '2'")
    assert sorted(int(r.data.tags["seed"]) for r in runs) == [0, 1]
    assert all(r.info.status == "FINISHED" and r.data.metrics["steps"] == 3 for r in runs)


def test_parallel_seeds_and_threads_are_checked():
    with pytest.raises(ValueError, match="train.parallel_seeds: must be >= 1"):
        resolve_train_config({**_cfg().__dict__, "parallel_seeds": 0})
    with pytest.raises(ValueError, match="train.threads: must be >= 1 or null"):
        resolve_train_config({**_cfg().__dict__, "threads": 0})
    from pvi.train.runs import process_threads

    cpus = len(os.sched_getaffinity(0))
    assert process_threads(_cfg(threads=3), 2) == 3  # the param wins
    assert process_threads(_cfg(), 2) == max(1, cpus // 2) and process_threads(_cfg(), 10 * cpus) == 1


def _fingerprint_of(out: Path) -> str:
    return torch.load(out / CHECKPOINT, weights_only=True)["fingerprint"]


def test_paper_protocol_selects_on_test_and_evaluate_refuses_an_empty_test_split(repo, tmp_path):
    from pvi.train.evaluation import evaluate_run
    from pvi.train.runs import train_run

    root, params = repo["root"], json.loads(json.dumps(repo["params"]))
    params["protocol"] = "paper"
    windows, splits = root / "data/processed/europvi/windows", root / "data/processed/europvi/splits.parquet"
    [res] = train_run("europvi", "cv", windows, splits, tmp_path / "paper", params)
    assert res.select_metric == "test/fde_3s_n20"
    assert json.loads((tmp_path / "paper/seed_0/config.json").read_text())["protocol"] == "paper"
    no_test = tmp_path / "no_test.parquet"
    pd.DataFrame({"sequence": ["s0", "s1", "s2"], "split": ["train", "val", "val"]}).to_parquet(no_test)
    with pytest.raises(ValueError, match="trained on data"):  # other splits = other data hash
        evaluate_run("europvi", "cv", tmp_path / "paper", windows, no_test, tmp_path / "m.json", params)
    train_run("europvi", "cv", windows, no_test, tmp_path / "paper2", {**params, "protocol": "leak_free"})
    with pytest.raises(ValueError, match="test split .* has no target agent"):
        evaluate_run("europvi", "cv", tmp_path / "paper2", windows, no_test, tmp_path / "m.json",
                     {**params, "protocol": "leak_free"})
    with pytest.raises(ValueError, match=r"model of europvi/cv \(leak_free\), asked to evaluate europvi/cv \(paper\)"):
        evaluate_run("europvi", "cv", tmp_path / "paper2", windows, no_test, tmp_path / "m.json", params)


def test_scripts_report_bad_input_as_one_error_line(repo, caplog):
    data = ["--windows=data/processed/nuscenes/nothing", "--splits=data/processed/nuscenes/splits.parquet"]
    assert repo["train"].main(["--dataset=nuscenes", "--run=cv", *data, "--out=models/x"]) == 1
    assert "nothing: no meta.json" in caplog.text
    assert repo["train"].main(["--dataset=nuscenes", "--run=sgan", *data, "--out=models/x"]) == 1
    assert "run 'sgan' not found in runs or visual_runs" in caplog.text
    assert repo["evaluate"].main(["--dataset=nuscenes", "--run=cv", "--model=models/none", *data, "--out=m.json"]) == 1
    assert "models/none: no seed_<k>/ folder (run the train stage)" in caplog.text
    (repo["root"] / "models/broken/seed_0").mkdir(parents=True)
    assert repo["evaluate"].main(["--dataset=nuscenes", "--run=cv", "--model=models/broken", *data, "--out=m.json"]) == 1
    assert "seed_0/config.json: missing (run the train stage)" in caplog.text
    assert repo["report"].main(["--metrics=reports/none", "--stats=x.json", "--interim=i", "--processed=p", "--tables=t",
                                "--figures=f", "--plots=pl", "--report=r.md"]) == 1
    assert "metrics folder not found" in caplog.text


class _DiesWhenUnpickled:
    """A seed that kills the worker process receiving it (as the kernel's OOM killer would)."""

    def __reduce__(self):
        return (os._exit, (137,))


def test_a_killed_seed_process_is_one_clear_error(monkeypatch, caplog):
    """A worker that dies without a Python error (BrokenProcessPool before) is SeedProcessDied naming
    the remedy; pipeline/train.py prints it as one line, no traceback, exit 1."""
    from types import SimpleNamespace

    from pvi.train.runs import SeedProcessDied, _train_parallel

    job = SimpleNamespace(cfg=SimpleNamespace(seeds=[_DiesWhenUnpickled()], threads=1))
    with pytest.raises(SeedProcessDied, match="ended abruptly.*train.parallel_seeds to 1.*resume"):
        _train_parallel(job, 1)
    train = _script("train")

    def killed(*args, **kwargs):
        raise SeedProcessDied("a training process ... ended abruptly")

    monkeypatch.setattr(train, "train_run", killed)
    args = ["--dataset", "d", "--run", "r", "--windows", "w", "--splits", "s", "--out", "o"]
    assert train.main(args) == 1
    assert "ended abruptly" in caplog.text


class Ramped(NoisyGain):
    """NoisyGain with a warm-up of its own (as Trajectron++'s annealing ramps)."""

    def warmup_steps(self) -> int:
        return 7


def test_the_plateau_rule_waits_for_the_models_warm_up(tmp_path):
    """lr 0: the validation curve is flat from the first validation, so the plateau rule (patience
    2) stops a model without warm-up at step 3; one with a 7-step warm-up trains on to step 7."""
    train_w, val_w = _windows()
    cfg = _cfg(max_steps=12, lr=0.0, plateau_patience=2, plateau_min_rel_improvement=0.01)
    assert NoisyGain(CVConfig(), pp=False, pv=True).warmup_steps() == 0  # the Predictor default: no warm-up
    for cls, stop in ((NoisyGain, 3), (Ramped, 7)):
        seed_everything(11)
        res = fit(cls(CVConfig(), pp=False, pv=True), train_w, val_w, cfg, protocol="leak_free", select_split="val",
                  seed=3, out_dir=tmp_path / cls.__name__, fingerprint="fp")
        assert res.plateaued and res.steps_done == stop, (cls.__name__, res.steps_done)


def test_trajectron_warm_up_is_its_kl_and_logit_clip_ramps_at_99_percent():
    from pvi.models.trajectron import TrajectronConfig, sigmoid_anneal

    model = build_model("trajectron_pp", {}, True, True)
    c = model.cfg
    assert isinstance(c, TrajectronConfig)
    step = model.warmup_steps()
    assert isinstance(model.n_trainable, int) and model.n_trainable > 0  # (a property, logged to MLflow)
    assert step == 860  # 400 + 100 ln 99 = 859.5 (the logit clip is done at 576)
    kl = lambda s: sigmoid_anneal(s, c.kl_weight_start, c.kl_weight, c.kl_crossover, c.kl_sigmoid_divisor)  # noqa: E731
    assert kl(step) >= 0.99 * c.kl_weight > kl(step - 1)
    clip = sigmoid_anneal(step, c.z_logit_clip_start, c.z_logit_clip_final, c.z_logit_clip_crossover,
                          c.z_logit_clip_divisor)
    assert clip >= 0.99 * c.z_logit_clip_final


def test_a_run_without_steps_validates_its_seeds_in_the_stages_process(repo, monkeypatch):
    """max_steps 0 (cv_sampled): no worker processes whatever train.parallel_seeds says (their start-ups
    cost ~20x the validation), the same per-seed results as parallel_seeds 1."""
    from pvi.train import runs

    root = repo["root"]
    params = json.loads(json.dumps(repo["params"]))
    params["train"].update(parallel_seeds=3, threads=1)
    data = (root / "data/processed/nuscenes/windows", root / "data/processed/nuscenes/splits.parquet")

    def no_pool(*args, **kwargs):
        raise AssertionError("worker processes started for a run without steps")

    monkeypatch.setattr(runs, "_train_parallel", no_pool)
    three = runs.train_run("nuscenes", "cv_sampled", *data, root / "models/nosteps3", params)
    params["train"]["parallel_seeds"] = 1
    one = runs.train_run("nuscenes", "cv_sampled", *data, root / "models/nosteps1", params)
    assert len(three) == len(params["train"]["seeds"]) == 3
    assert [(r.history, r.best_value) for r in three] == [(r.history, r.best_value) for r in one]
