"""Batch / Predictor interface and the constant-velocity baselines."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from pvi.data.schema import CLASS_ID
from pvi.metrics import summarize
from pvi.models import MODELS, Batch, build_model, iter_batches, sample_targets
from pvi.models.base import window_rows
from synth_windows import straight_windows

CV_SAMPLED = {"speed_sigma": 0.15, "heading_sigma_rad": 0.15, "min_speed_mps": 0.3}
EGO = CLASS_ID["ego"]


# -- Batch ------------------------------------------------------------------------------------
def test_window_rows_concatenates_ranges():
    start = np.array([0, 2, 5, 6])
    np.testing.assert_array_equal(window_rows(start, np.array([2, 0, 1])), [5, 0, 1, 2, 3, 4])
    assert window_rows(start, np.array([], dtype=np.int64)).shape == (0,)


def test_batch_from_windows_selects_rows_and_offsets():
    w = straight_windows(n_windows=4, agents_per_window=2)
    b = Batch.from_windows(w, "leak_free", np.array([3, 1]))
    assert b.n_windows == 2 and b.n_agents == 6 and b.obs_len == 5 and b.pred_len == 30
    assert b.window_start.tolist() == [0, 3, 6]
    assert b.rows.tolist() == [9, 10, 11, 3, 4, 5]
    np.testing.assert_array_equal(b.hist.numpy(), w.hist[[9, 10, 11, 3, 4, 5]])
    assert b.agent_window().tolist() == [0, 0, 0, 1, 1, 1]
    assert b.cls.dtype == torch.int64 and b.is_target.dtype == torch.bool and b.dt == pytest.approx(0.1)
    assert b.to("cpu").hist.shape == (6, 5, 2)


def test_batch_missing_protocol_feature_is_a_clear_error():
    w = straight_windows(n_windows=1)
    del w.feats["vel_paper"]
    with pytest.raises(ValueError, match="vel_paper.*extract.protocols"):
        Batch.from_windows(w, "paper")
    with pytest.raises(ValueError, match="unknown value 'oracle'"):
        Batch.from_windows(w, "oracle")


def test_select_agents_keeps_window_grouping():
    b = Batch.from_windows(straight_windows(n_windows=3, agents_per_window=2), "leak_free")
    sub = b.select_agents(b.cls != EGO)
    assert sub.n_agents == 6 and sub.n_windows == 3 and sub.window_start.tolist() == [0, 2, 4, 6]
    assert (sub.cls != EGO).all()


def test_iter_batches_seeded_shuffle_covers_each_window_once():
    w = straight_windows(n_windows=7, agents_per_window=1)

    def order(seed):
        return [r for b in iter_batches(w, "leak_free", 3, shuffle=True, seed=seed) for r in b.rows[::2].tolist()]

    sizes = [b.n_windows for b in iter_batches(w, "leak_free", 3)]
    assert sizes == [3, 3, 1]
    assert order((1, 0)) == order((1, 0))
    assert order((1, 0)) != order((1, 1))
    assert sorted(order((1, 0))) == list(range(0, 14, 2))  # every window's ego row exactly once
    with pytest.raises(ValueError, match="seed"):
        next(iter_batches(w, "leak_free", 3, shuffle=True))


def test_interaction_mask_encodes_pp_and_pv():
    b = Batch.from_windows(straight_windows(n_windows=2, agents_per_window=2), "leak_free")  # rows: e a a | e a a
    both = build_model("cv", {}, pp=True, pv=True).interaction_mask(b)
    assert both[1].tolist() == [True, False, True, False, False, False]  # ego and the other agent, same window
    assert not both[:3, 3:].any() and not both.diagonal().any()
    pv_only = build_model("cv", {}, pp=False, pv=True).interaction_mask(b)
    assert pv_only[1].tolist() == [True, False, False, False, False, False]
    pp_only = build_model("cv", {}, pp=True, pv=False).interaction_mask(b)
    assert pp_only[1].tolist() == [False, False, True, False, False, False]
    assert not build_model("cv", {}, pp=False, pv=False).interaction_mask(b).any()


# -- registry ---------------------------------------------------------------------------------
def test_registry_and_build_errors():
    assert set(MODELS) >= {"cv", "cv_sampled"}
    assert build_model("cv_sampled", CV_SAMPLED, False, False).cfg.speed_sigma == 0.15
    with pytest.raises(ValueError, match="unknown method 'sgan'"):
        build_model("sgan", {}, True, True)
    with pytest.raises(ValueError, match=r"models.cv: unknown config field\(s\) \['lr'\]"):
        build_model("cv", {"lr": 1}, True, True)
    with pytest.raises(ValueError, match=r"missing config field\(s\) \['min_speed_mps'\]"):
        build_model("cv_sampled", {"speed_sigma": 0.1, "heading_sigma_rad": 0.1}, True, True)
    with pytest.raises(ValueError, match="speed_sigma: expected a number"):
        build_model("cv_sampled", {**CV_SAMPLED, "speed_sigma": "big"}, True, True)
    with pytest.raises(ValueError, match="visual 'camera' not supported"):
        build_model("cv", {}, True, True, visual="camera")
    with pytest.raises(ValueError, match="unknown visual 'radar'"):
        build_model("cv", {}, True, True, visual="radar")


# -- constant velocity ------------------------------------------------------------------------
def test_cv_hand_computed_extrapolation():
    w = straight_windows(n_windows=1, agents_per_window=1, pred_len=3)
    w.hist[1, -1] = [1.0, 2.0]
    w.feats["vel_leak_free"][1, -1] = [3.0, -1.0]
    b = Batch.from_windows(w, "leak_free")
    pred = build_model("cv", {}, False, True).predict(b)[1]
    # dt = 0.1: (1 + 0.3 k, 2 - 0.1 k), k = 1..3
    np.testing.assert_allclose(pred.numpy(), [[1.3, 1.9], [1.6, 1.8], [1.9, 1.7]], atol=1e-6)


def test_cv_uses_the_protocol_features():
    w = straight_windows(n_windows=2)
    w.feats["vel_paper"] = w.feats["vel_paper"] * 2
    model = build_model("cv", {}, False, True)
    leak = model.predict(Batch.from_windows(w, "leak_free"))
    paper = model.predict(Batch.from_windows(w, "paper"))
    last = torch.as_tensor(w.hist[:, -1])[:, None]
    torch.testing.assert_close(paper - last, 2 * (leak - last))


def test_cv_is_exact_on_straight_tracks():
    w = straight_windows(n_windows=5)
    model = build_model("cv", {}, False, False)
    b = Batch.from_windows(w, "leak_free")
    terms = model.loss(b)
    assert terms["loss"].item() == 0.0 and terms["ade"].item() == pytest.approx(0.0, abs=1e-5)
    samples = sample_targets(model, w, "leak_free", 20, 2, seed=0)
    assert samples.shape == (20, int(w.is_target.sum()), 30, 2)
    assert (samples == samples[:1]).all()  # n identical samples
    tgt = w.is_target
    m = summarize(samples, w.fut[tgt], w.cls[tgt], w.agents["window"].to_numpy()[tgt], dt=w.dt,
                  n_samples=[20, 3], horizons_s=[1.0, 2.0, 3.0], prefix="test", log_pdf_min=-20.0)
    for k, v in m.items():
        if "ade" in k or "fde" in k:
            assert v == pytest.approx(0.0, abs=1e-5), k
        if "nll" in k:
            assert v == 20.0, k  # degenerate (identical) samples: the documented clip value


def test_pv_false_removes_ego_rows():
    b = Batch.from_windows(straight_windows(n_windows=2), "leak_free")
    out = build_model("cv", {}, False, False).sample(b, 2)
    assert out.shape == (2, b.n_agents, b.pred_len, 2)
    ego = b.cls == EGO
    assert torch.isnan(out[:, ego]).all() and torch.isfinite(out[:, ~ego]).all()
    assert torch.isfinite(build_model("cv", {}, False, True).sample(b, 2)).all()


# -- constant velocity with noise -------------------------------------------------------------
def test_cv_sampled_gives_distinct_seeded_futures():
    w = straight_windows(n_windows=3)
    b = Batch.from_windows(w, "leak_free")
    model = build_model("cv_sampled", CV_SAMPLED, False, True)

    def draw(seed):
        return model.sample(b, 6, generator=torch.Generator().manual_seed(seed))

    a = draw(3)
    assert a.shape == (6, b.n_agents, b.pred_len, 2)
    finals = a[:, :, -1]  # (6, A, 2)
    pair = torch.cdist(finals.permute(1, 0, 2), finals.permute(1, 0, 2))  # (A, 6, 6)
    assert (pair + torch.eye(6) > 0).all()  # pairwise different futures for every agent
    torch.testing.assert_close(a, draw(3), rtol=0, atol=0)
    assert not torch.equal(a, draw(4))


def test_cv_sampled_noise_model():
    w = straight_windows(n_windows=1, agents_per_window=2)
    b = Batch.from_windows(w, "leak_free")
    cv = build_model("cv", {}, False, True).predict(b)
    quiet = build_model("cv_sampled", {"speed_sigma": 0.0, "heading_sigma_rad": 0.0, "min_speed_mps": 0.3}, False, True)
    torch.testing.assert_close(quiet.sample(b, 3, torch.Generator().manual_seed(0)), cv.expand(3, -1, -1, -1))
    # heading noise only: speed (and so the distance covered) is exactly the observed one
    turn = build_model("cv_sampled", {"speed_sigma": 0.0, "heading_sigma_rad": 0.5, "min_speed_mps": 0.3}, False, True)
    s = turn.sample(b, 50, torch.Generator().manual_seed(0))  # (50, A, T, 2)
    travelled = (s[:, :, -1] - b.hist[None, :, -1]).norm(dim=-1)  # (50, A)
    expected = (cv[:, -1] - b.hist[:, -1]).norm(dim=-1)  # (A,)
    torch.testing.assert_close(travelled, expected.expand(50, -1), atol=1e-4, rtol=1e-4)
    # a standing agent gets absolute speed noise: std speed_sigma * min_speed_mps
    w.feats["vel_leak_free"][1, -1] = 0.0
    still = build_model("cv_sampled", {"speed_sigma": 0.5, "heading_sigma_rad": 0.0, "min_speed_mps": 2.0}, False, True)
    s = still.sample(Batch.from_windows(w, "leak_free"), 4000, torch.Generator().manual_seed(1))
    speed = (s[:, 1, 0] - torch.as_tensor(w.hist[1, -1])).norm(dim=-1) / w.dt  # |N(0, 1)| m/s
    assert speed.mean().item() == pytest.approx(np.sqrt(2 / np.pi), rel=0.05)


def test_sample_targets_draws_large_sample_sets_in_chunks_of_max_rows():
    """max_rows: a batch's n samples come in consecutive chunks of max_rows // agents samples from
    the same generator -- exactly what consecutive model.sample calls of those sizes draw -- and a
    bound above n x agents changes nothing."""
    model = build_model("cv_sampled", CV_SAMPLED, pp=False, pv=False)
    w = straight_windows(n_windows=2, agents_per_window=3)  # one batch of 8 agent rows (2 egos)
    whole = sample_targets(model, w, "leak_free", 7, 2, seed=3)
    assert np.array_equal(sample_targets(model, w, "leak_free", 7, 2, seed=3, max_rows=7 * 8), whole)
    chunked = sample_targets(model, w, "leak_free", 7, 2, seed=3, max_rows=3 * 8 + 5)  # chunks of 3, 3, 1
    assert chunked.shape == whole.shape and np.isfinite(chunked).all()
    assert not np.array_equal(chunked, whole)  # other draws of the same distribution
    batch = next(iter_batches(w, "leak_free", 2))
    tgt = batch.is_target
    with torch.random.fork_rng():
        torch.manual_seed(3)
        gen = torch.Generator().manual_seed(3)
        parts = [model.sample(batch, k, generator=gen)[:, tgt] for k in (3, 3, 1)]
    np.testing.assert_array_equal(chunked, torch.cat(parts).double().numpy())
