"""cVAE and beta-cVAE: the paper's non-interacting ablations of Joint-beta-cVAE (Eq. 1).

One class, two registry entries: ``cvae`` (the ELBO: KL weight 1 / pred_len against the per-step
mean NLL, ``beta_over_pred_len``) and ``beta_cvae`` (beta = 0.1 in the released units, the paper's
Joint-beta-cVAE value; 0.08-0.12 works).  Per agent i, independently:

* observation encoder x_i = LSTM(128)(Linear(4 -> 32)([v, a]) ++ class embedding) over the observed
  velocity and acceleration features of the protocol (scaled by ``vel_scale_mps`` /
  ``acc_scale_mps2``; masked steps leave the state unchanged);
* conditional prior p(z_i | x_i) = N(mu, diag exp(logvar)) from MLP(128 -> 128 -> 64), latent 32;
* posterior q(z_i | x_i, y_i) from MLP(128 -> 128 -> 64) on a second encoder, LSTM(128) over the
  observed velocities followed by the future velocities (ground truth; training only);
* decoder LSTM(128) on [x_i, z_i] repeated over the horizon -> per step t 5 outputs: a bivariate
  Gaussian N(d_t; mu_t, Sigma_t) over the step's DISPLACEMENT d_t = p_t - p_{t-1} in metres (mean a
  velocity in units of ``vel_scale_mps`` times dt; sigma_x, sigma_y, rho: learned observation
  noise, Lucas et al. 2019), as the released Joint-beta-cVAE (its ``y`` is the per-step
  displacement, its positions ``relative_to_abs`` = last observed position + cumulative sum).

Loss (the released ``main.py`` reduction, so beta is the paper's beta on every dataset)::

    loss = mean_{(i,t) in S} -log N(d_it; mu_it, Sigma_it)  +  w * mean_{i in A} KL(q(z_i | x_i, y_i) || p(z_i | x_i)),
    w = beta (beta_cvae: 0.1), or beta / pred_len with ``beta_over_pred_len`` (cvae: 1 / pred_len, the ELBO)

S: the (agent, step) pairs of agents of ``loss_classes`` whose step has both endpoints observed;
A: every agent of the batch the model sees; z_i drawn from q (reparameterised).  With w = beta the
KL of one agent weighs against the NLL of ONE step, for any ``pred_len`` (30 at 10 Hz, 6 at 2 Hz):
beta = 1 there would be an ELBO weight of 30 on Euro-PVI and 6 on nuScenes (a collapsed posterior),
so cVAE uses w = 1 / pred_len.
Logged terms: ``nll``, ``kl`` (the two means) and ``ade`` (the mean trajectory decoded from the
posterior sample, target agents).

``sample`` (as the release's evaluation): z ~ p(z | x), then every step's displacement is drawn from
its Gaussian and the draws are integrated, so the samples carry the output noise, accumulated over
the horizon (``sample_noise: false`` returns the integrated means per z instead).

Departures from the released code / the paper (measured effects: docs/models.md):
* sigma = ``sigma_min_m`` + softplus(raw) and rho = ``rho_max`` tanh(raw) (the release: exp and
  tanh, unbounded), so the NLL cannot diverge on a degenerate step;
* the posterior encoder reads observed then future velocities (the release: observed
  accelerations then future displacements); the posterior MLP reads the posterior LSTM state
  only; the class embedding (``class_dim``) is concatenated to every encoder step's input (the
  release: Linear(class) merged after the LSTM);
* the paper "alternately optimizes the posterior and the prior"; here (as in the release) both
  are optimised jointly by one gradient step on the loss;
* Adam with an exponential lr decay per step (``lr_decay_per_step``, the paper's 0.9999) through
  the training loop's hook (``configure_optimizers`` / ``training_step``, see ``pvi.train.loop``);
  the paper's lr 3e-3 is ``train.lr`` of the run.

No interactions: the model refuses ``pp`` or ``pv`` true (the ego would only be one more
independent agent), so moving any other agent never changes an agent's prediction.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, ClassVar

import torch
from torch import Tensor, nn

from pvi.data.schema import CLASS_ID
from pvi.models.base import Batch, Predictor, masked_ade
from pvi.models.layers import (
    BIVARIATE_DIM,
    BivariateGaussian,
    MaskedEncoder,
    float_head,
    future_velocity,
    kl_diag_gaussian,
    mlp,
    observation_features,
    sample_diag_gaussian,
)

OBS_FEATURES = 4  # [vx, vy, ax, ay]
VEL_FEATURES = 2  # [vx, vy] of the posterior encoder
POSTERIOR_OBS = ("velocity", "acceleration")  # what the posterior LSTM reads of the observed steps


@dataclass
class CVAEConfig:
    beta: float = 1.0  # KL weight against the per-step mean NLL: 0.1 = beta_cvae (paper: 0.08-0.12)
    beta_over_pred_len: bool = False  # true: the KL weight is beta / pred_len (beta 1: the exact ELBO, cvae)
    latent_dim: int = 32  # z per agent (paper appendix)
    embed_dim: int = 32  # Linear(4 -> 32) input embedding of the encoders
    hidden: int = 128  # encoder, posterior and decoder LSTM units (paper appendix)
    class_dim: int = 8  # class embedding concatenated to every encoder step (0: none)
    mlp_hidden: int = 128  # prior / posterior MLP hidden units (-> 2 * latent_dim)
    vel_scale_mps: float = 2.0  # velocities are divided by this before encoding; decoder velocity unit
    acc_scale_mps2: float = 2.0  # accelerations are divided by this before encoding
    sigma_min_m: float = 0.01  # lower bound of the per-step displacement sigma (m)
    rho_max: float = 0.95  # |rho| bound of the bivariate Gaussian
    sigma_param: str = "softplus"  # sigma = sigma_min_m + softplus(raw) | exp(raw) (release: exp, sigma_min_m 0, rho_max 1)
    posterior_obs: str = "velocity"  # the posterior LSTM's observed part: velocity | acceleration (release)
    class_merge: str = "step"  # class embedding at every encoder step | after: merged after the observation LSTM, none in the posterior's (release)
    loss_classes: list[str] = field(default_factory=lambda: ["ped", "bike"])  # agents whose future NLL is trained
    sample_noise: bool = True  # sample: draw each step's displacement from the decoder's Gaussian (false: its mean per z)
    lr_decay_per_step: float = 0.9999  # exponential lr decay per optimiser step (paper appendix)


class TrajectoryDecoder(nn.Module):
    """LSTM(hidden) on a context repeated over the horizon -> per step a bivariate Gaussian over the
    step's DISPLACEMENT (metres per step), as the released Joint-beta-cVAE decoder; positions are
    the last observed one plus the cumulative displacements (``CVAE.positions``)."""

    def __init__(self, in_dim: int, hidden: int, vel_scale_mps: float, sigma_min_m: float, rho_max: float,
                 sigma_param: str = "softplus") -> None:
        super().__init__()
        self.lstm = nn.LSTM(in_dim, hidden, batch_first=True)
        self.head = nn.Linear(hidden, BIVARIATE_DIM)
        self.vel_scale, self.sigma_min, self.rho_max, self.sigma_param = vel_scale_mps, sigma_min_m, rho_max, sigma_param

    def forward(self, ctx: Tensor, pred_len: int, dt: float) -> BivariateGaussian:
        """``ctx`` (B, in_dim) -> per-step displacement Gaussians, mu (B, pred_len, 2) in metres."""
        out, _ = self.lstm(ctx[:, None].expand(-1, pred_len, -1))  # (B, pred_len, hidden)
        raw = float_head(self.head, out)  # (B, pred_len, 5)
        mu = raw[..., :2] * (self.vel_scale * dt)  # (B, pred_len, 2) a velocity (units of vel_scale) times dt
        return BivariateGaussian.from_raw(raw, mu, self.sigma_min, self.rho_max, self.sigma_param)


class CVAE(Predictor):
    """cVAE / beta-cVAE (independent latents per agent)."""

    Config = CVAEConfig
    interacts: ClassVar[bool] = False  # subclasses that model interactions set True

    def __init__(self, cfg: CVAEConfig, pp: bool, pv: bool, visual: str = "none") -> None:
        super().__init__(cfg, pp=pp, pv=pv, visual=visual)
        name = type(self).__name__
        if not self.interacts and (self.pp or self.pv):
            raise ValueError(f"{name} models no interactions: use pp: false, pv: false (got pp={pp}, pv={pv})")
        unknown = sorted(set(cfg.loss_classes) - set(CLASS_ID))
        if unknown:
            raise ValueError(f"{name}: loss_classes has unknown class(es) {unknown} (known: {sorted(CLASS_ID)})")
        if cfg.posterior_obs not in POSTERIOR_OBS:
            raise ValueError(f"{name}: posterior_obs {cfg.posterior_obs!r} unknown (known: {', '.join(POSTERIOR_OBS)})")
        self.encoder = MaskedEncoder(OBS_FEATURES, cfg.embed_dim, cfg.hidden, cfg.class_dim, cfg.class_merge)  # x_i
        post_class = 0 if cfg.class_merge == "after" else cfg.class_dim  # the release's posterior LSTM has no class input
        self.posterior_encoder = MaskedEncoder(VEL_FEATURES, cfg.embed_dim, cfg.hidden, post_class)  # (x_i, y_i)
        self.decoder = TrajectoryDecoder(cfg.hidden + cfg.latent_dim, cfg.hidden, cfg.vel_scale_mps, cfg.sigma_min_m, cfg.rho_max,
                                         cfg.sigma_param)
        self._build_latents()

    def _build_latents(self) -> None:
        cfg: CVAEConfig = self.cfg
        self.prior = mlp([cfg.hidden, cfg.mlp_hidden, 2 * cfg.latent_dim])
        self.posterior = mlp([cfg.hidden, cfg.mlp_hidden, 2 * cfg.latent_dim])

    # -- encoders ----------------------------------------------------------------------------------
    def encode(self, batch: Batch) -> Tensor:
        """(A, hidden) observation encodings."""
        cfg: CVAEConfig = self.cfg
        x = observation_features(batch, cfg.vel_scale_mps, cfg.acc_scale_mps2)  # (A, obs_len, 4)
        return self.encoder(x, batch.hist_mask, batch.cls)

    def encode_posterior(self, batch: Batch) -> Tensor:
        """(A, hidden) the posterior LSTM over the observed velocities (``posterior_obs`` "acceleration":
        accelerations / ``acc_scale_mps2``, the release's) then the future velocities (reads the future)."""
        cfg: CVAEConfig = self.cfg
        fut_vel, fut_mask = future_velocity(batch)  # (A, pred_len, 2), (A, pred_len)
        if cfg.posterior_obs == "acceleration":
            obs = observation_features(batch, cfg.vel_scale_mps, cfg.acc_scale_mps2)[..., 2:4]  # (A, obs_len, 2) a / acc_scale
        else:
            obs = batch.vel * batch.hist_mask[..., None] / cfg.vel_scale_mps  # (A, obs_len, 2)
        seq = torch.cat([obs, fut_vel / cfg.vel_scale_mps], dim=1)  # (A, obs_len + pred_len, 2)
        mask = torch.cat([batch.hist_mask, fut_mask], dim=1)  # (A, obs_len + pred_len)
        return self.posterior_encoder(seq, mask, batch.cls)

    # -- latents (overridden by the joint model) ---------------------------------------------------
    def latents_train(self, batch: Batch, x_enc: Tensor) -> tuple[Tensor, Tensor]:
        """z (A, latent) drawn from the posterior and KL(q || p) (A,) per agent."""
        q = self.posterior(self.encode_posterior(batch))  # (A, 2L)
        p = self.prior(x_enc)  # (A, 2L)
        mu_q, logvar_q = q.chunk(2, dim=-1)
        mu_p, logvar_p = p.chunk(2, dim=-1)
        z = sample_diag_gaussian(mu_q, logvar_q)  # (A, L)
        return z, kl_diag_gaussian(mu_q, logvar_q, mu_p, logvar_p)

    def prior_state(self, batch: Batch, x_enc: Tensor) -> Any:
        """What the prior's draws need that does not depend on them: mean and log-variance (A, L)."""
        return self.prior(x_enc).chunk(2, dim=-1)

    def latents_prior(self, prior: Any, n: int, generator: torch.Generator | None) -> Tensor:
        """(n, A, latent) z drawn from the prior (``prior``: ``prior_state``)."""
        mu_p, logvar_p = prior  # (A, L) each
        shape = (n, *mu_p.shape)
        return sample_diag_gaussian(mu_p.expand(shape), logvar_p.expand(shape), generator)

    # -- the interface -----------------------------------------------------------------------------
    def decode(self, batch: Batch, x_enc: Tensor, z: Tensor) -> BivariateGaussian:
        """``x_enc`` (A, H), ``z`` (..., A, L) -> Gaussians with mu (..., A, pred_len, 2) relative to the last position."""
        lead = z.shape[:-2]
        ctx = torch.cat([x_enc.expand(*lead, -1, -1), z], dim=-1).reshape(-1, x_enc.shape[-1] + z.shape[-1])  # (B, H + L)
        g = self.decoder(ctx, batch.pred_len, batch.dt)
        shape = (*lead, batch.n_agents, batch.pred_len)
        return BivariateGaussian(g.mu.reshape(*shape, 2), g.sigma.reshape(*shape, 2), g.rho.reshape(shape))

    @staticmethod
    def positions(batch: Batch, disp: Tensor) -> Tensor:
        """Absolute positions (..., A, pred_len, 2) from per-step displacements ``disp`` (same shape):
        the last observed position plus their cumulative sum (the release's ``relative_to_abs``)."""
        return batch.hist[:, -1:] + torch.cumsum(disp, dim=-2)

    def _loss(self, batch: Batch) -> dict[str, Tensor]:
        cfg: CVAEConfig = self.cfg
        x_enc = self.encode(batch)  # (A, H)
        z, kl = self.latents_train(batch, x_enc)  # (A, L), (A,)
        g = self.decode(batch, x_enc, z)  # per-step displacement Gaussians, mu (A, pred_len, 2)
        fut_vel, disp_mask = future_velocity(batch)  # (A, pred_len, 2) m/s, (A, pred_len) both endpoints observed
        disp = fut_vel * batch.dt  # (A, pred_len, 2) ground-truth displacement of each step (m)
        classes = torch.tensor([CLASS_ID[c] for c in cfg.loss_classes], dtype=batch.cls.dtype, device=batch.device)
        agents = torch.isin(batch.cls, classes)  # (A,) agents whose future is trained
        step_mask = disp_mask & agents[:, None]  # (A, pred_len)
        # the released reduction: mean NLL over the (agent, step) pairs, mean KL over the agents, so
        # beta weighs one agent's KL against ONE step's NLL whatever pred_len and the frame rate
        nll = (g.nll(disp) * step_mask).sum() / step_mask.sum().clamp(min=1)  # () masked steps contribute 0
        kl_mean = kl.sum() / max(batch.n_agents, 1)
        ade = masked_ade(self.positions(batch, g.mu), batch).detach()
        return {"loss": nll + self.kl_weight(batch.pred_len) * kl_mean, "nll": nll.detach(), "kl": kl_mean.detach(),
                "ade": ade}

    def kl_weight(self, pred_len: int) -> float:
        """The KL's weight against the per-step mean NLL: ``beta``, or with ``beta_over_pred_len``
        beta / pred_len (beta 1: the ELBO -- the sum of the steps' NLL plus the KL, divided by
        pred_len -- the same objective on every dataset whatever its horizon in steps)."""
        return self.cfg.beta / pred_len if self.cfg.beta_over_pred_len else self.cfg.beta

    def _sample_state(self, batch: Batch) -> tuple[Tensor, Any]:
        x_enc = self.encode(batch)  # (A, H)
        return x_enc, self.prior_state(batch, x_enc)

    def _sample_from(self, batch: Batch, state: tuple[Tensor, Any], n: int, generator: torch.Generator | None) -> Tensor:
        x_enc, prior = state
        z = self.latents_prior(prior, n, generator)  # (n, A, L)
        g = self.decode(batch, x_enc, z)  # mu (n, A, pred_len, 2) per-step displacements
        disp = g.sample(generator) if self.cfg.sample_noise else g.mu  # (n, A, pred_len, 2)
        return self.positions(batch, disp)

    # -- training hook (pvi.train.loop) ------------------------------------------------------------
    def configure_optimizers(self, train_cfg: Any) -> dict[str, torch.optim.Optimizer]:
        """Adam(``train.lr``; the paper uses 3e-3) over all parameters; ``training_step`` decays its
        lr per step and applies ``train.grad_clip_norm``."""
        self._grad_clip_norm = train_cfg.grad_clip_norm
        self._lr_decay = self.cfg.lr_decay_per_step if train_cfg.lr_schedule == "release" else 1.0
        opt = torch.optim.Adam([p for p in self.parameters() if p.requires_grad], lr=train_cfg.lr)
        for group in opt.param_groups:
            group["base_lr"] = train_cfg.lr
        return {"adam": opt}

    def training_step(self, batch: Batch, optimizers: dict[str, torch.optim.Optimizer], step: int) -> dict[str, Tensor]:
        """One Adam step on the ELBO with lr = base_lr * lr_decay_per_step ** step under
        ``train.lr_schedule: release`` (base_lr = train.lr; ``step``: the loop's global batch index,
        so a resumed run continues the same schedule); under ``cosine`` the loop sets base_lr per
        step and the decay is off."""
        opt = optimizers["adam"]
        lr = 0.0
        for group in opt.param_groups:
            group["lr"] = lr = group["base_lr"] * getattr(self, "_lr_decay", self.cfg.lr_decay_per_step)**step
        terms = self.loss(batch)
        opt.zero_grad(set_to_none=True)
        terms["loss"].backward()
        if getattr(self, "_grad_clip_norm", None) is not None:
            nn.utils.clip_grad_norm_(self.parameters(), self._grad_clip_norm)
        opt.step()
        return {**terms, "loss": terms["loss"].detach(), "lr": torch.tensor(lr)}
