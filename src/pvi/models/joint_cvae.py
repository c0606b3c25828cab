"""Joint-beta-cVAE (the paper's method, Eq. 2-5 and appendix; the released code
apratimbhattacharyya18/jbcvae): a joint latent space over the agents of a window, factorised
autoregressively over agents.

Per window with agents ordered 1..n (the ego first when ``pv``, then the others in window row
order, i.e. by instance id as strings; the paper notes the factorisation is agnostic to the order):

* x_i: the cVAE observation encoder (Linear(4 -> 32) + LSTM(128), class embedding; ``cvae.CVAE``);
* h_i: the posterior LSTM(128) over agent i's observed VELOCITIES then its future velocities (the
  released code feeds the observed acceleration then the future displacements there);
* s_i: social attention of agent i over EVERY agent j != i of its window allowed by
  ``Predictor.interaction_mask`` (pp / pv), additive with 64 hidden units, keyed on x_i, x_j and
  the relative last observed position p_j - p_i (divided by ``pos_scale_m``); values x_j;
* s^q_i: the same attention (its own weights) over every allowed agent's h_j: every agent's FUTURE
  reaches every agent's posterior, as in the release's ``JointRecog.get_joint_feats``;
* joint prior (Eq. 4) p(z_i | z_<i, X) = N(MLP([x_i, s_i, c^p_i])), with
  c^p_i = sum_{j<i} a^p_ij [x_j, z_j] an additive attention (64 hidden units, keyed as above) over
  the earlier allowed agents; MLP 416 -> 128 -> 64 (mean and log-variance of a 32-d latent);
* joint posterior (Eq. 3) q(z_i | z_<i, X, Y) = N(MLP([h_i, s^q_i, c^q_i])) with
  c^q_i = sum_{j<i} a^q_ij [h_j, z_j] (its own attention, keyed on h_i, h_j and p_j - p_i);
  MLP 416 -> 128 -> 64;
* decoder p(y_i | z_i, x_i): the cVAE decoder on [x_i, z_i], a bivariate Gaussian per step over
  the step's displacement (the paper: conditioning on Z_<=i, X is sufficient; here the other
  agents reach y_i only through z_i, which is how the joint latent space carries the interactions).

Loss (Eq. 5 with the released ``main.py`` reduction; beta = 0.1)::

    loss = mean_{(i,t) in S} -log N(d_it; mu_it, Sigma_it)
           + beta * mean_{i in A} KL(q(z_i | z^q_<i, X, Y) || p(z_i | z^p_<i, X)),
    z^q ~ q (the posterior chain's own draws), z^p ~ p (``prior_chain: release``) or z^p = z^q (``teacher_forced``)

S: the (agent, step) pairs of ``loss_classes`` agents (ego, ped, bike: the ego's future is a
training target, never an input of ``sample``) whose step displacement d_it has both endpoints
observed; A: every agent of the windows; the decoder reads z^q.  ``prior_chain`` (default
``release``, because the method is the released Joint-beta-cVAE: its ``JointBetaCVAE.forward``
calls ``self.prior(x_enc, ...)``, whose ``joint_sample_batched`` draws each z_j from the prior
itself, independently of the posterior's draws):

* ``release``: the training-time prior runs its own chain, each z^p_j drawn (reparameterised) from
  p(z_j | z^p_<j, X), exactly as ``sample`` does, so no future reaches a prior mean.  The KL term
  compares two conditionals given DIFFERENT histories z_<i: a one-sample surrogate, not the ELBO's
  KL(q(Z | X, Y) || p(Z | X)) (which for i > 1 needs the prior at the posterior's z_<i).
* ``teacher_forced``: the prior is evaluated at the posterior's z^q_<i (``prior_given``), the
  chain-rule KL of the ELBO.  Since s^q_i attends over every agent's future, z^q_<i carries y_i
  (and every other future), so the prior of agent i learns to read its own future through the
  earlier latents during training while ``sample`` feeds it prior draws that carry none.

``sample``: z from the prior chain, each step's displacement drawn from its Gaussian and integrated
(``cvae.CVAE``; ``sample_noise: false`` = the means).

The attention weights depend only on the encodings and positions, so they are computed once per
batch for all pairs; only the latent part of the context is filled in slot by slot (the loop runs
over agent slots, vectorised over windows and samples).  Attention includes a learned "nobody" slot
(see ``layers.AdditiveAttention``): the first agent of a window, or one with no allowed neighbour,
gets a zero context.  With ``pp`` and ``pv`` false no information flows between agents and the
model reduces to a cVAE with zero contexts.

Departures (measured effects where known: docs/models.md): as in ``cvae`` (bounded sigma / rho,
velocity inputs of the posterior encoder, class embedding per step, lr decay per step through the
training loop's hook); the social attentions leave agent i out of its own softmax (the release
attends over the window including i, ``social_self: true``; h_i / x_i enter the MLPs directly) and
have the "nobody" slot; the release's chain attention scores [enc_j, p_j - p_i] without a query term, ours add the
query (x_i or h_i); the release masks agents by non-zero encodings, ours by P-P / P-V.

Visual conditioning (Joint-beta-cVAE + {Camera, Lidar}; ``visual: camera | lidar | camera+lidar``):
the target's camera crop (``Batch.camera``) and lidar BEV raster (``Batch.lidar``) each go
through a small VGG-16-like CNN (``layers.SmallVGG``: ``cnn_channels`` blocks of
``cnn_convs_per_block`` 3x3 convs + ReLU and a 2x2 max-pool, one FC to ``visual_dim``; input
resized to ``camera_px`` / ``bev_px``; far smaller than VGG-16 and trained from scratch so that
CPU training is feasible).  The embeddings are concatenated to s_i and s^q_i, so both the prior
and the posterior MLPs are conditioned on them.  Agents that are not targets, have no crop / BEV,
or are out of the camera's view (``in_view`` false: the stored crop is black) get a learned
"missing" embedding per modality (``layers.VisualEncoder``).  The decoder is not conditioned on
them directly (the paper conditions the latent distributions).

``visual_pixels`` (ablation, issue 27; not in the paper): ``keep`` (default) feeds the crops and
BEVs; ``zero`` replaces every crop and BEV by zeros at the model input and keeps the masks, so a
target with a crop / BEV gets the CNN's (learned) embedding of an all-zero image and the others the
"missing" embedding: the model sees exactly which modality is present (the camera's: "in the ego's
field of view") and no pixel.  With ``keep`` minus ``zero`` the camera + lidar gain splits into
vision and that geometry.  ``bev_frame`` (ablation, issue 27): which BEV the run reads, ``ego``
(default: bev.npy, rows along the ego heading at the sweep) or ``north`` (bev_north.npy, world axes,
written with ``render.bev_north``); the model is the same, ``pvi.train.runs.load_visual`` picks
the file, so the heading in the BEV's axes can be told apart from what the BEV shows.

``ego_plan`` (an oracle ablation, issue 27; not in the paper): the ego's FUTURE, which a self-driving
car knows as its own plan, conditions the latents of every other agent: e_i = PlanEncoder (an
LSTM(``plan_dim``) over the ego's future positions relative to agent i's last observed position, divided
by ``pos_scale_m``, and their mask; its last hidden state) is concatenated to s_i and s^q_i like the
visual features; the ego's own row (and a window without an ego) gets a learned "missing" embedding.
It reads the ego rows' ``fut`` and no other agent's, in training and in ``sample`` (needs ``pv``).  It
is an upper bound of what the ego's motion can tell a model (Trajectron++'s release conditions on the
robot's future the same way, ``incl_robot_node``), run beside P-P+P-V to see whether the ego's 0.5 s
of observed motion is what limits the P-V gain.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import ClassVar

import torch
from torch import Tensor, nn

from pvi.data.features import BEV_FILES, MODALITIES
from pvi.models.base import EGO_CLASS, VISUAL_KINDS, Batch
from pvi.models.cvae import CVAE, CVAEConfig
from pvi.models.layers import (
    AdditiveAttention,
    SmallVGG,
    VisualEncoder,
    WindowPadding,
    kl_diag_gaussian,
    mlp,
    relative_last_positions,
    sample_diag_gaussian,
)

REL_DIM = 2  # relative position (x, y) in the attention keys
PRIOR_CHAINS = ("release", "teacher_forced")  # JointCVAEConfig.prior_chain
VISUAL_PIXELS = ("keep", "zero")  # JointCVAEConfig.visual_pixels
RGB = 3  # camera crop channels


@dataclass
class JointCVAEConfig(CVAEConfig):
    beta: float = 0.1  # KL weight (paper: 0.08-0.12 works)
    attn_hidden: int = 64  # hidden units of the social and latent attentions (paper appendix)
    pos_scale_m: float = 10.0  # relative positions are divided by this before the attention keys
    loss_classes: list[str] = field(default_factory=lambda: ["ego", "ped", "bike"])  # the ego's future is trained too
    prior_chain: str = "release"  # training-time prior: release (its own draws z^p_<i) | teacher_forced (the posterior's z^q_<i)
    # visual conditioning (only read when the run's visual is not none)
    visual_dim: int = 32  # embedding per modality (camera, lidar)
    camera_px: int = 32  # camera crops are resized to this input size
    bev_px: int = 32  # lidar BEV rasters are resized to this input size
    visual_pixels: str = "keep"  # keep | zero: crops and BEVs replaced by zeros at the input, masks kept (ablation)
    bev_frame: str = "ego"  # ego | north: the BEV the run's features give (bev.npy | bev_north.npy; pvi.train.runs)
    bev_channels: int | None = None  # channels C of the BEV raster; None: the features' C (pvi.train.runs fills it in)
    cnn_channels: list[int] = field(default_factory=lambda: [16, 32, 32])  # one conv block per entry
    cnn_convs_per_block: int = 1  # 3x3 conv + ReLU layers per block (VGG-16: 2-3)
    chain_query: bool = True  # the chains' attention scores read the query (x_i / h_i); false: the release's fc_e(enc_j) + fc_l(p_j - p_i)
    social_self: bool = False  # the social attentions s_i / s^q_i also attend over agent i itself (the release: over its window including i)
    ego_plan: bool = False  # oracle ablation: the ego's future (its plan) conditions the other agents' latents (needs pv)
    plan_dim: int = 32  # hidden units of the ego plan's LSTM (only read with ego_plan)


@dataclass
class Scene:
    """What the latent chains need of a batch, per window slot (W windows, N slots); X only."""

    pad: WindowPadding
    x: Tensor  # (W, N, H) observation encodings
    rel: Tensor  # (W, N, N, 2) p_j - p_i at the last observed frame, / pos_scale_m
    allowed: Tensor  # (W, N, N) bool: j may inform i (interaction_mask)
    social: Tensor  # (W, N, N) bool: the keys of the social attentions s_i / s^q_i (allowed, with i itself under social_self)
    earlier: Tensor  # (W, N, N) bool: allowed and j < i (the autoregressive order)
    cond: Tensor | None  # (W, N, V) conditioning: the visual features, then the ego plan's embedding; or None
    own: Tensor  # (W, N, H + V) the prior's [s_i, cond]: social attention over every allowed x_j
    w_prior: Tensor  # (W, N, N) prior attention weights over earlier agents (0 elsewhere)


class PlanEncoder(nn.Module):
    """The ego's plan as one agent sees it: LSTM(``hidden``) over (A, P, 3) [relative position x, y,
    mask] -> its last hidden state; rows without a plan (``has`` false) get a learned "missing" vector."""

    def __init__(self, hidden: int) -> None:
        super().__init__()
        self.lstm = nn.LSTM(3, hidden, batch_first=True)
        self.missing = nn.Parameter(torch.zeros(hidden))

    def forward(self, x: Tensor, has: Tensor) -> Tensor:
        """``x`` (A, P, 3), ``has`` (A,) bool -> (A, hidden)."""
        if x.shape[0] == 0:
            return self.missing.expand(0, -1)
        _, (h_n, _) = self.lstm(x)  # (1, A, hidden)
        return torch.where(has[:, None], h_n[-1], self.missing.to(h_n.dtype))


class JointCVAE(CVAE):
    """Joint-beta-cVAE."""

    Config = JointCVAEConfig
    interacts: ClassVar[bool] = True
    visual_kinds = tuple(k for k in VISUAL_KINDS if k != "scene")  # the paper's camera / lidar inputs

    def _build_latents(self) -> None:
        cfg: JointCVAEConfig = self.cfg
        h, lat = cfg.hidden, cfg.latent_dim
        if cfg.prior_chain not in PRIOR_CHAINS:
            raise ValueError(f"models.joint_beta_cvae.prior_chain: {cfg.prior_chain!r} unknown (known: {', '.join(PRIOR_CHAINS)})")
        if cfg.visual_pixels not in VISUAL_PIXELS:
            raise ValueError(f"models.joint_beta_cvae.visual_pixels: {cfg.visual_pixels!r} unknown (known: {', '.join(VISUAL_PIXELS)})")
        if cfg.bev_frame not in BEV_FILES:
            raise ValueError(f"models.joint_beta_cvae.bev_frame: {cfg.bev_frame!r} unknown (known: {', '.join(BEV_FILES)})")
        self.modalities = MODALITIES[self.visual]
        self.visual_dim = cfg.visual_dim * len(self.modalities)  # width of visual_features
        if "lidar" in self.modalities and (cfg.bev_channels is None or cfg.bev_channels < 1):
            raise ValueError(f"models.joint_beta_cvae: visual {self.visual!r} needs bev_channels >= 1 (the BEV raster's C)")
        sizes = {"camera": (RGB, cfg.camera_px), "lidar": (cfg.bev_channels, cfg.bev_px)}
        self.visual_encoders = nn.ModuleDict({
            m: VisualEncoder(SmallVGG(sizes[m][0], sizes[m][1], cfg.cnn_channels, cfg.cnn_convs_per_block, cfg.visual_dim),
                             cfg.visual_dim)
            for m in self.modalities
        })
        self.social = AdditiveAttention(h, h, REL_DIM, cfg.attn_hidden)  # prior: over every allowed x_j
        self.posterior_social = AdditiveAttention(h, h, REL_DIM, cfg.attn_hidden)  # posterior: over every allowed h_j (futures)
        self.prior_attn = AdditiveAttention(h, h, REL_DIM, cfg.attn_hidden, cfg.chain_query)  # prior chain over earlier [x_j, z_j]
        self.posterior_attn = AdditiveAttention(h, h, REL_DIM, cfg.attn_hidden, cfg.chain_query)  # posterior chain over earlier [h_j, z_j]
        if cfg.ego_plan and not self.pv:
            raise ValueError("models.joint_beta_cvae.ego_plan needs pv true (the plan is the ego's future)")
        cond = self.visual_dim + (cfg.plan_dim if cfg.ego_plan else 0)  # width of Scene.cond
        in_dim = h + (h + cond) + (h + lat)  # [x_i or h_i, s_i (+ cond), context over [x_j or h_j, z_j]]: 416
        self.prior = mlp([in_dim, cfg.mlp_hidden, 2 * lat])
        self.posterior = mlp([in_dim, cfg.mlp_hidden, 2 * lat])
        self.plan_encoder = PlanEncoder(cfg.plan_dim) if cfg.ego_plan else None  # built last: other weights' init unchanged

    def visual_features(self, batch: Batch) -> Tensor | None:
        """(A, visual_dim) visual conditioning of each agent; None without a visual input."""
        if not self.modalities:
            return None
        parts = []
        for m in self.modalities:
            x, mask = getattr(batch, m), getattr(batch, f"{m}_mask")
            if x is None or mask is None:
                raise ValueError(f"JointCVAE(visual={self.visual!r}): the batch has no {m} input "
                                 "(train/evaluate need --features, the render stage's folder)")
            if self.cfg.visual_pixels == "zero":  # the ablation: no pixel reaches the model, the mask does
                x = torch.zeros_like(x)
            parts.append(self.visual_encoders[m](x, mask))  # (A, visual_dim)
        return torch.cat(parts, dim=-1)

    def plan_features(self, batch: Batch) -> Tensor | None:
        """(A, plan_dim) the ego's plan as each agent sees it (``ego_plan``; None without): the ego's
        future positions minus the agent's last observed position, / ``pos_scale_m``, 0 where the
        ego's future is masked.  Reads ``fut`` of the ego rows only."""
        if self.plan_encoder is None:
            return None
        window = batch.agent_window()  # (A,)
        is_ego = batch.cls == EGO_CLASS  # (A,)
        ego_rows = torch.nonzero(is_ego, as_tuple=True)[0]  # (E,)
        if ego_rows.numel() and int(torch.bincount(window[ego_rows]).max()) > 1:
            raise ValueError("JointCVAE(ego_plan): a window has more than one ego row")
        ego_of = torch.full((batch.n_windows,), -1, dtype=torch.int64, device=window.device)  # (W,)
        ego_of[window[ego_rows]] = ego_rows
        e = ego_of[window]  # (A,) the ego row of each agent's window, -1: none
        has = (e >= 0) & ~is_ego  # (A,)
        e = e.clamp(min=0)
        m = batch.fut_mask[e] & has[:, None]  # (A, P)
        rel = (batch.fut[e] - batch.hist[:, -1:]) / self.cfg.pos_scale_m  # (A, P, 2)
        rel = torch.where(m[..., None], rel, torch.zeros_like(rel))  # masked (and NaN) entries never read
        return self.plan_encoder(torch.cat([rel, m[..., None].to(rel.dtype)], dim=-1), has & m.any(dim=1))

    # -- the scene -----------------------------------------------------------------------------
    def scene(self, batch: Batch, x_enc: Tensor) -> Scene:
        cfg: JointCVAEConfig = self.cfg
        pad = WindowPadding(batch.window_start, order=(batch.cls != EGO_CLASS).to(torch.int64))  # ego in slot 0
        x = pad.pad(x_enc)  # (W, N, H)
        rel = relative_last_positions(pad.pad(batch.hist[:, -1]) / cfg.pos_scale_m)  # (W, N, N, 2) p_j - p_i
        allowed = pad.pad_pairs(self.interaction_mask(batch))  # (W, N, N) j may inform i
        n = pad.n_slots
        earlier = allowed & torch.ones((n, n), dtype=torch.bool, device=batch.device).tril(-1)  # (W, N, N) j < i
        parts = [f for f in (self.visual_features(batch), self.plan_features(batch)) if f is not None]
        cond = pad.pad(torch.cat(parts, dim=-1)) if parts else None  # (W, N, V)
        social = allowed | torch.diag_embed(pad.valid) if cfg.social_self else allowed  # (W, N, N)
        return Scene(pad=pad, x=x, rel=rel, allowed=allowed, social=social, earlier=earlier, cond=cond,
                     own=self._own(self.social, x, rel, social, cond),
                     w_prior=self.prior_attn.weights(x, x, rel, earlier))

    @staticmethod
    def _own(attn: AdditiveAttention, enc: Tensor, rel: Tensor, allowed: Tensor, cond: Tensor | None) -> Tensor:
        """(W, N, H [+ V]) [attention of each agent over EVERY allowed agent's encoding, conditioning]."""
        parts = [attn(enc, enc, rel, allowed, enc)]  # (W, N, H)
        if cond is not None:
            parts.append(cond)  # (W, N, V)
        return torch.cat(parts, dim=-1)

    @staticmethod
    def chain(head: nn.Module, own: Tensor, w: Tensor, h: Tensor, generator: torch.Generator | None
              ) -> tuple[Tensor, Tensor, Tensor]:
        """Draw z slot by slot: z_k ~ N(head([own_k, sum_{j<k} w_kj [h_j, z_j]])).

        ``own`` (B, N, D), ``w`` (B, N, N) (zero for j >= k), ``h`` (B, N, H) -> z, mu, logvar (B, N, L).
        """
        lat = head[-1].out_features // 2
        if own.shape[1] == 0:  # no agent in any window
            empty = own.new_zeros((own.shape[0], 0, lat))
            return empty, empty, empty
        fixed = torch.cat([own, w @ h], dim=-1)  # (B, N, D + H) the part of the input known upfront
        zs: list[Tensor] = []
        mus: list[Tensor] = []
        logvars: list[Tensor] = []
        for k in range(own.shape[1]):
            if zs:
                cz = (w[:, k, :k, None] * torch.stack(zs, dim=1)).sum(1)  # (B, L) attended earlier latents
            else:
                cz = own.new_zeros((own.shape[0], lat))  # (B, L) nobody earlier
            mu, logvar = head(torch.cat([fixed[:, k], cz], dim=-1)).chunk(2, dim=-1)  # (B, L) each
            zs.append(sample_diag_gaussian(mu, logvar, generator))
            mus.append(mu)
            logvars.append(logvar)
        return torch.stack(zs, 1), torch.stack(mus, 1), torch.stack(logvars, 1)

    # -- latents -------------------------------------------------------------------------------
    def posterior_chain(self, batch: Batch, sc: Scene, generator: torch.Generator | None = None
                        ) -> tuple[Tensor, Tensor, Tensor]:
        """z, mu, logvar (W, N, L) of the joint posterior q(z_i | z_<i, X, Y) (Eq. 3): h_i reads agent
        i's future; s^q_i attends over EVERY allowed agent's h_j (so every agent's future reaches
        every agent's posterior, as in the release); the chain attends over the earlier [h_j, z_j]."""
        own, w_post, h = self.posterior_inputs(batch, sc)
        return self.chain(self.posterior, own, w_post, h, generator)

    def posterior_inputs(self, batch: Batch, sc: Scene) -> tuple[Tensor, Tensor, Tensor]:
        """The posterior chain's [h_i, s^q_i (+ cond)] (W, N, 2H [+ V]), its weights over the earlier
        agents (W, N, N) and its values h (W, N, H)."""
        h = sc.pad.pad(self.encode_posterior(batch))  # (W, N, H)
        own = torch.cat([h, self._own(self.posterior_social, h, sc.rel, sc.social, sc.cond)], dim=-1)
        w_post = self.posterior_attn.weights(h, h, sc.rel, sc.earlier)  # (W, N, N) keyed on the future-seeing encodings
        return own, w_post, h

    def latents_train(self, batch: Batch, x_enc: Tensor) -> tuple[Tensor, Tensor]:
        sc = self.scene(batch, x_enc)
        z, mu_q, logvar_q = self.posterior_chain(batch, sc)  # (W, N, L)
        mu_p, logvar_p = self.training_prior(sc, z)  # (W, N, L) each
        kl = kl_diag_gaussian(mu_q, logvar_q, mu_p, logvar_p)  # (W, N)
        return sc.pad.unpad(z), sc.pad.unpad(kl)

    def training_prior(self, sc: Scene, z_q: Tensor, generator: torch.Generator | None = None) -> tuple[Tensor, Tensor]:
        """Mean and log-variance (W, N, L) of the prior the KL compares the posterior with, per
        ``prior_chain``: ``release`` runs the prior chain on its own (reparameterised) draws, as
        ``sample`` does, and ignores the posterior's latents ``z_q``; ``teacher_forced`` evaluates
        every p(z_i | z_<i, X) at z_q (``prior_given``)."""
        if self.cfg.prior_chain == "teacher_forced":
            return self.prior_given(sc, z_q)
        _, mu, logvar = self.chain(self.prior, self.prior_own(sc), sc.w_prior, sc.x, generator)
        return mu, logvar

    def prior_own(self, sc: Scene) -> Tensor:
        """(W, N, H + H [+ V]) the prior chain's [x_i, s_i (+ cond)]: what it knows of agent i upfront."""
        return torch.cat([sc.x, sc.own], dim=-1)

    def prior_given(self, sc: Scene, z: Tensor) -> tuple[Tensor, Tensor]:
        """Mean and log-variance (W, N, L) of every p(z_i | z_<i, X) for given latents ``z``
        (W, N, L) at once (teacher forcing: the same inputs as ``chain`` builds slot by slot)."""
        ctx = sc.w_prior @ torch.cat([sc.x, z], dim=-1)  # (W, N, H + L) attended [x_j, z_j], j < i
        mu, logvar = self.prior(torch.cat([self.prior_own(sc), ctx], dim=-1)).chunk(2, dim=-1)
        return mu, logvar

    def prior_state(self, batch: Batch, x_enc: Tensor) -> Scene:
        return self.scene(batch, x_enc)

    def latents_prior(self, prior: Scene, n: int, generator: torch.Generator | None) -> Tensor:
        sc = prior
        w_, n_ = sc.pad.n_windows, sc.pad.n_slots

        def rep(t: Tensor) -> Tensor:  # (W, ...) -> (n * W, ...) sample-major
            return t.unsqueeze(0).expand(n, *t.shape).reshape(n * w_, *t.shape[1:])

        z, _, _ = self.chain(self.prior, rep(self.prior_own(sc)), rep(sc.w_prior), rep(sc.x), generator)  # (n * W, N, L)
        z = z.reshape(n, w_, n_, z.shape[-1])  # (n, W, N, L)
        return z[:, sc.pad.window, sc.pad.slot]  # (n, A, L)
