"""Shared layers (pvi.models.layers) and the cVAE / beta-cVAE ablations (pvi.models.cvae)."""
from __future__ import annotations

import dataclasses
import io

import numpy as np
import pytest
import torch
from torch.distributions import MultivariateNormal, Normal, kl_divergence

from pvi.data.schema import CLASS_ID
from pvi.models import MODELS, Batch, build_model
from pvi.models.cvae import CVAE
from pvi.models.layers import (
    AdditiveAttention,
    BivariateGaussian,
    MaskedEncoder,
    WindowPadding,
    future_velocity,
    kl_diag_gaussian,
    relative_last_positions,
)
from pvi.params import load_params
from synth_windows import splits_for, straight_windows

TINY = dict(latent_dim=4, embed_dim=8, hidden=16, class_dim=2, mlp_hidden=16)
EGO = CLASS_ID["ego"]


@pytest.fixture(autouse=True)
def one_thread():
    """Tiny models run fastest (and least disturbed by a loaded machine) on one thread."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


def batch_of(n_windows: int = 4, agents: int = 3, seed: int = 0, **kw) -> Batch:
    return Batch.from_windows(straight_windows(n_windows=n_windows, agents_per_window=agents, seed=seed, **kw), "leak_free")


def seeded(method: str, cfg: dict, pp: bool, pv: bool, seed: int = 0):
    torch.manual_seed(seed)
    return build_model(method, cfg, pp, pv)


def samples(model, batch: Batch, n: int = 6, seed: int = 3) -> torch.Tensor:
    model.eval()
    with torch.no_grad():
        return model.sample(batch, n, torch.Generator().manual_seed(seed))


def moved(batch: Batch, row: int, offset: tuple[float, float]) -> Batch:
    """The batch with agent ``row`` translated by ``offset`` (its velocities unchanged)."""
    d = torch.tensor(offset)
    hist, fut = batch.hist.clone(), batch.fut.clone()
    hist[row] += d
    fut[row] += d
    return dataclasses.replace(batch, hist=hist, fut=fut)


def overfit(model, batch: Batch, steps: int, lr: float) -> tuple[dict, dict]:
    """First and mean-of-last-10 loss terms of ``steps`` Adam steps on one batch."""
    opt = torch.optim.Adam(model.parameters(), lr=lr)
    first, last = None, []
    for _ in range(steps):
        terms = model.loss(batch)
        opt.zero_grad()
        terms["loss"].backward()
        opt.step()
        vals = {k: float(v.detach()) for k, v in terms.items()}
        first = first or vals
        last.append(vals)
    return first, {k: float(np.mean([v[k] for v in last[-10:]])) for k in first}


OVERFIT_SEEDS = (0, 1, 2)


def overfits(build, batch: Batch, steps: int = 150, lr: float = 1e-2) -> None:
    """``build(seed)`` models fitted to one batch: every seed's loss halves, and the best seed halves
    its ADE.  Several seeds because the tiny models' fit under a heteroscedastic NLL is seed
    dependent (measured at the base commit with the position Gaussian too: the joint model halved
    its ADE in 150 steps for 1 of 4 seeds, beta-cVAE for 1 of 4), so one seed tests its luck."""
    runs = [overfit(build(seed), batch, steps=steps, lr=lr) for seed in OVERFIT_SEEDS]
    for first, last in runs:
        assert first["loss"] > 0 and last["loss"] < 0.5 * first["loss"]
    assert min(last["ade"] / first["ade"] for first, last in runs) < 0.5, [(f["ade"], l["ade"]) for f, l in runs]


def train_steps(model, batch: Batch, steps: int) -> None:
    opt = torch.optim.Adam(model.parameters(), lr=1e-3)
    for _ in range(steps):
        opt.zero_grad()
        model.loss(batch)["loss"].backward()
        opt.step()


# -- layers -----------------------------------------------------------------------------------
def test_bivariate_nll_matches_torch_and_samples_have_its_covariance():
    mu = torch.tensor([[0.5, -1.0], [2.0, 0.0], [0.0, 0.0]])
    sigma = torch.tensor([[1.0, 2.0], [0.3, 0.5], [1.5, 1.5]])
    rho = torch.tensor([0.0, 0.8, -0.6])
    g = BivariateGaussian(mu, sigma, rho)
    y = torch.tensor([[1.0, 1.0], [2.2, -0.3], [-1.0, 2.0]])
    for k in range(3):
        cov = torch.tensor([[sigma[k, 0] ** 2, rho[k] * sigma[k, 0] * sigma[k, 1]],
                            [rho[k] * sigma[k, 0] * sigma[k, 1], sigma[k, 1] ** 2]])
        ref = -MultivariateNormal(mu[k], cov).log_prob(y[k])
        assert g.nll(y)[k].item() == pytest.approx(ref.item(), rel=1e-5)
    big = BivariateGaussian(torch.tensor([1.0, -2.0]).expand(100_000, 2), torch.tensor([2.0, 0.5]).expand(100_000, 2),
                            torch.full((100_000,), 0.7))
    s = big.sample(torch.Generator().manual_seed(0))  # (100000, 2)
    np.testing.assert_allclose(s.mean(0).numpy(), [1.0, -2.0], atol=0.03)
    np.testing.assert_allclose(torch.cov(s.T).numpy(), [[4.0, 0.7], [0.7, 0.25]], rtol=0.03, atol=0.01)


def test_bivariate_from_raw_bounds_sigma_and_rho():
    raw = torch.tensor([[0.0, 0.0, -50.0, 50.0, 30.0]])
    g = BivariateGaussian.from_raw(raw, torch.zeros(1, 2), sigma_min=0.01, rho_max=0.95)
    assert g.sigma[0, 0].item() == pytest.approx(0.01, abs=1e-6) and g.sigma[0, 1].item() == pytest.approx(50.01, rel=1e-5)
    assert g.rho.item() == pytest.approx(0.95)


def test_kl_diag_gaussian_matches_torch():
    gen = torch.Generator().manual_seed(0)
    mq, lq, mp, lp = (torch.randn(5, 3, generator=gen) for _ in range(4))
    ref = kl_divergence(Normal(mq, (0.5 * lq).exp()), Normal(mp, (0.5 * lp).exp())).sum(-1)
    torch.testing.assert_close(kl_diag_gaussian(mq, lq, mp, lp), ref)
    assert kl_diag_gaussian(mq, lq, mq, lq).abs().max().item() < 1e-6


def test_masked_encoder_ignores_masked_steps_and_fast_path_agrees():
    torch.manual_seed(0)
    enc = MaskedEncoder(4, 8, 16, 2)
    x = torch.randn(3, 5, 4)
    cls = torch.tensor([1, 2, 1])
    full = enc(x, torch.ones(3, 5, dtype=torch.bool), cls)  # fast path
    mask = torch.ones(3, 5, dtype=torch.bool)
    mask[1, :2] = False  # agent 1 appears at step 2
    mask[2] = False  # agent 2 never observed
    loop = enc(x, mask, cls)  # masked loop
    torch.testing.assert_close(loop[0], full[0])  # same math on both paths
    x2 = x.clone()
    x2[1, :2] = 99.0  # garbage at masked steps
    torch.testing.assert_close(enc(x2, mask, cls), loop)
    torch.testing.assert_close(loop[1], enc(x[1:2, 2:], torch.ones(1, 3, dtype=torch.bool), cls[1:2])[0])
    assert (loop[2] == 0).all()
    assert not torch.allclose(loop[1], full[1])


def _step_by_step(enc: MaskedEncoder, x: torch.Tensor, mask: torch.Tensor, cls: torch.Tensor) -> torch.Tensor:
    """The masked encoder's definition, one LSTM step at a time: a masked step keeps (h, c)."""
    e = torch.cat([torch.relu(enc.embed(x)), enc.class_embed(cls)[:, None].expand(-1, x.shape[1], -1)], dim=-1)
    h = e.new_zeros((1, x.shape[0], enc.hidden))
    c = torch.zeros_like(h)
    for t in range(x.shape[1]):
        _, (h_new, c_new) = enc.lstm(e[:, t : t + 1], (h, c))
        m = mask[None, :, t, None]
        h, c = torch.where(m, h_new, h), torch.where(m, c_new, c)
    return h[0]


def test_masked_encoder_equals_stepping_the_lstm_over_every_mask_pattern():
    """Leading, trailing and interior gaps, rows never observed, rows always observed: the encoder
    (one fused LSTM call over the observed steps moved to the front) gives the state, and the
    gradients, of stepping the LSTM one step at a time with masked steps keeping the state."""
    gen = torch.Generator().manual_seed(3)
    torch.manual_seed(3)
    enc = MaskedEncoder(4, 8, 16, 2)
    a, t = 40, 9
    x = torch.randn(a, t, 4, generator=gen)
    cls = torch.randint(0, 2, (a,), generator=gen)
    mask = torch.rand(a, t, generator=gen) > 0.35  # random gaps anywhere
    mask[0], mask[1] = True, False  # always / never observed
    mask[2] = torch.tensor([False, False, True, True, True, False, True, False, False])
    assert not bool(mask.all())
    xs = x.clone().requires_grad_(True)
    got = enc(xs, mask, cls)
    grad_got = torch.autograd.grad((got * torch.linspace(-1, 1, 16)).sum(), [xs, *enc.parameters()])
    xr = x.clone().requires_grad_(True)
    ref = _step_by_step(enc, xr, mask, cls)
    grad_ref = torch.autograd.grad((ref * torch.linspace(-1, 1, 16)).sum(), [xr, *enc.parameters()])
    torch.testing.assert_close(got, ref, atol=1e-6, rtol=1e-5)
    assert (got[1] == 0).all() and not (got[2] == 0).all()
    for g, r in zip(grad_got, grad_ref):
        torch.testing.assert_close(g, r, atol=1e-6, rtol=1e-5)
    assert (grad_got[0][~mask] == 0).all()  # masked steps' inputs never reach the encoding


def test_future_velocity_hand_computed():
    b = batch_of(1, 1, pred_len=3)
    fut_mask = b.fut_mask.clone()
    fut_mask[1, 1] = False
    b = dataclasses.replace(b, fut_mask=fut_mask)
    vel, mask = future_velocity(b)
    assert mask[1].tolist() == [True, False, False]  # step 2 missing: steps 2 and 3 lack an endpoint
    true_v = b.vel[1, -1]  # straight tracks: constant velocity
    torch.testing.assert_close(vel[1, 0], true_v, atol=1e-4, rtol=1e-4)
    assert (vel[1, 1:] == 0).all()


def test_window_padding_round_trip_order_and_pairs():
    start = torch.tensor([0, 3, 5])
    pad = WindowPadding(start, order=torch.tensor([1, 0, 1, 1, 0]))  # rows 1 and 4 first in their windows
    assert pad.slot.tolist() == [1, 0, 2, 1, 0] and pad.n_slots == 3
    assert pad.valid.tolist() == [[True, True, True], [True, True, False]]
    x = torch.arange(5.0)[:, None]
    torch.testing.assert_close(pad.unpad(pad.pad(x)), x)
    assert pad.pad(x)[0, :, 0].tolist() == [1.0, 0.0, 2.0]
    m = torch.arange(25.0).view(5, 5)
    pp = pad.pad_pairs(m)
    assert pp[0, 0, 1].item() == m[1, 0].item() and pp[1, 0, 1].item() == m[4, 3].item()
    assert pp[1, 2].abs().sum() == 0 and pp[1, :, 2].abs().sum() == 0  # empty slot
    assert WindowPadding(start).slot.tolist() == [0, 1, 2, 0, 1]


def test_additive_attention_masks_and_nobody_slot():
    torch.manual_seed(0)
    att = AdditiveAttention(4, 4, 2, 8)
    x = torch.randn(1, 3, 4)
    rel = relative_last_positions(torch.randn(1, 3, 2))  # (1, 3, 3, 2)
    assert rel[0, 0, 2].tolist() == pytest.approx((rel[0, 2, 0] * -1).tolist())
    mask = torch.tensor([[[False, True, True], [False, False, False], [True, False, False]]])
    w = att.weights(x, x, rel, mask)  # (1, 3, 3)
    assert (w[~mask] == 0).all() and (w[mask] > 0).all()
    assert (w.sum(-1) < 1).all()  # the nobody slot keeps some weight
    assert (att(x, x, rel, mask, torch.randn(1, 3, 5))[0, 1] == 0).all()  # no allowed key: zero context
    rel2 = rel.clone()
    rel2[0, 2, 0] += 1.0  # the only neighbour of agent 2 moves: its weight changes
    assert att.weights(x, x, rel2, mask)[0, 2, 0] != w[0, 2, 0]


# -- cVAE / beta-cVAE -------------------------------------------------------------------------
def test_registry_params_and_flags():
    assert MODELS["cvae"] is CVAE and MODELS["beta_cvae"] is CVAE
    params = load_params()["models"]
    assert build_model("cvae", params["cvae"], False, False).cfg.beta == 1.0
    assert build_model("beta_cvae", params["beta_cvae"], False, False).cfg.beta == pytest.approx(0.1)
    with pytest.raises(ValueError, match="no interactions"):
        build_model("cvae", {}, True, False)
    with pytest.raises(ValueError, match="no interactions"):
        build_model("beta_cvae", {}, False, True)
    with pytest.raises(ValueError, match=r"loss_classes has unknown class\(es\) \['car'\]"):
        build_model("cvae", {"loss_classes": ["car"]}, False, False)
    with pytest.raises(ValueError, match="visual 'camera' not supported"):
        build_model("cvae", {}, False, False, visual="camera")


@pytest.mark.parametrize("method", ["cvae", "beta_cvae"])
def test_paper_default_config_shapes(method):
    params = load_params()["models"][method]
    model = seeded(method, params, False, False)
    assert model.encoder.embed.in_features == 4 and model.encoder.embed.out_features == 32
    assert model.encoder.lstm.hidden_size == 128 and model.decoder.lstm.hidden_size == 128
    assert model.prior[-1].out_features == 64 and model.posterior[0].in_features == 128
    for obs_len, pred_len, dt in ((5, 30, 0.1), (10, 6, 0.5)):
        b = batch_of(3, 4, obs_len=obs_len, pred_len=pred_len, dt=dt)
        terms = model.loss(b)
        assert set(terms) == {"loss", "nll", "kl", "ade"} and all(v.shape == () for v in terms.values())
        assert torch.isfinite(terms["loss"]) and terms["kl"] >= 0
        out = samples(model, b, n=7)
        assert out.shape == (7, b.n_agents, pred_len, 2)
        ego = b.cls == EGO
        assert torch.isnan(out[:, ego]).all() and torch.isfinite(out[:, ~ego]).all()


def test_samples_differ_are_seeded_and_never_read_the_future():
    model = seeded("beta_cvae", TINY, False, False)
    b = batch_of()
    out = samples(model, b, n=5)
    tgt = b.is_target
    assert (out[:, tgt] - out[:1, tgt]).abs().amax(dim=(1, 2, 3))[1:].min() > 1e-4  # 5 different futures
    torch.testing.assert_close(samples(model, b, n=5), out, equal_nan=True)  # same generator seed, same samples
    blind = dataclasses.replace(b, fut=torch.full_like(b.fut, float("nan")), fut_mask=torch.zeros_like(b.fut_mask))
    torch.testing.assert_close(samples(model, blind, n=5), out, equal_nan=True)
    assert not torch.allclose(samples(model, b, n=5, seed=4)[:, tgt], out[:, tgt])
    means = seeded("beta_cvae", {**TINY, "sample_noise": False}, False, False)  # same weights, no output noise
    assert not torch.allclose(samples(means, b, n=5)[:, tgt], out[:, tgt])


def test_masked_history_gives_finite_loss_and_samples():
    b = batch_of()
    mask = b.hist_mask.clone()
    mask[1, :3] = False
    mask[2, :4] = False
    fut_mask = b.fut_mask.clone()
    fut_mask[3, 10:] = False
    b = dataclasses.replace(b, hist_mask=mask, fut_mask=fut_mask)
    model = seeded("cvae", TINY, False, False)
    assert torch.isfinite(model.loss(b)["loss"])
    assert torch.isfinite(samples(model, b)[:, b.cls != EGO]).all()


def test_overfits_eight_windows():
    # beta_cvae's beta (the class default is 1)
    overfits(lambda s: seeded("beta_cvae", {**TINY, "beta": 0.1}, False, False, seed=s), batch_of(8, 3))


def test_no_interactions_moving_other_agents_changes_nothing():
    model = seeded("cvae", TINY, False, False)
    b = batch_of(2, 3)
    base = samples(model, b)
    for row in (0, 2):  # the ego (removed) and another pedestrian
        out = samples(model, moved(b, row, (4.0, -3.0)))
        torch.testing.assert_close(out[:, 1], base[:, 1])


def test_same_seed_same_weights_after_ten_steps_and_state_dict_round_trip():
    b = batch_of()
    a, c, other = (seeded("cvae", TINY, False, False, seed=s) for s in (1, 1, 2))
    for m, s in ((a, 7), (c, 7), (other, 8)):
        torch.manual_seed(s)
        train_steps(m, b, 10)
    for k, v in a.state_dict().items():
        torch.testing.assert_close(v, c.state_dict()[k], rtol=0, atol=0)
    assert any(not torch.equal(v, other.state_dict()[k]) for k, v in a.state_dict().items())
    buf = io.BytesIO()
    torch.save(a.state_dict(), buf)
    buf.seek(0)
    fresh = seeded("cvae", TINY, False, False, seed=9)
    fresh.load_state_dict(torch.load(buf, weights_only=True))
    torch.testing.assert_close(samples(fresh, b), samples(a, b), rtol=0, atol=0, equal_nan=True)


def test_training_hook_decays_lr_per_step_and_clips():
    model = seeded("cvae", {**TINY, "lr_decay_per_step": 0.5}, False, False)
    opts = model.configure_optimizers(_train_cfg(lr=0.004, grad_clip_norm=1e-3))
    b = batch_of(1, 1)
    before = {k: v.clone() for k, v in model.state_dict().items()}
    terms = model.training_step(b, opts, 3)
    assert opts["adam"].param_groups[0]["lr"] == pytest.approx(0.0005) and terms["lr"].item() == pytest.approx(0.0005)
    assert not terms["loss"].requires_grad and {"nll", "kl", "ade"} <= set(terms)
    grads = [p.grad for p in model.parameters() if p.grad is not None]
    assert torch.linalg.vector_norm(torch.stack([torch.linalg.vector_norm(g) for g in grads])).item() <= 1e-3 * 1.001
    assert any(not torch.equal(v, model.state_dict()[k]) for k, v in before.items())
    assert model.training_step(b, opts, 0)["lr"].item() == pytest.approx(0.004)  # from the step, not a counter


def test_fit_trains_through_the_hook(tmp_path):
    from pvi.train.loop import fit

    w = straight_windows(n_windows=6, seed=5)
    splits = splits_for(w, {"s0": "train", "s1": "val", "s2": "test"})
    tr, va = w.split("train", splits), w.split("val", splits)
    model = seeded("beta_cvae", TINY, False, False)
    res = fit(model, tr, va, _train_cfg(max_steps=2), protocol="leak_free", select_split="val", seed=1,
              out_dir=tmp_path, fingerprint="f")
    assert res.finished and len(res.history) == 2
    lrs = [h["train/lr"] for h in res.history]
    assert lrs[0] == pytest.approx(0.003) and lrs[1] < lrs[0]  # decayed per step, logged per validation
    assert (tmp_path / "model.pt").exists()


def _train_cfg(**kw):
    from pvi.train.loop import TrainConfig

    base = dict(device="cpu", max_steps=1, batch_size=2, lr=0.003, grad_clip_norm=None, val_n_samples=3, val_horizons_s=[1.0, 3.0],
                val_every_steps=1)
    return TrainConfig(**{**base, **kw})


# -- the released reduction and output distribution (issue 9, points 1 and 3) ------------------------
HEAD = (0.3, -0.2, -1.0, 0.5, 0.4)  # decoder head bias: mean velocity (units of vel_scale), sigma / rho raw
PRIOR = (0.2, -0.5)  # prior mean, log-variance (every latent dim)
POSTERIOR = (-0.4, 0.3)


def constant_heads(model) -> None:
    """Zero the last layers of the decoder, prior and posterior so that their outputs are the
    biases: known constants whatever the inputs (a hand-computable loss)."""
    lat = model.cfg.latent_dim
    with torch.no_grad():
        for layer, bias in ((model.decoder.head, HEAD), (model.prior[-1], [PRIOR[0]] * lat + [PRIOR[1]] * lat),
                            (model.posterior[-1], [POSTERIOR[0]] * lat + [POSTERIOR[1]] * lat)):
            layer.weight.zero_()
            layer.bias.copy_(torch.tensor(bias))


def hand_step_nll(d: np.ndarray, cfg) -> float:
    """-log of the bivariate normal density of one step's displacement ``d`` (2,) under HEAD, written out."""
    import math

    mu = np.array(HEAD[:2]) * cfg.vel_scale_mps * DT
    sx, sy = (cfg.sigma_min_m + math.log1p(math.exp(r)) for r in HEAD[2:4])
    rho = cfg.rho_max * math.tanh(HEAD[4])
    nx, ny = (d - mu) / (sx, sy)
    quad = (nx * nx + ny * ny - 2 * rho * nx * ny) / (1 - rho * rho)
    return 0.5 * quad + math.log(2 * math.pi * sx * sy * math.sqrt(1 - rho * rho))


def hand_kl(lat: int) -> float:
    import math

    (mq, lq), (mp, lp) = POSTERIOR, PRIOR
    return lat * 0.5 * (math.exp(lq - lp) + (mq - mp) ** 2 * math.exp(-lp) - 1 - (lq - lp))


DT = 0.1


@pytest.mark.parametrize("method, pp", [("cvae", False), ("joint_beta_cvae", True)])
def test_loss_is_per_step_mean_nll_plus_beta_kl_for_any_pred_len(method, pp):
    """Two agents (the ego removed): loss = mean over their observed steps of the displacement NLL +
    beta * mean over agents of the KL, for 30 and for 6 predicted steps (beta means the same)."""
    beta = 0.5
    model = seeded(method, {**TINY, "beta": beta, "attn_hidden": 8} if pp else {**TINY, "beta": beta}, pp, False)
    constant_heads(model)
    kl = hand_kl(model.cfg.latent_dim)
    weights = []
    for pred_len in (30, 6):
        b = batch_of(1, 2, pred_len=pred_len, dt=DT)
        fut_mask = b.fut_mask.clone()
        fut_mask[2, pred_len // 2:] = False  # agent 2 leaves half way: fewer steps, same per-step weight
        b = dataclasses.replace(b, fut_mask=fut_mask)
        steps = []
        for row in (1, 2):
            track = torch.cat([b.hist[row, -1:], b.fut[row]]).double().numpy()  # (1 + pred_len, 2)
            for t in range(pred_len):
                if fut_mask[row, t]:
                    steps.append(hand_step_nll(track[t + 1] - track[t], model.cfg))
        nll = float(np.mean(steps))
        terms = model.loss(b)
        assert terms["nll"].item() == pytest.approx(nll, rel=1e-4)
        assert terms["kl"].item() == pytest.approx(kl, rel=1e-5)
        assert terms["loss"].item() == pytest.approx(nll + beta * kl, rel=1e-4)
        weights.append((terms["loss"].item() - terms["nll"].item()) / terms["kl"].item())
    assert weights[0] == pytest.approx(weights[1], rel=1e-4) == beta  # the KL weighs the same at pred_len 30 and 6


def test_samples_integrate_draws_of_the_per_step_displacement_gaussian():
    """The decoder's Gaussian is over per-step displacements (the release): a sample is the last
    position + the cumulative sum of one draw per step, so the spread of the position grows as the
    square root of the step (a random walk); means-only sampling stays an option."""
    model = seeded("cvae", TINY, False, False)
    constant_heads(model)
    b = batch_of(1, 1, pred_len=30, dt=DT)
    out = samples(model, b, n=20000)[:, 1] - b.hist[1, -1]  # (n, pred_len, 2) of the one pedestrian
    cfg = model.cfg
    mu = torch.tensor(HEAD[:2]) * cfg.vel_scale_mps * DT
    sx, sy = (cfg.sigma_min_m + torch.nn.functional.softplus(torch.tensor(r)).item() for r in HEAD[2:4])
    rho = cfg.rho_max * np.tanh(HEAD[4])
    for t in (0, 9, 29):
        k = t + 1  # steps summed
        np.testing.assert_allclose(out[:, t].mean(0).numpy(), (k * mu).numpy(), atol=4 * max(sx, sy) * np.sqrt(k / 20000))
        cov = torch.cov(out[:, t].T).numpy()
        np.testing.assert_allclose(cov, k * np.array([[sx * sx, rho * sx * sy], [rho * sx * sy, sy * sy]]), rtol=0.06)
    means = seeded("cvae", {**TINY, "sample_noise": False}, False, False)
    constant_heads(means)
    flat = samples(means, b, n=3)[:, 1] - b.hist[1, -1]
    torch.testing.assert_close(flat, (torch.arange(1, 31)[:, None] * mu).expand(3, -1, -1), rtol=1e-5, atol=1e-5)


def test_cvae_is_the_elbo_on_both_datasets_and_beta_cvae_keeps_its_beta():
    """params.yaml's cvae: KL weight x pred_len = 1 on Euro-PVI (30 steps) and nuScenes (6), the ELBO
    in the per-step mean units; beta_cvae: 0.1 whatever pred_len (the released units)."""
    from pathlib import Path

    import yaml

    from pvi.models import build_model

    params = yaml.safe_load((Path(__file__).resolve().parents[2] / "params.yaml").read_text())
    cvae = build_model("cvae", params["models"]["cvae"], False, False)
    beta = build_model("beta_cvae", params["models"]["beta_cvae"], False, False)
    joint = build_model("joint_beta_cvae", params["models"]["joint_beta_cvae"], True, True)  # merges cvae's params
    for pred_len in (30, 6):
        assert cvae.kl_weight(pred_len) * pred_len == pytest.approx(1.0)
        assert beta.kl_weight(pred_len) == pytest.approx(0.1) and joint.kl_weight(pred_len) == pytest.approx(0.1)


# -- the released variants of the departures (options; docs/models.md measures them) -------------
def test_sigma_param_exp_is_the_release_parametrisation():
    raw = torch.tensor([[0.3, -0.2, -2.0, 1.5, 0.7]])
    mu = raw[..., :2]
    g = BivariateGaussian.from_raw(raw, mu, 0.0, 1.0, "exp")
    assert torch.equal(g.sigma, torch.exp(raw[..., 2:4]))
    assert torch.equal(g.rho, torch.tanh(raw[..., 4]))
    soft = BivariateGaussian.from_raw(raw, mu, 0.0, 1.0)
    assert torch.allclose(soft.sigma, torch.nn.functional.softplus(raw[..., 2:4]))
    with pytest.raises(ValueError, match="sigma_param 'log'"):
        BivariateGaussian.from_raw(raw, mu, 0.0, 1.0, "log")
    model = seeded("beta_cvae", {**TINY, "sigma_param": "exp", "sigma_min_m": 0.0, "rho_max": 1.0}, False, False)
    assert model.decoder.sigma_param == "exp"
    assert torch.isfinite(model.loss(batch_of())["loss"])


def test_posterior_obs_acceleration_reads_observed_accelerations_not_velocities():
    b = batch_of()
    other_vel = dataclasses.replace(b, vel=b.vel + 0.5)
    other_acc = dataclasses.replace(b, acc=b.acc + 0.5)
    acc = seeded("cvae", {**TINY, "posterior_obs": "acceleration"}, False, False)
    vel = seeded("cvae", TINY, False, False)
    with torch.no_grad():
        assert torch.equal(acc.encode_posterior(b), acc.encode_posterior(other_vel))
        assert not torch.allclose(acc.encode_posterior(b), acc.encode_posterior(other_acc))
        assert not torch.allclose(vel.encode_posterior(b), vel.encode_posterior(other_vel))
        assert torch.equal(vel.encode_posterior(b), vel.encode_posterior(other_acc))
    with pytest.raises(ValueError, match="posterior_obs 'jerk'"):
        seeded("cvae", {**TINY, "posterior_obs": "jerk"}, False, False)


def test_class_merge_after_feeds_the_class_past_the_lstm_only():
    torch.manual_seed(0)
    enc = MaskedEncoder(4, 8, 16, 2, "after")
    assert enc.lstm.input_size == 8 and enc.merge.in_features == 16 + 2
    x, mask = torch.randn(5, 6, 4), torch.ones(5, 6, dtype=torch.bool)
    mask[1, :2] = False
    ped, bike = torch.full((5,), CLASS_ID["ped"]), torch.full((5,), CLASS_ID["bike"])
    with torch.no_grad():
        assert torch.equal(enc._final_state(x, mask, ped), enc._final_state(x, mask, bike))  # the LSTM never sees it
        h = enc._final_state(x, mask, ped)
        assert torch.allclose(enc(x, mask, ped), enc.merge(torch.cat([h, enc.class_embed(ped)], dim=-1)))
        assert not torch.allclose(enc(x, mask, ped), enc(x, mask, bike))
    model = seeded("cvae", {**TINY, "class_merge": "after"}, False, False)
    assert model.encoder.merge is not None and model.posterior_encoder.class_embed is None  # as the release's recog LSTM
    with pytest.raises(ValueError, match="class_merge 'before'"):
        MaskedEncoder(4, 8, 16, 2, "before")


def test_attention_without_query_ignores_it():
    torch.manual_seed(0)
    att = AdditiveAttention(6, 6, 2, 8, use_query=False)
    key, rel = torch.randn(2, 4, 6), torch.randn(2, 3, 4, 2)
    mask = torch.ones(2, 3, 4, dtype=torch.bool)
    w1 = att.weights(torch.randn(2, 3, 6), key, rel, mask)
    w2 = att.weights(torch.randn(2, 3, 6), key, rel, mask)
    assert torch.equal(w1, w2)
    att.use_query = True
    assert not torch.allclose(att.weights(torch.randn(2, 3, 6), key, rel, mask), w1)
