"""Absolute coordinates keep millimetres: UTM-scale (x ~ 650 km, y ~ 5,640 km, what real logs carry)
and a 1e12 m offset round-trip through ingest -> extract to < 1 mm, and every consumer (models,
metrics) sees the same numbers as for the same scene near the origin.

Before the per-window origin, windows held absolute float32 positions: 0.5 m spacing at 5.6e6 m,
up to 0.25 m of error in ``fut``; a 1e12 m offset destroyed them.
"""
from __future__ import annotations

import numpy as np
import pytest
from real_data import REPO, Clock, europvi_release

from pvi.data.extract import ExtractConfig, extract_windows
from pvi.formats import build_reader
from pvi.formats.ingest import reader_options
from pvi.metrics import summarize
from pvi.models import build_model, sample_targets
from pvi.params import load_params

PARAMS = load_params(REPO / "params.yaml")
UTM = (650_000.0, 5_640_000.0)


def windows_of(root):
    t = build_reader("europvi", **reader_options(PARAMS, "europvi")).read(root)
    assert (t.quarantine["severity"] == "info").all()
    w, summary = extract_windows(t.sequences, t.frames, t.agents, ExtractConfig.from_params(PARAMS, "europvi"))
    return w, summary


def truth(w, written) -> tuple[np.ndarray, np.ndarray]:
    """(A, obs_len, 2), (A, pred_len, 2) true world positions of every window row (from the release)."""
    seq = w.windows["sequence"].to_numpy()[w.agent_window]
    t = w.windows["frame"].to_numpy()[w.agent_window]
    inst = w.agents["instance"].to_numpy()
    hist = np.stack([written.tracks[s][i][1][f - w.obs_len + 1: f + 1] for s, i, f in zip(seq, inst, t)])
    fut = np.stack([written.tracks[s][i][1][f + 1: f + 1 + w.pred_len] for s, i, f in zip(seq, inst, t)])
    return hist, fut


@pytest.mark.parametrize("origin", [UTM, (1e12, -1e12)], ids=["utm", "1e12"])
def test_world_positions_round_trip_to_a_millimetre(tmp_path, origin):
    written = europvi_release(tmp_path / "eu", Clock(0.1), n_frames=45, origin=origin, seed=7)
    w, summary = windows_of(written.root)
    hist, fut = truth(w, written)
    assert w.hist_mask.all() and w.fut_mask.all()  # straight, gap-free tracks
    assert np.abs(w.world_hist() - hist).max() < 1e-3
    assert np.abs(w.world_fut() - fut).max() < 1e-3
    assert summary["float32_resolution_m"] < 1e-4  # offsets from the window origin are small
    assert np.abs(w.origin).max() > 0.9 * max(abs(origin[0]), abs(origin[1]))


def test_models_and_metrics_see_the_same_scene_anywhere(tmp_path):
    """The same release at UTM coordinates and near (0, 0): identical window arrays, identical
    constant-velocity samples and metrics."""
    near = europvi_release(tmp_path / "near", Clock(0.1), n_frames=45, origin=(0.0, 0.0), seed=8)
    far = europvi_release(tmp_path / "far", Clock(0.1), n_frames=45, origin=UTM, seed=8)
    (w0, _), (w1, _) = windows_of(near.root), windows_of(far.root)
    np.testing.assert_allclose(w1.hist, w0.hist, atol=1e-6)
    np.testing.assert_allclose(w1.fut, w0.fut, atol=1e-6)
    np.testing.assert_allclose(w1.origin - w0.origin, np.broadcast_to(UTM, w0.origin.shape), atol=1e-6)
    model = build_model("cv", PARAMS["models"]["cv"], False, False, "none")
    metrics = []
    for w in (w0, w1):
        s = sample_targets(model, w, "leak_free", 1, 64, 0, "cpu")  # (1, T, pred_len, 2)
        tgt = w.is_target
        metrics.append(summarize(s, w.fut[tgt], w.cls[tgt], w.agents["window"].to_numpy()[tgt], dt=w.dt,
                                 n_samples=[1], horizons_s=[1.0, 3.0], prefix="test"))
        assert metrics[-1]["test/fde_3s_n1"] < 1e-3  # straight lines: CV exact
    for k, v in metrics[0].items():
        assert metrics[1][k] == pytest.approx(v, abs=1e-5), k
