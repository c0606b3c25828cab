"""``Predictor.sample_chunks``: a batch's samples in consecutive chunks draw what consecutive
``sample`` calls of those sizes draw (bit for bit), with the observation encoder run once per batch
instead of once per chunk (``sample_targets`` with ``max_rows``: the evaluate stage's passes).

Every learned run of params.yaml (its model config, small synthetic windows; random rasters for
the visual and scene runs), in float32 and, where native, bfloat16.
"""
from __future__ import annotations

import numpy as np
import pytest
import torch
from synth_windows import straight_windows
from test_bf16 import LEARNED, model_and_batch
from test_models_social_gan import single_thread  # noqa: F401  (autouse: one torch thread)

from pvi.models import sample_targets

SIZES = (3, 3, 1)
ENCODERS = ("encoder", "history")  # the observation encoder: the cVAE family, Social-GAN, SoPhie | Trajectron++


def encoder_calls(model) -> list[int]:
    """A counter of the observation encoder's forward calls."""
    calls = [0]
    (module,) = [m for name, m in model.named_children() if name in ENCODERS]
    module.register_forward_hook(lambda *_: calls.__setitem__(0, calls[0] + 1))
    return calls


@pytest.mark.parametrize("precision", ["fp32", pytest.param("bf16", marks=pytest.mark.bf16)])
@pytest.mark.parametrize("run", LEARNED)
def test_sample_chunks_are_consecutive_sample_calls_with_one_encoding(run, precision):
    model, batch, _ = model_and_batch(run)
    model.set_precision(precision).eval()
    calls = encoder_calls(model)
    with torch.no_grad():
        gen = torch.Generator().manual_seed(4)
        torch.manual_seed(4)
        chunks = list(model.sample_chunks(batch, SIZES, gen))
        assert calls[0] == 1, f"{run}: encoder ran {calls[0]} times for {len(SIZES)} chunks"
        gen = torch.Generator().manual_seed(4)
        torch.manual_seed(4)
        calls_each = [model.sample(batch, k, gen) for k in SIZES]
    assert [c.shape[0] for c in chunks] == list(SIZES)
    for got, want in zip(chunks, calls_each):
        torch.testing.assert_close(got, want, rtol=0, atol=0, equal_nan=True)
    kept = torch.isfinite(chunks[0][0, :, 0, 0])
    assert bool(kept[batch.is_target].all()), run


@pytest.mark.parametrize("run", ["jbcvae_pppv", "tpp_pppv", "sgan_pp"])
def test_sample_targets_encodes_each_batch_once_whatever_max_rows(run):
    """max_rows splits a batch's draws into chunks; the encoder still runs once per batch."""
    model, _, _ = model_and_batch(run)
    calls = encoder_calls(model)
    w = straight_windows(n_windows=4, agents_per_window=3, obs_len=5, pred_len=12, dt=0.25)
    whole = sample_targets(model, w, "leak_free", 7, 2, seed=3)  # 2 batches of 2 windows (8 rows)
    assert calls[0] == 2
    calls[0] = 0
    chunked = sample_targets(model, w, "leak_free", 7, 2, seed=3, max_rows=3 * 8)  # chunks of 3, 3, 1
    assert calls[0] == 2, f"{run}: encoder ran {calls[0]} times for 2 batches"
    assert chunked.shape == whole.shape and np.isfinite(chunked).all()

