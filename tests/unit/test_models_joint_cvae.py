"""Joint-beta-cVAE (pvi.models.joint_cvae): shapes, the autoregressive chain, P-P / P-V flags."""
from __future__ import annotations

import dataclasses
import io

import pytest
import torch

from pvi.models import MODELS, Batch, build_model
from pvi.models.joint_cvae import JointCVAE
from pvi.params import load_params
from test_models_cvae import EGO, TINY, batch_of, moved, one_thread, overfits, samples, seeded, train_steps  # noqa: F401

JTINY = {**TINY, "attn_hidden": 8}
M = "joint_beta_cvae"
PED, OTHER = 1, 2  # rows of window 0 (row 0 is the ego)


def changed(a: torch.Tensor, b: torch.Tensor) -> float:
    return float((a - b).abs().max().detach())


def ped_view(model, b: Batch) -> tuple[torch.Tensor, torch.Tensor]:
    """Agent PED's samples relative to its last position (n, pred_len, 2) and its prior latents
    (n, L), both drawn with the same generator seed."""
    rel = samples(model, b)[:, PED] - b.hist[PED, -1]
    inp, _ = model.inputs(b)
    with torch.no_grad():
        z = model.latents_prior(model.prior_state(inp, model.encode(inp)), 6, torch.Generator().manual_seed(3))  # (n, A', L)
    row = int(torch.nonzero(inp.rows == b.rows[PED])[0, 0])
    return rel, z[:, row]


def assert_moves(model, b: Batch, b_moved: Batch, expect: bool) -> None:
    (rel, z), (rel2, z2) = ped_view(model, b), ped_view(model, b_moved)
    if expect:  # small at initialisation, but a blocked path gives bit-identical outputs (below)
        assert changed(z, z2) > 1e-6 and changed(rel, rel2) > 1e-6
    else:
        torch.testing.assert_close(rel2, rel, rtol=0, atol=0)
        torch.testing.assert_close(z2, z, rtol=0, atol=0)


def test_registry_params_and_visual():
    assert MODELS[M] is JointCVAE
    cfg = build_model(M, load_params()["models"][M], True, True).cfg
    assert cfg.beta == pytest.approx(0.1) and "ego" in cfg.loss_classes
    with pytest.raises(ValueError, match="needs bev_channels"):  # lidar: the raster's channels must be known
        build_model(M, {}, True, True, visual="lidar")
    with pytest.raises(ValueError, match="visual 'camera' not supported"):  # only the joint model takes images
        build_model("cvae", {}, False, False, visual="camera")


@pytest.mark.parametrize("pv", [True, False])
def test_paper_default_config_shapes(pv):
    model = seeded(M, load_params()["models"][M], True, pv)
    for mlp in (model.prior, model.posterior):  # appendix: MLP 416 -> 128 -> 64
        assert [mlp[0].in_features, mlp[0].out_features, mlp[-1].out_features] == [416, 128, 64]
    assert model.social.q.out_features == 64 and model.prior_attn.q.out_features == 64
    for obs_len, pred_len, dt in ((5, 30, 0.1), (10, 6, 0.5)):
        b = batch_of(3, 7, obs_len=obs_len, pred_len=pred_len, dt=dt)
        terms = model.loss(b)
        assert set(terms) == {"loss", "nll", "kl", "ade"} and torch.isfinite(terms["loss"]) and terms["kl"] >= 0
        out = samples(model, b, n=4)
        assert out.shape == (4, b.n_agents, pred_len, 2)
        ego = b.cls == EGO
        assert torch.isfinite(out[:, ~ego]).all()
        assert torch.isfinite(out[:, ego]).all() if pv else torch.isnan(out[:, ego]).all()


def test_samples_differ_are_seeded_and_never_read_the_future():
    model = seeded(M, JTINY, True, True)
    b = batch_of()
    out = samples(model, b, n=5)
    tgt = b.is_target
    assert (out[:, tgt] - out[:1, tgt]).abs().amax(dim=(1, 2, 3))[1:].min() > 1e-4  # 5 different futures
    torch.testing.assert_close(samples(model, b, n=5), out)
    blind = dataclasses.replace(b, fut=torch.full_like(b.fut, float("nan")), fut_mask=torch.zeros_like(b.fut_mask))
    torch.testing.assert_close(samples(model, blind, n=5), out)  # the ego's future included


def test_overfits_eight_windows():
    overfits(lambda s: seeded(M, JTINY, True, True, seed=s), batch_of(8, 3))


@pytest.mark.parametrize("pp", [False, True])
def test_pv_moving_the_ego_changes_a_pedestrian_only_with_pv(pp):
    b = batch_of(2, 3)
    ego_moved = moved(b, 0, (3.0, -4.0))
    assert_moves(seeded(M, JTINY, pp, True), b, ego_moved, expect=True)
    assert_moves(seeded(M, JTINY, pp, False), b, ego_moved, expect=False)


@pytest.mark.parametrize("pv", [False, True])
def test_pp_moving_another_pedestrian_changes_nothing_without_pp(pv):
    b = batch_of(2, 3)
    other_moved = moved(b, OTHER, (3.0, -4.0))
    assert_moves(seeded(M, JTINY, False, pv), b, other_moved, expect=False)
    with_pp = seeded(M, JTINY, True, pv)
    assert_moves(with_pp, b, other_moved, expect=True)
    # windows never inform each other
    torch.testing.assert_close(samples(with_pp, b)[:, 4:], samples(with_pp, other_moved)[:, 4:], rtol=0, atol=0, equal_nan=True)


def test_ego_future_is_a_training_target_only_with_pv():
    b = batch_of(2, 3)
    fut = b.fut.clone()
    fut[0] += torch.linspace(0, 5, b.pred_len)[:, None]  # the ego brakes differently
    other = dataclasses.replace(b, fut=fut)
    for pv in (True, False):
        model = seeded(M, JTINY, True, pv)
        torch.manual_seed(0)
        nll = model.loss(b)["nll"]
        torch.manual_seed(0)
        nll_other = model.loss(other)["nll"]
        assert (abs(float(nll - nll_other)) > 1e-3) == pv


def test_ego_takes_the_first_slot():
    b = batch_of(2, 3)
    perm = torch.tensor([2, 0, 1, 3, 5, 7, 4, 6])  # the ego is row 1 of window 0 and row 2 of window 1
    fields = {f.name: getattr(b, f.name)[perm] for f in dataclasses.fields(b) if f.name not in ("window_start", "dt") and getattr(b, f.name) is not None}
    shuffled = dataclasses.replace(b, **fields)
    model = seeded(M, JTINY, True, True)
    sc = model.scene(shuffled, model.encode(shuffled))
    ego = shuffled.cls == EGO
    assert ego.tolist() == [False, True, False, False, False, False, True, False]
    assert sc.pad.slot.tolist() == [1, 0, 2, 3, 1, 2, 0, 3]  # the ego first, then row order
    # every weight on a later (or the same) slot is zero: the chain is autoregressive
    _, w_post, _ = model.posterior_inputs(shuffled, sc)
    assert (torch.triu(sc.w_prior[0]) == 0).all() and (torch.triu(w_post[0]) == 0).all()


def test_chain_is_causal_over_slots():
    model = seeded(M, JTINY, True, True)
    b = batch_of(3, 4)
    sc = model.scene(b, model.encode(b))
    own = torch.cat([sc.x, sc.own], -1)
    z, mu, _ = model.chain(model.prior, own, sc.w_prior, sc.x, torch.Generator().manual_seed(0))
    own2 = own.clone()
    own2[:, 3:] += 1.0  # change what slots 3.. see
    z2, mu2, _ = model.chain(model.prior, own2, sc.w_prior, sc.x, torch.Generator().manual_seed(0))
    torch.testing.assert_close(z2[:, :3], z[:, :3])
    assert changed(mu2[:, 3:], mu[:, 3:]) > 1e-4
    # the prior of slot k depends on the latents drawn before it
    z3, mu3, _ = model.chain(model.prior, own, sc.w_prior, sc.x, torch.Generator().manual_seed(1))
    torch.testing.assert_close(mu3[:, 0], mu[:, 0])
    assert changed(mu3[:, 1:], mu[:, 1:]) > 1e-5
    # training's teacher-forced prior (used in the KL) is the prior the chain samples from
    mu_tf, logvar_tf = model.prior_given(sc, z)
    _, mu_c, logvar_c = model.chain(model.prior, own, sc.w_prior, sc.x, torch.Generator().manual_seed(0))
    valid = sc.pad.valid
    torch.testing.assert_close(mu_tf[valid], mu_c[valid])
    torch.testing.assert_close(logvar_tf[valid], logvar_c[valid])


def check_same_seed_same_weights(build, b: Batch):
    """``build(seed)`` models trained 10 steps on ``b``: the same seed gives the same weights,
    another seed others.  Returns one of the trained models."""
    a, c, other = (build(s) for s in (1, 1, 2))
    for m in (a, c, other):
        torch.manual_seed(7)
        train_steps(m, b, 10)
    for k, v in a.state_dict().items():
        torch.testing.assert_close(v, c.state_dict()[k], rtol=0, atol=0)
    assert any(not torch.equal(v, other.state_dict()[k]) for k, v in a.state_dict().items())
    return a


def test_same_seed_same_weights_after_ten_steps_and_state_dict_round_trip():
    b = batch_of()
    a = check_same_seed_same_weights(lambda s: seeded(M, JTINY, True, True, seed=s), b)
    buf = io.BytesIO()
    torch.save(a.state_dict(), buf)
    buf.seek(0)
    fresh = seeded(M, JTINY, True, True, seed=9)
    fresh.load_state_dict(torch.load(buf, weights_only=True))
    torch.testing.assert_close(samples(fresh, b), samples(a, b), rtol=0, atol=0)


def test_uneven_windows_and_masked_history():
    w_big, w_small = batch_of(1, 5, seed=1), batch_of(1, 1, seed=2)
    fields = {f.name: torch.cat([getattr(w_big, f.name), getattr(w_small, f.name)])
              for f in dataclasses.fields(w_big) if f.name not in ("window_start", "dt") and getattr(w_big, f.name) is not None}
    b = dataclasses.replace(w_big, window_start=torch.tensor([0, 6, 8]), **fields)
    mask = b.hist_mask.clone()
    mask[2, :3] = False
    b = dataclasses.replace(b, hist_mask=mask)
    model = seeded(M, JTINY, True, True)
    assert torch.isfinite(model.loss(b)["loss"])
    out = samples(model, b)
    assert out.shape == (6, 8, b.pred_len, 2) and torch.isfinite(out).all()
    # pv false: the one-agent window keeps its pedestrian, the windows stay separate
    no_ego = seeded(M, JTINY, True, False)
    assert torch.isfinite(no_ego.loss(b)["loss"])
    assert torch.isfinite(samples(no_ego, b)[:, b.cls != EGO]).all()
    only_ego = b.select_agents(b.cls == EGO)  # pv false leaves nobody at all
    assert torch.isnan(samples(no_ego, only_ego)).all()


# -- the joint posterior sees every agent's future (issue 9, point 2) -------------------------------
def with_future(b: Batch, row: int, offset: tuple[float, float]) -> Batch:
    """The batch with agent ``row``'s FUTURE bent by ``offset`` (growing linearly to it); its past unchanged."""
    fut = b.fut.clone()
    fut[row] += torch.linspace(0, 1, b.pred_len)[:, None] * torch.tensor(offset)
    return dataclasses.replace(b, fut=fut)


def posterior_and_prior(model, b: Batch, z: torch.Tensor | None = None):
    """(posterior mu, logvar) (W, N, L) of the joint posterior and (prior mu, logvar) given latents
    ``z`` (default: the posterior's own draw), with the global RNG seeded the same way."""
    with torch.no_grad():
        sc = model.scene(b, model.encode(b))
        torch.manual_seed(0)
        zq, mu_q, logvar_q = model.posterior_chain(b, sc)
        mu_p, logvar_p = model.prior_given(sc, zq if z is None else z)
    return sc, zq, (mu_q, logvar_q), (mu_p, logvar_p)


@pytest.mark.parametrize("pv", [True, False])
def test_joint_posterior_of_the_first_agent_sees_the_last_agents_future(pv):
    """Eq. 3 with the release's attention over ALL agents' future encodings: bending the last agent's
    future moves the first agent's posterior; no future ever moves the prior (given the same z),
    nor the samples; without P-P (and P-V) nothing flows between agents."""
    b = batch_of(2, 3)
    model = seeded(M, JTINY, True, pv)
    inp, _ = model.inputs(b)
    sc, z, (mu_q, lv_q), (mu_p, lv_p) = posterior_and_prior(model, inp)
    last_slot = int(sc.pad.valid[0].sum()) - 1
    last_row = int(torch.nonzero((sc.pad.window == 0) & (sc.pad.slot == last_slot))[0, 0])  # row in inp
    bent = with_future(inp, last_row, (2.0, -3.0))
    _, _, (mu_q2, lv_q2), (mu_p2, lv_p2) = posterior_and_prior(model, bent, z)
    assert changed(mu_q2[0, 0], mu_q[0, 0]) > 1e-6 and changed(lv_q2[0, 0], lv_q[0, 0]) > 1e-6  # slot 0 = first
    torch.testing.assert_close(mu_p2, mu_p, rtol=0, atol=0)  # the prior reads X only
    torch.testing.assert_close(lv_p2, lv_p, rtol=0, atol=0)
    torch.testing.assert_close(mu_q2[1], mu_q[1], rtol=0, atol=0)  # another window's posterior: untouched
    full_bent = with_future(b, int(inp.rows[last_row]), (2.0, -3.0))
    torch.testing.assert_close(samples(model, full_bent), samples(model, b), rtol=0, atol=0, equal_nan=True)
    alone = seeded(M, JTINY, False, False)  # no interactions: only an agent's own future reaches its posterior
    inp0, _ = alone.inputs(b)
    sc0, z0, (m0, _), _ = posterior_and_prior(alone, inp0)
    last0 = int(torch.nonzero((sc0.pad.window == 0) & (sc0.pad.slot == int(sc0.pad.valid[0].sum()) - 1))[0, 0])
    _, _, (m1, _), _ = posterior_and_prior(alone, with_future(inp0, last0, (2.0, -3.0)), z0)
    torch.testing.assert_close(m1[0, :-1], m0[0, :-1], rtol=0, atol=0)
    assert changed(m1[0, int(sc0.pad.slot[last0])], m0[0, int(sc0.pad.slot[last0])]) > 1e-6


def _bent(b: Batch, row: int) -> Batch:
    """``b`` with agent ``row``'s future bent away (its observation unchanged)."""
    fut = b.fut.clone()
    fut[row] = fut[row] + torch.linspace(0.0, 3.0, b.pred_len)[:, None] * torch.tensor([1.0, -2.0])
    return dataclasses.replace(b, fut=fut)


def test_ego_plan_reads_the_egos_future_and_no_other():
    """ego_plan (the oracle ablation): the samples follow the ego's future; every other agent's future
    (NaN and masked here) is never read; without ego_plan the ego's future is never read either."""
    b = batch_of(2, 3)
    plan = seeded(M, {**JTINY, "ego_plan": True, "plan_dim": 4}, True, True)
    out = samples(plan, b, n=4)
    others = b.cls != EGO
    fut, fut_mask = b.fut.clone(), b.fut_mask.clone()
    fut[others], fut_mask[others] = float("nan"), False
    blind = dataclasses.replace(b, fut=fut, fut_mask=fut_mask)
    torch.testing.assert_close(samples(plan, blind, n=4), out, rtol=0, atol=0)
    assert torch.isfinite(out[:, others]).all()
    ego_row = int(torch.nonzero(~others)[0, 0])
    assert changed(samples(plan, _bent(b, ego_row), n=4)[:, PED], out[:, PED]) > 1e-6  # the plan reaches a pedestrian
    plain = seeded(M, JTINY, True, True)
    torch.testing.assert_close(samples(plain, _bent(b, ego_row), n=4), samples(plain, b, n=4), rtol=0, atol=0)


def test_ego_plan_needs_pv_adds_only_its_encoder_and_trains_it():
    with pytest.raises(ValueError, match="ego_plan needs pv"):
        build_model(M, {**JTINY, "ego_plan": True}, True, False)
    plain = seeded(M, JTINY, True, True)
    plan = seeded(M, {**JTINY, "ego_plan": True, "plan_dim": 4}, True, True)
    extra = {k for k in plan.state_dict() if k.startswith("plan_encoder.")}
    assert extra and set(plan.state_dict()) - extra == set(plain.state_dict())
    assert plan.prior[0].in_features == plain.prior[0].in_features + 4  # [x_i, s_i, plan, context]
    assert plan.posterior[0].in_features == plain.posterior[0].in_features + 4
    terms = plan.loss(b := batch_of(2, 3))
    assert torch.isfinite(terms["loss"])
    terms["loss"].backward()
    assert plan.plan_encoder.lstm.weight_ih_l0.grad.abs().sum() > 0 and b.n_agents > 0


def test_chain_query_false_drops_the_query_from_both_chains_only():
    torch.manual_seed(0)
    m = build_model("joint_beta_cvae", {**TINY, "chain_query": False}, True, True)
    assert not m.prior_attn.use_query and not m.posterior_attn.use_query
    assert m.social.use_query and m.posterior_social.use_query
    torch.manual_seed(0)
    assert build_model("joint_beta_cvae", TINY, True, True).prior_attn.use_query


@pytest.mark.parametrize("pp, pv", [(False, False), (True, True)])
def test_social_self_adds_agent_i_to_its_own_social_attentions_only(pp, pv):
    """social_self (the release's attention over the window including i): the same parameters; the
    social attentions s_i / s^q_i get agent i as one more key (their weights over i are > 0), the
    chains' earlier-agent attentions do not; without P-P and P-V still nothing flows between agents."""
    plain = seeded(M, JTINY, pp, pv)
    with_self = seeded(M, {**JTINY, "social_self": True}, pp, pv)
    assert set(plain.state_dict()) == set(with_self.state_dict())
    b = batch_of(2, 3)
    inp, _ = with_self.inputs(b)
    with torch.no_grad():
        for model, expect in ((plain, False), (with_self, True)):
            sc = model.scene(inp, model.encode(inp))
            eye = torch.diag_embed(sc.pad.valid)
            assert torch.equal(sc.social, sc.allowed | eye if expect else sc.allowed)
            assert not bool((sc.earlier & eye).any())  # the chains never attend over i itself
            w = model.social.weights(sc.x, sc.x, sc.rel, sc.social)
            assert bool((w[eye] > 0).all()) == expect and bool((w[eye] == 0).all()) != expect
    if not pp and not pv:
        assert_moves(with_self, b, moved(b, OTHER, (3.0, -4.0)), expect=False)
        assert_moves(with_self, b, moved(b, 0, (3.0, -4.0)), expect=False)
    terms = with_self.loss(b)
    terms["loss"].backward()
    assert torch.isfinite(terms["loss"]) and with_self.social.k.weight.grad.abs().sum() > 0
