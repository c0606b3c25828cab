"""SoPhie (Sadeghian et al., CVPR 2019): a Social-GAN style generator with social AND physical
attention.

Everything but the attention modules is ``pvi.models.social_gan.SocialGAN`` (encoder, context MLP,
noise, decoder, local LSTM discriminator, the same GAN losses and best-of-k variety loss on
displacements, 2 discriminator steps per generator step), at SoPhie's sizes: hidden 64 (encoder,
decoder and discriminator LSTMs), embedding 16, noise 8, bottleneck 32, MLP 64.  The generator
objective (as Social-GAN's, see its module)::

    L_G = BCE(D(x, y_hat), u) + l2_weight * sum_w min_k (sum_{i in w, t} |s (v_hat^k_it - v_it)|^2) / T_w

(s = ``variety_step_s``, 0.4 s: displacements over the released Social-GAN's frame step, see its module)

with y_hat = G(x, C^so, C^ph, z): the decoder's initial state is MLP([h_i, C^so_i, C^ph_i]) ++ z.

Social attention C^so_i, per agent i: the agents j that may inform i (``interaction_mask``) and i
itself are ordered by their OBSERVED distance to i (i first, then by the mean squared distance over
the observed steps where both are present; ties by row), keeping the ``n_slots`` = 64 nearest
(slot 0 is i).  Each slot gets MLP([embed(p_j - p_i), h_j]) (16 + 64 -> 512 -> 32, ReLU after both,
p the last observed positions); the attention weights are softmax(Linear(n_slots * 32 -> n_slots))
of the concatenated slots, so a weight depends on the slot's rank in the distance order (that is why
the order matters); the context is the weighted sum of the slot features (32-d).

Physical attention C^ph_i (``visual: scene``; the paper: soft attention over VGG features of a
top-view image of the scene): the target's scene raster (``Batch.scene``: the render stage's
north-up ``render.scene`` square around the agent, lidar returns on Euro-PVI, the map's drivable
area on nuScenes, see ``pvi.sensors.scene`` and docs/models.md) -> log(1 + x) -> a small CNN
(``scene_cnn_channels`` VGG blocks of 3x3 conv + ReLU + 2x2 max-pool, trained from scratch; 32 px
-> 8 x 8 cells of 32 features) -> additive soft attention over the L cells queried with h_i and
keyed on each cell's features and its position in the raster (``layers.AdditiveAttention``, with
its learned "nobody" slot) -> the weighted sum of Linear(32 -> 32) cell values (32-d).  Agents
without a raster (the ego, non-targets, targets whose frame had no sweep / no map) get a learned
"missing" context.  With ``visual: none`` the model is the social-only variant (its runs must be
labelled so: the report maps the paper's SoPhie rows to ``visual: scene``).

Departures from the public re-implementation (coolsunxu/sophie) and the paper:

* the scene input is a 20 m raster around each agent from lidar (Euro-PVI) or the map (nuScenes),
  not the dataset's static top-view camera image, through a small CNN trained from scratch instead
  of an ImageNet VGG-19 (CPU budget); the physical attention is queried with the agent's encoding
  (the paper: the decoder state; the public code: an embedding of the agent's absolute image
  position, which is constant here since the raster is centred at the agent);
* neighbours are ordered by distance over the observed steps only; the public code sorted by the
  summed squared distance over observed AND future steps, i.e. the order leaked the ground truth;
* empty slots (windows with fewer than 64 agents, and agents excluded by ``pp``/``pv``) have zero
  features and are masked out of the softmax; the public code padded with zero trajectories that
  took part in the attention;
* attention is computed once from the observation encodings (as in the public code), not at every
  decoder step as in the paper;
* the generator's gradient is clipped to ``g_clip_norm`` (Social-GAN's 1.5; the public code does
  not clip), and the losses are Social-GAN's (see its module for the remaining departures that
  SoPhie shares: masked encoders, a linear discriminator logit, every batch used
  for both updates, losses on target agents only); the discriminator does not see the scene.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from functools import partial

import torch
from torch import Tensor, nn

from pvi.models.base import Batch
from pvi.models.layers import AdditiveAttention, WindowPadding, check_px, conv_blocks, mlp, on_rows, relative_last_positions, resized
from pvi.models.social_gan import SocialGAN, SocialGANConfig, pair_mlp

GRID_DIM = 2  # a cell's (row, col) position in the raster, in [-1, 1]


@dataclass
class SoPhieConfig(SocialGANConfig):
    encoder_h_dim: int = 64  # SoPhie's hidden 64 (encoder, decoder and discriminator)
    decoder_h_dim: int = 64
    disc_h_dim: int = 64
    n_slots: int = 64  # neighbour slots of the social attention, self included (public code MAX_PEDS)
    # physical attention (visual: scene)
    scene_channels: int | None = None  # channels C of the scene raster; None: the features' C (pvi.train.runs fills it in)
    scene_px: int = 32  # scene rasters are resized to this input size
    scene_cnn_channels: list[int] = field(default_factory=lambda: [16, 32])  # one VGG block per entry (32 px -> 8 x 8 cells)
    scene_convs_per_block: int = 1  # 3x3 conv + ReLU layers per block
    physical_attn_hidden: int = 32  # hidden units of the additive physical attention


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
        feat = on_rows(partial(pair_mlp, self), (rel, h), valid, 0.0)  # (..., S, B) the valid slots' only, zero elsewhere
        pad = self.n_slots - feat.shape[-2]
        feat = nn.functional.pad(feat, (0, 0, 0, pad))  # (..., n_slots, B) empty slots are zero
        valid = nn.functional.pad(valid, (0, pad), value=False)  # (..., n_slots)
        logits = self.score(feat.flatten(-2))  # (..., n_slots)
        # finite fill: a padding row with no valid slot gets uniform weights over zero features
        # (context 0) instead of a NaN softmax whose backward would poison the score layer
        logits = logits.masked_fill(~valid, torch.finfo(logits.dtype).min)
        weights = torch.softmax(logits, dim=-1)  # (..., n_slots)
        return (weights[..., None] * feat).sum(-2)  # (..., B)


class PhysicalAttention(nn.Module):
    """Soft attention of each agent (query h_i) over the cells of a small CNN's feature map of its
    scene raster; rows without a raster get a learned "missing" context."""

    def __init__(self, in_channels: int, in_px: int, channels: list[int], convs_per_block: int, h_dim: int,
                 attn_hidden: int, out_dim: int) -> None:
        super().__init__()
        check_px("SoPhie scene CNN", in_px, len(channels))
        self.cnn = conv_blocks(in_channels, channels, convs_per_block)
        side = in_px // 2 ** len(channels)
        feat = channels[-1] if channels else in_channels
        self.attn = AdditiveAttention(h_dim, feat, GRID_DIM, attn_hidden)
        self.value = nn.Linear(feat, out_dim)
        self.missing = nn.Parameter(torch.zeros(out_dim))
        centres = (torch.arange(side, dtype=torch.float32) + 0.5) / side * 2.0 - 1.0  # (side,) in [-1, 1]
        grid = torch.stack(torch.meshgrid(centres, centres, indexing="ij"), dim=-1).reshape(-1, GRID_DIM)  # (L, 2)
        self.register_buffer("grid", grid, persistent=False)
        self.in_px = in_px

    def forward(self, h: Tensor, scene: Tensor, mask: Tensor) -> Tensor:
        """``h`` (A, H) encodings, ``scene`` (A, C, S, S) rasters, ``mask`` (A,) bool -> (A, out_dim)."""
        out = self.missing.expand(h.shape[0], -1)  # (A, D)
        idx = torch.nonzero(mask, as_tuple=True)[0]  # (k,)
        if idx.numel() == 0:
            return out
        x = resized(torch.log1p(scene[idx].clamp(min=0.0)), self.in_px)  # (k, C, P, P) O(1) inputs
        cells = self.cnn(x).flatten(2).transpose(1, 2)  # (k, L, F)
        k, n_cells = cells.shape[:2]
        rel = self.grid.expand(k, 1, n_cells, GRID_DIM)  # (k, 1, L, 2)
        every = torch.ones((k, 1, n_cells), dtype=torch.bool, device=h.device)
        w = self.attn.weights(h[idx, None], cells, rel, every)  # (k, 1, L)
        return out.index_put((idx,), (w @ self.value(cells))[:, 0].to(out.dtype))  # (A, D)


class SoPhie(SocialGAN):
    Config = SoPhieConfig
    visual_kinds = ("none", "scene")  # scene: SoPhie (social + physical attention); none: the social-only variant

    def build_social(self) -> nn.Module:
        cfg: SoPhieConfig = self.cfg
        self.physical = None
        if self.visual == "scene":
            if cfg.scene_channels is None or cfg.scene_channels < 1:
                raise ValueError("models.sophie: visual 'scene' needs scene_channels >= 1 (the scene raster's C)")
            self.physical = PhysicalAttention(cfg.scene_channels, cfg.scene_px, cfg.scene_cnn_channels,
                                              cfg.scene_convs_per_block, cfg.encoder_h_dim, cfg.physical_attn_hidden,
                                              cfg.bottleneck_dim)
        return SocialAttention(cfg.embedding_dim, cfg.encoder_h_dim, cfg.pool_hidden_dim, cfg.bottleneck_dim, cfg.n_slots)

    def social_dim(self) -> int:
        """C^so (bottleneck) ++ C^ph (bottleneck, with the scene input)."""
        return self.cfg.bottleneck_dim * (2 if self.physical is not None else 1)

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
        social = wp.unpad(self.social(h_slots, rel, valid))  # (A, B)
        if self.physical is None:
            return social
        if batch.scene is None or batch.scene_mask is None:
            raise ValueError("SoPhie(visual='scene'): the batch has no scene input "
                             "(train/evaluate need --features, the render stage's folder)")
        return torch.cat([social, self.physical(h, batch.scene, batch.scene_mask)], dim=-1)  # (A, 2B)
