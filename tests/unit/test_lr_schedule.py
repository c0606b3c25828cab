"""train.lr_schedule (issue 23): one budget-tied cosine schedule for every method's optimisers."""
from __future__ import annotations

import math

import pytest
import torch

from pvi.models import build_model
from pvi.params import load_params
from pvi.train.loop import TrainConfig, fit, lr_factor, make_optimizers, resolve_train_config, train_steps
from synth_windows import splits_for, straight_windows

TINY_CVAE = dict(latent_dim=4, embed_dim=8, hidden=16, class_dim=2, mlp_hidden=16)


def cfg(**kw) -> TrainConfig:
    base = dict(device="cpu", max_steps=11, batch_size=2, lr=0.01, grad_clip_norm=None, val_n_samples=3,
                val_horizons_s=[1.0], val_every_steps=100, lr_schedule="cosine", lr_warmup_steps=4,
                lr_final_fraction=0.1)
    return TrainConfig(**{**base, **kw})


def test_cosine_factor_known_values():
    c = cfg()
    # warm-up: (s + 1) / 4; then 0.1 + 0.9 (1 + cos(pi (s - 4) / 6)) / 2, 1 at s = 4 and 0.1 at s = 10
    assert [lr_factor(c, s) for s in range(4)] == pytest.approx([0.25, 0.5, 0.75, 1.0])
    assert lr_factor(c, 4) == pytest.approx(1.0)
    assert lr_factor(c, 7) == pytest.approx(0.1 + 0.9 * 0.5)
    assert lr_factor(c, 10) == pytest.approx(0.1)
    after = [lr_factor(c, s) for s in range(4, 11)]
    assert all(a > b for a, b in zip(after, after[1:]))
    assert lr_factor(cfg(lr_schedule="release"), 10) == 1.0


def test_bad_schedule_params_are_refused():
    train = load_params()["train"]
    with pytest.raises(ValueError, match="train.lr_schedule"):
        resolve_train_config(train, {"lr_schedule": "linear"})
    with pytest.raises(ValueError, match="train.lr_final_fraction"):
        resolve_train_config(train, {"lr_final_fraction": 0.0})
    with pytest.raises(ValueError, match="train.lr_warmup_steps"):
        resolve_train_config(train, {"lr_warmup_steps": -1})


def test_params_schedule_is_cosine_ending_small():
    c = resolve_train_config(load_params()["train"])
    assert c.lr_schedule == "cosine" and c.lr_final_fraction <= 0.05
    assert lr_factor(c, c.max_steps - 1) == pytest.approx(c.lr_final_fraction)


def _windows():
    w = straight_windows(n_windows=6, seed=5)
    splits = splits_for(w, {"s0": "train", "s1": "val", "s2": "test"})
    return w.split("train", splits), w.split("val", splits)


@pytest.mark.parametrize("method,pp,model_cfg", [
    ("cvae", False, {**TINY_CVAE, "lr_decay_per_step": 0.5}),  # its own decay is off under cosine
    ("social_gan", True, dict(embedding_dim=8, encoder_h_dim=16, decoder_h_dim=16, mlp_dim=16, bottleneck_dim=8,
                        pool_hidden_dim=16, noise_dim=4, disc_h_dim=16, best_k=2, d_steps=1)),
    ("trajectron_pp", True, dict(history_dim=8, edge_dim=8, future_dim=8, decoder_dim=16, n_latent=5, p_z_x_hidden=8,
                                 q_z_xy_hidden=8, rnn_dropout=0.0, mlp_dropout=0.0, lr_decay_per_step=0.5, min_lr=0.0)),
])
def test_every_optimiser_follows_the_schedule(method, pp, model_cfg):
    tr, _ = _windows()
    torch.manual_seed(0)
    model = build_model(method, model_cfg, pp, False)
    c = cfg()
    opt = make_optimizers(model, c)
    groups = [g for o in (opt.values() if isinstance(opt, dict) else [opt]) for g in o.param_groups]
    initial = [g["lr"] for g in groups]
    for step in (0, 2, 5, 10):
        terms = train_steps(model, opt, tr, c, protocol="leak_free", seed=0, first=step, last=step + 1)
        for g, lr0 in zip(groups, initial):
            assert g["lr"] == pytest.approx(lr0 * lr_factor(c, step))
        if "train/lr" in terms:
            assert terms["train/lr"] == pytest.approx(0.01 * lr_factor(c, step))


def test_release_schedule_keeps_the_methods_own_decay():
    tr, _ = _windows()
    torch.manual_seed(0)
    model = build_model("cvae", {**TINY_CVAE, "lr_decay_per_step": 0.5}, False, False)
    c = cfg(lr_schedule="release")
    opt = make_optimizers(model, c)
    terms = train_steps(model, opt, tr, c, protocol="leak_free", seed=0, first=3, last=4)
    assert terms["train/lr"] == pytest.approx(0.01 * 0.5**3)


def test_plateau_waits_for_the_lr_warm_up(tmp_path):
    tr, va = _windows()
    torch.manual_seed(0)
    model = build_model("cvae", TINY_CVAE, False, False)
    # patience 1 and a 100 % threshold: any two validations are a plateau, once the warm-up is over
    c = cfg(max_steps=12, val_every_steps=1, plateau_patience=1, plateau_min_rel_improvement=1.0, lr_warmup_steps=6)
    res = fit(model, tr, va, c, protocol="leak_free", select_split="val", seed=1, out_dir=tmp_path, fingerprint="f")
    assert res.plateaued and res.steps_done == 6
    assert math.isfinite(res.best_value)
