"""Seeds and RNG states (python, numpy, torch), all derived from params ``seed``.

RNG states are stored in checkpoints as plain ints and tensors so that checkpoints load with
``torch.load(..., weights_only=True)``.
"""
from __future__ import annotations

import random
from typing import Any

import numpy as np
import torch

# Purposes of derived seeds: one independent stream per use of the base seed.
PURPOSE_INIT = 0  # model initialisation and the training RNG
PURPOSE_VALIDATE = 1  # sampling during model selection
PURPOSE_EVALUATE = 2  # sampling of the test split in the evaluate stage
PURPOSE_VAL_SUBSET = 3  # the fixed subset of selection windows (train.val_max_windows)
PURPOSE_NLL = 4  # sampling of the KDE NLL pass of the evaluate stage (evaluate.nll_n_samples)
PURPOSE_NLL_SUBSET = 5  # the test windows the KDE NLL is computed on (evaluate.nll_max_windows)


def derive_seed(seed: int, *keys: int) -> int:
    """A 31-bit seed that depends only on ``seed`` and ``keys`` (numpy SeedSequence)."""
    return int(np.random.SeedSequence([int(seed), *map(int, keys)]).generate_state(1)[0] & 0x7FFFFFFF)


def seed_everything(seed: int) -> None:
    """Seed python's ``random``, numpy's global RNG and torch (CPU and CUDA)."""
    random.seed(seed)
    np.random.seed(seed)
    torch.manual_seed(seed)


def get_rng_state() -> dict[str, Any]:
    """The python, numpy and torch RNG states (CUDA too when available), weights_only-loadable."""
    kind, keys, pos, has_gauss, cached = np.random.get_state()
    version, internal, gauss_next = random.getstate()
    state: dict[str, Any] = {
        "python": [version, list(internal), gauss_next],
        "numpy": {"kind": kind, "keys": torch.from_numpy(keys.astype(np.int64)), "pos": int(pos),
                  "has_gauss": int(has_gauss), "cached_gaussian": float(cached)},
        "torch": torch.get_rng_state(),
    }
    if torch.cuda.is_available():
        state["cuda"] = torch.cuda.get_rng_state_all()
    return state


def set_rng_state(state: dict[str, Any]) -> None:
    version, internal, gauss_next = state["python"]
    random.setstate((version, tuple(internal), gauss_next))
    npst = state["numpy"]
    np.random.set_state((npst["kind"], npst["keys"].numpy().astype(np.uint32), npst["pos"],
                         npst["has_gauss"], npst["cached_gaussian"]))
    torch.set_rng_state(state["torch"])
    if "cuda" in state and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(state["cuda"])
