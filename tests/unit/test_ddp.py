"""Distributed training (pvi.train.distributed): 2 gloo processes with the same global batch end with
the weights, history and selection of 1 process; only rank 0 writes; unshardable batches are refused."""
from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch
import torch.distributed as dist
import torch.multiprocessing as mp
from torch import nn

from pvi.models.base import masked_ade
from pvi.models.cv import CVConfig
from pvi.train.distributed import check_shardable
from pvi.train.loop import MODEL_FILE, fit
from pvi.train.seeding import seed_everything
from synth_windows import splits_for, straight_windows
from test_train import NoisyGain, _cfg

WORLD = 2


class Gain(NoisyGain):
    """NoisyGain without the loss noise (the noise stream of a shard differs from one process's)
    and with a learnable offset, so two parameters of different shapes are synchronised."""

    def __init__(self, *args, **kw) -> None:
        super().__init__(*args, **kw)
        self.offset = nn.Parameter(torch.zeros(2))

    def _loss(self, batch):
        ade = masked_ade(self.predict(batch) + self.offset, batch)
        return {"loss": ade, "ade": ade.detach()}


class HookGain(Gain):
    """The same model trained through the loop's hook (its own optimiser, backward and step)."""

    def configure_optimizers(self, cfg):
        return {"adam": torch.optim.Adam(self.parameters(), lr=cfg.lr)}

    def training_step(self, batch, optimizers, step):
        terms = self.loss(batch)
        optimizers["adam"].zero_grad(set_to_none=True)
        terms["loss"].backward()
        optimizers["adam"].step()
        return {**terms, "loss": terms["loss"].detach()}


MODELS = {"ddp": Gain, "hook": HookGain}


def _windows():
    # 5 training windows of 3 targets: global batches of 3 windows (full batches only), shards of 2+1
    w = straight_windows(n_windows=15, seed=5)
    splits = splits_for(w, {"s0": "train", "s1": "val", "s2": "test"})
    return w.split("train", splits), w.split("val", splits)


def _train(kind: str, out: Path) -> dict:
    seed_everything(11)
    model = MODELS[kind](CVConfig(), pp=False, pv=True)
    train_w, val_w = _windows()
    # clipping on: under DDP it acts on the synchronised gradient, as in one process
    cfg = _cfg(max_steps=3, batch_size=3, lr=0.05, grad_clip_norm=None if kind == "hook" else 0.5)
    res = fit(model, train_w, val_w, cfg, protocol="leak_free", select_split="val", seed=3, out_dir=out, fingerprint="fp")
    return {"state": {k: v.tolist() for k, v in model.state_dict().items()}, "history": res.history,
            "best_step": res.best_step}


def _worker(rank: int, kind: str, tmp: str) -> None:
    dist.init_process_group("gloo", init_method=f"file://{tmp}/rendezvous", rank=rank, world_size=WORLD)
    try:
        result = _train(kind, Path(tmp) / f"out{rank}")
        (Path(tmp) / f"result{rank}.json").write_text(json.dumps(result))
    finally:
        dist.destroy_process_group()


@pytest.mark.parametrize("kind", sorted(MODELS))
def test_two_gloo_processes_match_one_process(tmp_path, kind):
    single = _train(kind, tmp_path / "single")
    mp.start_processes(_worker, args=(kind, str(tmp_path)), nprocs=WORLD, join=True, start_method="spawn")
    ranks = [json.loads((tmp_path / f"result{r}.json").read_text()) for r in range(WORLD)]
    assert ranks[0] == ranks[1]  # same weights, history and selection on every rank
    for name, value in single["state"].items():
        torch.testing.assert_close(torch.tensor(ranks[0]["state"][name]), torch.tensor(value), atol=1e-5, rtol=1e-5)
    assert ranks[0]["best_step"] == single["best_step"]
    assert [h["step"] for h in ranks[0]["history"]] == [1, 2, 3]
    for h_ddp, h_one in zip(ranks[0]["history"], single["history"]):
        assert h_ddp.keys() == h_one.keys()
        assert h_ddp == pytest.approx(h_one, rel=1e-5, abs=1e-6)
    assert single["state"]["gain"] != pytest.approx(0.0)  # it trained
    assert sorted(p.name for p in (tmp_path / "out0").iterdir()) == [MODEL_FILE]  # rank 0 writes
    assert not (tmp_path / "out1").exists() or not any((tmp_path / "out1").iterdir())  # rank 1 never


def test_batches_smaller_than_the_world_are_refused():
    check_shardable(5, 3, 2)
    with pytest.raises(ValueError, match=r"train.batch_size = 3 with 4 training windows gives a batch of 1 window"):
        check_shardable(4, 3, 2)
    with pytest.raises(ValueError, match="fewer than the 4 processes"):
        check_shardable(10, 3, 4)


def test_torchrun_two_cpu_processes_run_the_train_stage(tmp_path):
    """The stage script under torchrun (gloo): one MLflow run, rank 0's model.pt and config.json only."""
    import os
    import subprocess
    import sys

    import mlflow
    import yaml

    repo = Path(__file__).resolve().parents[2]
    (tmp_path / "dvc.yaml").write_text((repo / "dvc.yaml").read_text())
    params = yaml.safe_load((repo / "params.yaml").read_text())
    params["train"].update(max_steps=1, batch_size=4, seeds=[0])
    params["runs"]["vae"] = {"method": "cvae", "pp": False, "pv": False, "visual": "none"}
    (tmp_path / "params.yaml").write_text(yaml.safe_dump(params, sort_keys=False))
    w = straight_windows(n_windows=24, seed=1)
    w.save(tmp_path / "windows")
    splits_for(w, {"s0": "train", "s1": "val", "s2": "test"}).to_parquet(tmp_path / "splits.parquet")
    uri = f"sqlite:///{tmp_path / 'mlflow.db'}"
    torchrun = Path(sys.executable).with_name("torchrun")
    cmd = [str(torchrun), f"--nproc_per_node={WORLD}", str(repo / "pipeline/train.py"), "--", "--dataset=d", "--run=vae",
           "--windows=windows", "--splits=splits.parquet", "--out=models/vae"]
    proc = subprocess.run(cmd, cwd=tmp_path, env={**os.environ, "MLFLOW_TRACKING_URI": uri}, capture_output=True,
                          text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert sorted(p.name for p in (tmp_path / "models/vae/seed_0").iterdir()) == ["config.json", MODEL_FILE]
    assert proc.stderr.count("pvi.train.runs: seed 0: 1 steps") == 1  # rank 0 only
    client = mlflow.MlflowClient(tracking_uri=uri)  # not the global URI: other tests set theirs
    runs = client.search_runs([e.experiment_id for e in client.search_experiments()])
    assert [(r.data.tags["mlflow.runName"], r.info.status) for r in runs] == [("d/cvae", "FINISHED")]  # <dataset>/<method>[+variant]
    assert runs[0].data.tags["run"] == "vae"
    assert [m.step for m in client.get_metric_history(runs[0].info.run_id, "train/loss")] == [1]
    torch.load(tmp_path / "models/vae/seed_0" / MODEL_FILE, weights_only=True)
