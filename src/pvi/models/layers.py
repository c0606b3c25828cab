"""Small layers shared by the methods (owned by the cVAE family; others may APPEND, never edit).

* ``BivariateGaussian``: a 2-d Gaussian per agent and step parameterised by
  (mu_x, mu_y, sigma_x, sigma_y, rho), built from 5 raw network outputs (``from_raw``), with its
  negative log-likelihood and reparameterised sampling.
* ``observation_features`` / ``future_velocity``: what the encoders read (observed velocity and
  acceleration scaled to O(1); future per-step velocities from the ground truth, for posteriors
  only: ``sample`` must never call ``future_velocity``).
* ``MaskedEncoder``: Linear(in -> embed) + ReLU + LSTM(hidden) over a masked sequence with a class
  embedding concatenated to every step's input; masked steps leave the LSTM state unchanged
  (an agent with no observed step encodes to the zero state).  The cVAE observation encoder is
  ``MaskedEncoder(4, 32, 128, ...)`` over [velocity, acceleration].
* ``kl_diag_gaussian``: KL(q || p) between diagonal Gaussians given by mean and log-variance.
* ``mlp``: Linear/ReLU stacks.
* ``WindowPadding``: the flat agent rows of a ``Batch`` as a padded (W, N, ...) layout (N = most
  agents in a window) for per-window attention, and back.
* ``AdditiveAttention``: Bahdanau-style scores ``w^T tanh(W_q q_i + W_k k_j + W_r r_ij)`` keyed on
  the encodings of both agents and their relative position ``r_ij``, softmax over the allowed
  agents ``j`` plus one learned "nobody" slot whose value is zero.  The extra slot is a departure
  from plain additive attention: without it an agent with exactly one allowed neighbour would give
  it weight 1 whatever its position (so the relative position could not matter), and an agent
  with none would have an undefined softmax.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import torch
from torch import Tensor, nn
from torch.nn import functional as F

from pvi.data.schema import CLASSES

BIVARIATE_DIM = 5  # raw outputs per step: mu_x, mu_y, sigma_x, sigma_y, rho
SIGMA_PARAMS = ("softplus", "exp")  # sigma from its raw output: softplus (ours) or exp (the released Joint-beta-cVAE)
CLASS_MERGES = ("step", "after")  # MaskedEncoder's class input: at every step, or merged after the LSTM (release)
N_CLASSES = len(CLASSES)
LOG_2PI = math.log(2.0 * math.pi)


# -- bivariate Gaussian --------------------------------------------------------------------------
@dataclass
class BivariateGaussian:
    """A 2-d Gaussian with correlation, batched over any leading shape (...)."""

    mu: Tensor  # (..., 2)
    sigma: Tensor  # (..., 2) > 0
    rho: Tensor  # (...) in (-1, 1)

    @classmethod
    def from_raw(cls, raw: Tensor, mu: Tensor, sigma_min: float, rho_max: float,
                 sigma_param: str = "softplus") -> "BivariateGaussian":
        """``raw`` (..., 5) network outputs of which [2:5] give sigma and rho; ``mu`` (..., 2) the mean
        (the caller decides how raw[..., :2] becomes the mean, e.g. integrated displacements).
        sigma = sigma_min + softplus(raw) (``sigma_param`` "exp": sigma_min + exp(raw), the release's
        with sigma_min 0), rho = rho_max * tanh(raw): bounded away from degeneracy for sigma_min > 0,
        rho_max < 1."""
        if sigma_param not in SIGMA_PARAMS:
            raise ValueError(f"sigma_param {sigma_param!r} unknown (known: {', '.join(SIGMA_PARAMS)})")
        raw, mu = raw.float(), mu.float()  # float32 likelihoods and draws also under bf16 autocast
        pos = torch.exp if sigma_param == "exp" else F.softplus
        sigma = sigma_min + pos(raw[..., 2:4])  # (..., 2)
        rho = rho_max * torch.tanh(raw[..., 4])  # (...)
        return cls(mu=mu, sigma=sigma, rho=rho)

    def nll(self, y: Tensor) -> Tensor:
        """(...) negative log-density of ``y`` (..., 2)."""
        d = (y - self.mu) / self.sigma  # (..., 2) standardised residuals
        one_m_r2 = 1.0 - self.rho**2  # (...)
        quad = (d[..., 0] ** 2 + d[..., 1] ** 2 - 2.0 * self.rho * d[..., 0] * d[..., 1]) / one_m_r2  # (...)
        log_det = 2.0 * torch.log(self.sigma).sum(-1) + torch.log(one_m_r2)  # (...) log |Sigma|
        return 0.5 * (quad + log_det) + LOG_2PI

    def sample(self, generator: torch.Generator | None = None) -> Tensor:
        """(..., 2) one draw per element (reparameterised: differentiable in mu, sigma, rho)."""
        eps = torch.randn(self.mu.shape, generator=generator, device=self.mu.device, dtype=self.mu.dtype)  # (..., 2)
        e0, e1 = eps[..., 0], eps[..., 1]
        x = self.mu[..., 0] + self.sigma[..., 0] * e0
        y = self.mu[..., 1] + self.sigma[..., 1] * (self.rho * e0 + torch.sqrt(1.0 - self.rho**2) * e1)
        return torch.stack([x, y], dim=-1)


# -- inputs --------------------------------------------------------------------------------------
def float_head(layer: nn.Module, x: Tensor) -> Tensor:
    """``layer(x)`` in float32 with autocast off: the output heads whose values become positions,
    velocities or distribution parameters (cheap: a few outputs per row) keep full precision when
    the rest of the model runs under bf16 autocast (``Predictor.precision``)."""
    with torch.autocast(device_type=x.device.type, enabled=False):
        return layer(x.float())


def observation_features(batch, vel_scale: float, acc_scale: float) -> Tensor:
    """(A, obs_len, 4) [velocity / vel_scale, acceleration / acc_scale] (0 where masked).
    ``batch`` is a ``pvi.models.base.Batch``."""
    feats = torch.cat([batch.vel / vel_scale, batch.acc / acc_scale], dim=-1)  # (A, obs_len, 4)
    return feats * batch.hist_mask[..., None]


def future_velocity(batch) -> tuple[Tensor, Tensor]:
    """Ground-truth per-step future velocities (A, pred_len, 2) in m/s and their mask (A, pred_len)
    (both endpoints observed; the first step starts at the last observed position).  Reads
    ``batch.fut``: for training posteriors only, never for ``sample``."""
    prev = torch.cat([batch.hist[:, -1:], batch.fut[:, :-1]], dim=1)  # (A, pred_len, 2)
    prev_mask = torch.cat([batch.hist_mask[:, -1:], batch.fut_mask[:, :-1]], dim=1)  # (A, pred_len)
    mask = batch.fut_mask & prev_mask  # (A, pred_len)
    vel = (batch.fut - prev) / batch.dt * mask[..., None]  # (A, pred_len, 2)
    return vel, mask


def relative_last_positions(last: Tensor) -> Tensor:
    """``last`` (..., N, 2) positions at the last observed frame -> (..., N, N, 2) with
    [..., i, j, :] = last_j - last_i (where agent j is as seen from agent i)."""
    return last[..., None, :, :] - last[..., :, None, :]


# -- encoders and heads --------------------------------------------------------------------------
def on_rows(f: Any, xs: tuple[Tensor, ...], mask: Tensor, fill: float) -> Tensor:
    """``f`` (row-wise: (R, D_1), (R, D_2), ... -> (R, D')) applied to the rows of ``xs`` (each
    (..., D_k)) where ``mask`` (...) holds, ``fill`` at the other positions -> (..., D'): the values
    of ``f(*xs)`` where ``mask`` holds, for a padded pair layout (W, N, N) whose slots are mostly
    padding at the cost of the real pairs only."""
    rows = f(*(x[mask] for x in xs))  # (R, D')
    return rows.new_full((*mask.shape, rows.shape[-1]), fill).index_put((mask,), rows)  # (..., D')


def mlp(dims: list[int]) -> nn.Sequential:
    """Linear layers of sizes ``dims`` with ReLU between them (none after the last)."""
    layers: list[nn.Module] = []
    for i in range(len(dims) - 1):
        layers.append(nn.Linear(dims[i], dims[i + 1]))
        if i < len(dims) - 2:
            layers.append(nn.ReLU())
    return nn.Sequential(*layers)


class MaskedEncoder(nn.Module):
    """Linear(in_dim -> embed_dim) + ReLU, concatenated with a class embedding, into an
    LSTM(hidden); the final hidden state (A, hidden) is the encoding.  Steps where ``mask`` is
    False do not update the state.  ``class_dim = 0`` disables the class embedding.
    ``class_merge`` "after" (the released Joint-beta-cVAE's ``encode_x``): the LSTM reads the
    embedded steps only and the encoding is Linear(hidden + class_dim -> hidden)([h, class
    embedding])."""

    def __init__(self, in_dim: int, embed_dim: int, hidden: int, class_dim: int, class_merge: str = "step") -> None:
        super().__init__()
        if class_merge not in CLASS_MERGES:
            raise ValueError(f"class_merge {class_merge!r} unknown (known: {', '.join(CLASS_MERGES)})")
        self.embed = nn.Linear(in_dim, embed_dim)
        self.class_embed = nn.Embedding(N_CLASSES, class_dim) if class_dim > 0 else None
        self.after = class_merge == "after" and class_dim > 0
        self.lstm = nn.LSTM(embed_dim + (0 if self.after else class_dim), hidden, batch_first=True)
        self.merge = nn.Linear(hidden + class_dim, hidden) if self.after else None
        self.hidden = hidden

    def forward(self, x: Tensor, mask: Tensor, cls: Tensor) -> Tensor:
        """``x`` (A, T, in_dim), ``mask`` (A, T) bool, ``cls`` (A,) int64 -> (A, hidden)."""
        h = self._final_state(x, mask, cls)  # (A, hidden)
        if self.merge is None:
            return h
        return self.merge(torch.cat([h, self.class_embed(cls).to(h.dtype)], dim=-1))  # (A, hidden)

    def _final_state(self, x: Tensor, mask: Tensor, cls: Tensor) -> Tensor:
        e = F.relu(self.embed(x))  # (A, T, embed_dim)
        if self.class_embed is not None and not self.after:
            c = self.class_embed(cls)[:, None].expand(-1, x.shape[1], -1)  # (A, T, class_dim)
            e = torch.cat([e, c], dim=-1)  # (A, T, embed_dim + class_dim)
        if bool(mask.all()):  # every step observed: the final state of one fused LSTM call
            _, (h, _) = self.lstm(e)  # h (1, A, hidden)
            return h[0]
        # A masked step keeps the state, so a row's final state is that of the LSTM run over its
        # observed steps only, in time order: move them to the front of the row (a stable sort on
        # "masked"), run ONE fused LSTM call over the whole (A, T) block and read each row's output
        # after its last observed step (the output of a one-layer LSTM is its hidden state; what
        # follows in the row does not reach it).  The same arithmetic as stepping the LSTM one
        # masked step at a time (tests: test_models_cvae.py), with one LSTM call instead of T.
        order = torch.argsort((~mask).to(torch.uint8), dim=1, stable=True)  # (A, T) observed steps first
        packed = torch.gather(e, 1, order[..., None].expand(-1, -1, e.shape[-1]))  # (A, T, E)
        out, _ = self.lstm(packed)  # (A, T, hidden)
        n_obs = mask.sum(dim=1)  # (A,)
        last = out[torch.arange(x.shape[0], device=x.device), (n_obs - 1).clamp(min=0)]  # (A, hidden)
        return torch.where((n_obs > 0)[:, None], last, torch.zeros_like(last))  # no observed step: the zero state


def kl_diag_gaussian(mu_q: Tensor, logvar_q: Tensor, mu_p: Tensor, logvar_p: Tensor) -> Tensor:
    """(...) KL(N(mu_q, exp(logvar_q)) || N(mu_p, exp(logvar_p))) summed over the last dim (float32)."""
    mu_q, logvar_q, mu_p, logvar_p = (t.float() for t in (mu_q, logvar_q, mu_p, logvar_p))
    var_ratio = torch.exp(logvar_q - logvar_p)  # (..., D)
    maha = (mu_q - mu_p) ** 2 * torch.exp(-logvar_p)  # (..., D)
    return 0.5 * (var_ratio + maha - 1.0 - (logvar_q - logvar_p)).sum(-1)


def sample_diag_gaussian(mu: Tensor, logvar: Tensor, generator: torch.Generator | None = None) -> Tensor:
    """(..., D) reparameterised draw mu + exp(logvar / 2) * eps (float32: the same draws under bf16 autocast)."""
    mu, logvar = mu.float(), logvar.float()
    eps = torch.randn(mu.shape, generator=generator, device=mu.device, dtype=mu.dtype)
    return mu + torch.exp(0.5 * logvar) * eps


# -- per-window layout ---------------------------------------------------------------------------
class WindowPadding:
    """Flat agent rows (A, ...) <-> padded per-window slots (W, N, ...), N = most agents in a window.

    ``order`` (A,) optional int64 sort key within each window: slot k of a window holds its agent
    with the k-th smallest key (ties by row); default: row order.
    """

    def __init__(self, window_start: Tensor, order: Tensor | None = None) -> None:
        counts = torch.diff(window_start)  # (W,)
        self.n_windows = int(counts.shape[0])
        self.n_slots = int(counts.max()) if self.n_windows else 0
        device = window_start.device
        window = torch.repeat_interleave(torch.arange(self.n_windows, device=device), counts)  # (A,)
        row_slot = torch.arange(window.shape[0], device=device) - window_start[window]  # (A,) slot in row order
        if order is not None:  # two stable sorts: by order key, then by window (ties keep row order)
            ranked = torch.argsort(order, stable=True)  # (A,) rows
            ranked = ranked[torch.argsort(window[ranked], stable=True)]  # (A,) window-major, by key
            row_slot = torch.empty_like(row_slot)
            row_slot[ranked] = torch.arange(window.shape[0], device=device) - window_start[window[ranked]]
        self.window, self.slot = window, row_slot  # (A,), (A,)
        self.valid = torch.zeros((self.n_windows, self.n_slots), dtype=torch.bool, device=device)  # (W, N)
        self.valid[window, row_slot] = True

    def pad(self, x: Tensor, fill: float = 0.0) -> Tensor:
        """(A, ...) -> (W, N, ...) with ``fill`` in empty slots."""
        out = x.new_full((self.n_windows, self.n_slots, *x.shape[1:]), fill)
        out[self.window, self.slot] = x
        return out

    def unpad(self, xp: Tensor) -> Tensor:
        """(W, N, ...) -> (A, ...)."""
        return xp[self.window, self.slot]

    def pad_pairs(self, m: Tensor) -> Tensor:
        """An (A, A) per-pair tensor (e.g. ``Predictor.interaction_mask``) -> (W, N, N), only
        same-window pairs kept (False / 0 elsewhere)."""
        out = m.new_zeros((self.n_windows, self.n_slots, self.n_slots))
        same = self.window[:, None] == self.window[None, :]  # (A, A)
        i, j = torch.nonzero(same, as_tuple=True)
        out[self.window[i], self.slot[i], self.slot[j]] = m[i, j]
        return out


class AdditiveAttention(nn.Module):
    """Additive attention of each query agent i over key agents j, keyed on both encodings and the
    relative position r_ij, with one learned "nobody" slot (value zero).  Returns the weights so a
    caller can attend over values that are filled in later (the autoregressive latent chain)."""

    def __init__(self, query_dim: int, key_dim: int, rel_dim: int, hidden: int, use_query: bool = True) -> None:
        super().__init__()
        self.use_query = use_query  # false: the scores ignore the query (its Linear's bias only), as the
        # released Joint-beta-cVAE's chain attention fc_e(enc_j) + fc_l(p_j - p_i)
        self.q = nn.Linear(query_dim, hidden)
        self.k = nn.Linear(key_dim, hidden, bias=False)
        self.r = nn.Linear(rel_dim, hidden, bias=False)
        self.nobody = nn.Parameter(torch.zeros(hidden))  # key of the empty slot
        self.v = nn.Linear(hidden, 1, bias=False)

    def weights(self, query: Tensor, key: Tensor, rel: Tensor, mask: Tensor) -> Tensor:
        """``query`` (..., Nq, Dq), ``key`` (..., Nk, Dk), ``rel`` (..., Nq, Nk, R), ``mask``
        (..., Nq, Nk) bool -> (..., Nq, Nk) weights, zero where masked; each row sums to 1 minus
        the weight of the "nobody" slot."""
        q = self.q(query if self.use_query else torch.zeros_like(query))  # (..., Nq, H) without the query: its bias
        pair = q[..., :, None, :] + self.k(key)[..., None, :, :] + self.r(rel)  # (..., Nq, Nk, H)
        score = self.v(torch.tanh(pair))[..., 0]  # (..., Nq, Nk)
        score = score.masked_fill(~mask, float("-inf"))
        empty = self.v(torch.tanh(q + self.nobody))  # (..., Nq, 1)
        w = torch.softmax(torch.cat([score, empty], dim=-1), dim=-1)  # (..., Nq, Nk + 1)
        return w[..., :-1]

    def forward(self, query: Tensor, key: Tensor, rel: Tensor, mask: Tensor, value: Tensor) -> Tensor:
        """(..., Nq, Dv) the weighted sum of ``value`` (..., Nk, Dv)."""
        return self.weights(query, key, rel, mask) @ value


# -- visual encoders (Joint-beta-cVAE + {Camera, Lidar}; SoPhie's scene CNN) -----------------------
def conv_blocks(in_channels: int, channels: list[int], convs_per_block: int) -> nn.Sequential:
    """VGG-style blocks: per entry of ``channels``, ``convs_per_block`` x (3x3 conv, padding 1, +
    ReLU) then a 2x2 max-pool (so the side halves per block)."""
    layers: list[nn.Module] = []
    c_in = in_channels
    for c_out in channels:
        for _ in range(convs_per_block):
            layers += [nn.Conv2d(c_in, c_out, kernel_size=3, padding=1), nn.ReLU()]
            c_in = c_out
        layers.append(nn.MaxPool2d(2))
    return nn.Sequential(*layers)


def check_px(owner: str, in_px: int, blocks: int) -> None:
    if in_px % (2 ** blocks):
        raise ValueError(f"{owner}: input size {in_px} px is not divisible by 2^{blocks} (one max-pool per block)")


def resized(x: Tensor, px: int) -> Tensor:
    """``x`` (B, C, S, S) bilinearly resized to ``px`` when S differs, in the channels-last memory
    layout (the same tensor values; the convolutions and max-pools after it keep that layout, where
    this CPU's oneDNN kernels run them faster: docs/performance.md, "The real pairs only, ...")."""
    if x.shape[-1] != px:
        x = F.interpolate(x, size=(px, px), mode="bilinear", align_corners=False)
    return x.contiguous(memory_format=torch.channels_last)


class SmallVGG(nn.Module):
    """A small VGG-16-like CNN: ``len(channels)`` blocks of ``convs_per_block`` x (3x3 conv,
    padding 1, + ReLU) followed by a 2x2 max-pool, then one Linear + ReLU to ``out_dim``.

    Departure from VGG-16 (13 convolutions in 5 blocks of 64..512 channels, 224 px input, two
    4096-unit FC layers, ImageNet weights): far fewer and narrower blocks, a small input (resized
    to ``in_px`` bilinearly when the data's size differs), one FC layer, trained from scratch, so
    that CPU training stays feasible."""

    def __init__(self, in_channels: int, in_px: int, channels: list[int], convs_per_block: int, out_dim: int) -> None:
        super().__init__()
        check_px("SmallVGG", in_px, len(channels))
        self.features = conv_blocks(in_channels, channels, convs_per_block)
        side = in_px // 2 ** len(channels)
        self.fc = nn.Linear((channels[-1] if channels else in_channels) * side * side, out_dim)
        self.in_px = in_px

    def forward(self, x: Tensor) -> Tensor:
        """``x`` (B, C, S, S) -> (B, out_dim)."""
        return F.relu(self.fc(self.features(resized(x, self.in_px)).flatten(1)))


class VisualEncoder(nn.Module):
    """One modality: ``SmallVGG`` on the rows that have an image, a learned "missing" embedding
    (one ``out_dim`` vector) on the others (non-targets, no crop / BEV)."""

    def __init__(self, cnn: SmallVGG, out_dim: int) -> None:
        super().__init__()
        self.cnn = cnn
        self.missing = nn.Parameter(torch.zeros(out_dim))

    def forward(self, x: Tensor, mask: Tensor) -> Tensor:
        """``x`` (A, C, S, S), ``mask`` (A,) bool -> (A, out_dim)."""
        out = self.missing.expand(x.shape[0], -1)  # (A, D)
        idx = torch.nonzero(mask, as_tuple=True)[0]  # (k,)
        if idx.numel() == 0:
            return out
        return out.index_put((idx,), self.cnn(x[idx]).to(out.dtype))
