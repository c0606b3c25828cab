"""Joint-beta-cVAE's training-time prior chain (issue 27, item 2): ``prior_chain: release`` runs the
prior on its own draws, as the released ``JointPrior.joint_sample_batched``, so no agent's future
reaches any prior mean the KL uses; ``teacher_forced`` evaluates the prior at the posterior's
latents, which read every agent's future."""
from __future__ import annotations

import pytest
import torch

from pvi.models import build_model
from pvi.models.layers import kl_diag_gaussian
from pvi.params import load_params
from test_models_cvae import batch_of, one_thread, seeded  # noqa: F401
from test_models_joint_cvae import JTINY, M, changed, with_future


def training_priors(model, b):
    """(posterior mu (W, N, L), prior mu, prior logvar (W, N, L)) exactly as ``latents_train`` builds
    them, with the global RNG seeded the same way for every call."""
    with torch.no_grad():
        sc = model.scene(b, model.encode(b))
        torch.manual_seed(0)
        z_q, mu_q, _ = model.posterior_chain(b, sc)
        mu_p, logvar_p = model.training_prior(sc, z_q)
    return sc, mu_q, mu_p, logvar_p


def bent_rows(model, b):
    """Each agent of window 0 (rows of the model's input batch), the ego included when pv."""
    inp, _ = model.inputs(b)
    sc = model.scene(inp, model.encode(inp))
    return inp, [int(r) for r in torch.nonzero(sc.pad.window == 0)[:, 0]]


@pytest.mark.parametrize("pv", [True, False])
def test_release_chain_bending_one_future_leaves_every_training_prior_unchanged(pv):
    model = seeded(M, {**JTINY, "prior_chain": "release"}, True, pv)
    inp, rows = bent_rows(model, batch_of(2, 3))
    _, mu_q, mu_p, logvar_p = training_priors(model, inp)
    for row in rows:
        _, mu_q2, mu_p2, logvar_p2 = training_priors(model, with_future(inp, row, (2.0, -3.0)))
        assert changed(mu_q2, mu_q) > 1e-6  # the bent future reaches the posterior ...
        torch.testing.assert_close(mu_p2, mu_p, rtol=0, atol=0)  # ... and no prior mean
        torch.testing.assert_close(logvar_p2, logvar_p, rtol=0, atol=0)


def test_teacher_forced_chain_lets_a_future_reach_later_priors():
    """The same check fails with teacher forcing (the chain before issue 27): the test can fail."""
    model = seeded(M, {**JTINY, "prior_chain": "teacher_forced"}, True, True)
    inp, rows = bent_rows(model, batch_of(2, 3))
    sc, _, mu_p, _ = training_priors(model, inp)
    moved = []
    for row in rows:
        _, _, mu_p2, _ = training_priors(model, with_future(inp, row, (2.0, -3.0)))
        torch.testing.assert_close(mu_p2[:, 0], mu_p[:, 0], rtol=0, atol=0)  # slot 0 has nobody earlier
        torch.testing.assert_close(mu_p2[1], mu_p[1], rtol=0, atol=0)  # another window: untouched
        moved.append(changed(mu_p2[0, 1:], mu_p[0, 1:]))
    assert min(moved) > 1e-7, moved  # every agent's future reaches a later agent's prior


@pytest.mark.parametrize("chain", ["release", "teacher_forced"])
def test_the_kl_of_the_loss_uses_the_training_prior(chain):
    model = seeded(M, {**JTINY, "prior_chain": chain}, True, True)
    inp, _ = model.inputs(batch_of(2, 3))
    with torch.no_grad():
        x = model.encode(inp)
        torch.manual_seed(0)
        _, kl = model.latents_train(inp, x)
        sc = model.scene(inp, x)
        torch.manual_seed(0)
        z_q, mu_q, logvar_q = model.posterior_chain(inp, sc)
        mu_p, logvar_p = model.training_prior(sc, z_q)
    torch.testing.assert_close(kl, sc.pad.unpad(kl_diag_gaussian(mu_q, logvar_q, mu_p, logvar_p)), rtol=0, atol=0)


def test_release_is_the_default_and_a_bad_value_names_the_field():
    params = load_params()["models"]
    assert build_model(M, params[M], True, True).cfg.prior_chain == "release"
    assert params["joint_beta_cvae_visual"]["prior_chain"] == params[M]["prior_chain"]
    assert build_model(M, JTINY, True, True).cfg.prior_chain == "release"  # the dataclass default too
    with pytest.raises(ValueError, match=r"models\.joint_beta_cvae\.prior_chain: 'posterior' unknown"):
        build_model(M, {**JTINY, "prior_chain": "posterior"}, True, True)
