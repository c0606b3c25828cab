"""Resume under `dvc repro`: the train stage script killed (simulated with --stop-after-epochs)
after its output folder was deleted (DVC removes a stage's outs before running it) resumes from
the checkpoint folder and ends with the weights of an uninterrupted run; other params start
afresh; the epoch budget knobs; the device param."""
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

from pvi.train.loop import CHECKPOINT, MODEL_FILE, TrainConfig, batches_per_epoch, resolve_device, selection_subset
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
    params["train"].update(epochs=3, batch_size=2, windows_per_epoch=2, val_max_windows=2, val_n_samples=3)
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


def _weights(root: Path, name: str) -> dict[str, torch.Tensor]:
    return torch.load(root / "models" / name / MODEL_FILE, weights_only=True)


def test_killed_stage_resumes_after_dvc_deleted_its_outputs(stage, caplog):
    root, _, run = stage
    assert run("whole") == 0
    assert not (root / "checkpoints/whole" / CHECKPOINT).exists()  # removed once finished
    assert run("killed", "--stop-after-epochs=2") == 0
    assert (root / "checkpoints/killed" / CHECKPOINT).exists() and not (root / "models/killed" / MODEL_FILE).exists()
    shutil.rmtree(root / "models/killed")  # what dvc repro does to the stage's outs before re-running it
    with caplog.at_level(logging.INFO):
        assert run("killed") == 0
    assert "resuming after epoch 2 of 3" in caplog.text
    whole, resumed = _weights(root, "whole"), _weights(root, "killed")
    assert whole.keys() == resumed.keys()
    for k in whole:
        torch.testing.assert_close(resumed[k], whole[k], rtol=0, atol=0)
    a = json.loads((root / "models/whole/config.json").read_text())["selection"]
    assert a == json.loads((root / "models/killed/config.json").read_text())["selection"]


def test_changed_params_start_afresh(stage, caplog):
    root, params, run = stage
    assert run("p", "--stop-after-epochs=1") == 0
    params["runs"]["tiny"]["train"]["lr"] = 3.0e-3
    (root / "params.yaml").write_text(yaml.safe_dump(params, sort_keys=False))
    with caplog.at_level(logging.INFO):
        assert run("p") == 0
    assert "starting afresh" in caplog.text and "resuming" not in caplog.text
    assert run("fresh") == 0  # the same new params, never interrupted
    for k, v in _weights(root, "fresh").items():
        torch.testing.assert_close(_weights(root, "p")[k], v, rtol=0, atol=0)


def test_budget_knobs():
    w = straight_windows(n_windows=9, agents_per_window=2, seed=8)
    base = dict(device="cpu", epochs=3, batch_size=2, lr=1e-3, grad_clip_norm=None, val_n_samples=3, val_horizons_s=[1.0])
    assert batches_per_epoch(w, TrainConfig(**base)) == 5
    assert batches_per_epoch(w, TrainConfig(**base, windows_per_epoch=3)) == 2
    assert batches_per_epoch(w, TrainConfig(**base, windows_per_epoch=100)) == 5
    sub = selection_subset(w, TrainConfig(**base, val_max_windows=4), seed=1)
    assert len(sub) == 4 and len(set(sub)) == 4 and (np.diff(sub) > 0).all() and sub.max() < 9
    np.testing.assert_array_equal(sub, selection_subset(w, TrainConfig(**base, val_max_windows=4), seed=1))
    assert selection_subset(w, TrainConfig(**base, val_max_windows=9), seed=1) is None


def test_patience_stops_early_at_the_same_epoch_after_a_resume(stage):
    root, params, run = stage
    params["train"].update(epochs=8, patience=1)
    (root / "params.yaml").write_text(yaml.safe_dump(params, sort_keys=False))
    assert run("whole") == 0
    assert run("killed", "--stop-after-epochs=1") == 0
    assert run("killed") == 0
    whole = json.loads((root / "models/whole/config.json").read_text())
    killed = json.loads((root / "models/killed/config.json").read_text())
    # stopped right after `patience` epochs without a better selection metric (or at the last epoch)
    assert whole["epochs_done"] == min(8, whole["selection"]["epoch"] + 1)
    assert (killed["selection"], killed["epochs_done"]) == (whole["selection"], whole["epochs_done"])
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
