"""``train.precision: bf16``: every method's forward under bfloat16 autocast, float32 out.

Checked per run of params.yaml (its model config, small synthetic windows; random rasters for the
visual and scene runs): the loss terms, every gradient and the samples are float32 and finite; the
bf16 loss is the fp32 loss of the same weights to bfloat16 rounding (relative 5 %); a training step
moves the weights. For Trajectron++'s rollout: the bf16 outputs and gradients are those of the
float32 rollout to bfloat16 rounding. And the precision is what train.precision says, at
training and at evaluation (config.json).
"""
from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch
from synth_windows import straight_windows
from test_models_social_gan import single_thread  # noqa: F401  (autouse: one torch thread)

from pvi.data.features import MODALITIES
from pvi.models import build_model
from pvi.models.base import Batch
from pvi.models.trajectron import GRURollout
from pvi.params import load_params
from pvi.train.loop import make_optimizers, resolve_train_config

PARAMS = load_params()
RUNS = {**PARAMS["runs"], **PARAMS["scene_runs"], **PARAMS["visual_runs"]}
LEARNED = sorted(name for name, spec in RUNS.items() if spec["method"] not in ("cv", "cv_sampled"))


def model_and_batch(run: str):
    spec = RUNS[run]
    cfg = dict(spec["model"])
    modalities = MODALITIES[spec["visual"]]
    for m, key in (("lidar", "bev_channels"), ("scene", "scene_channels")):
        if m in modalities and cfg.get(key) is None:
            cfg[key] = 3
    torch.manual_seed(0)
    model = build_model(spec["method"], cfg, spec["pp"], spec["pv"], spec["visual"])
    w = straight_windows(n_windows=4, agents_per_window=3, obs_len=5, pred_len=12, dt=0.25)
    batch = Batch.from_windows(w, "leak_free")
    gen = torch.Generator().manual_seed(1)
    px = {"camera": (3, cfg.get("camera_px", 32)), "lidar": (cfg.get("bev_channels"), cfg.get("bev_px", 32)),
          "scene": (cfg.get("scene_channels"), cfg.get("scene_px", 32))}
    fields = {}
    for m in modalities:
        c, p = px[m]
        fields[m], fields[f"{m}_mask"] = torch.rand((batch.n_agents, c, p, p), generator=gen), batch.is_target.clone()
    return model, dataclasses.replace(batch, **fields), spec


@pytest.mark.bf16
@pytest.mark.parametrize("run", LEARNED)
def test_bf16_forward_is_float32_out_and_the_fp32_function(run):
    model, batch, spec = model_and_batch(run)
    model.eval()  # no dropout: the two precisions see the same function
    torch.manual_seed(0)
    ref = model.loss(batch)
    model.set_precision("bf16")
    torch.manual_seed(0)
    low = model.loss(batch)
    for name, value in low.items():
        assert value.dtype == torch.float32, (run, name, value.dtype)
        assert torch.isfinite(value).all(), (run, name)
    assert float(low["loss"].detach()) == pytest.approx(float(ref["loss"].detach()), rel=0.05), run
    assert float(low["loss"].detach()) != float(ref["loss"].detach()), f"{run}: bf16 changed nothing (autocast not applied?)"

    model.train()
    low = model.loss(batch)
    low["loss"].backward()
    grads = [p.grad for p in model.parameters() if p.requires_grad and p.grad is not None]
    assert grads and all(g.dtype == torch.float32 and torch.isfinite(g).all() for g in grads), run
    with torch.no_grad():
        s = model.sample(batch, 3, generator=torch.Generator().manual_seed(0))
    assert s.dtype == torch.float32 and s.shape == (3, batch.n_agents, batch.pred_len, 2)
    kept = batch.cls != 0 if not spec["pv"] else torch.ones(batch.n_agents, dtype=torch.bool)
    assert torch.isfinite(s[:, kept]).all(), run


@pytest.mark.bf16
@pytest.mark.parametrize("run", ["cvae", "tpp_pp", "sgan_pp"])
def test_bf16_training_step_moves_the_weights(run):
    model, batch, _ = model_and_batch(run)
    model.set_precision("bf16").train()
    cfg = resolve_train_config(PARAMS["train"], RUNS[run].get("train"))
    opt = make_optimizers(model, cfg)
    before = [p.detach().clone() for p in model.parameters()]
    model.training_step(batch, opt, 0)
    after = list(model.parameters())
    assert all(p.dtype == torch.float32 for p in after)
    assert any(not torch.equal(a, b) for a, b in zip(after, before))


def _rollout_inputs(m=300, d=16, seed=0):
    g = torch.Generator().manual_seed(seed)
    def r(*shape, scale=1.0):
        return (torch.randn(*shape, generator=g) * scale).requires_grad_()
    return [r(m, 3 * d), r(m, d, scale=0.5), r(m, 2), r(3 * d, 2, scale=0.3), r(3 * d, d, scale=0.3),
            r(3 * d, scale=0.1), r(5, d, scale=0.3), r(5, scale=0.1)]


def test_bf16_rollout_is_the_fp32_rollout_to_bf16_rounding():
    outs, grads = {}, {}
    for dtype in (None, torch.bfloat16):
        args = _rollout_inputs()
        out = GRURollout.apply(*args, 8, torch.Generator().manual_seed(3), dtype)
        weight = torch.randn(out.shape, generator=torch.Generator().manual_seed(4))
        (out * weight).sum().backward()
        outs[dtype], grads[dtype] = out.detach(), [a.grad for a in args]
    ref, low = outs[None], outs[torch.bfloat16]
    assert not torch.equal(ref, low)  # the products did run in bfloat16
    assert float((low - ref).norm() / ref.norm()) < 0.02
    for g_ref, g_low in zip(grads[None], grads[torch.bfloat16]):
        cos = torch.nn.functional.cosine_similarity(g_ref.flatten(), g_low.flatten(), dim=0)
        assert float(cos) > 0.995
        assert float((g_low - g_ref).norm() / g_ref.norm()) < 0.05


def test_bf16_rollout_forward_matches_an_eager_bf16_gru():
    """The fast path's arithmetic (folded biases, tanh via the sigmoid) is a GRUCell whose hidden
    product runs in bfloat16: compare with nn.GRUCell math written out with that one product rounded."""
    args = [a.detach() for a in _rollout_inputs(seed=5)]
    g_const, h, a, w_a, w_hh, b_hh, w_o, b_o = args
    d = h.shape[1]
    out = GRURollout.apply(*args, 6, torch.Generator().manual_seed(7), torch.bfloat16)
    gen = torch.Generator().manual_seed(7)
    raws = []
    for _ in range(6):
        gi = g_const + a @ w_a.T
        gh = (h.bfloat16() @ w_hh.T.bfloat16()).float() + b_hh
        r = torch.sigmoid(gi[:, :d] + gh[:, :d])
        u = torch.sigmoid(gi[:, d : 2 * d] + gh[:, d : 2 * d])
        c = torch.tanh(gi[:, 2 * d :] + r * gh[:, 2 * d :])
        h = c + u * (h - c)
        raw = h @ w_o.T + b_o
        eps = torch.randn((h.shape[0], 2), generator=gen)
        s, rho = torch.exp(raw[:, 2:4]), torch.tanh(raw[:, 4])
        a = torch.stack([raw[:, 0] + s[:, 0] * eps[:, 0],
                         raw[:, 1] + s[:, 1] * (rho * eps[:, 0] + torch.sqrt(1 - rho**2) * eps[:, 1])], -1)
        raws.append(raw)
    np.testing.assert_allclose(out.numpy(), torch.stack(raws, 1).numpy(), rtol=0, atol=2e-2)


def test_precision_param_is_checked_and_recorded():
    with pytest.raises(ValueError, match="train.precision"):
        resolve_train_config({**PARAMS["train"], "precision": "fp16"})
    model, _, _ = model_and_batch("cvae")
    with pytest.raises(ValueError, match="train.precision"):
        model.set_precision("half")
    with pytest.raises(ValueError, match="train.precision"):
        model.set_precision("auto")  # a model runs at a resolved precision (resolve_precision)
    assert resolve_train_config({**PARAMS["train"], "precision": "fp32"}).precision == "fp32"


@pytest.mark.parametrize("native", [True, False])
def test_auto_precision_is_bf16_only_where_bf16_is_native(monkeypatch, native):
    """train.precision auto resolves to bf16 on a device with native bfloat16 kernels and to fp32
    elsewhere (a CPU without AVX-512 BF16 / AMX, where oneDNN's bf16 LSTM cannot run); an explicit
    bf16 there is an error that says what to set; the resolved value is what the run records."""
    import pvi.models.base as base

    monkeypatch.setattr(base, "native_bf16", lambda device="cpu": native)
    assert resolve_train_config({**PARAMS["train"], "precision": "auto"}).precision == ("bf16" if native else "fp32")
    if native:
        assert resolve_train_config({**PARAMS["train"], "precision": "bf16"}).precision == "bf16"
    else:
        with pytest.raises(ValueError, match="train.precision: bf16 needs native bfloat16 kernels.*auto"):
            resolve_train_config({**PARAMS["train"], "precision": "bf16"})
    assert base.resolve_precision("fp32") == "fp32"


def test_native_bf16_is_the_kernels_that_run():
    """native_bf16() is never True where a bfloat16 LSTM fails under CPU autocast (as on a CPU
    without AVX-512 BF16: what made a bf16 run crash there before ``auto``)."""
    from pvi.models.base import native_bf16

    lstm = torch.nn.LSTM(4, 8, batch_first=True)
    try:
        with torch.autocast("cpu", dtype=torch.bfloat16):
            lstm(torch.randn(2, 3, 4))
        runs = True
    except RuntimeError:
        runs = False
    assert runs or not native_bf16(), "native_bf16() is True where a bf16 LSTM cannot run"


def test_a_bf16_model_where_bf16_is_not_native_is_an_error_naming_its_config(monkeypatch, tmp_path):
    """A model trained at bf16 is evaluated at bf16 (config.json); on a machine without native bf16
    that is a ValueError naming the file and the field, not oneDNN's primitive-descriptor crash."""
    import json

    import pvi.models.base as base
    from pvi.train.evaluation import load_model
    from pvi.train.loop import MODEL_FILE
    from pvi.train.runs import CONFIG_FILE

    model, _, spec = model_and_batch("cvae")
    torch.save(model.state_dict(), tmp_path / MODEL_FILE)
    config = {"method": spec["method"], "cfg": dict(spec["model"]), "pp": spec["pp"], "pv": spec["pv"],
              "visual": spec["visual"], "protocol": "leak_free", "dataset": "europvi", "run": "cvae", "seed": 0,
              "params_hash": "x", "data_hash": "y", "train": {"precision": "bf16"}}
    (tmp_path / CONFIG_FILE).write_text(json.dumps(config))
    monkeypatch.setattr(base, "native_bf16", lambda device="cpu": False)
    with pytest.raises(ValueError, match=f"{CONFIG_FILE}: train.precision: bf16 needs native bfloat16"):
        load_model(tmp_path, torch.device("cpu"))
    monkeypatch.setattr(base, "native_bf16", lambda device="cpu": True)
    assert load_model(tmp_path, torch.device("cpu"))[0].precision == "bf16"
