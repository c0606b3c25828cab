"""Trajectron++ (pvi.models.trajectron): shapes, sampling, interactions, schedules, determinism."""
from __future__ import annotations

import dataclasses
import io
import math
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
import torch
import yaml
from torch import nn

from pvi.data.schema import CLASS_ID
from pvi.models import Batch, build_model
from pvi.models.trajectron import Trajectron, TrajectronConfig, last_hidden, observed_run, sigmoid_anneal
from pvi.train.loop import TrainConfig, fit
from synth_windows import splits_for, straight_windows

REPO = Path(__file__).resolve().parents[2]
EGO = CLASS_ID["ego"]
# small sizes where an assertion does not depend on them (the paper config has its own test)
TINY = dataclasses.asdict(TrajectronConfig(
    history_dim=8, edge_dim=8, future_dim=8, decoder_dim=16, n_latent=5, p_z_x_hidden=8, q_z_xy_hidden=8,
    rnn_dropout=0.0, mlp_dropout=0.0,
))


@pytest.fixture(autouse=True)
def one_thread():
    """These tensors are tiny: one intra-op thread avoids thread hand-off overhead (10x on a busy
    2-core machine); restored after each test."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


def tiny(pp: bool = True, pv: bool = True, **kw) -> Trajectron:
    return build_model("trajectron_pp", {**TINY, **kw}, pp=pp, pv=pv)


def windows(n_windows: int = 2, agents: int = 3, pred_len: int = 6, seed: int = 0):
    """Straight tracks; every window's agents are moved next to its first pedestrian (row 1), so
    all are within the attention radii: ego 4 m away, the others 2 m apart."""
    w = straight_windows(n_windows=n_windows, agents_per_window=agents, pred_len=pred_len, seed=seed)
    for s in range(n_windows):
        first = w.window_start[s]
        anchor = w.hist[first + 1, -1].copy()
        for j in range(agents + 1):
            if j == 1:
                continue
            shift = anchor + np.array([4.0, 0.0] if j == 0 else [0.0, 2.0 * j]) - w.hist[first + j, -1]
            w.hist[first + j] += shift
            w.fut[first + j] += shift
    return w


def draw(model: Trajectron, batch: Batch, n: int = 8, seed: int = 0) -> torch.Tensor:
    model.eval()
    with torch.no_grad():
        return model.sample(batch, n, generator=torch.Generator().manual_seed(seed))


def moved(w, row: int, offset=(1.5, -1.0)):
    """A copy of ``w`` with agent ``row``'s whole track shifted by ``offset`` (m)."""
    w2 = dataclasses.replace(w, hist=w.hist.copy(), fut=w.fut.copy())
    w2.hist[row] += np.asarray(offset, np.float32)
    w2.fut[row] += np.asarray(offset, np.float32)
    return w2


# -- building blocks --------------------------------------------------------------------------
def test_sigmoid_anneal_matches_the_released_schedule():
    # start + (finish - start) * sigmoid((step - centre) / (centre / divisor))
    assert sigmoid_anneal(400, 0.0, 100.0, 400, 4) == pytest.approx(50.0)
    assert sigmoid_anneal(500, 0.0, 100.0, 400, 4) == pytest.approx(100.0 / (1.0 + math.exp(-1.0)))
    assert sigmoid_anneal(0, 0.05, 5.0, 300, 5) == pytest.approx(0.05 + 4.95 / (1.0 + math.exp(5.0)))
    m = tiny()
    assert m.kl_weight(10_000) == pytest.approx(100.0) and m.z_logit_clip(10_000) == pytest.approx(5.0)


def test_observed_run_is_the_suffix_ending_at_t():
    mask = torch.tensor([[1, 1, 1, 1], [0, 1, 1, 1], [1, 0, 1, 1], [1, 1, 0, 1]], dtype=torch.bool)
    expect = [[1, 1, 1, 1], [0, 1, 1, 1], [0, 0, 1, 1], [0, 0, 0, 1]]
    assert observed_run(mask).int().tolist() == expect


def test_last_hidden_runs_each_row_over_its_own_steps():
    torch.manual_seed(0)
    lstm = nn.LSTM(3, 5, batch_first=True)
    x = torch.randn(4, 6, 3)
    run = torch.tensor([[1] * 6, [0, 0, 1, 1, 1, 1], [0] * 5 + [1], [0, 1, 1, 1, 1, 1]], dtype=torch.bool)
    got = last_hidden(lstm, x, run)
    for r in range(4):
        steps = x[r : r + 1, run[r]]  # (1, L, 3) only the observed run
        _, (h, _) = lstm(steps)
        torch.testing.assert_close(got[r], h[0, 0])
    torch.testing.assert_close(last_hidden(lstm, x, torch.ones(4, 6, dtype=torch.bool)), lstm(x)[1][0][0])


def test_position_gaussian_is_the_single_integrator():
    # constant velocity mean (1, -2) m/s, sigma (0.5, 0.2), rho 0.3: position mean and covariance
    # after k steps: last + k dt mu, k dt^2 Sigma_v
    dt, p = 0.1, 4
    raw = torch.tensor([1.0, -2.0, math.log(0.5), math.log(0.2), math.atanh(0.3)]).expand(1, p, 5)
    g = Trajectron._position_gaussian(raw, torch.tensor([[3.0, 4.0]]), dt)
    k = torch.arange(1, p + 1, dtype=torch.float32)
    torch.testing.assert_close(g.mu[0], torch.stack([3.0 + k * dt, 4.0 - 2.0 * k * dt], -1))
    torch.testing.assert_close(g.sigma[0], torch.stack([0.5 * dt * k.sqrt(), 0.2 * dt * k.sqrt()], -1))
    torch.testing.assert_close(g.rho[0], torch.full((p,), 0.3))


# -- the interface ----------------------------------------------------------------------------
def test_paper_config_from_params_shapes_and_terms():
    params = yaml.safe_load((REPO / "params.yaml").read_text())["models"]["trajectron_pp"]
    assert params == dataclasses.asdict(TrajectronConfig())  # the dataclass defaults are the params
    model = build_model("trajectron_pp", params, pp=True, pv=True)
    assert list(model.edges) == ["ped", "ego"]
    assert model.history.hidden_size == 32 and model.dec_cell.hidden_size == 128
    assert model.future.bidirectional and model.q_z_xy[-1].out_features == 25
    b = Batch.from_windows(windows(n_windows=2, pred_len=30), "leak_free")
    terms = model.loss(b)
    assert set(terms) == {"loss", "nll", "kl", "mi_p", "kl_weight"}
    assert all(torch.isfinite(v) for v in terms.values())
    out = draw(model, b, n=3)
    assert out.shape == (3, b.n_agents, 30, 2) and torch.isfinite(out).all()
    no_ego = build_model("trajectron_pp", params, pp=True, pv=False)
    assert list(no_ego.edges) == ["ped"]
    out = draw(no_ego, b, n=2)
    assert torch.isnan(out[:, b.cls == EGO]).all() and torch.isfinite(out[:, b.cls != EGO]).all()
    assert build_model("trajectron_pp", params, pp=False, pv=False).edge_attention is None


def test_sample_gives_n_distinct_seeded_futures_without_reading_the_future():
    torch.manual_seed(0)
    model = tiny()
    b = Batch.from_windows(windows(), "leak_free")
    a = draw(model, b, n=6, seed=3)
    finals = a[:, :, -1].permute(1, 0, 2)  # (A, 6, 2)
    assert (torch.cdist(finals, finals) + torch.eye(6) > 0).all()  # pairwise different for every agent
    torch.testing.assert_close(a, draw(model, b, n=6, seed=3), rtol=0, atol=0)
    assert not torch.equal(a, draw(model, b, n=6, seed=4))
    blind = dataclasses.replace(b, fut=torch.full_like(b.fut, float("nan")), fut_mask=torch.zeros_like(b.fut_mask))
    torch.testing.assert_close(draw(model, blind, n=6, seed=3), a, rtol=0, atol=0)


def test_loss_reads_only_target_futures():
    w = windows()
    b = Batch.from_windows(w, "leak_free")
    ego_moved = dataclasses.replace(b, fut=b.fut.clone())
    ego_moved.fut[b.cls == EGO] += 5.0  # the ego is never a target
    model = tiny()
    model.eval()  # no dropout; decoder draws are seeded below
    torch.manual_seed(1)
    base = model.loss(b)["loss"]
    torch.manual_seed(1)
    assert model.loss(ego_moved)["loss"].item() == base.item()
    torch.manual_seed(1)
    target_moved = dataclasses.replace(b, fut=b.fut + 0.5 * b.is_target[:, None, None])
    assert model.loss(target_moved)["loss"].item() != base.item()


@pytest.mark.parametrize("pv", [True, False])
def test_moving_the_ego_changes_a_pedestrian_only_with_pv(pv):
    torch.manual_seed(0)
    model = tiny(pp=True, pv=pv)
    w = windows()
    ped = 1  # row 1: the first pedestrian of window 0 (row 0 is its ego, 4 m away)
    assert w.cls[0] == EGO and w.cls[ped] == CLASS_ID["ped"]
    before = draw(model, Batch.from_windows(w, "leak_free"))[:, ped]
    after = draw(model, Batch.from_windows(moved(w, 0), "leak_free"))[:, ped]
    assert torch.equal(before, after) is (not pv)


@pytest.mark.parametrize("pp", [True, False])
def test_moving_another_pedestrian_changes_nothing_without_pp(pp):
    torch.manual_seed(0)
    model = tiny(pp=pp, pv=True)
    w = windows()
    ped, other = 1, 2  # same window, 2 m apart
    before = draw(model, Batch.from_windows(w, "leak_free"))[:, ped]
    after = draw(model, Batch.from_windows(moved(w, other), "leak_free"))[:, ped]
    assert torch.equal(before, after) is (not pp)


def test_neighbours_beyond_the_attention_radius_are_ignored():
    torch.manual_seed(0)
    model = tiny(pp=True, pv=True)
    w = windows()
    far = moved(w, 0, offset=(30.0, 0.0))  # ego beyond ego_radius_m = 20 m
    farther = moved(w, 0, offset=(40.0, 0.0))
    a = draw(model, Batch.from_windows(far, "leak_free"))[:, 1]
    b = draw(model, Batch.from_windows(farther, "leak_free"))[:, 1]
    assert torch.equal(a, b)


# -- training ---------------------------------------------------------------------------------
def _cfg(lr: float = 1e-2, grad_clip_norm: float | None = None) -> TrainConfig:
    return TrainConfig(device="cpu", max_steps=1, batch_size=4, lr=lr, grad_clip_norm=grad_clip_norm,
                       val_n_samples=3, val_horizons_s=[0.6], val_every_steps=1)


def _train(model: Trajectron, batch: Batch, steps: int, lr: float = 1e-2) -> list[float]:
    """``steps`` optimiser steps through the training loop's hook."""
    opts = model.configure_optimizers(_cfg(lr))
    model.train()
    return [model.training_step(batch, opts, step)["loss"].item() for step in range(steps)]


def _best_of_ade(model: Trajectron, batch: Batch, n: int = 5) -> float:
    s = draw(model, batch, n=n)[:, batch.is_target]  # (n, T, P, 2)
    err = (s - batch.fut[batch.is_target][None]).norm(dim=-1).mean(-1)  # (n, T)
    return err.min(0).values.mean().item()


def test_overfits_eight_windows():
    torch.manual_seed(0)
    model = tiny()
    b = Batch.from_windows(windows(n_windows=8, pred_len=6, seed=2), "leak_free")
    ade0 = _best_of_ade(model, b)
    losses = _train(model, b, 200)
    first, last = float(np.mean(losses[:5])), float(np.mean(losses[-5:]))
    assert first > 0 and last < first / 2, (first, last)
    assert _best_of_ade(model, b) < ade0 / 2
    assert model.schedule_step == 199


def test_same_seed_same_weights_after_ten_steps():
    b = Batch.from_windows(windows(n_windows=3), "leak_free")

    def run(seed):
        torch.manual_seed(seed)
        model = tiny(rnn_dropout=0.25, mlp_dropout=0.1)  # dropout draws from the seeded global RNG too
        _train(model, b, 10)
        return model.state_dict()

    a, c = run(5), run(5)
    assert all(torch.equal(a[k], c[k]) for k in a)
    d = run(6)
    assert not all(torch.equal(a[k], d[k]) for k in a)


def test_training_step_schedules_lr_clip_and_annealing():
    model = tiny(lr_decay_per_step=0.5, min_lr=1e-3, grad_clip_value=1e-6)
    b = Batch.from_windows(windows(), "leak_free")
    opts = model.configure_optimizers(_cfg(lr=1e-2))
    before = {k: v.clone() for k, v in model.state_dict().items()}
    lrs = []
    for step in (0, 1, 2, 3, 4, 10):
        terms = model.training_step(b, opts, step)
        lrs.append(terms["lr"].item())
        assert terms["kl_weight"].item() == pytest.approx(model.kl_weight(step + 1))
    assert lrs == pytest.approx([1e-2, 5e-3, 2.5e-3, 1.25e-3, 1e-3, 1e-3])  # halved per step, floored at min_lr
    # gradients clipped by value: Adam's first step moves every weight by ~lr whatever the gradient,
    # so check the clipped gradients directly
    for p in model.parameters():
        if p.grad is not None:
            assert p.grad.abs().max().item() <= 1e-6 + 1e-12
    assert any(not torch.equal(before[k], v) for k, v in model.state_dict().items())
    with pytest.raises(ValueError, match="grad_clip_norm"):
        model.configure_optimizers(_cfg(grad_clip_norm=1.0))


def test_trains_through_the_loop(tmp_path):
    w = windows(n_windows=4)
    w.windows["sequence"] = pd.array(["s0", "s0", "s1", "s1"], dtype="string")
    splits = splits_for(w, {"s0": "train", "s1": "val"})
    torch.manual_seed(0)
    model = tiny()
    res = fit(model, w.split("train", splits), w.split("val", splits), _cfg(), protocol="leak_free",
              select_split="val", seed=0, out_dir=tmp_path, fingerprint="fp")
    assert res.finished and math.isfinite(res.best_value)
    assert {"train/loss", "train/nll", "train/kl", "train/lr", "train/kl_weight"} <= set(res.history[-1])
    state = torch.load(tmp_path / "model.pt", weights_only=True)
    assert set(state) == set(model.state_dict())


def test_state_dict_round_trip_weights_only():
    torch.manual_seed(0)
    model = tiny()
    b = Batch.from_windows(windows(), "leak_free")
    _train(model, b, 3)
    buf = io.BytesIO()
    torch.save(model.state_dict(), buf)
    buf.seek(0)
    state = torch.load(buf, weights_only=True)
    torch.manual_seed(99)
    fresh = tiny()
    fresh.load_state_dict(state)
    torch.testing.assert_close(draw(fresh, b), draw(model, b), rtol=0, atol=0)


# -- the decoder rollout (hand-written backward) ----------------------------------------------
def _grucell_rollout(cell: nn.GRUCell, out: nn.Linear, const: torch.Tensor, h0: torch.Tensor, a0: torch.Tensor,
                     steps: int, gen: torch.Generator) -> torch.Tensor:
    """Reference: nn.GRUCell on [const, a_{t-1}], the velocity Gaussian's reparameterised draw fed back."""
    from pvi.models.layers import BivariateGaussian

    h, a, outs = h0, a0, []
    for _ in range(steps):
        h = cell(torch.cat([const, a], dim=1), h)
        raw = out(h)
        a = BivariateGaussian(mu=raw[:, :2], sigma=torch.exp(raw[:, 2:4]), rho=torch.tanh(raw[:, 4])).sample(gen)
        outs.append(raw)
    return torch.stack(outs, dim=1)


def test_gru_rollout_matches_autograd_through_grucell():
    from pvi.models.trajectron import GRURollout

    torch.manual_seed(0)
    m, c, d, p = 7, 4, 6, 5
    cell, out = nn.GRUCell(c + 2, d).double(), nn.Linear(d, 5).double()
    const = torch.randn(m, c, dtype=torch.float64, requires_grad=True)
    h0 = torch.randn(m, d, dtype=torch.float64, requires_grad=True)
    a0 = torch.randn(m, 2, dtype=torch.float64, requires_grad=True)
    upstream = torch.randn(m, p, 5, dtype=torch.float64)  # a generic gradient of the outputs

    ref = _grucell_rollout(cell, out, const, h0, a0, p, torch.Generator().manual_seed(3))
    leaves = [const, h0, a0, cell.weight_ih, cell.weight_hh, cell.bias_ih, cell.bias_hh, out.weight, out.bias]
    ref_grads = torch.autograd.grad((ref * upstream).sum(), leaves)

    g_const = const @ cell.weight_ih[:, :c].T + cell.bias_ih  # the constant part of the input projection
    got = GRURollout.apply(g_const, h0, a0, cell.weight_ih[:, c:], cell.weight_hh, cell.bias_hh, out.weight, out.bias,
                           p, torch.Generator().manual_seed(3))
    got_grads = torch.autograd.grad((got * upstream).sum(), leaves)
    torch.testing.assert_close(got, ref, rtol=1e-12, atol=1e-12)
    for name, g, r in zip(["const", "h0", "a0", "w_ih", "w_hh", "b_ih", "b_hh", "w_o", "b_o"], got_grads, ref_grads):
        torch.testing.assert_close(g, r, rtol=1e-10, atol=1e-10, msg=lambda s, n=name: f"d {n}: {s}")


def test_decoder_rows_spread_matches_indexing():
    from pvi.models.trajectron import DecoderRows

    per_agent, per_latent = torch.randn(3, 4), torch.randn(5, 4)
    rows = DecoderRows(3, 5)  # agent-major: row r*K + j
    agent, latent = torch.arange(3).repeat_interleave(5), torch.arange(5).repeat(3)
    torch.testing.assert_close(rows.spread(per_agent, per_latent), per_agent[agent] + per_latent[latent], rtol=0, atol=0)
    torch.testing.assert_close(rows.spread(per_agent), per_agent[agent], rtol=0, atol=0)
    drawn = torch.tensor([[0, 4, 2], [1, 1, 3]])  # (n=2, A=3): sample-major rows s*A + a
    rows = DecoderRows(3, 5, latent=drawn)
    agent = torch.arange(3).repeat(2)
    torch.testing.assert_close(rows.spread(per_agent, per_latent), per_agent[agent] + per_latent[drawn.reshape(-1)],
                               rtol=0, atol=0)
    assert rows.n_rows == 6


@pytest.mark.parametrize("precision", ["fp32", pytest.param("bf16", marks=pytest.mark.bf16)])
def test_rollout_in_row_blocks_is_the_whole_rollout(monkeypatch, precision):
    """The decoder rows are independent: run in blocks of ROLLOUT_CHUNK_ROWS with the noise drawn
    as the whole rollout draws it, the loss, its gradients and the samples are the unblocked ones."""
    import pvi.models.trajectron as tpp

    model = tiny().set_precision(precision)
    batch = Batch.from_windows(windows(n_windows=3), "leak_free")  # 9 targets x 5 latent values = 45 rows
    results = []
    for rows in (10**9, 7):  # one block; blocks of 7 rows (the last one shorter)
        monkeypatch.setattr(tpp, "ROLLOUT_CHUNK_ROWS", rows)
        model.zero_grad()
        torch.manual_seed(0)
        loss = model.loss(batch)["loss"]
        loss.backward()
        grads = [p.grad.clone() for p in model.parameters() if p.grad is not None]
        results.append((loss.detach(), grads, draw(model, batch, n=4, seed=1)))
        model.train()
    (l1, g1, s1), (l2, g2, s2) = results
    assert float(l1) == pytest.approx(float(l2), rel=1e-6, abs=1e-6)
    torch.testing.assert_close(s1, s2, rtol=1e-5, atol=1e-5, equal_nan=True)
    for a, b in zip(g1, g2):
        if precision == "fp32":
            torch.testing.assert_close(a, b, rtol=1e-4, atol=1e-6)
        else:  # the weight-gradient products are rounded to bfloat16 once per block: bf16-level agreement
            assert float((a - b).norm()) <= 0.02 * float(a.norm()) + 1e-6


def test_rotation_augmentation_turns_each_scene_rigidly():
    """Batch.rotated: distances between the agents of a window unchanged at every step, headings
    (velocity directions) turned by the window's angle, masked entries still 0; Trajectron++'s
    training step draws multiples of 15 degrees (the release's 24 scene rotations)."""
    import math

    from pvi.models import build_model
    from pvi.models.base import Batch
    from synth_windows import straight_windows

    w = straight_windows(n_windows=4, agents_per_window=3, seed=3)
    batch = Batch.from_windows(w, "leak_free")
    angles = torch.tensor([0.0, math.pi / 2, math.radians(15), -1.0])
    turned = batch.rotated(angles)
    for i in range(batch.n_windows):
        sl = slice(int(batch.window_start[i]), int(batch.window_start[i + 1]))
        for name in ("hist", "fut"):
            a, b = getattr(batch, name)[sl], getattr(turned, name)[sl]
            torch.testing.assert_close(torch.cdist(b.transpose(0, 1), b.transpose(0, 1)),
                                       torch.cdist(a.transpose(0, 1), a.transpose(0, 1)), atol=1e-4, rtol=0)
        v0, v1 = batch.vel[sl][:, -1], turned.vel[sl][:, -1]
        moving = v0.norm(dim=-1) > 1e-3
        turn = torch.atan2(v1[:, 1], v1[:, 0]) - torch.atan2(v0[:, 1], v0[:, 0])
        turn = torch.remainder(turn - angles[i] + math.pi, 2 * math.pi) - math.pi
        assert moving.any() and turn[moving].abs().max() < 1e-4
    assert (turned.hist[~batch.hist_mask] == 0).all() and (turned.fut[~batch.fut_mask] == 0).all()
    torch.testing.assert_close(turned.rotated(-angles).hist, batch.hist, atol=1e-5, rtol=0)

    model = build_model("trajectron_pp", {}, True, True)
    torch.manual_seed(0)
    drawn = model.augment(batch)
    ratio = torch.atan2(drawn.fut[:, -1, 1], drawn.fut[:, -1, 0]) - torch.atan2(batch.fut[:, -1, 1], batch.fut[:, -1, 0])
    steps = torch.remainder(torch.rad2deg(ratio), 360.0) / 15.0
    moved = batch.fut[:, -1].norm(dim=-1) > 1e-3
    assert torch.allclose(steps[moved], steps[moved].round(), atol=1e-3)
    off = build_model("trajectron_pp", {"augment_rotation_step_deg": 0.0}, True, True)
    assert off.augment(batch) is batch
