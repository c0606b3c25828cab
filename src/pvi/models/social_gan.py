"""Social-GAN (Gupta et al., CVPR 2018) with the settings of its released models (SGAN-20VP-20).

Generator, per agent i of a window (all agents of the batch at once):

* encoder: Linear(2 -> 16) + LSTM(32) over the observed per-step displacements (metres per data
  step, the protocol's velocity feature times dt: ``input_units: displacement``, the release's);
* pooling module (PoolHiddenNet): for every agent j that may inform i (``interaction_mask``) and
  i itself, the relative last observed position p_j - p_i is embedded (Linear(2 -> 16)),
  concatenated with j's encoding and passed through MLP(48 -> 512 -> 32) (ReLU after both
  layers), then max-pooled over j into a 32-d bottleneck.  With ``pv`` the ego is one of the
  pooled neighbours (its own rows are encoded like every agent's);
* context MLP(64 -> 64 -> 24) (ReLU after both) on [h_i, pool_i], concatenated with 8-d Gaussian
  noise into the decoder's initial hidden state (cell state 0).  Noise is "global" as in the
  released SGAN-20VP-20: one vector per window shared by its agents (``noise_mix_type: agent``
  draws one per agent);
* decoder: LSTM(32) fed Linear(2 -> 16) of the previous step's displacement (the last observed one
  first), Linear(32 -> 2) to the next displacement; positions add them up from the last observed
  position.  No pooling inside the decoder (released ``pool_every_timestep 0``).

Discriminator ("local", released ``d_type local``): Linear(2 -> 16) + LSTM(64) over the observed
displacements followed by the real or generated future displacements of each target agent, then
MLP(64 -> 64 -> 1) to a logit.

Training (``training_step``, called by the training loop per batch; see ``pvi.train.loop``):
``d_steps`` = 2 discriminator updates (BCE with real labels ~ U(0.7, 1.2), fake labels 0), then one
generator update on adversarial BCE (labels ~ U(0.7, 1.2)) + ``l2_weight`` x variety loss, with
the generator's gradient clipped to L2 norm 1.5.  The variety loss is the released best-of-k
(k = 20) on DISPLACEMENTS (the release's ``l2_loss(pred_traj_fake_rel, pred_traj_gt_rel)``, metres
per frame step of its ETH/UCY data, 0.4 s): per window, the minimum over k samples of the summed
squared displacement errors of its target agents divided by their number of future steps, summed
over the windows of the batch.  The displacements are taken over ``variety_step_s`` = 0.4 s, the
release's frame step, whatever the data's (see the departures).  The generator objective, in one
formula::

    L_G = BCE(D(x, y_hat), u) + l2_weight * sum_w min_k (sum_{i in w, t} |s (v_hat^k_it - v_it)|^2) / (T_w)

(u ~ U(0.7, 1.2) smoothed real labels; v the per-step velocities, so s v is the displacement over
s = ``variety_step_s`` (0.4 s; ``null``: the data's own step dt); T_w the number of (target,
future step) pairs of window w); the discriminator minimises BCE(D(x, y), u) + BCE(D(x, y_hat), 0).
Adam for both, generator lr = ``train.lr`` (released 1e-3), discriminator lr ``d_lr`` (1e-3).
``loss(batch)`` returns the generator objective (``loss``, ``variety``, ``g_adv``) without
stepping; ``training_step`` adds ``d_loss`` (the last discriminator step's BCE).

Departures from the released code (agrimgupta92/sgan), all deliberate:

* (not a departure by default) ``input_units: velocity`` feeds the protocol's velocity features
  (m/s) instead of the release's displacements (metres per step) to every sequence layer: the same
  function up to the scale of the first and last layers, so what differs is the initialisation and
  Adam's step.  Measured (docs/models.md, "The released variants, A/B"): Euro-PVI ``sgan_pp``,
  3 seeds, the displacement default plateaus at a 14.5 % lower val Best-of-20 FDE@3s
  (-0.115 m, 95 % t [-0.167, -0.063]) and 2-3x sooner;
* the variety loss is on displacements over the release's 0.4 s frame step, not over the data's
  step: a displacement error over dt is dt x the velocity error, so over the data's own step the
  variety term's weight against the adversarial BCE would scale with dt^2: 1/16 of the release's
  balance at 10 Hz (Euro-PVI), 0.64 at 2 Hz (nuScenes), exactly it on ETH/UCY (0.4 s).  Measured
  (Euro-PVI default data, ``sgan_pp``, seed 0, 300 steps, val Best-of-20 FDE@3s on 256 windows,
  2026-12-18): over the data's 0.1 s step 3.39 m (4.69 / 3.89 / 3.63 / 3.81 / 3.44 / 3.39 at steps
  50..300), worse than constant velocity (1.19); over 0.4 s 1.06 m (3.42 / 3.32 / 2.42 / 1.83 /
  1.32 / 1.06), still falling.  ``variety_step_s: null`` gives the data's step (before issue 9 the
  loss was on velocities, i.e. s = 1 s: 100x / 4x the data-step weight at 10 / 2 Hz);
  missing observed steps leave the encoder state unchanged (``layers.MaskedEncoder``, which also
  puts a ReLU after the input embedding; the release has none) where the release has no gaps;
* the discriminator's last layer has no ReLU (the release's ``make_mlp`` puts one after the logit,
  so its scores cannot go below 0; ``d_logit_relu: true`` restores it);
* every batch is used for the ``d_steps`` discriminator updates and then for the generator update;
  the release spends ``d_steps`` batches on the discriminator and the next one on the generator
  (``alternate_batches: true``: training step s updates the discriminator once when
  s mod (d_steps + 1) < d_steps, else the generator, so a budget of S steps makes S / (d_steps + 1)
  generator updates, as the release's S batches do);
* the losses cover target agents only (pedestrians/bicyclists with a full future); the ego and
  partially observed agents are inputs (and pooled neighbours) but are not supervised;
* label smoothing draws from the seeded torch RNG instead of python's ``random``.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from functools import partial
from typing import Any

import torch
from torch import Tensor, nn
from torch.nn import functional as F

from pvi.models.base import Batch, Predictor
from pvi.models.layers import MaskedEncoder, WindowPadding, float_head, future_velocity, mlp, on_rows, relative_last_positions

VEL_DIM = 2  # per-step input/output: (x, y) displacement or velocity (input_units)
NOISE_MIX_TYPES = ("global", "agent")
INPUT_UNITS = ("velocity", "displacement")


@dataclass
class SocialGANConfig:
    embedding_dim: int = 16  # Linear(2 -> 16) of velocities and relative positions (released)
    encoder_h_dim: int = 32  # generator encoder LSTM (released encoder_h_dim_g)
    decoder_h_dim: int = 32  # generator decoder LSTM (released decoder_h_dim_g)
    mlp_dim: int = 64  # hidden units of the context MLP and of the discriminator's classifier
    bottleneck_dim: int = 32  # pooled social vector
    pool_hidden_dim: int = 512  # hidden layer of the pre-pooling MLP (hard-coded 512 in the release)
    noise_dim: int = 8
    noise_mix_type: str = "global"  # global: one noise vector per window | agent: one per agent
    disc_h_dim: int = 64  # discriminator LSTM (released encoder_h_dim_d)
    best_k: int = 20  # variety loss: best of k generator samples per window
    l2_weight: float = 1.0  # weight of the variety loss (released l2_loss_weight)
    variety_step_s: float | None = 0.4  # displacements of the variety loss over this step (released data: 0.4 s); None: dt
    d_steps: int = 2  # discriminator updates per generator update
    d_lr: float = 1.0e-3  # discriminator Adam lr (the generator uses train.lr)
    g_clip_norm: float = 1.5  # generator gradient clip, L2 norm (released clipping_threshold_g)
    d_clip_norm: float | None = None  # discriminator gradient clip (released: none)
    real_label_min: float = 0.7  # label smoothing: real targets ~ U(min, max)
    real_label_max: float = 1.2
    input_units: str = "displacement"  # encoder / decoder / discriminator sequences: displacement (m per data step, the release's) | velocity (m/s)
    d_logit_relu: bool = False  # a ReLU after the discriminator's logit, as the release's make_mlp (its scores >= 0)
    alternate_batches: bool = False  # true: the release's schedule, d_steps batches update the discriminator once each, the next the generator


class PoolHiddenNet(nn.Module):
    """Social-GAN's pooling module: max over allowed neighbours (and self) of
    MLP([embed(p_j - p_i), h_j]), on the per-window padded layout."""

    def __init__(self, embedding_dim: int, h_dim: int, hidden_dim: int, bottleneck_dim: int) -> None:
        super().__init__()
        self.embed = nn.Linear(2, embedding_dim)
        self.mlp = nn.Sequential(mlp([embedding_dim + h_dim, hidden_dim, bottleneck_dim]), nn.ReLU())

    def forward(self, h: Tensor, rel: Tensor, allowed: Tensor) -> Tensor:
        """``h`` (W, N, H) encodings, ``rel`` (W, N, N, 2) p_j - p_i, ``allowed`` (W, N, N) bool
        with the diagonal of real slots set -> (W, N, B)."""
        h_j = h[:, None].expand(-1, h.shape[1], -1, -1)  # (W, N, N, H) [w, i, j] = h_j
        feat = on_rows(partial(pair_mlp, self), (rel, h_j), allowed, float("-inf"))  # (W, N, N, B) the allowed pairs' only
        return feat.amax(dim=2).clamp(min=0.0)  # (W, N, B); empty padding slots -inf -> 0


def pair_mlp(net: nn.Module, rel: Tensor, h_j: Tensor) -> Tensor:
    """(R, 2) p_j - p_i, (R, H) h_j -> (R, B) ``net.mlp([net.embed(p_j - p_i), h_j])``: the pair
    features of Social-GAN's pooling and SoPhie's social attention."""
    return net.mlp(torch.cat([net.embed(rel), h_j], dim=-1))


class TrajDiscriminator(nn.Module):
    """LSTM over observed + future steps of each agent (in the model's input_units) -> one real/fake logit."""

    def __init__(self, embedding_dim: int, h_dim: int, mlp_dim: int, logit_relu: bool = False) -> None:
        super().__init__()
        self.encoder = MaskedEncoder(VEL_DIM, embedding_dim, h_dim, class_dim=0)
        self.classifier = nn.Sequential(mlp([h_dim, mlp_dim, 1]), nn.ReLU()) if logit_relu else mlp([h_dim, mlp_dim, 1])

    def forward(self, obs_vel: Tensor, obs_mask: Tensor, fut_vel: Tensor) -> Tensor:
        """``obs_vel`` (R, obs_len, 2), ``obs_mask`` (R, obs_len), ``fut_vel`` (R, pred_len, 2) -> (R,)."""
        seq = torch.cat([obs_vel, fut_vel], dim=1)  # (R, obs_len + pred_len, 2)
        mask = torch.cat([obs_mask, obs_mask.new_ones(fut_vel.shape[:2])], dim=1)  # (R, obs_len + pred_len)
        h = self.encoder(seq, mask, torch.zeros(seq.shape[0], dtype=torch.long, device=seq.device))  # (R, H)
        return self.classifier(h)[:, 0]


def lstm_cell(cell: nn.LSTMCell, x: Tensor, h: Tensor, c: Tensor) -> tuple[Tensor, Tensor]:
    """One step of ``cell`` (its weights, ``nn.LSTMCell``'s math): gates [i | f | g | o] = x W_ih^T + b_ih +
    h W_hh^T + b_hh, c' = sigmoid(f) c + sigmoid(i) tanh(g), h' = sigmoid(o) tanh(c').  Returns (h', c').

    The same function written for this CPU: the two products run at the autocast precision (bfloat16
    under ``train.precision: bf16``), the gates and the state in float32, every sigmoid in ONE call over
    the (M, 4H) gates (the g block pre-scaled by 2) and tanh(y) as 2 sigmoid(2y) - 1.  In float32 it is
    ``nn.LSTMCell`` to float rounding (tests/unit/test_models_social_gan.py); under bf16 autocast
    ``nn.LSTMCell`` would run its element-wise part in bfloat16, where this torch build's sigmoid is
    ~10x slower than in float32 and tanh 3-8x slower than sigmoid (docs/performance.md, "LSTM cell").
    Measured (docs/performance.md, "Social-GAN / SoPhie decoder cell"): Social-GAN's Euro-PVI training step
    1.3-2.1x faster; SoPhie's and Social-GAN's on nuScenes (6 decoder steps) no reliable change."""
    hd = h.shape[-1]
    scale = torch.ones(4 * hd, device=x.device)
    scale[2 * hd : 3 * hd] = 2.0  # tanh(g) = 2 sigmoid(2 g) - 1
    gates = (F.linear(x, cell.weight_ih, cell.bias_ih) + F.linear(h, cell.weight_hh, cell.bias_hh)).float()
    i, f, g2, o = torch.sigmoid(gates * scale).chunk(4, dim=1)
    c_new = f * c + i * (2.0 * g2 - 1.0)
    return o * (2.0 * torch.sigmoid(2.0 * c_new) - 1.0), c_new


class SocialGAN(Predictor):
    Config = SocialGANConfig

    def __init__(self, cfg: SocialGANConfig, pp: bool, pv: bool, visual: str = "none") -> None:
        super().__init__(cfg, pp=pp, pv=pv, visual=visual)
        if cfg.noise_mix_type not in NOISE_MIX_TYPES:
            raise ValueError(f"{type(self).__name__}: noise_mix_type {cfg.noise_mix_type!r} unknown "
                             f"(known: {', '.join(NOISE_MIX_TYPES)})")
        if cfg.variety_step_s is not None and not cfg.variety_step_s > 0:
            raise ValueError(f"{type(self).__name__}: variety_step_s must be a positive number of seconds or null "
                             f"(the data's frame step), got {cfg.variety_step_s!r}")
        if cfg.input_units not in INPUT_UNITS:
            raise ValueError(f"{type(self).__name__}: input_units {cfg.input_units!r} unknown (known: {', '.join(INPUT_UNITS)})")
        if cfg.decoder_h_dim <= cfg.noise_dim:
            raise ValueError(f"{type(self).__name__}: decoder_h_dim ({cfg.decoder_h_dim}) must exceed noise_dim ({cfg.noise_dim})")
        self.encoder = MaskedEncoder(VEL_DIM, cfg.embedding_dim, cfg.encoder_h_dim, class_dim=0)
        self.social = self.build_social()
        self.context = nn.Sequential(
            mlp([cfg.encoder_h_dim + self.social_dim(), cfg.mlp_dim, cfg.decoder_h_dim - cfg.noise_dim]), nn.ReLU()
        )
        self.dec_embed = nn.Linear(VEL_DIM, cfg.embedding_dim)
        self.dec_lstm = nn.LSTMCell(cfg.embedding_dim, cfg.decoder_h_dim)
        self.dec_out = nn.Linear(cfg.decoder_h_dim, VEL_DIM)
        self.discriminator = TrajDiscriminator(cfg.embedding_dim, cfg.disc_h_dim, cfg.mlp_dim, cfg.d_logit_relu)

    # -- the social module (SoPhie overrides build_social and social_context) ---------------------
    def build_social(self) -> nn.Module:
        cfg: SocialGANConfig = self.cfg
        return PoolHiddenNet(cfg.embedding_dim, cfg.encoder_h_dim, cfg.pool_hidden_dim, cfg.bottleneck_dim)

    def social_dim(self) -> int:
        """Size of the social (and, in subclasses, physical) context appended to h_i."""
        return self.cfg.bottleneck_dim

    def social_context(self, batch: Batch, h: Tensor) -> Tensor:
        """(A, social_dim) from the encodings ``h`` (A, H) of the batch's agents."""
        wp = WindowPadding(batch.window_start)
        allowed = wp.pad_pairs(self.interaction_mask(batch))  # (W, N, N)
        allowed |= torch.diag_embed(wp.valid)  # self is always pooled (released: p_i - p_i = 0)
        rel = relative_last_positions(wp.pad(batch.hist[:, -1]))  # (W, N, N, 2)
        return wp.unpad(self.social(wp.pad(h), rel, allowed))  # (A, B)

    # -- generator --------------------------------------------------------------------------------
    def unit(self, batch: Batch) -> float:
        """The factor from velocities (m/s) to the model's sequence units: 1, or the data's frame
        step dt (``input_units: displacement``, metres per step as the release reads them)."""
        return batch.dt if self.cfg.input_units == "displacement" else 1.0

    def encode(self, batch: Batch) -> Tensor:
        """(A, decoder_h_dim - noise_dim): the noise-free part of the decoder's initial state."""
        vel = batch.vel * batch.hist_mask[..., None] * self.unit(batch)  # (A, obs_len, 2)
        h = self.encoder(vel, batch.hist_mask, batch.cls)  # (A, H)
        return self.context(torch.cat([h, self.social_context(batch, h)], dim=-1))  # (A, D - Z)

    def noise(self, batch: Batch, n: int, generator: torch.Generator | None = None) -> Tensor:
        """(n, A, noise_dim) standard normal noise, shared by a window's agents when ``global``."""
        cfg: SocialGANConfig = self.cfg
        rows = batch.n_windows if cfg.noise_mix_type == "global" else batch.n_agents
        z = torch.randn((n, rows, cfg.noise_dim), generator=generator, device=batch.device)  # (n, W or A, Z)
        return z[:, batch.agent_window()] if cfg.noise_mix_type == "global" else z  # (n, A, Z)

    def decode(self, batch: Batch, ctx: Tensor, z: Tensor) -> Tensor:
        """Future velocities (n, A, pred_len, 2) from ``ctx`` (A, D - Z) and noise ``z`` (n, A, Z)
        (the decoder runs in the model's units, ``unit``)."""
        n, a = z.shape[:2]
        u = self.unit(batch)
        h = torch.cat([ctx[None].expand(n, -1, -1), z], dim=-1).reshape(n * a, -1)  # (n*A, D)
        c = torch.zeros_like(h)
        v = batch.vel[:, -1][None].expand(n, -1, -1).reshape(n * a, VEL_DIM) * u  # (n*A, 2) last observed
        out = []
        for _ in range(batch.pred_len):
            h, c = lstm_cell(self.dec_lstm, self.dec_embed(v), h, c)
            v = float_head(self.dec_out, h)  # (n*A, 2)
            out.append(v)
        vel = torch.stack(out, dim=1).reshape(n, a, batch.pred_len, VEL_DIM)
        return vel / u

    @staticmethod
    def integrate(batch: Batch, vel: Tensor) -> Tensor:
        """Absolute positions (n, A, pred_len, 2) from future velocities ``vel`` (n, A, pred_len, 2)."""
        return batch.hist[None, :, -1:] + batch.dt * torch.cumsum(vel, dim=2)

    def _sample_state(self, batch: Batch) -> Tensor:
        return self.encode(batch)  # (A, D - Z)

    def _sample_from(self, batch: Batch, state: Tensor, n: int, generator: torch.Generator | None) -> Tensor:
        return self.integrate(batch, self.decode(batch, state, self.noise(batch, n, generator)))

    # -- losses ------------------------------------------------------------------------------------
    def _real_label(self, device: torch.device) -> Tensor:
        cfg: SocialGANConfig = self.cfg
        return torch.empty((), device=device).uniform_(cfg.real_label_min, cfg.real_label_max)

    def _discriminate(self, batch: Batch, fut_vel: Tensor) -> Tensor:
        """(..., T) logits of the target agents with future velocities ``fut_vel`` (..., A, pred_len, 2)
        (several futures of the batch, e.g. real and generated, judged in ONE discriminator call)."""
        tgt, u = batch.is_target, self.unit(batch)
        obs = (batch.vel * batch.hist_mask[..., None] * u)[tgt]  # (T, obs_len, 2)
        fut = (fut_vel * u)[..., tgt, :, :]  # (..., T, pred_len, 2)
        lead = fut.shape[:-3]
        n = math.prod(lead)
        logits = self.discriminator(obs.repeat(n, 1, 1), batch.hist_mask[tgt].repeat(n, 1),
                                    fut.reshape(-1, *fut.shape[-2:]))  # (n * T,)
        return logits.float().reshape(*lead, -1)

    def _loss(self, batch: Batch, ctx: Tensor | None = None) -> dict[str, Tensor]:
        """The generator objective: adversarial BCE of one sample + l2_weight * best-of-k variety.

        The gradient of a minimum over k samples is the gradient of the best sample, so the k
        samples are decoded without gradient, and only the best one of each window (and the last
        one, which the discriminator judges as in the release) is decoded again with gradient:
        the released loss and gradient at a fraction of the cost of k differentiable decodes.
        ``ctx``: ``encode(batch)`` (with its gradient) when the caller has it already."""
        cfg: SocialGANConfig = self.cfg
        ctx = self.encode(batch) if ctx is None else ctx  # (A, D - Z)
        z = self.noise(batch, cfg.best_k)  # (k, A, Z)
        real, real_mask = future_velocity(batch)  # (A, pred_len, 2), (A, pred_len)
        mask = real_mask & batch.is_target[:, None]  # (A, pred_len)
        window = batch.agent_window()  # (A,)
        steps = real.new_zeros(batch.n_windows).index_add_(0, window, mask.sum(-1).to(real.dtype))  # (W,)

        step = batch.dt if cfg.variety_step_s is None else cfg.variety_step_s

        def window_error(vel: Tensor) -> Tensor:  # (m, A, pred_len, 2) -> (m, W) summed squared DISPLACEMENT errors
            err = ((((vel - real) * step) ** 2).sum(-1) * mask).sum(-1)  # (m, A) metres per release step
            return err.new_zeros((vel.shape[0], batch.n_windows)).index_add_(1, window, err)

        with torch.no_grad():
            best = window_error(self.decode(batch, ctx.detach(), z)).argmin(0)  # (W,) best sample per window
        rows = torch.arange(batch.n_agents, device=batch.device)
        vel = self.decode(batch, ctx, torch.stack([z[best[window], rows], z[-1]]))  # (2, A, pred_len, 2)
        has = steps > 0
        variety = (window_error(vel[:1])[0][has] / steps[has]).sum()
        if bool(batch.is_target.any()):
            logits = self._discriminate(batch, vel[1])  # (T,)
            g_adv = F.binary_cross_entropy_with_logits(logits, self._real_label(logits.device).expand_as(logits))
        else:  # nothing to judge: keep the graph so backward still works
            g_adv = vel.sum() * 0.0
        return {"loss": cfg.l2_weight * variety + g_adv, "variety": variety.detach(), "g_adv": g_adv.detach()}

    def discriminator_loss(self, batch: Batch, ctx: Tensor | None = None) -> Tensor:
        """BCE of the discriminator on the real futures and one generated future per target (float32;
        the forward under the model's precision, like ``loss``).  ``ctx``: the generator's
        ``encode`` of the model's inputs of ``batch`` when the caller has it (used detached)."""
        with self.autocast():
            return self._discriminator_loss(batch, ctx).float()

    def _discriminator_loss(self, batch: Batch, ctx: Tensor | None) -> Tensor:
        inp, _ = self.inputs(batch)
        if not bool(inp.is_target.any()):
            return sum(p.sum() * 0.0 for p in self.discriminator.parameters())
        with torch.no_grad():
            ctx = self.encode(inp) if ctx is None else ctx.detach()  # (A, D - Z)
            fake = self.decode(inp, ctx, self.noise(inp, 1))[0]  # (A, pred_len, 2)
        real, _ = future_velocity(inp)  # (A, pred_len, 2)
        s_real, s_fake = self._discriminate(inp, torch.stack([real, fake]))  # (T,), (T,)
        return (F.binary_cross_entropy_with_logits(s_real, self._real_label(s_real.device).expand_as(s_real))
                + F.binary_cross_entropy_with_logits(s_fake, torch.zeros_like(s_fake)))

    # -- training hook (pvi.train.loop) ------------------------------------------------------------
    def generator_parameters(self) -> list[nn.Parameter]:
        return [p for name, p in self.named_parameters() if not name.startswith("discriminator.")]

    def configure_optimizers(self, train_cfg: Any) -> dict[str, torch.optim.Optimizer]:
        """Adam(train.lr) for the generator, Adam(d_lr) for the discriminator.  The clips are this
        model's (``g_clip_norm``, ``d_clip_norm``): a non-null ``train.grad_clip_norm`` is refused
        rather than silently ignored."""
        if train_cfg.grad_clip_norm is not None:
            raise ValueError(
                f"train.grad_clip_norm = {train_cfg.grad_clip_norm}: {type(self).__name__} clips its generator with "
                f"its own g_clip_norm ({self.cfg.g_clip_norm}); set train.grad_clip_norm to null for this run"
            )
        return {
            "generator": torch.optim.Adam(self.generator_parameters(), lr=train_cfg.lr),
            "discriminator": torch.optim.Adam(self.discriminator.parameters(), lr=self.cfg.d_lr),
        }

    def training_step(self, batch: Batch, optimizers: dict[str, torch.optim.Optimizer], step: int) -> dict[str, Tensor]:
        """``d_steps`` discriminator updates, then one generator update, on ``batch`` (with
        ``alternate_batches``: one of the two, by ``step``; the discriminator-only steps return
        ``d_loss`` alone, the training loop averages each term over the steps that returned it).

        The generator's encoding of the batch (``encode``: its encoder LSTM and its social module,
        SoPhie's attention and scene CNN) is computed ONCE, with its gradient: the discriminator's
        updates do not change the generator, so the fakes of every discriminator step (detached)
        and the generator's loss read the same values the three separate encodings gave (bit for
        bit: tests/unit/test_models_social_gan.py)."""
        cfg: SocialGANConfig = self.cfg
        opt_g, opt_d = optimizers["generator"], optimizers["discriminator"]
        if cfg.alternate_batches and step % (cfg.d_steps + 1) < cfg.d_steps:  # this batch: one discriminator update
            return {"d_loss": self._discriminator_step(batch, None, opt_d).detach()}
        inp, _ = self.inputs(batch)
        with self.autocast():
            ctx = self.encode(inp)  # (A, D - Z)
        d_loss = None
        for _ in range(0 if cfg.alternate_batches else cfg.d_steps):
            d_loss = self._discriminator_step(batch, ctx, opt_d)
        terms = self.loss(batch, ctx=ctx)
        gen = self.generator_parameters()
        opt_g.zero_grad(set_to_none=True)
        terms["loss"].backward(inputs=gen)  # the discriminator's gradients are not needed here
        nn.utils.clip_grad_norm_(gen, cfg.g_clip_norm)
        opt_g.step()
        out = {**terms, "loss": terms["loss"].detach()}
        return out if d_loss is None else {**out, "d_loss": d_loss.detach()}

    def _discriminator_step(self, batch: Batch, ctx: Tensor | None, opt_d: torch.optim.Optimizer) -> Tensor:
        """One discriminator update on ``batch`` (``ctx``: the generator's encoding, when at hand); its BCE."""
        d_loss = self.discriminator_loss(batch, ctx)
        opt_d.zero_grad(set_to_none=True)
        d_loss.backward()
        if self.cfg.d_clip_norm is not None:
            nn.utils.clip_grad_norm_(self.discriminator.parameters(), self.cfg.d_clip_norm)
        opt_d.step()
        return d_loss
