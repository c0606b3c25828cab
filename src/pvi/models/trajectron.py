"""Trajectron++ (Salzmann, Ivanovic, Chakravarty, Pavone, ECCV 2020), pedestrian configuration.

The method (numbers from the released ``config/config.json`` and ``trajectron/model/mgcvae.py`` of
StanfordASL/Trajectron-plus-plus; the values live in params ``models.trajectron_pp``):

* Node state [position, velocity, acceleration] (6-d), standardised as the released preprocessing
  does: positions relative to the node's last observed position divided by the PED-PED attention
  radius, velocity / 2, acceleration / 1.  History encoder LSTM(32) over the observed run of states.
* Edges: one LSTM(32) per edge type (PED-PED when ``pp``, PED-EGO when ``pv``) over
  [sum of the standardised neighbour states of that type, the node's own standardised state] per
  observed step.  Neighbours are the agents within the type's attention radius at the last observed
  frame (nuScenes preprocessing: 10 m PED-PED, 20 m PED-VEHICLE); their states are made relative
  to the node's current state (positions, velocities and accelerations) and divided by
  [radius, velocity std, acceleration std] of the neighbour's type (VEHICLE: 15, 4).  An edge
  type without any neighbour encodes to zero.  The edge-type encodings are combined by additive
  attention (Bahdanau, internal size (32 + 32) / 2, no biases) queried with the history encoding.
  x = [edge influence (32), history (32)].
* Future encoder: bi-LSTM(32) over the standardised future positions (relative to the last observed
  position), forward initial state Linear(state -> 32) of the current standardised state, backward
  zero; y_e = [h_fwd, h_bwd, c_fwd, c_bwd] (128).
* Discrete latent z with K = 25 values.  p(z|x): Linear(64 -> 32) + ReLU + dropout + Linear(-> 25);
  q(z|x, y): the same on [x, y_e] (192 -> 32 -> 25).  Logits are made zero-mean and, in training,
  clipped to +-c with c annealed (sigmoid from 0.05 to 5.0, centre step 300, width 300 / 5).
* Decoder: GRUCell(128) with initial state Linear([z, x] -> 128) and input [z, x, a_{t-1}]
  (a_0 = Linear(state -> 2) of the current standardised state); each step gives a bivariate Gaussian
  over the velocity (mu, log sigma, tanh correlation), and the decoder is fed a reparameterised draw
  of it.  Single-integrator dynamics: positions are the last observed position plus dt times the
  cumulative velocities, and the position covariance the cumulative dt^2-scaled velocity covariances
  (the released Kalman integration with F = [I, dt I]).
* Training loss, as the released ``train_loss``: the decoder runs once per latent value; per future
  step, log sum_k q(k|x, y) N(y_t; mu_k,t, Sigma_k,t) clipped above at ``log_p_yt_max`` (6), summed
  over steps and averaged over targets; KL(q || p) averaged over targets and clamped below at
  ``kl_min`` (0.07, free bits); the mutual information I(x; z) of p (entropy of the batch-mean
  prior minus the mean prior entropy) is added:
  ``loss = -(log_lik - kl_weight * max(KL, kl_min) + I_p)`` with ``kl_weight`` annealed by a sigmoid
  from 0 to 100 centred at step 400 with width 400 / 4.
* Sampling (``full_dist=False``, the released Best-of-N evaluation): z ~ p(z|x), the decoder rolls
  out with its own draws fed back, and the returned velocities are a second draw from each step's
  Gaussian (as ``p_y_xz`` in PREDICT mode does), integrated from the last observed position.
* Optimisation (released ``train.py``): Adam, lr 1e-3 decayed by 0.9999 per step (floored at 1e-5,
  ``min_learning_rate`` of the config), gradients clipped BY VALUE at 1.0, all inside the training
  loop's hook (``configure_optimizers`` / ``training_step``, see ``pvi.train.loop``).  The hook also
  sets ``schedule_step`` (the loop's global batch index) from which the KL weight and the logit clip
  are annealed; step i (0-based) uses the schedules at i + 1, as the released code steps its
  annealers before each loss.  A ``loss`` call outside the hook uses the last step set (0 for a
  fresh model).

Implementation (no change of the method): the decoder rollout, the training cost (K x P GRU steps
per target), is ``GRURollout``, an autograd Function with the GRUCell's forward arithmetic (in
float32 the loss and the samples are bit-identical to autograd through ``nn.GRUCell``'s math) and
a hand-written backward that keeps 5 instead of about 12 (M, 128) tensors per step; its gradients
match autograd to float rounding (float64: 1e-12).  Under bfloat16 autocast (``train.precision:
bf16``) the rollout runs its hidden-state product h W_hh^T (forward and backward) in bfloat16 and
everything else in float32, with b_hh's reset / update part folded into the constant input part
and tanh as 2 sigmoid(2x) - 1 (the same function to 1e-7, 2-5x faster here); the outputs match the
float32 rollout to bfloat16 rounding (tests/unit/test_bf16.py).  The rollout's rows are
independent, so it runs over blocks of ``ROLLOUT_CHUNK_ROWS`` with the draws' noise drawn first in
the whole rollout's order (the same forward; only the weight-gradient sums are grouped by block).
Measured effect: ``bench/train_throughput.py`` (docs/performance.md).

Departures from the released code (also see params ``models.trajectron_pp``):

* Bicyclists (and any other non-ego agent) are PEDESTRIAN nodes: one model, and every non-ego
  neighbour is on the PED-PED edge type.  The ego is a neighbour node (edge type PED-EGO), never a
  conditioned robot future (``incl_robot_node`` false, as the pedestrian config).  No map.
* Binary edges: a neighbour is in or out by its distance at the last observed frame; the released
  edge addition/removal filters (a 4-step ramp of edge weights) are not modelled.
* A neighbour's steps where it was not observed are left out of the neighbour sum (the released code
  pads them with zero states before making them relative, i.e. with a position at the world origin).
* The history covers the run of observed steps ending at the last observed frame (the released
  ``first_history_index``); observed steps before a gap are ignored.
* q(z|x, y) has a 32-unit hidden layer as the issue asks (``q_z_xy_hidden``); the released
  config.json has ``q_z_xy_MLP_dims: null`` (``q_z_xy_hidden: 0`` reproduces that: one Linear).
* The scene-rotation augmentation is drawn per training window (``augment``: every row of the
  window, the ego's included, turned by one of 24 angles in 15 degree steps about the window's
  origin; the release pre-rotates each training scene 24 times and picks one per sample).  No
  Gumbel-softmax temperature (unused by the exact enumeration over K in the released code).
* Ego rows (with ``pv``) are encoded and sampled like pedestrians; they are never targets, so the
  loss and the metrics ignore them.
* Per-dataset settings: the runs use the released nuScenes ``int_ee`` config's lr 3e-3 on Euro-PVI
  and nuScenes (vehicle-pedestrian data; the pedestrian config has 1e-3, which the ETH/UCY
  experiment uses, with the release's 3 m PEDESTRIAN-PEDESTRIAN radius, from params
  ``ethucy_experiment.method_settings``; 10 m here, its nuScenes value).
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import torch
from torch import Tensor, nn
from torch.nn.utils.rnn import pack_padded_sequence

from pvi.models.base import EGO_CLASS, Batch, Predictor
from pvi.models.layers import BivariateGaussian, float_head

STATE_DIM = 6  # [x, y, vx, vy, ax, ay]
MIN_VARIANCE = 1e-8  # released GMM2D.from_log_pis_mus_cov_mats: variance clamp
MIN_ONE_MINUS_RHO2 = 1e-5  # released GMM2D: 1 - rho^2 clamp ("otherwise log can be nan")
# the decoder rollout runs over blocks of at most this many rows (its rows are independent): the
# crowd's 87,000 rows took 3.6x less time in blocks of 4096 (the gates' temporaries stay in cache),
# Euro-PVI's ~9000 rows 1.15x (bf16, one thread, a rollout micro-benchmark)
ROLLOUT_CHUNK_ROWS = 4096


@dataclass
class TrajectronConfig:
    """Hyper-parameters; the defaults are the released pedestrian config (params: models.trajectron_pp)."""

    history_dim: int = 32  # enc_rnn_dim_history: LSTM over the node's states
    edge_dim: int = 32  # enc_rnn_dim_edge: one LSTM per edge type
    future_dim: int = 32  # enc_rnn_dim_future: bi-LSTM over the future (posterior only)
    decoder_dim: int = 128  # dec_rnn_dim: GRU
    n_latent: int = 25  # K values of the discrete latent (N = 1)
    p_z_x_hidden: int = 32  # p_z_x_MLP_dims
    q_z_xy_hidden: int = 32  # issue: 32; released q_z_xy_MLP_dims null = 0 (a single Linear)
    rnn_dropout: float = 0.25  # 1 - rnn_kwargs.dropout_keep_prob (0.75)
    mlp_dropout: float = 0.1  # 1 - MLP_dropout_keep_prob (0.9)
    log_p_yt_max: float = 6.0  # log_p_yt_xz_max: per-step log-likelihood clip
    kl_min: float = 0.07  # free bits: the batch-mean KL is clamped below
    kl_weight_start: float = 0.0  # KL weight sigmoid annealing: start
    kl_weight: float = 100.0  # ... final value
    kl_crossover: float = 400.0  # ... centre (optimiser steps)
    kl_sigmoid_divisor: float = 4.0  # ... width = kl_crossover / kl_sigmoid_divisor
    z_logit_clip_start: float = 0.05  # latent logit clip sigmoid annealing (training only): start
    z_logit_clip_final: float = 5.0  # ... final value
    z_logit_clip_crossover: float = 300.0  # ... centre (optimiser steps)
    z_logit_clip_divisor: float = 5.0  # ... width = crossover / divisor
    ped_radius_m: float = 10.0  # PED-PED attention radius (nuScenes preprocessing; ETH/UCY: 3.0)
    ego_radius_m: float = 20.0  # PED-VEHICLE attention radius (nuScenes preprocessing)
    ped_pos_std: float = 1.0  # standardisation of the future positions (posterior input), m
    ped_vel_std: float = 2.0  # PEDESTRIAN velocity standardisation, m/s
    ped_acc_std: float = 1.0  # PEDESTRIAN acceleration standardisation, m/s^2
    ego_vel_std: float = 15.0  # VEHICLE velocity standardisation (nuScenes), m/s
    ego_acc_std: float = 4.0  # VEHICLE acceleration standardisation (nuScenes), m/s^2
    lr_decay_per_step: float = 0.9999  # learning_decay_rate: exponential lr decay per optimiser step
    min_lr: float = 1.0e-5  # min_learning_rate: floor of the decayed lr
    grad_clip_value: float = 1.0  # grad_clip: every gradient element clipped into [-1, 1]
    augment_rotation_step_deg: float = 15.0  # training only: each window's scene turned about its origin by
    #   k x this, k uniform (release: scene.augment, 24 rotations in 15 degree steps); 0: no augmentation


def sigmoid_anneal(step: float, start: float, finish: float, centre: float, divisor: float) -> float:
    """The released ``sigmoid_anneal``: start + (finish - start) * sigmoid((step - centre) / (centre / divisor))."""
    width = centre / divisor
    return start + (finish - start) * float(torch.sigmoid(torch.tensor((step - centre) / width, dtype=torch.float64)))


RAMP_DONE = 0.99  # an annealing ramp is done at this fraction of its final value (the plateau rule waits for it)


def ramp_done_step(start: float, finish: float, centre: float, divisor: float) -> int:
    """The first integer step at which ``sigmoid_anneal`` has covered ``RAMP_DONE`` of the way from
    ``start`` to ``finish`` relative to ``finish`` (|w - finish| <= (1 - RAMP_DONE) |finish|)."""
    if finish == start:
        return 0
    target = RAMP_DONE * finish if finish > start else (2 - RAMP_DONE) * finish  # 99 % of the way
    frac = (target - start) / (finish - start)  # the sigmoid's value needed
    if frac <= 0:
        return 0
    x = math.log(frac / (1 - frac))
    return max(0, math.ceil(centre + x * centre / divisor))


def last_hidden(lstm: nn.LSTM, x: Tensor, run: Tensor, state: tuple[Tensor, Tensor] | None = None) -> Tensor:
    """Final hidden state (R, H) of the unidirectional ``lstm`` over the steps of ``x`` (R, T, D)
    where ``run`` (R, T) bool is true; ``run`` must be a suffix (the steps ending at the last one).
    Rows are moved to the front and packed, so the LSTM starts at each row's first step."""
    lengths = run.sum(1).clamp(min=1)  # (R,) at least the last step
    n_rows, n_steps = run.shape
    if n_rows == 0:
        return x.new_zeros((0, lstm.hidden_size))
    if bool((lengths == n_steps).all()):
        _, (h, _) = lstm(x, state)  # h (1, R, H)
        return h[-1]
    first = n_steps - lengths  # (R,)
    idx = (torch.arange(n_steps, device=x.device)[None] + first[:, None]).clamp(max=n_steps - 1)  # (R, T)
    front = torch.gather(x, 1, idx[..., None].expand(-1, -1, x.shape[-1]))  # (R, T, D) valid steps first
    packed = pack_padded_sequence(front, lengths.cpu(), batch_first=True, enforce_sorted=False)
    _, (h, _) = lstm(packed, state)  # h (1, R, H) in the original row order
    return h[-1]


def observed_run(mask: Tensor) -> Tensor:
    """(A, T) bool: the contiguous observed steps ending at the last one."""
    return torch.flip(torch.cumprod(torch.flip(mask.to(torch.int64), [1]), 1), [1]).bool()


class EdgeTypeAttention(nn.Module):
    """Released Trajectron++ ``AdditiveAttention`` over the edge-type encodings: score
    v^T tanh(W1 e_k + W2 h), softmax over the edge types, weighted sum.  (Not the shared
    ``layers.AdditiveAttention``: that one attends over agents, keyed on relative positions, with a
    "nobody" slot.)"""

    def __init__(self, edge_dim: int, query_dim: int) -> None:
        super().__init__()
        inner = (edge_dim + query_dim) // 2
        self.w1 = nn.Linear(edge_dim, inner, bias=False)
        self.w2 = nn.Linear(query_dim, inner, bias=False)
        self.v = nn.Linear(inner, 1, bias=False)

    def forward(self, edges: Tensor, query: Tensor) -> Tensor:
        """``edges`` (R, E, D), ``query`` (R, Q) -> (R, D)."""
        score = self.v(torch.tanh(self.w1(edges) + self.w2(query)[:, None]))  # (R, E, 1)
        return (torch.softmax(score, dim=1) * edges).sum(1)  # (R, D)


def latent_head(in_dim: int, hidden: int, n_latent: int, dropout: float) -> nn.Sequential:
    """Linear -> ReLU -> dropout -> Linear to the K logits; a single Linear when ``hidden`` is 0."""
    if hidden == 0:
        return nn.Sequential(nn.Linear(in_dim, n_latent))
    return nn.Sequential(nn.Linear(in_dim, hidden), nn.ReLU(), nn.Dropout(dropout), nn.Linear(hidden, n_latent))


@dataclass
class DecoderRows:
    """Which agent and latent value each decoder row decodes, in one of two layouts:
    ``enumerate`` (training: row r*K + j is agent r with latent value j, every j) or ``samples``
    (sampling: row s*A + a is agent a with the latent value ``latent[s, a]`` drawn for sample s)."""

    n_agents: int
    n_latent: int
    latent: Tensor | None = None  # (n, A) int64 drawn latent values (``samples`` layout), None: enumerate

    @property
    def n_rows(self) -> int:
        return self.n_agents * (self.n_latent if self.latent is None else self.latent.shape[0])

    def spread(self, per_agent: Tensor, per_latent: Tensor | None = None) -> Tensor:
        """(M, F) rows: ``per_agent`` (A, F) of each row's agent, plus ``per_latent`` (K, F) of its
        latent value.  Broadcast, not gathered, so the backward is a sum instead of a scatter."""
        a, f = per_agent.shape
        if self.latent is None:  # (A, K, F) agent-major
            rows = per_agent[:, None].expand(a, self.n_latent, f)
            if per_latent is not None:
                rows = rows + per_latent[None]
        else:  # (n, A, F) sample-major
            rows = per_agent[None].expand(self.latent.shape[0], a, f)
            if per_latent is not None:
                rows = rows + per_latent[self.latent]
        return rows.reshape(self.n_rows, f)


def _sample_velocity(raw: Tensor, generator: torch.Generator | None, eps: Tensor | None = None) -> tuple[Tensor, Tensor]:
    """One reparameterised draw (M, 2) of the velocity Gaussian of ``raw`` (M, 5) and its noise (M, 2):
    the draw of ``BivariateGaussian.sample`` (same noise, same arithmetic), with the noise returned
    for ``_sample_velocity_backward``."""
    g = Trajectron._velocity_gaussian(raw)
    if eps is None:  # (a chunked rollout passes the noise drawn for all its rows)
        eps = torch.randn(g.mu.shape, generator=generator, device=raw.device, dtype=raw.dtype)  # (M, 2)
    e0, e1 = eps[:, 0], eps[:, 1]
    a_x = g.mu[:, 0] + g.sigma[:, 0] * e0
    a_y = g.mu[:, 1] + g.sigma[:, 1] * (g.rho * e0 + torch.sqrt(1.0 - g.rho**2) * e1)
    return torch.stack([a_x, a_y], dim=-1), eps


def _sample_velocity_backward(raw: Tensor, eps: Tensor, d_a: Tensor) -> Tensor:
    """Gradient (M, 5) with respect to ``raw`` of <d_a, a(raw, eps)> for the draw of ``_sample_velocity``:
    a_x = mu_x + s_x e0, a_y = mu_y + s_y (rho e0 + sqrt(1 - rho^2) e1), s = exp(raw[2:4]), rho = tanh(raw[4])."""
    s, rho = torch.exp(raw[:, 2:4]), torch.tanh(raw[:, 4])  # (M, 2), (M,)
    e0, e1 = eps[:, 0], eps[:, 1]
    sq = torch.sqrt(1.0 - rho**2)
    d_y_s = d_a[:, 1] * s[:, 1]  # (M,)
    return torch.stack([d_a[:, 0], d_a[:, 1], d_a[:, 0] * s[:, 0] * e0, d_y_s * (rho * e0 + sq * e1),
                        d_y_s * (e0 - rho / sq * e1) * (1.0 - rho**2)], dim=1)  # (M, 5)


def tanh_(x: Tensor) -> Tensor:
    """tanh in place as 2 sigmoid(2x) - 1: the same function to float rounding (1e-7 absolute in float32),
    2-5x faster than ``torch.tanh`` in this torch CPU build (measured on (8925, 128) float32: 2.35 ms
    for ``torch.tanh``, 0.46 ms in place, 1.0 ms out of place)."""
    return x.mul_(2.0).sigmoid_().mul_(2.0).sub_(1.0)


def rollout(g_const: Tensor, h0: Tensor, a0: Tensor, w_a: Tensor, w_hh: Tensor, b_hh: Tensor, w_o: Tensor,
            b_o: Tensor, pred_len: int, generator: torch.Generator | None,
            saved: list[tuple[Tensor, ...]] | None = None, mm_dtype: torch.dtype | None = None,
            noise: Tensor | None = None) -> tuple[Tensor, Tensor]:
    """The forward of ``GRURollout`` (arguments there): raw outputs (M, P, 5) and the last hidden
    state (M, D).  ``saved`` (a list) receives what the backward needs per step; None (sampling,
    no gradient) keeps nothing.  ``mm_dtype`` (e.g. bfloat16): the hidden-state product
    h W_hh^T in that precision (its operands rounded to it, the result in it); everything else,
    the state included, stays in the inputs' precision, with b_hh's reset / update part folded into
    the constant input part and the candidate's tanh as ``tanh_``.  None: every operation in the
    inputs' dtype, the arithmetic of ``nn.GRUCell``.
    ``noise`` (P, M, 2): the draws' standard normal noise of every step (None: drawn from ``generator`` per step)."""
    d = h0.shape[1]
    h, a = h0, a0
    w_a_t, w_o_t = w_a.T, w_o.T
    fast = mm_dtype is not None and mm_dtype != h0.dtype
    if fast:  # constants of the low-precision path: b_hh's reset / update part folded into the input part
        w_hh_t = w_hh.T.to(mm_dtype)  # (D, 3D)
        c_ru = g_const[:, : 2 * d] + b_hh[: 2 * d]  # (M, 2D)
        c_n, b_hn = g_const[:, 2 * d :].contiguous(), b_hh[2 * d :]  # (M, D), (D,)
        w_a_ru_t, w_a_n_t = w_a[: 2 * d].T, w_a[2 * d :].T  # (2, 2D), (2, D)
    else:
        w_hh_t = w_hh.T
    outs = []
    for t in range(pred_len):
        if fast:
            g_h = torch.mm(h.to(mm_dtype), w_hh_t)  # (M, 3D) hidden part, in mm_dtype
            ru = torch.addmm(c_ru, a, w_a_ru_t).add_(g_h[:, : 2 * d]).sigmoid_()  # (M, 2D) reset | update
            h_n = g_h[:, 2 * d :] + b_hn  # (M, D) W_hn h + b_hn, in h's dtype
            cand = tanh_(torch.addmm(c_n, a, w_a_n_t).addcmul_(ru[:, :d], h_n))  # (M, D) candidate
        else:
            g_in = torch.addmm(g_const, a, w_a_t)  # (M, 3D) input part: [r | u | c]
            g_h = torch.addmm(b_hh, h, w_hh_t)  # (M, 3D) hidden part
            ru = g_in[:, : 2 * d].add_(g_h[:, : 2 * d]).sigmoid_()  # (M, 2D) reset | update, in g_in
            h_n = g_h[:, 2 * d :]  # (M, D)
            cand = g_in[:, 2 * d :].add_(ru[:, :d] * h_n).tanh_()  # (M, D) candidate, in g_in
            h_n = h_n.clone() if saved is not None else h_n
        h_new = cand + ru[:, d:] * (h - cand)  # (M, D)
        raw = torch.addmm(b_o, h_new, w_o_t)  # (M, 5)
        a_new, eps = _sample_velocity(raw, generator, None if noise is None else noise[t])
        if saved is not None:
            saved.append((h, a, ru, cand, h_n, raw, eps))
        outs.append(raw)
        h, a = h_new, a_new
    return torch.stack(outs, dim=1), h  # (M, P, 5), (M, D)


class GRURollout(torch.autograd.Function):
    """The decoder's autoregressive rollout with a hand-written backward (the training cost of
    Trajectron++: K = 25 rows per target, a GRU(128) over the horizon).

    Per step t = 1..P, for M rows: the GRUCell on [z, x, a_{t-1}] (``nn.GRUCell`` math: reset and
    update gates r, u = sigmoid(W_i[r,u] in + b_i + W_h[r,u] h + b_h), candidate
    c = tanh(W_in in + b_in + r * (W_hn h + b_hn)), h_t = c + u * (h_{t-1} - c)), the output
    raw_t = W_o h_t + b_o (velocity mu, log sigma, correlation) and a reparameterised draw a_t of that
    Gaussian, fed back.  The [z, x] part of the input projection is the constant ``g_const``.

    Autograd through the same loop keeps about 12 (M, 128) tensors per step and runs some 40 kernels
    per step in the backward (split/cat of the gate chunks, zero-filled slice gradients, gradient
    accumulation); this keeps 5 per step (h_t, r, u, c, W_hn h + b_hn) and computes the gradients with
    the fused ``sigmoid_backward`` / ``tanh_backward`` kernels autograd itself uses.  The forward is
    the same arithmetic; gradients match autograd to float rounding (tests/unit/test_models_trajectron.py).

    Inputs: ``g_const`` (M, 3D), ``h0`` (M, D), ``a0`` (M, 2), ``w_a`` (3D, 2) input weights of the
    fed-back draw, ``w_hh`` (3D, D), ``b_hh`` (3D,), ``w_o`` (5, D), ``b_o`` (5,), ``pred_len`` P,
    ``generator`` of the draws.  Output: raw (M, P, 5).
    """

    @staticmethod
    def forward(ctx, g_const: Tensor, h0: Tensor, a0: Tensor, w_a: Tensor, w_hh: Tensor, b_hh: Tensor,
                w_o: Tensor, b_o: Tensor, pred_len: int, generator: torch.Generator | None,
                mm_dtype: torch.dtype | None = None, noise: Tensor | None = None) -> Tensor:
        saved: list[tuple[Tensor, ...]] = []
        out, ctx.h_last = rollout(g_const, h0, a0, w_a, w_hh, b_hh, w_o, b_o, pred_len, generator, saved, mm_dtype,
                                  noise)
        ctx.saved, ctx.weights, ctx.mm_dtype = saved, (w_a, w_hh, w_o), mm_dtype
        return out

    @staticmethod
    def backward(ctx, d_out: Tensor):
        w_a, w_hh, w_o = ctx.weights
        saved = ctx.saved
        d = w_hh.shape[1]
        m = d_out.shape[0]
        mm_dtype = ctx.mm_dtype if ctx.mm_dtype is not None else w_hh.dtype
        w_hh_mm = w_hh.to(mm_dtype)  # the hidden-state products in the forward's precision
        d_h = d_out.new_zeros((m, d))  # gradient of h_t from the later steps
        d_a = None  # gradient of the draw a_t (the input of step t + 1)
        d_g_const = d_out.new_zeros((m, 3 * d))
        d_w_a_t, d_w_hh = w_a.new_zeros(w_a.shape[::-1]), torch.zeros_like(w_hh)  # d_w_a transposed: (2, 3D)
        w_a_t = w_a.T.contiguous()  # (2, 3D)
        d_b_hh = d_out.new_zeros(3 * d)
        d_w_o, d_b_o = torch.zeros_like(w_o), d_out.new_zeros(w_o.shape[0])
        d_gi = d_out.new_empty((m, 3 * d))  # reused per step: d(input part) = d[r | u | c] pre-activations
        d_gh = d_out.new_empty((m, 3 * d), dtype=mm_dtype)  # reused: d(hidden part) = [d r_pre | d u_pre | d c_pre * r]
        for t in range(len(saved) - 1, -1, -1):
            h_prev, a_prev, ru, cand, h_n, raw, eps = saved[t]
            d_raw = d_out[:, t]  # (M, 5)
            if d_a is not None:
                d_raw = d_raw + _sample_velocity_backward(raw, eps, d_a)
            h_t = saved[t + 1][0] if t + 1 < len(saved) else ctx.h_last  # (M, D)
            d_h.addmm_(d_raw, w_o)  # (M, D) += d raw_t W_o
            d_w_o.addmm_(d_raw.T, h_t)
            d_b_o += d_raw.sum(0)
            r, u = ru[:, :d], ru[:, d:]
            torch.ops.aten.sigmoid_backward.grad_input(d_h * (h_prev - cand), u, grad_input=d_gi[:, d : 2 * d])
            d_h_u = d_h * u  # (M, D) the direct path h_{t-1} -> h_t
            torch.ops.aten.tanh_backward.grad_input(d_h.sub_(d_h_u), cand, grad_input=d_gi[:, 2 * d :])  # d_h now d cand
            d_gh[:, 2 * d :] = d_gi[:, 2 * d :] * r  # d(W_hn h + b_hn)
            torch.ops.aten.sigmoid_backward.grad_input(d_gi[:, 2 * d :] * h_n, r, grad_input=d_gi[:, :d])
            d_g_const += d_gi
            d_w_a_t.addmm_(a_prev.T, d_gi)  # (the products with a 2-wide side are an order faster this way round)
            d_a = (w_a_t @ d_gi.T).T  # (M, 2) gradient of a_{t-1}
            d_gh[:, : 2 * d] = d_gi[:, : 2 * d]
            h_mm = h_prev.to(mm_dtype)
            d_w_hh += d_gh.T @ h_mm  # (3D, D)
            d_b_hh[2 * d :] += d_gh[:, 2 * d :].sum(0)  # (the r, u part: from d_g_const below)
            d_h = d_h_u + d_gh @ w_hh_mm  # (M, D) d h_{t-1}
        d_b_hh[: 2 * d] = d_g_const[:, : 2 * d].sum(0)  # b_hh's r, u part enters like the input part
        ctx.saved = ctx.h_last = None
        return d_g_const, d_h, d_a, d_w_a_t.T, d_w_hh, d_b_hh, d_w_o, d_b_o, None, None, None, None


class Trajectron(Predictor):
    Config = TrajectronConfig

    def __init__(self, cfg: TrajectronConfig, pp: bool, pv: bool, visual: str = "none") -> None:
        super().__init__(cfg, pp, pv, visual)
        c = cfg
        # edge types this configuration may use: PED-PED needs pp, PED-EGO needs pv
        self.edge_types = [name for name, on in (("ped", self.pp), ("ego", self.pv)) if on]
        self.history = nn.LSTM(STATE_DIM, c.history_dim, batch_first=True)
        self.edges = nn.ModuleDict({e: nn.LSTM(2 * STATE_DIM, c.edge_dim, batch_first=True) for e in self.edge_types})
        self.edge_attention = EdgeTypeAttention(c.edge_dim, c.history_dim) if self.edge_types else None
        x_dim = c.edge_dim + c.history_dim
        self.future = nn.LSTM(2, c.future_dim, batch_first=True, bidirectional=True)
        self.future_h0 = nn.Linear(STATE_DIM, c.future_dim)
        self.future_c0 = nn.Linear(STATE_DIM, c.future_dim)
        self.p_z_x = latent_head(x_dim, c.p_z_x_hidden, c.n_latent, c.mlp_dropout)
        self.q_z_xy = latent_head(x_dim + 4 * c.future_dim, c.q_z_xy_hidden, c.n_latent, c.mlp_dropout)
        zx_dim = c.n_latent + x_dim
        self.dec_h0 = nn.Linear(zx_dim, c.decoder_dim)
        self.dec_a0 = nn.Linear(STATE_DIM, 2)  # released decoder/state_action
        self.dec_cell = nn.GRUCell(zx_dim + 2, c.decoder_dim)
        self.dec_out = nn.Linear(c.decoder_dim, 5)  # mu (2), log sigma (2), correlation (1) of the velocity
        self.dropout = nn.Dropout(c.rnn_dropout)
        self.schedule_step = 0  # optimiser step of the annealing schedules, set by ``training_step``

    # -- schedules and training-loop hooks -------------------------------------------------------
    def kl_weight(self, step: int) -> float:
        c = self.cfg
        return sigmoid_anneal(step, c.kl_weight_start, c.kl_weight, c.kl_crossover, c.kl_sigmoid_divisor)

    def augment(self, batch: Batch) -> Batch:
        """The released scene-rotation augmentation (training only): window w turned by k_w x
        ``augment_rotation_step_deg``, k_w uniform over a full turn, drawn from the global torch
        RNG (seeded per training seed, checkpointed with it)."""
        step = self.cfg.augment_rotation_step_deg
        if step <= 0:
            return batch
        n = max(1, round(360.0 / step))
        k = torch.randint(0, n, (batch.n_windows,))
        return batch.rotated(k.to(torch.float32) * math.radians(step))

    def warmup_steps(self) -> int:
        """The first step at which both annealing ramps (KL weight, latent logit clip) are at
        ``RAMP_DONE`` (99 %) of their final values: before it the loss is still being re-weighted
        (defaults: KL 400 + 100 ln 99 = 860, logit clip 575)."""
        c = self.cfg
        return max(ramp_done_step(c.kl_weight_start, c.kl_weight, c.kl_crossover, c.kl_sigmoid_divisor),
                   ramp_done_step(c.z_logit_clip_start, c.z_logit_clip_final, c.z_logit_clip_crossover,
                                  c.z_logit_clip_divisor))

    def z_logit_clip(self, step: int) -> float:
        c = self.cfg
        return sigmoid_anneal(step, c.z_logit_clip_start, c.z_logit_clip_final, c.z_logit_clip_crossover,
                              c.z_logit_clip_divisor)

    def configure_optimizers(self, train_cfg: Any) -> dict[str, torch.optim.Optimizer]:
        """Adam(``train.lr``, released 1e-3) over all parameters (the training loop's hook, see
        ``pvi.train.loop``).  Gradients are clipped by this model's ``grad_clip_value`` (released:
        by value), so a non-null ``train.grad_clip_norm`` is refused rather than silently ignored."""
        if train_cfg.grad_clip_norm is not None:
            raise ValueError(
                f"train.grad_clip_norm = {train_cfg.grad_clip_norm}: {type(self).__name__} clips its gradients by value "
                f"with its own grad_clip_value ({self.cfg.grad_clip_value}); set train.grad_clip_norm to null for this run"
            )
        self._lr_decay = self.cfg.lr_decay_per_step if train_cfg.lr_schedule == "release" else 1.0
        opt = torch.optim.Adam([p for p in self.parameters() if p.requires_grad], lr=train_cfg.lr)
        for group in opt.param_groups:
            group["base_lr"] = train_cfg.lr
        return {"adam": opt}

    def training_step(self, batch: Batch, optimizers: dict[str, torch.optim.Optimizer], step: int) -> dict[str, Tensor]:
        """One Adam step (``step``: the loop's global batch index, the same after a resume):
        lr = max(base_lr * lr_decay_per_step ** step, min_lr) (``train.lr_schedule: release``, base_lr
        = train.lr; ``cosine``: the loop sets base_lr per step, the decay is off), the annealed KL weight and logit
        clip of step + 1, gradients clipped by value at ``grad_clip_value``."""
        c = self.cfg
        opt = optimizers["adam"]
        lr = 0.0
        for group in opt.param_groups:
            group["lr"] = lr = max(group["base_lr"] * getattr(self, "_lr_decay", c.lr_decay_per_step)**step, c.min_lr)
        self.schedule_step = step
        terms = self.loss(self.augment(batch))
        opt.zero_grad(set_to_none=True)
        terms["loss"].backward()
        nn.utils.clip_grad_value_(self.parameters(), c.grad_clip_value)
        opt.step()
        return {**terms, "loss": terms["loss"].detach(), "lr": torch.tensor(lr)}

    # -- encoders --------------------------------------------------------------------------------
    def _std(self, kind: str, device: torch.device) -> Tensor:
        """(6,) standardisation of a node's (``ped``) or a neighbour's (``ped``/``ego``) state."""
        c = self.cfg
        if kind == "ped":
            r, v, a = c.ped_radius_m, c.ped_vel_std, c.ped_acc_std
        else:
            r, v, a = c.ego_radius_m, c.ego_vel_std, c.ego_acc_std
        return torch.tensor([r, r, v, v, a, a], device=device)

    def _encode(self, batch: Batch, rows: Tensor) -> tuple[Tensor, Tensor]:
        """x (R, 64) and the current standardised state (R, 6) of the agent ``rows`` (R,) int64."""
        c = self.cfg
        state = torch.cat([batch.hist, batch.vel, batch.acc], dim=-1)  # (A, T, 6) raw, 0 where masked
        mask = batch.hist_mask.to(state.dtype)  # (A, T)
        now = state[:, -1]  # (A, 6) state at the last observed frame
        node = state[rows]  # (R, T, 6)
        run = observed_run(batch.hist_mask[rows])  # (R, T)
        rel_pos = torch.zeros_like(now[rows])  # (R, 6)
        rel_pos[:, :2] = now[rows, :2]
        x_st = (node - rel_pos[:, None]) / self._std("ped", state.device) * run[..., None]  # (R, T, 6)
        h_hist = self.dropout(last_hidden(self.history, x_st, run))  # (R, history_dim)

        if self.edge_types:
            allowed = self.interaction_mask(batch)[rows]  # (R, A)
            last = batch.hist[:, -1]  # (A, 2)
            dist = torch.cdist(last[rows], last)  # (R, A)
            is_ego = batch.cls == EGO_CLASS  # (A,)
            masked_state = state * mask[..., None]  # (A, T, 6)
            encoded = []
            for kind in self.edge_types:  # at most 2 edge types
                radius = c.ego_radius_m if kind == "ego" else c.ped_radius_m
                of_kind = is_ego if kind == "ego" else ~is_ego  # (A,)
                w = (allowed & of_kind[None] & (dist <= radius)).to(state.dtype)  # (R, A) edges
                # sum_j w_ij m_jt (s_jt - now_i) / std: neighbour states relative to the node's current state
                summed = torch.einsum("ra,atd->rtd", w, masked_state)  # (R, T, 6) sum_j w_ij m_jt s_jt
                summed = summed - (w @ mask)[..., None] * now[rows][:, None]  # (R, T, 6) minus sum_j w_ij m_jt now_i
                summed = summed / self._std(kind, state.device) * run[..., None]  # (R, T, 6)
                enc = last_hidden(self.edges[kind], torch.cat([summed, x_st], dim=-1), run)  # (R, edge_dim)
                has_edge = (w.sum(1) > 0).to(state.dtype)[:, None]  # (R, 1) released edge mask, clamped to 1
                encoded.append(self.dropout(enc) * has_edge)
            influence = self.dropout(self.edge_attention(torch.stack(encoded, dim=1), h_hist))  # (R, edge_dim)
        else:
            influence = h_hist.new_zeros((len(rows), c.edge_dim))  # (R, edge_dim)
        return torch.cat([influence, h_hist], dim=-1), x_st[:, -1]  # (R, 64), (R, 6)

    def _encode_future(self, batch: Batch, rows: Tensor, now_st: Tensor) -> Tensor:
        """y_e (R, 4 * future_dim) of the ground-truth future (training only)."""
        y_st = (batch.fut[rows] - batch.hist[rows, -1:]) / self.cfg.ped_pos_std  # (R, P, 2)
        h_fwd, c_fwd = self.future_h0(now_st), self.future_c0(now_st)  # (R, F) each; the backward direction starts at 0
        h0, c0 = torch.stack([h_fwd, torch.zeros_like(h_fwd)]), torch.stack([c_fwd, torch.zeros_like(c_fwd)])  # (2, R, F)
        _, (h, cell) = self.future(y_st, (h0, c0))  # (2, R, F) each
        return self.dropout(torch.cat([h[0], h[1], cell[0], cell[1]], dim=-1))  # (R, 4F)

    def _log_probs(self, head: nn.Module, h: Tensor, clip: float | None) -> Tensor:
        """(R, K) log-probabilities from zero-mean (and, in training, clipped) logits."""
        logits = float_head(head, h)  # (R, K)
        logits = logits - logits.mean(-1, keepdim=True)
        if clip is not None:
            logits = logits.clamp(-clip, clip)
        return torch.log_softmax(logits, dim=-1)

    # -- decoder ---------------------------------------------------------------------------------
    @staticmethod
    def _velocity_gaussian(raw: Tensor) -> BivariateGaussian:
        """Per-step velocity Gaussian from the 5 decoder outputs (..., 5)."""
        return BivariateGaussian(mu=raw[..., :2], sigma=torch.exp(raw[..., 2:4]), rho=torch.tanh(raw[..., 4]))

    def _decode(self, x: Tensor, now_st: Tensor, layout: "DecoderRows", pred_len: int,
                generator: torch.Generator | None) -> Tensor:
        """Raw per-step outputs (M, P, 5) of the M decoder rows of ``layout`` (agent ``layout.agent[m]``
        of ``x`` (R, 64) / ``now_st`` (R, 6) with latent value ``layout.latent[m]``), feeding back one
        draw of each step's velocity Gaussian.

        The GRUCell(128) over [z, x, a_{t-1}] runs in ``GRURollout`` (its math, with a hand-written
        backward); the input projection of the constant [z, x] part is computed once per agent and
        latent value instead of at every step (z is one-hot, so its projection is a column of the
        weights)."""
        k, x_dim = self.cfg.n_latent, x.shape[-1]
        cell = self.dec_cell
        # under bf16 autocast (``precision``) the rollout's hidden-state products run in bfloat16,
        # everything else of it (state, gates, draws) in float32; autocast is off inside
        mm_dtype = torch.get_autocast_dtype(x.device.type) if torch.is_autocast_enabled(x.device.type) else None
        with torch.autocast(device_type=x.device.type, enabled=False):
            x, now_st = x.float(), now_st.float()
            w_ih = cell.weight_ih
            w0 = self.dec_h0.weight  # (D, K + 64)
            h0 = layout.spread(x @ w0[:, k:].T + self.dec_h0.bias, w0[:, :k].T)  # (M, D) = dec_h0([z, x])
            g_const = layout.spread(x @ w_ih[:, k : k + x_dim].T + cell.bias_ih, w_ih[:, :k].T)  # (M, 3D)
            a0 = layout.spread(self.dec_a0(now_st))  # (M, 2)
            weights = (w_ih[:, k + x_dim :], cell.weight_hh, cell.bias_hh, self.dec_out.weight, self.dec_out.bias)
            m = g_const.shape[0]
            noise = None
            if m > ROLLOUT_CHUNK_ROWS:  # row blocks, the noise drawn as the whole rollout draws it (same stream)
                noise = g_const.new_empty((pred_len, m, 2))  # (P, M, 2)
                for t in range(pred_len):
                    torch.randn((m, 2), generator=generator, out=noise[t])
            outs = []
            for i in range(0, m, ROLLOUT_CHUNK_ROWS):
                rows = slice(i, i + ROLLOUT_CHUNK_ROWS)
                args = (g_const[rows], h0[rows], a0[rows], *weights, pred_len, generator)
                block = None if noise is None else noise[:, rows]
                if torch.is_grad_enabled():
                    outs.append(GRURollout.apply(*args, mm_dtype, block))  # (rows, P, 5)
                else:  # sampling: nothing kept for a backward
                    outs.append(rollout(*args, mm_dtype=mm_dtype, noise=block)[0])
            return outs[0] if len(outs) == 1 else torch.cat(outs)  # (M, P, 5)

    @staticmethod
    def _position_gaussian(raw: Tensor, last: Tensor, dt: float) -> BivariateGaussian:
        """Single-integrator position Gaussian (..., P) from velocity outputs ``raw`` (..., P, 5)
        and last observed positions ``last`` (..., 2)."""
        vel = Trajectron._velocity_gaussian(raw)
        mu = last[..., None, :] + torch.cumsum(vel.mu, dim=-2) * dt  # (..., P, 2)
        sx, sy = vel.sigma[..., 0], vel.sigma[..., 1]  # (..., P)
        var_x = torch.cumsum(sx**2, -1) * dt**2  # (..., P)
        var_y = torch.cumsum(sy**2, -1) * dt**2
        cov = torch.cumsum(vel.rho * sx * sy, -1) * dt**2
        sigma = torch.stack([var_x, var_y], dim=-1).clamp(min=MIN_VARIANCE).sqrt()  # (..., P, 2)
        rho_max = (1.0 - MIN_ONE_MINUS_RHO2) ** 0.5
        rho = (cov / sigma.prod(-1)).clamp(-rho_max, rho_max)  # (..., P)
        return BivariateGaussian(mu=mu, sigma=sigma, rho=rho)

    # -- the interface ---------------------------------------------------------------------------
    def _loss(self, batch: Batch) -> dict[str, Tensor]:
        c = self.cfg
        step = self.schedule_step + 1  # the released annealers are stepped before each loss
        clip = self.z_logit_clip(step) if self.training else None
        kl_weight = self.kl_weight(step)
        rows = torch.nonzero(batch.is_target).flatten()  # (R,)
        if len(rows) == 0:  # nothing to predict: a zero that keeps the graph
            zero = self.dec_out.weight.sum() * 0.0
            return {"loss": zero, "nll": zero.detach(), "kl": zero.detach(), "mi_p": zero.detach(),
                    "kl_weight": torch.tensor(kl_weight)}
        x, now_st = self._encode(batch, rows)  # (R, 64), (R, 6)
        y_e = self._encode_future(batch, rows, now_st)  # (R, 128)
        log_q = self._log_probs(self.q_z_xy, torch.cat([x, y_e], dim=-1), clip)  # (R, K)
        log_p = self._log_probs(self.p_z_x, x, clip)  # (R, K)

        k, n_rows = c.n_latent, len(rows)
        layout = DecoderRows(n_rows, k)  # row r*K + j: agent r with latent value j
        raw = self._decode(x, now_st, layout, batch.pred_len, None)  # (R*K, P, 5)
        raw = raw.view(n_rows, k, batch.pred_len, 5)  # (R, K, P, 5)
        pos = self._position_gaussian(raw, batch.hist[rows, -1][:, None], batch.dt)  # (R, K, P)
        log_n = -pos.nll(batch.fut[rows][:, None])  # (R, K, P)
        log_py = torch.logsumexp(log_q[..., None] + log_n, dim=1).clamp(max=c.log_p_yt_max)  # (R, P)
        fut_mask = batch.fut_mask[rows].to(log_py.dtype)  # (R, P)
        log_lik = (log_py * fut_mask).sum(1).mean()

        q = log_q.exp()  # (R, K)
        kl = (q * (log_q - log_p)).sum(-1).mean()  # batch-mean KL(q || p)
        p = log_p.exp()  # (R, K)
        p_mean = p.mean(0)  # (K,)
        mi_p = -torch.special.xlogy(p_mean, p_mean).sum() + (p * log_p).sum(-1).mean()  # H(mean p) - mean H(p)
        loss = -(log_lik - kl_weight * kl.clamp(min=c.kl_min) + mi_p)
        return {"loss": loss, "nll": -log_lik.detach(), "kl": kl.detach(), "mi_p": mi_p.detach(),
                "kl_weight": torch.tensor(kl_weight)}

    def _sample_state(self, batch: Batch) -> tuple[Tensor, Tensor, Tensor] | None:
        if batch.n_agents == 0:
            return None
        x, now_st = self._encode(batch, torch.arange(batch.n_agents, device=batch.device))  # (A, 64), (A, 6)
        return x, now_st, self._log_probs(self.p_z_x, x, None)  # log_p (A, K)

    def _sample_from(self, batch: Batch, state: tuple[Tensor, Tensor, Tensor] | None, n: int,
                     generator: torch.Generator | None) -> Tensor:
        n_rows, pred_len = batch.n_agents, batch.pred_len
        if state is None:
            return batch.hist.new_zeros((n, 0, pred_len, 2))
        x, now_st, log_p = state
        draws = torch.multinomial(log_p.exp(), n, replacement=True, generator=generator)  # (A, n) z ~ p(z|x)
        layout = DecoderRows(n_rows, self.cfg.n_latent, latent=draws.T)  # row s*A + a: sample s of agent a
        raw = self._decode(x, now_st, layout, pred_len, generator)  # (n*A, P, 5)
        vel = self._velocity_gaussian(raw).sample(generator)  # (n*A, P, 2) the returned draw
        last = batch.hist[:, -1].repeat(n, 1)  # (n*A, 2)
        pos = last[:, None] + torch.cumsum(vel, dim=1) * batch.dt  # (n*A, P, 2)
        return pos.view(n, n_rows, pred_len, 2)
