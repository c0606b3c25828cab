"""SoPhie: the Social-GAN checks (shared helpers of test_models_social_gan.py) plus the social
attention's neighbour order (observed distance only, self first, n_slots nearest) and padding."""
from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from pvi.data.schema import CLASS_ID
from pvi.models import build_model
from pvi.models.layers import WindowPadding
from pvi.models.sophie import PhysicalAttention, SoPhie, SoPhieConfig, SocialAttention
from synth_windows import straight_windows
from test_models_social_gan import (  # noqa: F401  (single_thread: autouse fixture)
    TINY,
    batch_of,
    check_default_shapes,
    check_information_flow,
    check_loop_resume,
    check_overfits,
    check_row_order_invariance,
    check_sampling,
    check_seeded_training,
    check_state_dict_round_trip,
    draw,
    moved,
    single_thread,
    train_cfg,
)

TINY_SOPHIE = {**TINY, "n_slots": 8}


def test_default_config_shapes():
    cfg = SoPhieConfig()
    assert (cfg.encoder_h_dim, cfg.decoder_h_dim, cfg.disc_h_dim, cfg.embedding_dim, cfg.noise_dim) == (64, 64, 64, 16, 8)
    assert cfg.n_slots == 64
    check_default_shapes("sophie", {})


def test_sampling():
    torch.manual_seed(0)
    check_sampling(build_model("sophie", TINY_SOPHIE, pp=True, pv=True))


def test_information_flow_follows_pp_and_pv():
    check_information_flow("sophie", TINY_SOPHIE)


def test_row_order_invariance():
    check_row_order_invariance("sophie", TINY_SOPHIE)


def test_overfits_eight_windows():
    check_overfits("sophie", TINY_SOPHIE, steps=250)


def test_seeded_training_and_state_dict_round_trip(tmp_path):
    model = check_seeded_training("sophie", TINY_SOPHIE)
    check_state_dict_round_trip("sophie", TINY_SOPHIE, model, tmp_path)


def test_fit_through_the_hook_resumes(tmp_path):
    check_loop_resume("sophie", TINY_SOPHIE, tmp_path)


def _crossing_window():
    """One window: ego (row 0), target i (row 1), B (row 2) near i while observed but far in the
    future, C (row 3) far while observed and on top of i in the future."""
    w = straight_windows(n_windows=1, agents_per_window=3, obs_len=5, pred_len=10, dt=0.1, seed=0)
    t = np.arange(-4, 11)[:, None] * 0.1  # (15, 1) seconds from t
    tracks = {
        0: np.array([30.0, 30.0]) + t * np.array([5.0, 0.0]),  # the ego, far away
        1: np.zeros(2) + t * np.array([1.0, 0.0]),  # i walks along +x
        2: np.array([0.0, 2.0]) + t * np.array([1.0, 25.0]),  # B: 2 m away at t, then leaves fast
        3: np.array([6.0, 0.0]) + t * np.array([-5.0, 0.0]),  # C: 6 m away at t, then runs into i
    }
    for row, tr in tracks.items():
        w.hist[row], w.fut[row] = tr[:5], tr[5:]
        for f in ("vel_leak_free", "vel_paper"):
            w.feats[f][row] = np.gradient(tr, 0.1, axis=0)[:5]
    return w


def test_neighbours_are_ordered_by_observed_distance_only():
    w = _crossing_window()
    b = batch_of(w)
    model = build_model("sophie", TINY_SOPHIE, pp=True, pv=True)
    order, valid = model.neighbour_order(b, WindowPadding(b.window_start))  # (1, 4, 4)
    # i first, then B (near while observed), then C (near only in the future), then the ego
    assert order[0, 1].tolist() == [1, 2, 3, 0] and valid[0, 1].all()
    # summing over observed AND future steps (the public code) would put C before B
    full = np.concatenate([w.hist, w.fut], axis=1)  # (4, 15, 2)
    leak = ((full - full[1]) ** 2).sum((1, 2))  # (4,)
    assert list(np.argsort(leak, kind="stable")) == [1, 3, 2, 0]
    # and the ground truth never changes the order nor the samples
    b2 = batch_of(w)
    b2.fut.fill_(float("nan"))
    assert torch.equal(model.neighbour_order(b2, WindowPadding(b2.window_start))[0], order)


def test_excluded_agents_go_last_and_are_masked():
    b = batch_of(_crossing_window())
    order, valid = build_model("sophie", TINY_SOPHIE, pp=False, pv=True).neighbour_order(b, WindowPadding(b.window_start))
    assert order[0, 1, :2].tolist() == [1, 0]  # self, then the ego; the pedestrians are excluded
    assert valid[0, 1].tolist() == [True, True, False, False]
    peds = b.select_agents(b.cls != CLASS_ID["ego"])
    order, valid = build_model("sophie", TINY_SOPHIE, pp=False, pv=False).neighbour_order(peds, WindowPadding(peds.window_start))
    assert valid[0, 0].tolist() == [True, False, False]  # only itself


def test_only_the_n_slots_nearest_neighbours_count():
    """With 3 slots (self + 2 nearest), moving the farthest agent changes nothing; the nearest does."""
    w = _crossing_window()  # from i: B (2 m), C (6 m), ego (far)
    torch.manual_seed(0)
    model = build_model("sophie", {**TINY_SOPHIE, "n_slots": 3}, pp=True, pv=True)
    base = draw(model, batch_of(w))[:, 1]
    torch.testing.assert_close(draw(model, batch_of(moved(w, 0, (5.0, 5.0))))[:, 1], base, rtol=0, atol=0)
    assert not torch.equal(draw(model, batch_of(moved(w, 2, (0.3, 0.3))))[:, 1], base)


def test_social_attention_pads_to_n_slots_and_masks():
    torch.manual_seed(0)
    att = SocialAttention(embedding_dim=4, h_dim=6, hidden_dim=8, bottleneck_dim=5, n_slots=4)
    h, rel = torch.randn(3, 2, 6), torch.randn(3, 2, 2)  # 3 queries, 2 slots
    valid = torch.tensor([[True, True], [True, False], [False, False]])
    out = att(h, rel, valid)  # (3, 5)
    assert out.shape == (3, 5) and torch.isfinite(out).all()
    assert torch.equal(out[2], torch.zeros(5))  # no valid slot (a padding row): zero context
    # an invalid slot's content is irrelevant
    h2 = h.clone()
    h2[1, 1] += 10.0
    torch.testing.assert_close(att(h2, rel, valid)[1], out[1], rtol=0, atol=0)
    # the rank matters: the same neighbour in another slot gets another weight
    swapped = att(h[:, [1, 0]], rel[:, [1, 0]], valid[:1].expand(3, -1))
    assert not torch.allclose(swapped[0], out[0])
    out.sum().backward()
    assert all(torch.isfinite(p.grad).all() for p in att.parameters())


# -- physical attention over the scene raster (issue 9, point 4) -------------------------------------
SCENE_TINY = {**TINY_SOPHIE, "scene_channels": 2, "scene_px": 8, "scene_cnn_channels": [4], "physical_attn_hidden": 4}


def with_scene(w, seed: int = 0):
    """A batch of ``w`` whose target rows carry a random 2-channel 8 x 8 scene raster (mask true);
    the ego rows have none."""
    b = batch_of(w)
    g = torch.Generator().manual_seed(seed)
    scene = torch.rand((b.n_agents, 2, 8, 8), generator=g) * b.is_target[:, None, None, None]
    return dataclasses.replace(b, scene=scene, scene_mask=b.is_target.clone())


def test_sophie_reads_its_scene_raster_through_physical_attention():
    """Changing an agent's scene raster changes its samples (and only its own: the raster enters
    C^ph_i; no P-P / P-V here); a row without a raster takes the learned missing context, so its
    pixels are never read; the social-only variant has no physical module."""
    w = straight_windows(n_windows=2, agents_per_window=3, seed=3)
    b = with_scene(w)
    torch.manual_seed(0)
    model = build_model("sophie", SCENE_TINY, pp=False, pv=False, visual="scene")
    h_dim, bottleneck = model.cfg.encoder_h_dim, model.cfg.bottleneck_dim
    assert isinstance(model.physical, PhysicalAttention) and model.context[0][0].in_features == h_dim + 2 * bottleneck
    base = draw(model, b)
    row = 1  # a pedestrian of window 0
    other = b.scene.clone()
    other[row] = 1.0 - other[row]
    moved_scene = draw(model, dataclasses.replace(b, scene=other))
    assert not torch.equal(moved_scene[:, row], base[:, row])
    rest = torch.arange(b.n_agents) != row
    torch.testing.assert_close(moved_scene[:, rest], base[:, rest], rtol=0, atol=0, equal_nan=True)
    # no raster: the missing context, whatever the pixels
    mask = b.scene_mask.clone()
    mask[row] = False
    blind = dataclasses.replace(b, scene_mask=mask)
    torch.testing.assert_close(draw(model, blind), draw(model, dataclasses.replace(blind, scene=other)), rtol=0, atol=0,
                               equal_nan=True)
    with torch.no_grad():
        h = model.encoder(b.vel * b.hist_mask[..., None], b.hist_mask, b.cls)
        ctx = model.physical(h, b.scene, mask)
    torch.testing.assert_close(ctx[row], model.physical.missing.detach())
    with pytest.raises(ValueError, match="no scene input"):
        model.sample(dataclasses.replace(b, scene=None, scene_mask=None), 2)
    social_only = build_model("sophie", TINY_SOPHIE, pp=True, pv=True)
    assert social_only.physical is None and social_only.context[0][0].in_features == h_dim + bottleneck


def test_scene_training_is_seeded_and_learns_through_the_cnn():
    """A training step reaches the scene CNN; the attention weights over the raster's cells move."""
    w = straight_windows(n_windows=3, agents_per_window=3, seed=5)
    b = with_scene(w)
    torch.manual_seed(0)
    model = build_model("sophie", SCENE_TINY, pp=True, pv=True, visual="scene")
    opts = model.configure_optimizers(train_cfg())
    before = model.physical.cnn[0].weight.detach().clone()
    model.training_step(b, opts, 0)
    assert not torch.equal(model.physical.cnn[0].weight, before)
    with pytest.raises(ValueError, match="needs scene_channels"):
        build_model("sophie", TINY_SOPHIE, True, True, visual="scene")
    with pytest.raises(ValueError, match="visual 'lidar' not supported"):
        build_model("sophie", {}, True, True, visual="lidar")
    assert SoPhie.visual_kinds == ("none", "scene")


def test_physical_attention_cells_and_masking():
    torch.manual_seed(0)
    att = PhysicalAttention(in_channels=1, in_px=8, channels=[3], convs_per_block=1, h_dim=5, attn_hidden=4, out_dim=6)
    assert att.grid.shape == (16, 2) and att.grid.min() == -0.75 and att.grid.max() == 0.75  # 4 x 4 cell centres
    h, x = torch.randn(3, 5), torch.rand(3, 1, 16, 16)  # 16 px rasters are resized to 8
    out = att(h, x, torch.tensor([True, False, True]))
    assert out.shape == (3, 6) and torch.equal(out[1], att.missing.detach())
    assert torch.equal(att(h, x, torch.zeros(3, dtype=torch.bool)), att.missing.expand(3, -1))


def test_social_attention_on_the_valid_slots_is_the_dense_attention():
    """The slot MLP runs on the valid slots only: the values and gradients of the dense formulation
    (the MLP on every slot, multiplied by the valid mask) to float rounding."""
    torch.manual_seed(1)
    att = SocialAttention(8, 16, 32, 8, n_slots=6)
    h, rel = torch.randn(2, 4, 5, 16, requires_grad=True), torch.randn(2, 4, 5, 2)
    valid = torch.rand(2, 4, 5) < 0.5
    valid[1, 3] = False  # a query row without any valid slot
    got = att(h, rel, valid)
    feat = att.mlp(torch.cat([att.embed(rel), h], dim=-1)) * valid[..., None]
    feat = torch.nn.functional.pad(feat, (0, 0, 0, 1))
    logits = att.score(feat.flatten(-2)).masked_fill(~torch.nn.functional.pad(valid, (0, 1)), torch.finfo(torch.float32).min)
    want = (torch.softmax(logits, dim=-1)[..., None] * feat).sum(-2)
    torch.testing.assert_close(got, want, rtol=1e-6, atol=1e-7)
    g_got = torch.autograd.grad(got.square().sum(), [h, *att.parameters()])
    g_want = torch.autograd.grad(want.square().sum(), [h, *att.parameters()])
    for a, b in zip(g_got, g_want):
        torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-6)


def test_cnn_inputs_are_channels_last_with_the_same_values():
    """``layers.resized`` hands the CNNs their input in the channels-last layout (faster convolutions
    and max-pools on this CPU) with the values of the plain resize."""
    from pvi.models.layers import resized

    x = torch.rand(3, 4, 16, 16)
    for px in (16, 8):
        y = resized(x, px)
        assert y.is_contiguous(memory_format=torch.channels_last)
        want = x if px == 16 else torch.nn.functional.interpolate(x, size=(px, px), mode="bilinear", align_corners=False)
        torch.testing.assert_close(y, want, rtol=0, atol=0)
