"""Constant-velocity baselines (the sanity floor of every table).

* ``cv``: the last observed velocity feature of the protocol (``vel_leak_free``: backward
  difference over observed frames; ``vel_paper``: central difference that already sees the first
  future frame) extrapolated from the last observed position.  Deterministic: the ``n`` samples are
  identical, so Best-of-N does not depend on N and the KDE NLL is the degenerate value
  (see ``pvi.metrics.kde``).
* ``cv_sampled``: the same with per-sample speed and heading noise, a cheap multimodal baseline
  (not a method of the paper).  Speed noise is Gaussian with standard deviation
  ``speed_sigma * max(speed, min_speed_mps)`` (relative above ``min_speed_mps``, absolute below),
  a negative draw is reflected (|s|, the agent keeps the noisy heading); heading noise is Gaussian
  with ``heading_sigma_rad``.  A standing agent's heading is atan2(0, 0) = 0 (+x of the world frame).

Neither has trainable parameters (loss = 0): ``loss`` returns a zero total and the ADE of the deterministic
prediction (``ade``) as a logged term, so the training loop runs uniformly.  Neither models
interactions, so ``pp``/``pv`` change nothing for the targets (``pv=False`` still removes the ego
rows from the inputs, as for every method).
"""
from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from pvi.models.base import Batch, Predictor, masked_ade


@dataclass
class CVConfig:
    """No hyper-parameters."""


@dataclass
class CVSampledConfig:
    speed_sigma: float  # relative speed noise (fraction of the observed speed)
    heading_sigma_rad: float  # heading noise (rad)
    min_speed_mps: float  # below this speed the speed noise is absolute: speed_sigma * min_speed_mps


class ConstantVelocity(Predictor):
    Config = CVConfig

    def predict(self, batch: Batch) -> Tensor:
        """(A, pred_len, 2) the deterministic extrapolation."""
        last = batch.hist[:, -1]  # (A, 2) position at the last observed frame t
        vel = batch.vel[:, -1]  # (A, 2) velocity feature at t
        return last[:, None] + vel[:, None] * self._times(batch)[None, :, None]  # (A, pred_len, 2)

    @staticmethod
    def _times(batch: Batch) -> Tensor:
        """(pred_len,) seconds after t of each future step."""
        return torch.arange(1, batch.pred_len + 1, device=batch.device, dtype=batch.hist.dtype) * batch.dt

    def _loss(self, batch: Batch) -> dict[str, Tensor]:
        return {"loss": torch.zeros((), device=batch.device), "ade": masked_ade(self.predict(batch), batch).detach()}

    def _sample(self, batch: Batch, n: int, generator: torch.Generator | None) -> Tensor:
        return self.predict(batch).unsqueeze(0).expand(n, -1, -1, -1).clone()  # (n, A, pred_len, 2)


class ConstantVelocitySampled(ConstantVelocity):
    Config = CVSampledConfig

    def _sample(self, batch: Batch, n: int, generator: torch.Generator | None) -> Tensor:
        cfg: CVSampledConfig = self.cfg
        last = batch.hist[:, -1]  # (A, 2)
        vel = batch.vel[:, -1]  # (A, 2)
        speed = torch.linalg.vector_norm(vel, dim=-1)  # (A,)
        heading = torch.atan2(vel[:, 1], vel[:, 0])  # (A,)
        eps = torch.randn((2, n, batch.n_agents), generator=generator, device=batch.device, dtype=vel.dtype)  # (2, n, A)
        sigma = cfg.speed_sigma * speed.clamp(min=cfg.min_speed_mps)  # (A,)
        s = (speed + sigma * eps[0]).abs()  # (n, A)
        th = heading + cfg.heading_sigma_rad * eps[1]  # (n, A)
        v = torch.stack([s * torch.cos(th), s * torch.sin(th)], dim=-1)  # (n, A, 2)
        return last[None, :, None] + v[:, :, None] * self._times(batch)[None, None, :, None]  # (n, A, pred_len, 2)
