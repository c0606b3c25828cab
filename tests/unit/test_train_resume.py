"""Resume under `dvc repro`: the train stage script killed (simulated with --stop-after-steps)
after its output folder was deleted (DVC removes a stage's outs before running it) resumes from
the checkpoint folder and ends with the weights of an uninterrupted run, also when the kill came
during a later seed; other params start afresh; the step budget and the plateau rule; the device
param."""
from __future__ import annotations

import importlib.util
import json
import logging
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch
import yaml

from pvi.train.loop import (
    CHECKPOINT, MODEL_FILE, TrainConfig, batches_per_pass, plateau_reached, resolve_device, selection_subset, step_windows,
    validation_steps,
)
from synth_windows import splits_for, straight_windows
from test_models_cvae import TINY, one_thread  # noqa: F401

REPO = Path(__file__).resolve().parents[2]


def _script(name: str):
    spec = importlib.util.spec_from_file_location(f"pipeline_{name}_r", REPO / "pipeline" / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.fixture
def stage(tmp_path, monkeypatch):
    w = straight_windows(n_windows=9, agents_per_window=2, seed=8)
    w.save(tmp_path / "windows")
    splits_for(w, {"s0": "train", "s1": "val", "s2": "test"}).to_parquet(tmp_path / "splits.parquet")
    params = yaml.safe_load((REPO / "params.yaml").read_text())
    params["train"].update(max_steps=3, val_every_steps=1, batch_size=2, val_max_windows=2, val_n_samples=3, seeds=[0],
                           plateau_patience=None)
    params["runs"] = {"tiny": {"method": "beta_cvae", "pp": False, "pv": False, "visual": "none",
                               "model": {**TINY, "beta": 0.1}, "train": {"lr": 1.0e-2}}}
    (tmp_path / "params.yaml").write_text(yaml.safe_dump(params, sort_keys=False))
    (tmp_path / "dvc.yaml").write_text("stages: {}\n")
    monkeypatch.chdir(tmp_path)
    monkeypatch.setenv("MLFLOW_TRACKING_URI", f"sqlite:///{tmp_path / 'mlflow.db'}")
    train = _script("train")

    def run(name: str, *extra: str) -> int:
        return train.main(["--dataset=europvi", "--run=tiny", "--windows=windows", "--splits=splits.parquet",
                           f"--out=models/{name}", f"--checkpoints=checkpoints/{name}", *extra])

    return tmp_path, params, run


def _weights(root: Path, name: str, seed: int = 0) -> dict[str, torch.Tensor]:
    return torch.load(root / "models" / name / f"seed_{seed}" / MODEL_FILE, weights_only=True)


def test_killed_stage_resumes_after_dvc_deleted_its_outputs(stage, caplog):
    root, _, run = stage
    assert run("whole") == 0
    assert not (root / "checkpoints/whole/seed_0" / CHECKPOINT).exists()  # removed once finished
    assert run("killed", "--stop-after-steps=2") == 0
    assert (root / "checkpoints/killed/seed_0" / CHECKPOINT).exists()
    assert not (root / "models/killed/seed_0" / MODEL_FILE).exists()
    shutil.rmtree(root / "models/killed")  # what dvc repro does to the stage's outs before re-running it
    with caplog.at_level(logging.INFO):
        assert run("killed") == 0
    assert "resuming after step 2 of 3" in caplog.text
    whole, resumed = _weights(root, "whole"), _weights(root, "killed")
    assert whole.keys() == resumed.keys()
    for k in whole:
        torch.testing.assert_close(resumed[k], whole[k], rtol=0, atol=0)
    a = json.loads((root / "models/whole/seed_0/config.json").read_text())["selection"]
    assert a == json.loads((root / "models/killed/seed_0/config.json").read_text())["selection"]


@pytest.mark.parametrize("parallel", [1, 2])
def test_a_kill_during_a_later_seed_restores_the_finished_seeds(stage, caplog, parallel):
    """Seed 0 finished, seed 1 killed, the output folder deleted (as dvc repro does): seed 0 is
    restored from its kept final checkpoint (same weights, its MLflow run untouched, no training),
    seed 1 resumes; both end with the weights of an uninterrupted run.  With parallel_seeds 2 the
    uninterrupted and the resumed stage train their seeds in worker processes (whose log lines do
    not reach this process's caplog), the killed one (--stop-after-steps) one after the other."""
    import mlflow

    root, params, run = stage
    params["train"].update(seeds=[0, 1], parallel_seeds=parallel, threads=1)
    (root / "params.yaml").write_text(yaml.safe_dump(params, sort_keys=False))
    assert run("whole") == 0
    assert run("killed", "--stop-after-steps=4") == 0  # seed 0: its 3 steps; seed 1 stops after its step 1
    assert (root / "models/killed/seed_0" / MODEL_FILE).exists() and not (root / "models/killed/seed_1" / MODEL_FILE).exists()
    for seed in (0, 1):  # seed 0's finished checkpoint is kept until every seed is done
        assert (root / f"checkpoints/killed/seed_{seed}" / CHECKPOINT).exists()
    client = mlflow.MlflowClient(tracking_uri=f"sqlite:///{root / 'mlflow.db'}")
    exp = client.get_experiment_by_name("pvi").experiment_id
    killed_seed0 = client.search_runs([exp], "tags.seed = '0'", order_by=["attributes.start_time DESC"])[0]
    shutil.rmtree(root / "models/killed")
    with caplog.at_level(logging.INFO):
        assert run("killed") == 0
    if parallel == 1:
        assert "seed 0: restored from its finished checkpoint" in caplog.text and "resuming after step 1 of 3" in caplog.text
    else:
        assert "training seeds [0, 1], 2 at a time (one process each, 1 torch thread)" in caplog.text
    for seed in (0, 1):
        whole, resumed = _weights(root, "whole", seed), _weights(root, "killed", seed)
        for k in whole:
            torch.testing.assert_close(resumed[k], whole[k], rtol=0, atol=0)
        assert (json.loads((root / f"models/whole/seed_{seed}/config.json").read_text())
                == json.loads((root / f"models/killed/seed_{seed}/config.json").read_text()))
    runs = client.search_runs([exp], "tags.stage = 'train'")
    assert len(runs) == 4 and all(r.info.status == "FINISHED" for r in runs)  # 2 seeds x (whole, killed)
    after = client.get_run(killed_seed0.info.run_id)
    assert after.data.metrics == killed_seed0.data.metrics  # not logged to again
    assert not any((root / "checkpoints/killed").rglob(CHECKPOINT))


def test_changed_params_start_afresh(stage, caplog):
    root, params, run = stage
    assert run("p", "--stop-after-steps=1") == 0
    params["runs"]["tiny"]["train"]["lr"] = 3.0e-3
    (root / "params.yaml").write_text(yaml.safe_dump(params, sort_keys=False))
    with caplog.at_level(logging.INFO):
        assert run("p") == 0
    assert "starting afresh" in caplog.text and "resuming" not in caplog.text
    assert run("fresh") == 0  # the same new params, never interrupted
    for k, v in _weights(root, "fresh").items():
        torch.testing.assert_close(_weights(root, "p")[k], v, rtol=0, atol=0)


def test_budget_knobs():
    base = dict(device="cpu", max_steps=7, batch_size=2, lr=1e-3, grad_clip_norm=None, val_n_samples=3,
                val_horizons_s=[1.0], val_every_steps=3)
    assert validation_steps(TrainConfig(**base)) == [3, 6, 7]  # every 3 steps and the last
    assert validation_steps(TrainConfig(**{**base, "max_steps": 6})) == [3, 6]
    assert validation_steps(TrainConfig(**{**base, "max_steps": 0})) == [0]
    cfg = TrainConfig(**base)
    assert batches_per_pass(5, cfg) == 2  # full batches only: the 5th window waits for another pass
    assert batches_per_pass(1, cfg) == 1  # fewer windows than a batch: one batch of all
    # a pass over the data: batches of disjoint windows; the next pass another permutation
    first = [step_windows(5, cfg, seed=1, step=s) for s in (0, 1)]
    assert all(len(b) == 2 for b in first) and not set(first[0]) & set(first[1])
    np.testing.assert_array_equal(step_windows(5, cfg, seed=1, step=1), first[1])  # depends on (seed, step) only
    assert any(not np.array_equal(step_windows(5, cfg, seed=1, step=2 + i), first[i]) for i in (0, 1))
    w = straight_windows(n_windows=9, agents_per_window=2, seed=8)
    sub = selection_subset(w, TrainConfig(**base, val_max_windows=4), seed=1)
    assert len(sub) == 4 and len(set(sub)) == 4 and (np.diff(sub) > 0).all() and sub.max() < 9
    np.testing.assert_array_equal(sub, selection_subset(w, TrainConfig(**base, val_max_windows=4), seed=1))
    assert selection_subset(w, TrainConfig(**base, val_max_windows=9), seed=1) is None


def test_plateau_rule_hand_computed():
    # best so far b_k: 1.0, 0.9, 0.9, 0.895, 0.895
    values = [1.0, 0.9, 0.95, 0.895, 0.91]
    assert not plateau_reached(values[:2], 2, 0.01)  # k <= P: too early
    assert not plateau_reached(values[:3], 2, 0.01)  # b_1 = 1.0 -> b_3 = 0.9: 10 % better over the last 2
    assert plateau_reached(values[:4], 2, 0.01)  # b_2 = 0.9 -> b_4 = 0.895: 0.56 % <= 1 %
    assert not plateau_reached(values[:4], 2, 0.005)  # ... but more than 0.5 %
    assert plateau_reached(values, 2, 0.01)  # b_3 = 0.9 -> b_5 = 0.895
    assert not plateau_reached(values, None, 0.01)  # no patience: never
    assert plateau_reached([0.0, 0.0, 0.0], 2, 0.01)  # a perfect model has plateaued (0 <= 0)
    assert not plateau_reached([1.0, float("nan"), 0.5, 0.5], 2, 0.01)  # no targets: never


def test_patience_stops_on_the_plateau_at_the_same_step_after_a_resume(stage):
    root, params, run = stage
    params["train"].update(max_steps=16, plateau_patience=1, plateau_min_rel_improvement=0.5, lr_warmup_steps=0)  # no lr warm-up to wait for
    (root / "params.yaml").write_text(yaml.safe_dump(params, sort_keys=False))
    assert run("whole") == 0
    assert run("killed", "--stop-after-steps=1") == 0
    assert run("killed") == 0
    whole = json.loads((root / "models/whole/seed_0/config.json").read_text())
    killed = json.loads((root / "models/killed/seed_0/config.json").read_text())
    # stopped at the first validation that did not improve the best by more than 50 %, long before 16 steps
    assert whole["plateaued"] is True and whole["steps_done"] < 16
    assert (killed["selection"], killed["steps_done"], killed["plateaued"]) == (
        whole["selection"], whole["steps_done"], whole["plateaued"])
    for k, v in _weights(root, "whole").items():
        torch.testing.assert_close(_weights(root, "killed")[k], v, rtol=0, atol=0)


@pytest.mark.skipif(torch.cuda.is_available(), reason="checks the error when CUDA is missing")
def test_cuda_asked_and_unavailable_is_a_clear_error(stage, caplog):
    with pytest.raises(ValueError, match="train.device: device 'cuda' requested but CUDA is not available"):
        resolve_device("cuda", "train.device")
    assert resolve_device("cpu", "train.device").type == "cpu"
    root, params, run = stage
    params["train"]["device"] = "cuda"
    (root / "params.yaml").write_text(yaml.safe_dump(params, sort_keys=False))
    assert run("gpu") == 1
    assert "CUDA is not available" in caplog.text
