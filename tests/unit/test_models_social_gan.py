"""Social-GAN: shapes, sampling, information flow (pp / pv), the variety loss, the GAN training
hook through the training loop (including kill + resume), determinism and state_dict round trips.

The ``check_*`` helpers are shared with test_models_sophie.py (SoPhie is a SocialGAN subclass)."""
from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from pvi.data.schema import CLASS_ID
from pvi.models import Batch, build_model
from pvi.models.layers import future_velocity
from pvi.models.social_gan import SocialGAN, SocialGANConfig
from pvi.train.loop import CHECKPOINT, MODEL_FILE, TrainConfig, fit
from synth_windows import splits_for, straight_windows

EGO, PED = CLASS_ID["ego"], CLASS_ID["ped"]


@pytest.fixture(autouse=True)
def single_thread():
    """Tiny models: one intra-op thread is fastest, and robust on a loaded machine (OpenMP
    barriers of 2 threads competing with other processes slow small LSTMs down 10-100x)."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


# tiny sizes for the tests whose assertion does not depend on size
TINY = dict(embedding_dim=8, encoder_h_dim=16, decoder_h_dim=16, mlp_dim=16, bottleneck_dim=8,
            pool_hidden_dim=16, noise_dim=4, disc_h_dim=16, best_k=4)


def train_cfg(**kw) -> TrainConfig:
    base = dict(device="cpu", max_steps=2, batch_size=4, lr=1e-3, grad_clip_norm=None, val_n_samples=3, val_horizons_s=[1.0],
                val_every_steps=1)
    return TrainConfig(**{**base, **kw})


def batch_of(w) -> Batch:
    return Batch.from_windows(w, "leak_free")


def masked_history(w, seed: int = 0):
    """``w`` with part of every non-ego history missing (nuScenes-like: agents appear late)."""
    rng = np.random.default_rng(seed)
    first = rng.integers(0, w.obs_len - 1, size=w.n_agents)  # first observed step
    first[w.cls == EGO] = 0
    w.hist_mask[:] = np.arange(w.obs_len)[None] >= first[:, None]
    w.hist[~w.hist_mask] = 0.0
    for f in w.feats.values():
        f[~w.hist_mask] = 0.0
    return w


def draw(model, batch: Batch, n: int = 4, seed: int = 0) -> torch.Tensor:
    with torch.no_grad():
        return model.sample(batch, n, generator=torch.Generator().manual_seed(seed))


def moved(w, row: int, offset=(2.0, -1.5)):
    """A copy of ``w`` with agent ``row`` translated (history and future)."""
    import copy

    w2 = copy.deepcopy(w)
    w2.hist[row] += np.asarray(offset, np.float32) * w2.hist_mask[row][:, None]
    w2.fut[row] += np.asarray(offset, np.float32) * w2.fut_mask[row][:, None]
    return w2


# -- shared checks (also used by test_models_sophie.py) ----------------------------------------
def check_default_shapes(method: str, cfg: dict) -> None:
    """Paper-size model on Euro-PVI-like and nuScenes-like (masked history) windows."""
    for kw, mask in ((dict(obs_len=5, pred_len=30, dt=0.1), False), (dict(obs_len=10, pred_len=6, dt=0.5), True)):
        w = straight_windows(n_windows=3, agents_per_window=4, **kw)
        b = batch_of(masked_history(w) if mask else w)
        for pv in (True, False):
            torch.manual_seed(0)
            model = build_model(method, cfg, pp=True, pv=pv)
            terms = model.loss(b)
            assert set(terms) == {"loss", "variety", "g_adv"} and all(torch.isfinite(v) for v in terms.values())
            s = draw(model, b, 5)
            assert s.shape == (5, b.n_agents, b.pred_len, 2)
            ego = b.cls == EGO
            assert torch.isfinite(s[:, ~ego]).all()
            assert torch.isnan(s[:, ego]).all() != pv  # pv false: ego rows are not predicted
            assert torch.isfinite(model.discriminator_loss(b))


def check_sampling(model) -> None:
    """n different futures; the same generator seed gives the same ones; the future is never read."""
    w = straight_windows(n_windows=3, agents_per_window=3)
    b = batch_of(w)
    s = draw(model, b, 6)
    finals = s[:, b.is_target, -1].permute(1, 0, 2)  # (T, 6, 2)
    pair = torch.cdist(finals, finals)  # (T, 6, 6)
    assert (pair + torch.eye(6) > 1e-6).all()  # pairwise different futures for every target
    torch.testing.assert_close(s, draw(model, b, 6), rtol=0, atol=0)
    assert not torch.equal(s, draw(model, b, 6, seed=1))
    b.fut.fill_(float("nan"))  # sample must not read the ground truth
    b.fut_mask.fill_(False)
    torch.testing.assert_close(draw(model, b, 6), s, rtol=0, atol=0)


def check_information_flow(method: str, cfg: dict) -> None:
    """Moving the ego changes a pedestrian's samples iff pv; moving another pedestrian iff pp."""
    w = straight_windows(n_windows=2, agents_per_window=3, seed=3)  # rows: ego ped bike ped | ...
    ego, ped, other = 0, 1, 3
    assert w.cls[ego] == EGO and w.cls[ped] == PED and w.cls[other] == PED
    for pp in (False, True):
        for pv in (False, True):
            torch.manual_seed(0)
            model = build_model(method, cfg, pp=pp, pv=pv)
            base = draw(model, batch_of(w))[:, ped]
            by_ego = draw(model, batch_of(moved(w, ego)))[:, ped]
            by_other = draw(model, batch_of(moved(w, other)))[:, ped]
            assert (not torch.equal(base, by_ego)) == pv, (pp, pv)
            assert (not torch.equal(base, by_other)) == pp, (pp, pv)
            # the other window never matters
            far = draw(model, batch_of(moved(w, 5)))[:, ped]  # a pedestrian of window 1
            torch.testing.assert_close(far, base, rtol=0, atol=0)


def check_row_order_invariance(method: str, cfg: dict) -> None:
    """Permuting the agent rows inside a window permutes the predictions (per-window noise kept)."""
    w = straight_windows(n_windows=1, agents_per_window=4, seed=7)
    perm = np.array([2, 0, 4, 1, 3])
    w2 = w.select(np.array([0]))  # a copy
    for name in ("hist", "hist_mask", "fut", "fut_mask", "cls", "is_target"):
        setattr(w2, name, getattr(w, name)[perm])
    w2.feats = {k: v[perm] for k, v in w.feats.items()}
    torch.manual_seed(0)
    model = build_model(method, cfg, pp=True, pv=True)
    a, b = draw(model, batch_of(w)), draw(model, batch_of(w2))
    torch.testing.assert_close(b, a[:, perm], rtol=1e-5, atol=1e-5)


def check_overfits(method: str, cfg: dict, steps: int) -> None:
    """The variety (best-of-k) loss drops by at least half on 8 windows; the total drops too (by
    less: the adversarial BCE ~0.7 does not fall while the discriminator trains, so the total need
    not halve)."""
    w = straight_windows(n_windows=8, agents_per_window=3, pred_len=12, seed=1)
    b = batch_of(w)
    torch.manual_seed(0)
    model = build_model(method, cfg, pp=True, pv=True)
    opts = model.configure_optimizers(train_cfg(lr=3e-3))
    first = model.training_step(b, opts, 0)
    for step in range(1, steps):
        last = model.training_step(b, opts, step)
    assert set(last) == {"loss", "variety", "g_adv", "d_loss"}
    assert last["variety"] < 0.5 * first["variety"], (first, last)
    assert last["loss"] < first["loss"] - 0.5 * (first["variety"] - last["variety"]), (first, last)


def check_seeded_training(method: str, cfg: dict) -> None:
    """Same seed -> same weights after 10 steps (another seed -> others); state_dict round trip."""

    def trained(seed: int):
        torch.manual_seed(seed)
        model = build_model(method, cfg, pp=True, pv=True)
        opts = model.configure_optimizers(train_cfg())
        b = batch_of(straight_windows(n_windows=4, agents_per_window=3, pred_len=8))
        for step in range(10):
            model.training_step(b, opts, step)
        return model

    a, b, c = trained(5), trained(5), trained(6)
    for k, v in a.state_dict().items():
        assert torch.equal(v, b.state_dict()[k]), k
    assert any(not torch.equal(v, c.state_dict()[k]) for k, v in a.state_dict().items())
    return a


def check_state_dict_round_trip(method: str, cfg: dict, model, tmp_path) -> None:
    torch.save(model.state_dict(), tmp_path / "m.pt")
    torch.manual_seed(123)
    fresh = build_model(method, cfg, pp=True, pv=True)
    fresh.load_state_dict(torch.load(tmp_path / "m.pt", weights_only=True))
    b = batch_of(straight_windows(n_windows=2))
    torch.testing.assert_close(draw(fresh, b), draw(model, b), rtol=0, atol=0)


def check_loop_resume(method: str, cfg: dict, tmp_path) -> None:
    """Through ``fit`` (the training hook): a run killed after epoch 1 resumes to the same weights."""
    w = straight_windows(n_windows=9, agents_per_window=2, pred_len=10, seed=5)
    splits = splits_for(w, {"s0": "train", "s1": "val", "s2": "test"})
    train_w, val_w = w.split("train", splits), w.split("val", splits)

    def run(out, stop_after=None):
        torch.manual_seed(11)
        model = build_model(method, cfg, pp=True, pv=True)
        res = fit(model, train_w, val_w, train_cfg(max_steps=2, batch_size=2), protocol="leak_free", select_split="val",
                  seed=3, out_dir=out, fingerprint="fp", stop_after=stop_after)
        return model, res

    full_model, full = run(tmp_path / "full")
    assert full.finished and {"train/loss", "train/variety", "train/g_adv", "train/d_loss"} <= set(full.history[0])
    _, part = run(tmp_path / "resumed", stop_after=1)
    assert not part.finished
    ckpt = torch.load(tmp_path / "resumed" / CHECKPOINT, weights_only=True)
    assert set(ckpt["optimizer"]) == {"discriminator", "generator"}
    resumed_model, resumed = run(tmp_path / "resumed")
    assert resumed.history == full.history
    saved_full = torch.load(tmp_path / "full" / MODEL_FILE, weights_only=True)
    saved_resumed = torch.load(tmp_path / "resumed" / MODEL_FILE, weights_only=True)
    for k, v in saved_full.items():
        assert torch.equal(v, saved_resumed[k]), k


# -- Social-GAN ----------------------------------------------------------------------------------
def test_default_config_shapes():
    assert SocialGANConfig().encoder_h_dim == 32 and SocialGANConfig().best_k == 20
    check_default_shapes("social_gan", {})


def test_sampling():
    torch.manual_seed(0)
    check_sampling(build_model("social_gan", TINY, pp=True, pv=True))


def test_information_flow_follows_pp_and_pv():
    check_information_flow("social_gan", {})  # paper sizes: with 8 pooled dims an agent may win no max


def test_row_order_invariance():
    check_row_order_invariance("social_gan", TINY)


def test_overfits_eight_windows():
    check_overfits("social_gan", {**TINY, "encoder_h_dim": 32, "decoder_h_dim": 32}, steps=200)


def test_seeded_training_and_state_dict_round_trip(tmp_path):
    model = check_seeded_training("social_gan", TINY)
    check_state_dict_round_trip("social_gan", TINY, model, tmp_path)


def test_fit_through_the_hook_resumes(tmp_path):
    check_loop_resume("social_gan", TINY, tmp_path)


@pytest.mark.parametrize("dt, step_s, expected", [
    (0.5, None, 1.125), (0.1, None, 0.045),  # over the data's own step: 4.5 dt^2
    (0.5, 0.4, 0.72), (0.1, 0.4, 0.72),  # over the release's 0.4 s step (the default): 4.5 x 0.16, any dt
])
def test_variety_loss_is_the_per_window_best_of_k_on_displacements(dt, step_s, expected):
    """Hand-computed: per window, the minimum over k of the summed squared DISPLACEMENT errors
    (released ``l2_loss`` on ``pred_traj_gt_rel``: metres per step, not m/s) of its targets, divided
    by their number of future steps, summed over windows; the ego does not count.  The displacement
    is over ``variety_step_s`` (the release's 0.4 s frame step) or, null, the data's dt.  The second
    decode (with gradient) gets the noise of each window's best sample and the last."""
    w = straight_windows(n_windows=2, agents_per_window=2, pred_len=3, dt=dt, seed=2)  # rows: e p b | e p b
    b = batch_of(w)
    model = build_model("social_gan", {**TINY, "best_k": 3, "variety_step_s": step_s}, pp=True, pv=True)
    true_v = torch.as_tensor(np.diff(np.concatenate([w.hist[:, -1:], w.fut], 1), axis=1) / w.dt)  # (A, 3, 2)
    e = torch.tensor([[9.0, 1.0, 2.0, 9.0, 0.5, 0.5],  # (k, A) VELOCITY error (m/s) added to every step and coordinate
                      [9.0, 0.0, 3.0, 9.0, 1.0, 1.0],
                      [0.0, 2.0, 0.0, 0.0, 0.0, 2.0]])
    fake = true_v[None] + e[:, :, None, None]  # (k, A, 3, 2)
    rows = torch.arange(b.n_agents)
    noises = []

    def decode(batch, ctx, z):  # a decoder that maps sample k's noise to fake[k]
        if not noises:
            noises.append(z)
            return fake
        k_of = (z[:, None] == noises[0][None]).all(-1).to(torch.int64).argmax(1)  # (m, A) sample of each noise row
        noises.append(k_of)
        return fake[k_of, rows]

    model.decode = decode
    terms = model.loss(b)
    # displacement error = e * s on 3 steps x 2 coordinates (s = step_s or dt): a target adds 6 e^2 s^2
    # window 0 (targets 1, 2): 6 s^2 (1 + 4) = 30 s^2, 54 s^2, 24 s^2 -> 24 s^2 (sample 2)
    # window 1 (targets 4, 5): 6 s^2 (0.25 + 0.25) = 3 s^2, 12 s^2, 24 s^2 -> 3 s^2 (sample 0)
    # variety = 24 s^2 / 6 + 3 s^2 / 6 = 4.5 s^2: 1.125 at s = 0.5, 0.045 at 0.1, 0.72 at 0.4
    assert terms["variety"].item() == pytest.approx(expected, rel=1e-5)
    assert noises[1].tolist() == [[2, 2, 2, 0, 0, 0], [2] * 6]  # [best of the agent's window, last]


def test_config_and_train_errors():
    for bad in (0.0, -0.4):
        with pytest.raises(ValueError, match="variety_step_s must be a positive number of seconds or null"):
            build_model("social_gan", {**TINY, "variety_step_s": bad}, pp=True, pv=False)
    with pytest.raises(ValueError, match="noise_mix_type 'ped' unknown"):
        build_model("social_gan", {"noise_mix_type": "ped"}, True, True)
    with pytest.raises(ValueError, match="must exceed noise_dim"):
        build_model("social_gan", {"decoder_h_dim": 8, "noise_dim": 8}, True, True)
    model = build_model("social_gan", TINY, True, True)
    with pytest.raises(ValueError, match="train.grad_clip_norm = 1.0.*g_clip_norm"):
        model.configure_optimizers(train_cfg(grad_clip_norm=1.0))
    with pytest.raises(ValueError, match="visual 'lidar' not supported"):
        build_model("social_gan", {}, True, True, visual="lidar")


def test_agent_noise_mix_draws_per_agent():
    b = batch_of(straight_windows(n_windows=2, agents_per_window=2))
    glob = build_model("social_gan", TINY, True, True).noise(b, 3, torch.Generator().manual_seed(0))  # (3, A, Z)
    assert glob.shape == (3, b.n_agents, TINY["noise_dim"])
    window = b.agent_window()
    assert torch.equal(glob[:, window == 0], glob[:, :1].expand(-1, 3, -1))  # shared within a window
    per = build_model("social_gan", {**TINY, "noise_mix_type": "agent"}, True, True).noise(b, 3, torch.Generator().manual_seed(0))
    assert not torch.equal(per[:, 0], per[:, 1])


def test_discriminator_learns_to_separate():
    """Discriminator-only updates teach it to score real futures above generated ones."""
    torch.manual_seed(0)
    model = build_model("social_gan", TINY, True, True)
    opts = model.configure_optimizers(train_cfg())
    b = batch_of(straight_windows(n_windows=4, agents_per_window=3, pred_len=8))
    real, _ = future_velocity(b)

    def margin() -> float:
        with torch.no_grad():
            fake = model.decode(b, model.encode(b), model.noise(b, 1))[0]
            return (model._discriminate(b, real).mean() - model._discriminate(b, fake).mean()).item()

    before = margin()
    for _ in range(150):
        loss = model.discriminator_loss(b)
        opts["discriminator"].zero_grad()
        loss.backward()
        opts["discriminator"].step()
    assert margin() > before + 1.0


def test_is_a_social_gan():
    assert isinstance(build_model("social_gan", {}, True, True), SocialGAN)


def test_lstm_cell_is_nn_lstmcell_in_float32():
    """The decoder's hand-written cell (sigmoid-based tanh, one sigmoid over all gates) is nn.LSTMCell's
    function: outputs and gradients of input, state and weights equal to float rounding."""
    from pvi.models.social_gan import lstm_cell

    torch.manual_seed(3)
    cell = torch.nn.LSTMCell(5, 7)
    x, h, c = torch.randn(11, 5, requires_grad=True), torch.randn(11, 7, requires_grad=True), \
        3.0 * torch.randn(11, 7, requires_grad=True)  # cell states up to ~9: tanh's tails too
    ref_h, ref_c = cell(x, (h, c))
    ref = torch.autograd.grad((ref_h * torch.arange(7.0)).sum() + ref_c.square().sum(), [x, h, c, *cell.parameters()])
    got_h, got_c = lstm_cell(cell, x, h, c)
    got = torch.autograd.grad((got_h * torch.arange(7.0)).sum() + got_c.square().sum(), [x, h, c, *cell.parameters()])
    torch.testing.assert_close(got_h, ref_h, rtol=0, atol=1e-6)
    torch.testing.assert_close(got_c, ref_c, rtol=0, atol=1e-6)
    for a, b in zip(got, ref):
        torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-5)
    assert got_h.dtype == torch.float32 and got_c.dtype == torch.float32
    with torch.autocast("cpu", dtype=torch.bfloat16):  # under bf16 autocast: float32 state, bf16 products
        bh, bc = lstm_cell(cell, x, h, c)
    assert bh.dtype == torch.float32 and bc.dtype == torch.float32
    torch.testing.assert_close(bh, ref_h, rtol=0, atol=0.05)


# -- the released variants of two departures (options; docs/models.md) ---------------------------
@pytest.mark.parametrize("method", ["social_gan", "sophie"])
def test_displacement_units_are_velocity_units_with_rescaled_first_and_last_layers(method):
    """input_units displacement feeds v * dt (metres per step) to every sequence layer and reads the
    decoder's output as a displacement: the velocity model with its input embeddings scaled by dt
    and its output layer by 1 / dt is the same function (samples and discriminator scores)."""
    w = straight_windows(n_windows=3, agents_per_window=3, seed=2)
    b, dt = batch_of(w), float(w.dt)
    cfg = {**TINY, **({"scene_channels": 3} if method == "sophie" else {})}
    if method == "sophie":
        b = dataclasses.replace(b, scene=torch.rand(b.n_agents, 3, 32, 32), scene_mask=torch.ones(b.n_agents, dtype=torch.bool))
    torch.manual_seed(0)
    disp = build_model(method, {**cfg, "input_units": "displacement"}, True, True, "scene" if method == "sophie" else "none")
    vel = build_model(method, {**cfg, "input_units": "velocity"}, True, True, "scene" if method == "sophie" else "none")
    state = {k: v.clone() for k, v in disp.state_dict().items()}
    for k in ("encoder.embed.weight", "dec_embed.weight", "discriminator.encoder.embed.weight"):
        state[k] = state[k] * dt
    for k in ("dec_out.weight", "dec_out.bias"):
        state[k] = state[k] / dt
    vel.load_state_dict(state)
    for m in (disp, vel):
        m.eval()
    with torch.no_grad():
        a = disp.sample(b, 4, torch.Generator().manual_seed(5))
        c = vel.sample(b, 4, torch.Generator().manual_seed(5))
        assert torch.allclose(a, c, atol=1e-4)
        real, _ = future_velocity(b)
        assert torch.allclose(disp._discriminate(b, real), vel._discriminate(b, real), atol=1e-5)
        assert not torch.allclose(disp.sample(b, 4, torch.Generator().manual_seed(5)),
                                  build_model(method, {**cfg, "input_units": "velocity"}, True, True,
                                              "scene" if method == "sophie" else "none")
                                  .eval().sample(b, 4, torch.Generator().manual_seed(5)))
    with pytest.raises(ValueError, match="input_units 'pixels'"):
        build_model("social_gan", {**TINY, "input_units": "pixels"}, True, True)


def test_d_logit_relu_scores_never_below_zero():
    b = batch_of(straight_windows(n_windows=4, agents_per_window=3, seed=1))
    real, _ = future_velocity(b)
    scores = {}
    for relu in (False, True):
        torch.manual_seed(0)
        m = build_model("social_gan", {**TINY, "d_logit_relu": relu}, True, False)
        with torch.no_grad():
            scores[relu] = torch.cat([m._discriminate(b, real * s) for s in (-3.0, 0.0, 1.0, 5.0)])
    assert (scores[True] >= 0).all() and torch.equal(scores[True], scores[False].clamp(min=0))
    assert (scores[False] < 0).any()  # the case the ReLU changes is present


def reference_training_step(model, batch, opts) -> None:
    """The training step as three separate encodings compute it: d_steps x (discriminator_loss,
    Adam), then loss, clipped Adam -- the public pieces, each encoding the batch itself."""
    for _ in range(model.cfg.d_steps):
        d_loss = model.discriminator_loss(batch)
        opts["discriminator"].zero_grad(set_to_none=True)
        d_loss.backward()
        opts["discriminator"].step()
    gen = model.generator_parameters()
    loss = model.loss(batch)["loss"]
    opts["generator"].zero_grad(set_to_none=True)
    loss.backward(inputs=gen)
    torch.nn.utils.clip_grad_norm_(gen, model.cfg.g_clip_norm)
    opts["generator"].step()


@pytest.mark.parametrize("precision", ["fp32", pytest.param("bf16", marks=pytest.mark.bf16)])
@pytest.mark.parametrize("run", ["sgan_pp", "sophie_pppv"])
def test_training_step_encodes_once_and_trains_as_three_encodings(run, precision):
    """training_step shares one encoding between the discriminator's steps and the generator's
    loss: the generator's encoder runs once per step, and three steps leave every weight and Adam
    moment bit-identical to the step with three separate encodings."""
    from test_bf16 import model_and_batch

    model, batch, _ = model_and_batch(run)
    ref, _, _ = model_and_batch(run)
    for m in (model, ref):
        m.set_precision(precision).train()
    opts, ref_opts = model.configure_optimizers(train_cfg()), ref.configure_optimizers(train_cfg())
    calls = [0]
    model.encoder.register_forward_hook(lambda *_: calls.__setitem__(0, calls[0] + 1))
    for step in range(3):
        torch.manual_seed(step)
        model.training_step(batch, opts, step)
        torch.manual_seed(step)
        reference_training_step(ref, batch, ref_opts)
    assert calls[0] == 3, f"{run}: the encoder ran {calls[0]} times in 3 steps"
    for (name, p), q in zip(model.state_dict().items(), ref.state_dict().values()):
        torch.testing.assert_close(p, q, rtol=0, atol=0, msg=lambda m, name=name: f"{run} {name}: {m}")
    for key in ("generator", "discriminator"):
        for a, b in zip(opts[key].state.values(), ref_opts[key].state.values()):
            for k in ("exp_avg", "exp_avg_sq"):
                torch.testing.assert_close(a[k], b[k], rtol=0, atol=0)


def test_pooling_on_the_allowed_pairs_is_the_dense_pooling():
    """PoolHiddenNet runs its MLP on the allowed pairs only: the values and gradients of the dense
    formulation (the MLP on every (W, N, N) slot, masked to -inf before the max) to float rounding,
    also with padding slots, empty windows and pairs that are not allowed."""
    from pvi.models.social_gan import PoolHiddenNet

    torch.manual_seed(0)
    net = PoolHiddenNet(8, 16, 32, 8)
    h, rel = torch.randn(3, 5, 16, requires_grad=True), torch.randn(3, 5, 5, 2)
    allowed = torch.rand(3, 5, 5) < 0.4
    allowed[2] = False  # a window without any allowed pair
    got = net(h, rel, allowed)
    pair = torch.cat([net.embed(rel), h[:, None].expand(-1, 5, -1, -1)], dim=-1)
    want = net.mlp(pair).masked_fill(~allowed[..., None], float("-inf")).amax(dim=2).clamp(min=0.0)
    torch.testing.assert_close(got, want, rtol=1e-6, atol=1e-7)
    assert bool((got[2] == 0).all())
    g_got = torch.autograd.grad(got.square().sum(), [h, *net.parameters()])
    g_want = torch.autograd.grad(want.square().sum(), [h, *net.parameters()])
    for a, b in zip(g_got, g_want):
        torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-6)


def test_on_rows_fills_the_other_positions():
    from pvi.models.layers import on_rows

    x, y = torch.arange(12.0).reshape(2, 3, 2), torch.ones(2, 3, 1)
    mask = torch.tensor([[True, False, True], [False, False, True]])
    out = on_rows(lambda a, b: torch.cat([a.sum(-1, keepdim=True), b], dim=-1), (x, y), mask, -7.0)
    assert out.shape == (2, 3, 2)
    assert out[0, 0].tolist() == [1.0, 1.0] and out[0, 2].tolist() == [9.0, 1.0] and out[1, 2].tolist() == [21.0, 1.0]
    assert bool((out[~mask] == -7.0).all())


def test_alternate_batches_updates_the_discriminator_then_the_generator():
    """alternate_batches (the release's schedule): steps 0 .. d_steps - 1 update the discriminator
    only (one update each), step d_steps the generator only; the discriminator-only steps return
    d_loss alone."""
    torch.manual_seed(0)
    model = build_model("social_gan", {**TINY, "alternate_batches": True}, True, True)
    opts = model.configure_optimizers(train_cfg())
    b = batch_of(straight_windows(n_windows=3, agents_per_window=3, pred_len=6))
    gen_names = {n for n, _ in model.named_parameters() if not n.startswith("discriminator.")}

    def snapshot():
        return {n: p.detach().clone() for n, p in model.named_parameters()}

    for step in range(2 * (model.cfg.d_steps + 1)):
        before = snapshot()
        terms = model.training_step(b, opts, step)
        moved = {n for n, p in model.named_parameters() if not torch.equal(p, before[n])}
        if step % (model.cfg.d_steps + 1) < model.cfg.d_steps:
            assert set(terms) == {"d_loss"} and moved and not (moved & gen_names), step
        else:
            assert "loss" in terms and "d_loss" not in terms and moved and moved <= gen_names, step
    assert len(opts["discriminator"].state) and all(int(s["step"]) == 4 for s in opts["discriminator"].state.values())
    assert all(int(s["step"]) == 2 for s in opts["generator"].state.values())


def test_train_steps_averages_each_term_over_the_steps_that_returned_it(monkeypatch):
    """With alternate_batches the generator's terms come from one step in d_steps + 1: the loop's
    train/<term> is the mean over the steps that returned the term (not divided by every step)."""
    from pvi.train.loop import train_steps

    torch.manual_seed(0)
    model = build_model("social_gan", {**TINY, "alternate_batches": True}, True, True)
    cfg = train_cfg(batch_size=2)
    opts = model.configure_optimizers(cfg)
    w = straight_windows(n_windows=4, agents_per_window=2, pred_len=6)
    seen: dict[str, list[float]] = {}
    step_of = model.training_step

    def recorded(batch, optimizers, step):
        terms = step_of(batch, optimizers, step)
        for k, v in terms.items():
            seen.setdefault(k, []).append(float(v))
        return terms

    monkeypatch.setattr(model, "training_step", recorded)
    out = train_steps(model, opts, w, cfg, protocol="leak_free", seed=0, first=0, last=6)
    assert len(seen["d_loss"]) == 4 and len(seen["variety"]) == 2
    for k, values in seen.items():
        assert out[f"train/{k}"] == pytest.approx(float(np.mean(values)), rel=1e-12), k
