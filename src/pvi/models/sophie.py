"""SoPhie (Sadeghian et al., CVPR 2019): a Social-GAN style generator with social attention.

Everything but the social module is ``pvi.models.social_gan.SocialGAN`` (encoder, context MLP,
noise, decoder, local LSTM discriminator, the same GAN losses and best-of-k variety loss, 2
discriminator steps per generator step), at SoPhie's sizes: hidden 64 (encoder, decoder and
discriminator LSTMs), embedding 16, noise 8, bottleneck 32, MLP 64.

Social attention, per agent i: the agents j that may inform i (``interaction_mask``) and i itself
are ordered by their OBSERVED distance to i (i first, then by the mean squared distance over the
observed steps where both are present; ties by row), keeping the ``n_slots`` = 64 nearest (slot 0
is i).  Each slot gets MLP([embed(p_j - p_i), h_j]) (16 + 64 -> 512 -> 32, ReLU after both, p the
last observed positions); the attention weights are softmax(Linear(n_slots * 32 -> n_slots)) of
the concatenated slots, so a weight depends on the slot's rank in the distance order (that is why
the order matters); the context is the weighted sum of the slot features (32-d).

Physical attention over the target's bird's-eye-view raster is not built yet: the raster comes
with the sensors issue.  It will be ``layers.AdditiveAttention`` with query h_i over the cells of a
small CNN's feature map of the target's BEV crop (rel = cell offsets), its 32-d output appended
to the social context (``social_dim`` doubles), and ``visual_kinds`` gains the BEV input.  Until
then only ``visual: none`` is accepted.

Departures from the public re-implementation (coolsunxu/sophie) and the paper:

* neighbours are ordered by distance over the observed steps only; the public code sorted by the
  summed squared distance over observed AND future steps, i.e. the order leaked the ground truth;
* empty slots (windows with fewer than 64 agents, and agents excluded by ``pp``/``pv``) have zero
  features and are masked out of the softmax; the public code padded with zero trajectories that
  took part in the attention;
* attention is computed once from the observation encodings (as in the public code), not at every
  decoder step as in the paper;
* the generator's gradient is clipped to ``g_clip_norm`` (Social-GAN's 1.5; the public code does
  not clip), and the losses are Social-GAN's (see its module for the remaining departures that
  SoPhie shares: velocity inputs/losses, masked encoders, a linear discriminator logit, every
  batch used for both updates, losses on target agents only).
"""
from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor, nn

from pvi.models.base import Batch
from pvi.models.layers import WindowPadding, mlp, relative_last_positions
from pvi.models.social_gan import SocialGAN, SocialGANConfig


@dataclass
class SoPhieConfig(SocialGANConfig):
    encoder_h_dim: int = 64  # SoPhie's hidden 64 (encoder, decoder and discriminator)
    decoder_h_dim: int = 64
    disc_h_dim: int = 64
    n_slots: int = 64  # neighbour slots of the social attention, self included (public code MAX_PEDS)


class SocialAttention(nn.Module):
    """Attention over distance-ordered neighbour slots whose scores depend on the slot rank."""

    def __init__(self, embedding_dim: int, h_dim: int, hidden_dim: int, bottleneck_dim: int, n_slots: int) -> None:
        super().__init__()
        self.n_slots = n_slots
        self.embed = nn.Linear(2, embedding_dim)
        self.mlp = nn.Sequential(mlp([embedding_dim + h_dim, hidden_dim, bottleneck_dim]), nn.ReLU())
        self.score = nn.Linear(n_slots * bottleneck_dim, n_slots)

    def forward(self, h: Tensor, rel: Tensor, valid: Tensor) -> Tensor:
        """``h`` (..., S, H) slot encodings, ``rel`` (..., S, 2) p_j - p_i, ``valid`` (..., S) bool,
        S <= n_slots slots in distance order -> (..., B)."""
        feat = self.mlp(torch.cat([self.embed(rel), h], dim=-1)) * valid[..., None]  # (..., S, B)
        pad = self.n_slots - feat.shape[-2]
        feat = nn.functional.pad(feat, (0, 0, 0, pad))  # (..., n_slots, B) empty slots are zero
        valid = nn.functional.pad(valid, (0, pad), value=False)  # (..., n_slots)
        logits = self.score(feat.flatten(-2))  # (..., n_slots)
        # finite fill: a padding row with no valid slot gets uniform weights over zero features
        # (context 0) instead of a NaN softmax whose backward would poison the score layer
        logits = logits.masked_fill(~valid, torch.finfo(logits.dtype).min)
        weights = torch.softmax(logits, dim=-1)  # (..., n_slots)
        return (weights[..., None] * feat).sum(-2)  # (..., B)


class SoPhie(SocialGAN):
    Config = SoPhieConfig

    def build_social(self) -> nn.Module:
        cfg: SoPhieConfig = self.cfg
        return SocialAttention(cfg.embedding_dim, cfg.encoder_h_dim, cfg.pool_hidden_dim, cfg.bottleneck_dim, cfg.n_slots)

    def neighbour_order(self, batch: Batch, wp: WindowPadding) -> tuple[Tensor, Tensor]:
        """Per query slot i of each window: the slots j (W, N, S) in observed-distance order (i
        first, S = min(N, n_slots)) and whether each is an allowed neighbour or i itself (W, N, S)."""
        allowed = wp.pad_pairs(self.interaction_mask(batch))  # (W, N, N)
        eye = torch.diag_embed(wp.valid)  # (W, N, N)
        allowed = allowed | eye
        pos, mask = wp.pad(batch.hist), wp.pad(batch.hist_mask)  # (W, N, T, 2), (W, N, T)
        both = mask[:, :, None] & mask[:, None, :]  # (W, N, N, T)
        d2 = ((pos[:, None] - pos[:, :, None]) ** 2).sum(-1)  # (W, N, N, T) |p_j - p_i|^2, observed steps only
        dist = (d2 * both).sum(-1) / both.sum(-1).clamp(min=1)  # (W, N, N)
        dist = dist.masked_fill(eye, -1.0).masked_fill(~allowed, float("inf"))
        order = torch.argsort(dist, dim=-1, stable=True)[..., : self.cfg.n_slots]  # (W, N, S)
        return order, allowed.gather(-1, order)

    def social_context(self, batch: Batch, h: Tensor) -> Tensor:
        wp = WindowPadding(batch.window_start)
        order, valid = self.neighbour_order(batch, wp)  # (W, N, S), (W, N, S)
        rel = relative_last_positions(wp.pad(batch.hist[:, -1]))  # (W, N, N, 2)
        rel = rel.gather(2, order[..., None].expand(-1, -1, -1, 2))  # (W, N, S, 2)
        hp = wp.pad(h)  # (W, N, H)
        h_slots = hp[:, None].expand(-1, hp.shape[1], -1, -1).gather(2, order[..., None].expand(-1, -1, -1, hp.shape[-1]))  # (W, N, S, H)
        return wp.unpad(self.social(h_slots, rel, valid))  # (A, B)
