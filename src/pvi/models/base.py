"""The shared model interface: a typed ``Batch`` of windows and the ``Predictor`` base class.

Every method (constant velocity now; Social-GAN, SoPhie, Trajectron++, cVAE, beta-cVAE,
Joint-beta-cVAE later) is a ``Predictor``:

* ``loss(batch) -> {"loss": total, <term>: value, ...}``: the total to minimise under key ``"loss"``,
  every other key a term the training loop logs (``train/<term>``);
* ``sample(batch, n, generator=None) -> (n, A, pred_len, 2)``: absolute future positions of every
  agent row of the batch, drawn from ``generator`` (a seeded ``torch.Generator``) so evaluation is
  reproducible.  ``sample`` must never read ``batch.fut`` / ``batch.fut_mask`` (the ground truth).

Interaction flags shared by all methods (the paper's P-P / P-V columns):

* ``pv=False``: the ego rows are removed from the inputs before the model sees them
  (``Predictor.inputs``); ``sample`` returns NaN for those rows (they are never targets);
* ``pp=False``: no information may flow between pedestrians/bicyclists; models that pool over
  neighbours use ``Predictor.interaction_mask`` which encodes both flags.

Precision (``Predictor.precision``, from params ``train.precision`` through ``resolve_precision``:
``auto`` is ``bf16`` where the device has native bfloat16 kernels, ``fp32`` elsewhere): ``fp32`` runs every
operation in float32; ``bf16`` runs ``_loss`` and ``_sample`` under ``torch.autocast`` with bfloat16
(matrix products, convolutions and RNN layers in bfloat16, float32 accumulation) while the
weights, the optimiser state, the losses and the returned samples stay float32: each method
casts its distribution heads to float32 before its likelihoods, KL terms and draws.

A batch is flat over agents with per-window offsets ``window_start`` (like Social-GAN's
``seq_start_end``): agents of window ``w`` are rows ``window_start[w]:window_start[w+1]``.
"""
from __future__ import annotations

import dataclasses
import types
import typing
from dataclasses import dataclass
from typing import Any, ClassVar, Iterator, Sequence

import numpy as np
import torch
from torch import Tensor, nn
from tqdm import tqdm

from pvi.data.schema import CLASS_ID, EGO_INSTANCE
from pvi.data.windows import Windows

PROTOCOLS = ("leak_free", "paper")  # DESIGN.md, "Evaluation protocol"
VISUAL_KINDS = ("none", "camera", "lidar", "camera+lidar", "scene")  # scene: SoPhie's top-view raster
EGO_CLASS = CLASS_ID[EGO_INSTANCE]
PRECISIONS = {"fp32": None, "bf16": torch.bfloat16}  # a model's precision -> the autocast dtype (None: off)
AUTO_PRECISION = "auto"  # params train.precision: bf16 where the device has native bfloat16 kernels, else fp32


def check_precision(precision: str, *, allow_auto: bool = False) -> str:
    """``precision`` if it is a key of ``PRECISIONS`` (or ``auto`` where allowed), else a ValueError
    naming params train.precision."""
    if precision not in PRECISIONS and not (allow_auto and precision == AUTO_PRECISION):
        known = [*PRECISIONS, *([AUTO_PRECISION] if allow_auto else [])]
        raise ValueError(f"train.precision: expected one of {', '.join(known)}, got {precision!r}")
    return precision


def native_bf16(device: str | torch.device = "cpu") -> bool:
    """Whether bfloat16 autocast runs on native kernels of ``device``: on CUDA the GPU's bf16 support;
    on the CPU oneDNN's (AVX-512 BF16 or AMX).  Without them oneDNN's bfloat16 LSTM cannot run at all
    (``could not create a primitive descriptor``) and the products are emulated, slower than float32."""
    if torch.device(device).type == "cuda":
        return bool(torch.cuda.is_available() and torch.cuda.is_bf16_supported())
    try:
        return bool(torch.ops.mkldnn._is_mkldnn_bf16_supported())
    except (AttributeError, RuntimeError):  # a torch build without oneDNN
        return False


def resolve_precision(precision: str, device: str | torch.device = "cpu", owner: str = "train.precision") -> str:
    """The precision a model runs at on ``device``: ``auto`` -> ``bf16`` where ``native_bf16``, else
    ``fp32``; ``bf16`` where it is not native -> a ValueError saying what to set instead."""
    check_precision(precision, allow_auto=True)
    if precision == AUTO_PRECISION:
        return "bf16" if native_bf16(device) else "fp32"
    if precision == "bf16" and not native_bf16(device):
        what = "this GPU" if torch.device(device).type == "cuda" else "this CPU (no AVX-512 BF16 or AMX)"
        raise ValueError(f"{owner}: bf16 needs native bfloat16 kernels, which {what} lacks; set train.precision: "
                         f"auto (bf16 where native, fp32 elsewhere) or fp32")
    return precision


def feature_names(protocol: str) -> tuple[str, str]:
    """The Windows.feats keys (velocity, acceleration) of ``protocol``."""
    if protocol not in PROTOCOLS:
        raise ValueError(f"protocol: unknown value {protocol!r} (known: {', '.join(PROTOCOLS)})")
    return f"vel_{protocol}", f"acc_{protocol}"


def window_rows(window_start: np.ndarray, window_ids: np.ndarray) -> np.ndarray:
    """Agent rows of the windows ``window_ids`` (in that order), concatenated: (sum of counts,) int64."""
    window_ids = np.asarray(window_ids, dtype=np.int64)
    starts = np.asarray(window_start[window_ids], dtype=np.int64)  # (B,)
    counts = np.asarray(window_start[window_ids + 1], dtype=np.int64) - starts  # (B,)
    before = np.cumsum(counts) - counts  # (B,) rows of the batch before window i
    return np.arange(int(counts.sum()), dtype=np.int64) + np.repeat(starts - before, counts)


@dataclass
class Batch:
    """Windows as tensors, flat over agents (A rows, W windows)."""

    hist: Tensor  # (A, obs_len, 2) absolute positions, 0 where masked
    hist_mask: Tensor  # (A, obs_len) bool
    fut: Tensor  # (A, pred_len, 2) ground truth; never read by ``sample``
    fut_mask: Tensor  # (A, pred_len) bool
    vel: Tensor  # (A, obs_len, 2) m/s, features of the protocol (0 where masked)
    acc: Tensor  # (A, obs_len, 2) m/s^2
    cls: Tensor  # (A,) int64 index into schema.CLASSES
    is_target: Tensor  # (A,) bool
    window_start: Tensor  # (W+1,) int64
    rows: Tensor  # (A,) int64 row of each agent in the source Windows
    dt: float  # seconds between steps
    # Visual inputs (``pvi.data.features``; only for runs whose ``visual`` is not none, else None):
    camera: Tensor | None = None  # (A, 3, P, P) float32 RGB in [0, 1] of the target's camera crop, 0 where none
    camera_mask: Tensor | None = None  # (A,) bool: the row has a camera crop
    lidar: Tensor | None = None  # (A, C, G, G) float32 lidar BEV raster, 0 where none
    lidar_mask: Tensor | None = None  # (A,) bool: the row has a lidar BEV
    scene: Tensor | None = None  # (A, C, G, G) float32 north-up scene raster (pvi.sensors.scene), 0 where none
    scene_mask: Tensor | None = None  # (A,) bool: the row has a scene raster

    @classmethod
    def from_windows(cls, w: Windows, protocol: str, window_ids: np.ndarray | None = None,
                     visual: Any = None) -> "Batch":
        """The windows ``window_ids`` of ``w`` (all when None), with the velocity/acceleration of
        ``protocol``; ``visual`` (a ``pvi.data.features.VisualFeatures`` view) adds the visual inputs
        of the batch's agent rows."""
        vel_name, acc_name = feature_names(protocol)
        missing = [n for n in (vel_name, acc_name) if n not in w.feats]
        if missing:
            raise ValueError(
                f"windows lack feature(s) {missing} for protocol {protocol!r} (have: {sorted(w.feats)}); "
                f"extract.protocols must include {protocol!r}"
            )
        if window_ids is None:
            window_ids = np.arange(w.n_windows, dtype=np.int64)
        rows = window_rows(w.window_start, window_ids)  # (A,)
        counts = np.diff(w.window_start)[np.asarray(window_ids, dtype=np.int64)]  # (W,)
        start = np.concatenate([[0], np.cumsum(counts)]).astype(np.int64)  # (W+1,)

        def take(arr: np.ndarray, dtype: torch.dtype) -> Tensor:
            return torch.as_tensor(np.ascontiguousarray(arr[rows]), dtype=dtype)

        vis = {} if visual is None else visual.take(w, rows)
        return cls(
            **vis,
            hist=take(w.hist, torch.float32),
            hist_mask=take(w.hist_mask, torch.bool),
            fut=take(w.fut, torch.float32),
            fut_mask=take(w.fut_mask, torch.bool),
            vel=take(w.feats[vel_name], torch.float32),
            acc=take(w.feats[acc_name], torch.float32),
            cls=take(w.cls, torch.int64),
            is_target=take(w.is_target, torch.bool),
            window_start=torch.as_tensor(start),
            rows=torch.as_tensor(rows),
            dt=float(w.dt),
        )

    def to(self, device: torch.device | str) -> "Batch":
        return dataclasses.replace(self, **{
            f.name: getattr(self, f.name).to(device)
            for f in dataclasses.fields(self) if f.name != "dt" and getattr(self, f.name) is not None
        })

    @property
    def n_agents(self) -> int:
        return int(self.cls.shape[0])

    @property
    def n_windows(self) -> int:
        return int(self.window_start.shape[0]) - 1

    @property
    def obs_len(self) -> int:
        return int(self.hist.shape[1])

    @property
    def pred_len(self) -> int:
        return int(self.fut.shape[1])

    @property
    def device(self) -> torch.device:
        return self.hist.device

    def agent_window(self) -> Tensor:
        """(A,) int64 window index of each agent row."""
        counts = torch.diff(self.window_start)  # (W,)
        return torch.repeat_interleave(torch.arange(self.n_windows, device=counts.device), counts)

    def rotated(self, angles: Tensor) -> "Batch":
        """The batch with window w turned by ``angles[w]`` (W,) radians about its origin: positions
        (history, future), velocities and accelerations of every row, the ego's included, so each
        window's scene turns rigidly (distances kept, headings turned).  Masked entries stay 0.
        Raster inputs (camera, lidar, scene) cannot be turned this way: a batch with one is refused."""
        raster = [n for n in ("camera", "lidar", "scene") if getattr(self, n) is not None]
        if raster:
            raise ValueError(f"rotated: the batch has raster inputs {raster}, which a rotation of the coordinates "
                             "would leave unturned")
        a = angles.to(device=self.hist.device, dtype=torch.float32)[self.agent_window()]  # (A,)
        c, s = torch.cos(a)[:, None], torch.sin(a)[:, None]  # (A, 1)

        def turn(x: Tensor) -> Tensor:  # (A, T, 2)
            return torch.stack([c * x[..., 0] - s * x[..., 1], s * x[..., 0] + c * x[..., 1]], dim=-1)

        return dataclasses.replace(self, hist=turn(self.hist), fut=turn(self.fut), vel=turn(self.vel),
                                   acc=turn(self.acc))

    def select_agents(self, keep: Tensor) -> "Batch":
        """The agent rows where ``keep`` (A,) bool is true; windows keep their order (possibly empty)."""
        window = self.agent_window()  # (A,)
        counts = torch.bincount(window[keep], minlength=self.n_windows)  # (W,)
        start = torch.cat([counts.new_zeros(1), torch.cumsum(counts, 0)])  # (W+1,)
        per_agent = {
            f.name: getattr(self, f.name)[keep]
            for f in dataclasses.fields(self)
            if f.name not in ("window_start", "dt") and getattr(self, f.name) is not None
        }
        return dataclasses.replace(self, window_start=start, **per_agent)


def iter_batches(
    w: Windows,
    protocol: str,
    batch_size: int,
    *,
    shuffle: bool = False,
    seed: int | Sequence[int] | None = None,
    desc: str | None = None,
    shard: tuple[int, int] | None = None,
    max_windows: int | None = None,
    visual: Any = None,
) -> Iterator[Batch]:
    """Batches of ``batch_size`` windows (the last one smaller).

    ``max_windows`` keeps only the first ``max_windows`` windows of the (shuffled) order: with
    ``shuffle`` a seeded subsample (``train.windows_per_epoch``).  ``visual``: see ``Batch.from_windows``.

    ``shard=(rank, world_size)`` yields only rank's part of each batch (``numpy.array_split`` of
    the batch's windows into ``world_size`` contiguous parts), so the ranks of a distributed run
    together see exactly the batches of a single process (``pvi.train.distributed``).

    ``shuffle`` permutes the windows with ``numpy.random.default_rng(seed)``; pass e.g.
    ``(seed, epoch)`` so an epoch's order depends only on the params, never on how many epochs ran
    before in this process (a resumed run sees the same order).  ``desc`` shows a tqdm bar.
    """
    if batch_size < 1:
        raise ValueError(f"batch_size must be >= 1, got {batch_size}")
    order = np.arange(w.n_windows, dtype=np.int64)
    if shuffle:
        if seed is None:
            raise ValueError("iter_batches(shuffle=True) needs a seed")
        order = np.random.default_rng(seed).permutation(order)
    if max_windows is not None:
        order = order[:max_windows]
    chunks = [order[i : i + batch_size] for i in range(0, len(order), batch_size)]
    if shard is not None:
        rank, world_size = shard
        chunks = [np.array_split(ids, world_size)[rank] for ids in chunks]
    for ids in tqdm(chunks, desc=desc, disable=desc is None, leave=False):
        yield Batch.from_windows(w, protocol, ids, visual=visual)


def config_from_dict(config_cls: type, values: dict[str, Any] | None, owner: str) -> Any:
    """Build the dataclass ``config_cls`` from a params mapping, raising ValueError naming ``owner``
    on an unknown or missing field or a value of the wrong type (ints are accepted for floats)."""
    values = dict(values or {})
    hints = typing.get_type_hints(config_cls)
    fields = {f.name: f for f in dataclasses.fields(config_cls)}
    unknown = sorted(set(values) - set(fields))
    if unknown:
        raise ValueError(f"{owner}: unknown config field(s) {unknown} (known: {sorted(fields)})")
    required = [
        n for n, f in fields.items()
        if f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING  # type: ignore[misc]
    ]
    missing = [n for n in required if n not in values]
    if missing:
        raise ValueError(f"{owner}: missing config field(s) {missing}")
    out = {}
    for name, value in values.items():
        out[name] = _coerce(value, hints[name], f"{owner}.{name}")
    return config_cls(**out)


def _coerce(value: Any, hint: Any, where: str) -> Any:
    origin, args = typing.get_origin(hint), typing.get_args(hint)
    if origin in (typing.Union, types.UnionType):
        if value is None and type(None) in args:
            return None
        inner = [a for a in args if a is not type(None)]
        return _coerce(value, inner[0], where)
    if origin in (list, tuple):
        if not isinstance(value, (list, tuple)):
            raise ValueError(f"{where}: expected a list, got {value!r}")
        return [_coerce(v, args[0], where) for v in value] if args else list(value)
    if hint is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ValueError(f"{where}: expected a number, got {value!r}")
        return float(value)
    if hint is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ValueError(f"{where}: expected an integer, got {value!r}")
        return value
    if hint is bool:
        if not isinstance(value, bool):
            raise ValueError(f"{where}: expected true/false, got {value!r}")
        return value
    if hint is str and not isinstance(value, str):
        raise ValueError(f"{where}: expected a string, got {value!r}")
    return value


class Predictor(nn.Module):
    """Base of every method.  Subclasses set ``Config`` and implement ``_loss`` and ``_sample``
    (on the batch ``inputs`` returns, i.e. with the ego rows already removed when ``pv`` is false)."""

    Config: ClassVar[type]
    visual_kinds: ClassVar[tuple[str, ...]] = ("none",)  # which visual inputs the method accepts

    def __init__(self, cfg: Any, pp: bool, pv: bool, visual: str = "none") -> None:
        super().__init__()
        name = type(self).__name__
        if visual not in VISUAL_KINDS:
            raise ValueError(f"{name}: unknown visual {visual!r} (known: {', '.join(VISUAL_KINDS)})")
        if visual not in self.visual_kinds:
            raise ValueError(f"{name}: visual {visual!r} not supported (supported: {', '.join(self.visual_kinds)})")
        self.cfg, self.pp, self.pv, self.visual = cfg, bool(pp), bool(pv), visual
        self.precision = "fp32"

    def set_precision(self, precision: str) -> "Predictor":
        """``fp32`` or ``bf16`` (module docstring); returns the model."""
        self.precision = check_precision(precision)
        return self

    def autocast(self) -> torch.autocast:
        """The autocast context of ``precision`` on the model's device (disabled for fp32)."""
        dtype = PRECISIONS[self.precision]
        param = next(self.parameters(), None)
        device = param.device.type if param is not None else "cpu"
        return torch.autocast(device_type=device, dtype=dtype or torch.bfloat16, enabled=dtype is not None)

    # -- what the model may see ------------------------------------------------------------------
    def inputs(self, batch: Batch) -> tuple[Batch, Tensor | None]:
        """The batch the model sees and the kept rows (A,) bool (None when nothing is removed)."""
        if self.pv:
            return batch, None
        keep = batch.cls != EGO_CLASS  # (A,)
        return batch.select_agents(keep), keep

    def interaction_mask(self, batch: Batch) -> Tensor:
        """(A, A) bool: True where agent j (column) may inform agent i (row): same window, j != i,
        and j is the ego (only with ``pv``) or j is another agent (only with ``pp``)."""
        window = batch.agent_window()  # (A,)
        same = window[:, None] == window[None, :]  # (A, A)
        same &= ~torch.eye(batch.n_agents, dtype=torch.bool, device=window.device)
        is_ego = (batch.cls == EGO_CLASS)[None, :]  # (1, A) per column j
        pv, pp = (torch.tensor(flag, device=window.device) for flag in (self.pv, self.pp))
        allowed = torch.where(is_ego, pv, pp)  # (1, A)
        return same & allowed

    # -- the interface ---------------------------------------------------------------------------
    def loss(self, batch: Batch, **state: Any) -> dict[str, Tensor]:
        """``_loss`` of the model's inputs under its precision, float32 terms (``state``: what a
        model's own ``training_step`` computed of the same inputs, passed on to ``_loss``)."""
        inp, _ = self.inputs(batch)
        with self.autocast():
            terms = self._loss(inp, **state)
        if "loss" not in terms:
            raise KeyError(f"{type(self).__name__}._loss must return the total under key 'loss'")
        return {k: v.float() if torch.is_tensor(v) and v.is_floating_point() else v for k, v in terms.items()}

    def sample(self, batch: Batch, n: int, generator: torch.Generator | None = None) -> Tensor:
        """(n, A, pred_len, 2) absolute positions; NaN for rows removed from the inputs."""
        return next(self.sample_chunks(batch, [n], generator))

    def sample_chunks(self, batch: Batch, sizes: Sequence[int], generator: torch.Generator | None = None
                      ) -> Iterator[Tensor]:
        """For each k of ``sizes`` in turn, (k, A, pred_len, 2) samples as ``sample`` returns them,
        drawn from ``generator`` one chunk after the other: the same values as ``sample`` called once
        per size, with the work that does not depend on the draws (``_sample_state``: the
        observation encodings, the social context) done once for the batch."""
        inp, keep = self.inputs(batch)
        with self.autocast():
            state = self._sample_state(inp)
        for n in sizes:
            with self.autocast():
                out = self._sample_from(inp, state, n, generator).float()  # (n, A', pred_len, 2)
            if keep is None:
                yield out
                continue
            full = out.new_full((n, batch.n_agents, batch.pred_len, 2), float("nan"))  # (n, A, pred_len, 2)
            full[:, keep] = out
            yield full

    def warmup_steps(self) -> int:
        """Optimiser steps of this model's own warm-up (annealing ramps of its loss): the training
        loop's plateau rule is not applied before them.  0: none."""
        return 0

    @property
    def n_trainable(self) -> int:
        return sum(p.numel() for p in self.parameters() if p.requires_grad)

    def _loss(self, batch: Batch) -> dict[str, Tensor]:
        raise NotImplementedError

    def _sample(self, batch: Batch, n: int, generator: torch.Generator | None) -> Tensor:
        """(n, A, pred_len, 2) of the model's inputs: a model implements this, or the pair below."""
        raise NotImplementedError

    def _sample_state(self, batch: Batch) -> Any:
        """What ``_sample_from`` needs of ``batch`` that does not depend on the draws (computed once
        per batch by ``sample_chunks``; it must not draw random numbers).  Default: nothing."""
        return None

    def _sample_from(self, batch: Batch, state: Any, n: int, generator: torch.Generator | None) -> Tensor:
        """(n, A, pred_len, 2) draws given ``state = _sample_state(batch)``.  Default: ``_sample``."""
        return self._sample(batch, n, generator)


def masked_ade(pred: Tensor, batch: Batch) -> Tensor:
    """Mean over target agents of the mean L2 error over their observed future steps: () tensor.

    ``pred`` (A, pred_len, 2); 0 when the batch has no target.
    """
    err = torch.linalg.vector_norm(pred - batch.fut, dim=-1)  # (A, pred_len)
    mask = batch.fut_mask & batch.is_target[:, None]  # (A, pred_len)
    per_agent = (err * mask).sum(1) / mask.sum(1).clamp(min=1)  # (A,)
    n_targets = batch.is_target.sum().clamp(min=1)
    return (per_agent * batch.is_target).sum() / n_targets


@torch.no_grad()
def sample_targets(
    model: Predictor,
    w: Windows,
    protocol: str,
    n: int,
    batch_size: int,
    seed: int,
    device: torch.device | str = "cpu",
    desc: str | None = None,
    visual: Any = None,
    max_rows: int | None = None,
) -> np.ndarray:
    """(n, T, pred_len, 2) float64 samples for the T target rows of ``w`` (in row order), drawn
    with a ``torch.Generator`` seeded with ``seed`` and the global torch RNG forked and seeded the
    same way (for models that draw from it), so training RNG streams are untouched.  ``visual``:
    see ``Batch.from_windows``.  ``max_rows``: at most this many (sample, agent) rows per
    ``model.sample`` call; a batch whose n x agents is larger draws its n samples in consecutive
    chunks from the same generator (the KDE pass: 2000 samples x ~75 agents would otherwise stream
    gigabyte-sized decoder temporaries through memory), the batch's encodings computed once for all
    its chunks (``Predictor.sample_chunks``).  None: all n in one call."""
    device = torch.device(device)
    was_training = model.training
    model.eval()
    targets = np.flatnonzero(np.asarray(w.is_target))  # (T,)
    out = np.zeros((n, len(targets), w.pred_len, 2), dtype=np.float64)  # (n, T, pred_len, 2)
    where = np.full(w.n_agents, -1, dtype=np.int64)
    where[targets] = np.arange(len(targets))
    fork_devices = [device] if device.type == "cuda" else []
    with torch.random.fork_rng(devices=fork_devices):
        torch.manual_seed(seed)
        gen = torch.Generator(device=device).manual_seed(seed)
        for batch in iter_batches(w, protocol, batch_size, desc=desc, visual=visual):
            batch = batch.to(device)
            tgt = batch.is_target
            cols = where[batch.rows[tgt].numpy()]
            tgt = tgt.to(device)
            step = n if max_rows is None else max(1, min(n, max_rows // max(batch.n_agents, 1)))
            firsts = range(0, n, step)
            for first, samples in zip(firsts, model.sample_chunks(batch, [min(step, n - f) for f in firsts], gen)):
                out[first : first + samples.shape[0], cols] = samples[:, tgt].double().cpu().numpy()  # (k, A, pred_len, 2)
    model.train(was_training)
    bad = ~np.isfinite(out).all(axis=(0, 2, 3))  # (T,)
    if bad.any():
        raise ValueError(f"{type(model).__name__}.sample returned non-finite positions for {int(bad.sum())} target agents")
    return out
