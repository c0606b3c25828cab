"""Windows from the normalised tables (DESIGN.md, "Normalised data and windows").

For every sequence (sorted by id), the last observed frames ``t`` run from
``first + min_obs - 1`` in steps of ``stride`` while ``t + pred_len <= last`` (first / last: the
sequence's frame range).  A window holds every agent of ``keep_classes`` with a row at ``t``: the
ego first, then the others sorted by instance id as strings (so "12" comes before "3").  Each has
``obs_len`` observed positions (frames ``t-obs_len+1 .. t``) and ``pred_len`` future positions,
masked where absent (never interpolated).  Targets are pedestrians / bicyclists with the whole
future and at least ``min_obs`` contiguous observed steps ending at ``t``.  Windows without a
target are dropped and counted.  The lengths are params in frames (``obs_len``) or in seconds
(``obs_len_s``, turned into frames at the measured step: Euro-PVI's 0.5 s observed + 3 s predicted
are 5 + 30 frames at 10 Hz, 10 + 60 at 20 Hz), see ``ExtractConfig``.

Positions are stored as float32 offsets from a per-window origin (float64: the position at ``t``
of the window's first agent row, the ego when present; see ``pvi.data.windows``), computed in
float64 from the interim tables; an offset float32 cannot hold to ``position_resolution_m`` is an
error naming the agent (ingest's ``max_range_m`` keeps real data far inside that bound).

Clocks: one dataset has one frame step.  ``dt`` is the median of the sequences' measured steps;
a sequence further than ``dt_rel_tolerance`` from it is an error naming the sequences (ingest
already drops them, ``ingest.sequence_dt_tolerance``).  ``clock_tolerance_steps`` is recorded in
the windows: a duration within that fraction of a step of a whole number of steps is that number
(real keyframe periods are 0.499896 s, not 0.5 s).

Bounds (checked on the tables before any grid is allocated): a sequence spanning more than
``max_sequence_frames`` frames, or whose dense arrays would need more than ``max_sequence_mib``, is
dropped with a quarantine row (``summary["sequences_dropped_too_large"]``, the stage writes them to
``<windows>/quarantine.csv``); a dataset frame step outside ``plausible_step_s`` is an error naming
the time-unit setting (``STEP_SETTINGS``), not the window lengths.

Derivative features per protocol (``Windows.feats``, float32 ``(A, obs_len, 2)``, 0 where masked),
see ``pvi.data.tracks``:
  ``vel_leak_free`` / ``acc_leak_free``: backward differences of the observed steps only.
  ``vel_paper`` / ``acc_paper``: ``np.gradient`` over observed + future positions (as the official
  code did on whole tracks), sliced to the observed part: they see the first future frames.
"""
from __future__ import annotations

import logging
import math
from dataclasses import dataclass, replace

import numpy as np
import pandas as pd
from tqdm import tqdm

from pvi.data import interaction
from pvi.data.schema import CLASS_ID, EGO_INSTANCE, TARGET_CLASSES
from pvi.data.tracks import SequenceTracks, backward_derivative, central_derivative, check_agents, iter_sequence_tracks
from pvi.data.windows import Windows
from pvi.metrics.displacement import STEP_TOLERANCE, whole_steps

PROTOCOLS = ("leak_free", "paper")

log = logging.getLogger(__name__)


LENGTHS = ("obs_len", "pred_len", "min_obs", "stride")  # in frames; ``<name>_s``: the same in seconds
# The setting that decides how a dataset's timestamps become seconds (named when the step is implausible).
STEP_SETTINGS = {
    "europvi": "datasets.europvi.timestamp_unit",
    "ethucy": "ingest.ethucy.frame_period_s / frame_period_overrides (seconds per frame id)",
    "nuscenes": "the nuScenes tables' timestamps (microseconds by the format)",
    None: "the timestamps' unit",
}
# Estimated bytes of one sequence's arrays: per grid cell (instances x frames: float64 positions,
# a padded copy, masks) and per agent row and window step (the window arrays, features, copies).
BYTES_PER_GRID_CELL = 40
BYTES_PER_ROW_STEP = 160
MIB = 2**20


@dataclass(frozen=True)
class ExtractConfig:
    """Window settings.  Each of ``LENGTHS`` is given in frames (``obs_len``) or in seconds
    (``obs_len_s``): ``n`` positions ending at ``t`` last ``n * dt`` s, so 0.5 s at 10 Hz is 5, at
    20 Hz 10.  Seconds are turned into frames at the data's measured step by ``at_step`` (a duration
    that is not a whole number of steps within ``clock_tolerance_steps`` is an error naming it)."""

    obs_len: int | None = None  # observed positions incl. t
    pred_len: int | None = None  # future positions
    min_obs: int | None = None  # contiguous observed steps (ending at t) a target needs
    stride: int | None = None  # frames between consecutive windows of a sequence
    keep_classes: tuple[str, ...] = ("ego", "ped", "bike")
    protocols: tuple[str, ...] = PROTOCOLS
    dt_rel_tolerance: float = 0.0  # allowed relative spread of the sequences' dt around their median
    clock_tolerance_steps: float | None = None  # recorded in the windows (None: float noise only)
    position_resolution_m: float = float("inf")  # float32 offsets must hold to this (inf: unchecked)
    obs_len_s: float | None = None  # the lengths in seconds (instead of frames)
    pred_len_s: float | None = None
    min_obs_s: float | None = None
    stride_s: float | None = None
    params_key: str = "extract"  # where the settings come from (for messages)
    max_sequence_frames: float = float("inf")  # a longer frame span (first .. last frame) drops the sequence
    max_sequence_mib: float = float("inf")  # estimated memory of one sequence's dense arrays; more drops it
    plausible_step_s: tuple[float, float] | None = None  # [lo, hi] of a real frame step (None: unchecked)
    step_setting: str = "the timestamps' unit"  # the setting that decides the time unit (for messages)

    def __post_init__(self) -> None:
        for name in LENGTHS:
            frames, secs = getattr(self, name), getattr(self, f"{name}_s")
            if (frames is None) == (secs is None):
                raise ValueError(f"{self.params_key} has {'neither' if frames is None else 'both'} {name!r} (frames) "
                                 f"and {name + '_s'!r} (seconds): give exactly one of {name!r} (frames) and "
                                 f"{name + '_s'!r} (seconds), got {name}={frames}, {name}_s={secs}")
            if frames is not None and int(frames) < 1:
                raise ValueError(f"extract param {name!r} must be >= 1, got {frames}")
            if secs is not None and not (math.isfinite(secs) and secs > 0):
                raise ValueError(f"{self.params_key}.{name}_s must be a positive number of seconds, got {secs}")
        if self.in_frames and self.min_obs > self.obs_len:
            raise ValueError(f"extract param 'min_obs' ({self.min_obs}) exceeds 'obs_len' ({self.obs_len})")
        if self.min_obs_s is not None and self.obs_len_s is not None and self.min_obs_s > self.obs_len_s:
            raise ValueError(f"{self.params_key}: 'min_obs_s' ({self.min_obs_s}) exceeds 'obs_len_s' ({self.obs_len_s})")
        unknown = sorted(set(self.protocols) - set(PROTOCOLS))
        if unknown:
            raise ValueError(f"extract param 'protocols' has unknown entries {unknown} (known: {list(PROTOCOLS)})")
        bad = sorted(set(self.keep_classes) - set(CLASS_ID))
        if bad:
            raise ValueError(f"extract param 'keep_classes' has unknown classes {bad}")

    @property
    def in_frames(self) -> bool:
        """Every length is in frames (``at_step`` has been applied, or none was in seconds)."""
        return all(getattr(self, f"{name}_s") is None for name in LENGTHS)

    def at_step(self, dt: float) -> "ExtractConfig":
        """This config with every length in frames at the frame step ``dt`` (seconds)."""
        tol = STEP_TOLERANCE if self.clock_tolerance_steps is None else self.clock_tolerance_steps
        frames = {}
        for name in LENGTHS:
            secs = getattr(self, f"{name}_s")
            if secs is None:
                continue
            k = whole_steps(secs, dt, tol)
            if k is None:
                n = secs / dt
                lo, hi = max(math.floor(n), 1), max(math.ceil(n), 1)
                raise ValueError(
                    f"{self.params_key}.{name}_s: {secs:g} s is {n:.3f} steps of the data's measured frame step "
                    f"{dt:.6g} s, not a whole number (within extract.clock_tolerance_steps={tol:g}); give "
                    f"{name}_s as a multiple of the step (e.g. {lo * dt:.6g} s or {hi * dt:.6g} s) or {name} "
                    f"in frames")
            frames[name], frames[f"{name}_s"] = k, None
        return replace(self, **frames) if frames else self

    def describe(self, dt: float) -> str:
        """The lengths in frames and seconds at ``dt`` (for the log)."""
        return ", ".join(f"{name} {getattr(self, name)} ({getattr(self, name) * dt:.4g} s)" for name in LENGTHS)

    @classmethod
    def from_params(cls, params: dict, dataset: str) -> "ExtractConfig":
        ex = params["extract"]
        if dataset not in ex:
            raise KeyError(f"params.yaml: no section extract.{dataset}")
        d = ex[dataset]
        key = f"extract.{dataset}"
        lengths = {}
        for name in LENGTHS:
            if name not in d and f"{name}_s" not in d:
                raise KeyError(f"{key}.{name} (frames) or {key}.{name}_s (seconds)")
            if f"{name}_s" in d:
                lengths[f"{name}_s"] = float(d[f"{name}_s"])
            if name in d:
                lengths[name] = int(d[name])
        step = ex.get("plausible_step_s")
        return cls(
            **lengths,
            max_sequence_frames=float(ex.get("max_sequence_frames", float("inf"))),
            max_sequence_mib=float(ex.get("max_sequence_mib", float("inf"))),
            plausible_step_s=None if step is None else (float(step[0]), float(step[1])),
            step_setting=_step_setting(params, dataset),
            keep_classes=tuple(ex.get("keep_classes", ("ego", "ped", "bike"))),
            protocols=tuple(ex.get("protocols", PROTOCOLS)),
            dt_rel_tolerance=float(ex.get("dt_rel_tolerance", 0.0)),
            clock_tolerance_steps=float(ex["clock_tolerance_steps"]),
            position_resolution_m=float(ex["position_resolution_m"]),
            params_key=key,
        )


def _step_setting(params: dict, dataset: str) -> str:
    """The setting deciding the dataset's time unit, with its value where params hold it."""
    name = STEP_SETTINGS.get(dataset, STEP_SETTINGS[None])
    unit = ((params.get("datasets") or {}).get(dataset) or {}).get("timestamp_unit")
    return f"{name} (now {unit!r})" if unit is not None and dataset == "europvi" else name


def _window_frames(n_frames: int, cfg: ExtractConfig) -> np.ndarray:
    """Local frame indices (0 = first frame of the sequence) of the windows' last observed frame."""
    if not cfg.in_frames:
        raise ValueError(f"{cfg.params_key}: lengths in seconds need the data's frame step (ExtractConfig.at_step)")
    return np.arange(cfg.min_obs - 1, n_frames - cfg.pred_len, cfg.stride, dtype=np.int64)


def _run_length_ending_at_end(m: np.ndarray) -> np.ndarray:
    """Number of consecutive True values ending at the last column of ``m (A, L)``."""
    # position of the last False (or -1): run = L - 1 - that
    L = m.shape[1]
    last_false = np.where(~m, np.arange(L), -1).max(axis=1) if L else np.zeros(len(m), np.int64)
    return (L - 1 - last_false).astype(np.int64)


def _sequence_windows(tr: SequenceTracks, cfg: ExtractConfig) -> dict[str, np.ndarray] | None:
    """The windows of one sequence (arrays over agent rows, before dropping targetless windows)."""
    ts = _window_frames(tr.n_frames, cfg)  # (W,)
    if len(tr.instances) == 0 or len(ts) == 0:
        return None
    o, p = cfg.obs_len, cfg.pred_len
    pos = np.pad(tr.pos, ((0, 0), (o - 1, 0), (0, 0)))  # (I, o-1+F, 2): column t+o-1 is frame t
    mask = np.pad(tr.mask, ((0, 0), (o - 1, 0)))  # (I, o-1+F)
    present = tr.mask[:, ts]  # (I, W)
    w_idx, i_idx = np.nonzero(present.T)  # window-major, grid-row order (ego first) within a window
    span = ts[w_idx][:, None] + np.arange(o + p)[None, :]  # (A, o+p) padded columns t-o+1 .. t+p
    full = pos[i_idx[:, None], span]  # (A, o+p, 2)
    full_m = mask[i_idx[:, None], span]  # (A, o+p)
    hist, hist_m = full[:, :o], full_m[:, :o]
    fut, fut_m = full[:, o:], full_m[:, o:]
    cls_names = tr.cls[i_idx]
    is_target = np.isin(cls_names, TARGET_CLASSES) & fut_m.all(axis=1) & (_run_length_ending_at_end(hist_m) >= cfg.min_obs)

    ego_row = np.flatnonzero(tr.instances == EGO_INSTANCE)
    dist = np.full(len(i_idx), np.nan)
    if len(ego_row):
        e = int(ego_row[0])
        ego_at = tr.mask[e, ts]  # (W,)
        ego_xy = tr.pos[e, ts]  # (W, 2)
        ok = ego_at[w_idx]
        dist[ok] = np.hypot(*(hist[ok, -1] - ego_xy[w_idx[ok]]).T)

    feats: dict[str, np.ndarray] = {}
    if "leak_free" in cfg.protocols:
        v = backward_derivative(hist, hist_m, tr.dt)  # (A, o, 2)
        feats["vel_leak_free"] = v
        feats["acc_leak_free"] = backward_derivative(v, hist_m, tr.dt)
    if "paper" in cfg.protocols:
        v = central_derivative(full, full_m, tr.dt)  # (A, o+p, 2)
        feats["vel_paper"] = v[:, :o]
        feats["acc_paper"] = central_derivative(v, full_m, tr.dt)[:, :o]
    return {
        "w": w_idx, "t": ts[w_idx], "instance": tr.instances[i_idx], "cls_name": cls_names,
        "hist": hist, "hist_mask": hist_m, "fut": fut, "fut_mask": fut_m, "is_target": is_target,
        "dist_to_ego": dist, **{f"feat:{k}": v for k, v in feats.items()},
    }  # fmt: skip


def extract_windows(
    sequences: pd.DataFrame, frames: pd.DataFrame, agents: pd.DataFrame, cfg: ExtractConfig, source: str = "agents"
) -> tuple[Windows, dict]:
    """All windows of one dataset and a summary dict (counts, for the log).

    Raises ``ValueError`` naming ``source`` and the field for unknown classes, non-finite
    positions, duplicate frames or sequences without a positive ``dt``; raises if the sequences
    have different ``dt`` (a Windows holds one ``dt``).
    """
    check_agents(agents, sequences, source)
    dts = sequences["dt"].to_numpy(dtype=np.float64)
    if len(dts) == 0:
        raise ValueError("sequences: table is empty, nothing to extract")
    dt = float(np.median(dts))  # the dataset's frame step; each sequence is differentiated at its own dt
    off = np.abs(dts / dt - 1) > cfg.dt_rel_tolerance
    if off.any():
        names = sequences["sequence"].astype(str).to_numpy()[off]
        raise ValueError(
            f"sequences: field 'dt' of {int(off.sum())} sequence(s) differs from the median {dt:.6g} s by more "
            f"than extract.dt_rel_tolerance={cfg.dt_rel_tolerance}: "
            + ", ".join(f"{s!r} ({d:.6g} s)" for s, d in zip(names[:5], dts[off][:5]))
            + ("" if off.sum() <= 5 else ", ...")
            + "; one dataset needs one frame step (ingest.sequence_dt_tolerance drops such sequences)"
        )
    _check_step(dt, cfg)
    cfg = cfg.at_step(dt)  # lengths given in seconds -> frames at the measured step
    log.info("windows at the measured step %.6g s: %s", dt, cfg.describe(dt))
    dropped = _oversized(sequences, frames, agents, cfg, source)
    if dropped:
        gone = {r["record"] for r in dropped}
        for r in dropped:
            log.warning("%s: %s: %s (dropped)", r["file"], r["record"], r["reason"])
        if len(gone) == sequences["sequence"].nunique():
            raise ValueError(f"{source}: every sequence is too large to extract ({len(gone)}); first: "
                             f"{dropped[0]['record']}: {dropped[0]['reason']}")
        sequences = sequences[~sequences["sequence"].isin(gone)]
        frames = frames[~frames["sequence"].isin(gone)]
        agents = agents[~agents["sequence"].isin(gone)]
    ca = interaction.closest_approach(agents)[["sequence", "instance", "closest_approach_m"]]

    parts: list[dict] = []
    win_rows: list[pd.DataFrame] = []
    n_dropped = 0
    n_candidates = 0
    n_seq = sequences["sequence"].nunique()
    for tr in tqdm(iter_sequence_tracks(sequences, frames, agents, list(cfg.keep_classes)), total=n_seq, desc="extract", unit="seq"):
        n_ts = len(_window_frames(tr.n_frames, cfg))
        n_candidates += n_ts
        part = _sequence_windows(tr, cfg)
        if part is None:
            n_dropped += n_ts
            continue
        has_target = np.zeros(n_ts, dtype=bool)
        has_target[part["w"][part["is_target"]]] = True
        n_dropped += n_ts - int(has_target.sum())
        keep = has_target[part["w"]]
        part = {k: v[keep] for k, v in part.items()}
        if not keep.any():
            continue
        _, part["w"] = np.unique(part["w"], return_inverse=True)  # renumber kept windows 0..
        t_local = part["t"][np.r_[0, np.flatnonzero(np.diff(part["w"])) + 1]]  # (W_seq,)
        win_rows.append(pd.DataFrame({
            "sequence": tr.sequence,
            "frame": (t_local + tr.first_frame).astype(np.int64),
            "timestamp": tr.timestamps[t_local],
        }))  # fmt: skip
        part["sequence"] = np.full(len(part["w"]), tr.sequence, dtype=object)
        parts.append(part)

    if not parts:
        raise ValueError(f"{source}: no window has a target (candidates: {n_candidates}); check extract params")
    cat = {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}
    windows = pd.concat(win_rows, ignore_index=True)
    windows.insert(0, "window", np.arange(len(windows), dtype=np.int64))
    windows["sequence"] = windows["sequence"].astype("string")
    counts = np.array([int(p["w"].max()) + 1 for p in parts])  # windows per sequence
    offsets = np.r_[0, np.cumsum(counts)[:-1]]
    gw = np.concatenate([p["w"] + off for p, off in zip(parts, offsets)])  # (A,) global window id
    window_start = np.r_[0, np.cumsum(np.bincount(gw, minlength=len(windows)))].astype(np.int64)

    ag = pd.DataFrame({
        "window": gw.astype(np.int64),
        "sequence": pd.array(cat["sequence"].astype(str), dtype="string"),
        "instance": pd.array(cat["instance"].astype(str), dtype="string"),
        "cls": pd.array(cat["cls_name"].astype(str), dtype="string"),
        "dist_to_ego": cat["dist_to_ego"].astype(np.float64),
    })  # fmt: skip
    ag = ag.merge(ca, on=["sequence", "instance"], how="left", sort=False)
    ag = ag.rename(columns={"closest_approach_m": "closest_approach"}).drop(columns="sequence")
    ag["closest_approach"] = ag["closest_approach"].astype(np.float64)

    origin = cat["hist"][window_start[:-1], -1].astype(np.float64)  # (W, 2): every agent is present at t
    hist, fut = _offsets(cat["hist"], cat["hist_mask"], cat["fut"], cat["fut_mask"], origin, window_start,
                         windows, ag, cfg)
    w = Windows(
        dt=dt,
        hist=hist,
        hist_mask=cat["hist_mask"].astype(bool),
        fut=fut,
        fut_mask=cat["fut_mask"].astype(bool),
        cls=np.array([CLASS_ID[c] for c in cat["cls_name"]], dtype=np.int8),
        is_target=cat["is_target"].astype(bool),
        window_start=window_start,
        windows=windows[["window", "sequence", "frame", "timestamp"]],
        agents=ag[["window", "instance", "cls", "dist_to_ego", "closest_approach"]],
        feats={k.split(":", 1)[1]: cat[k].astype(np.float32) for k in sorted(cat) if k.startswith("feat:")},
        origin=origin,
        clock_tolerance_steps=cfg.clock_tolerance_steps,
    )
    max_abs = max(float(np.abs(hist).max(initial=0.0)), float(np.abs(fut).max(initial=0.0)))
    excluded = agents.loc[~agents["cls"].isin(cfg.keep_classes), "cls"].value_counts().sort_index()
    summary = {
        "n_sequences": int(n_seq),
        "n_windows": int(w.n_windows),
        "n_agent_rows": int(w.n_agents),
        "n_targets": int(w.is_target.sum()),
        "targets_per_class": {c: int(((ag["cls"] == c).to_numpy() & w.is_target).sum()) for c in TARGET_CLASSES},
        "candidate_windows": int(n_candidates),
        "windows_dropped_no_target": int(n_dropped),
        "agent_rows_excluded_by_class": {str(k): int(v) for k, v in excluded.items()},
        "dt": w.dt,
        "dt_range": [float(dts.min()), float(dts.max())],
        "float32_resolution_m": float(np.spacing(np.float32(max_abs))),  # at the largest offset from an origin
        "clock_tolerance_steps": cfg.clock_tolerance_steps,
        "sequences_dropped_too_large": dropped,  # quarantine rows (schema.QUARANTINE columns)
    }
    return w, summary


def _check_step(dt: float, cfg: ExtractConfig) -> None:
    """A ``ValueError`` naming the time-unit setting when the dataset's frame step is implausible for
    trajectory data (a unit read wrong is off by powers of 1000: ms read as us gives 0.0001 s)."""
    if cfg.plausible_step_s is None:
        return
    lo, hi = cfg.plausible_step_s
    if lo <= dt <= hi:
        return
    mid = math.sqrt(lo * hi)
    k = round(math.log(mid / dt, 1000))
    hint = (f"; x {1000.0 ** k:g} ({dt * 1000.0 ** k:.6g} s) would be plausible: the timestamps are likely read "
            f"in the wrong unit" if k and lo <= dt * 1000.0 ** k <= hi else "")
    raise ValueError(
        f"sequences: field 'dt': the dataset's measured frame step {dt:.6g} s is implausible for trajectory data "
        f"(extract.plausible_step_s = [{lo:g}, {hi:g}] s){hint}; check {cfg.step_setting} "
        f"and re-run ingest (not the window lengths: {cfg.params_key})")


def _oversized(sequences: pd.DataFrame, frames: pd.DataFrame, agents: pd.DataFrame, cfg: ExtractConfig,
               source: str) -> list[dict[str, str]]:
    """Quarantine rows of the sequences whose dense arrays would be too large to build: a frame span
    over ``max_sequence_frames`` (one timestamp with an extra digit spans 1e11 frames) or an estimated
    memory over ``max_sequence_mib``.  Computed from the tables alone, before any grid is allocated."""
    if not (math.isfinite(cfg.max_sequence_frames) or math.isfinite(cfg.max_sequence_mib)):
        return []
    both = pd.concat([frames[["sequence", "frame", "timestamp"]], agents[["sequence", "frame", "timestamp"]]],
                     ignore_index=True)
    if both.empty:
        return []
    g = both.groupby("sequence", sort=True)["frame"]
    span = g.agg(["min", "max", "median"])
    kept = agents[agents["cls"].isin(cfg.keep_classes)]
    n_inst = kept.groupby("sequence")["instance"].nunique().reindex(span.index, fill_value=0)
    n_rows = kept.groupby("sequence").size().reindex(span.index, fill_value=0)
    steps = cfg.obs_len + cfg.pred_len
    out = []
    for seq, r in span.iterrows():
        n_f = int(r["max"]) - int(r["min"]) + 1
        mib = (float(n_inst[seq]) * n_f * BYTES_PER_GRID_CELL + float(n_rows[seq]) * steps * BYTES_PER_ROW_STEP) / MIB
        if n_f > cfg.max_sequence_frames:
            rows = both[both["sequence"] == seq]
            far = rows.iloc[int(np.argmax(np.abs(rows["frame"].to_numpy(np.float64) - float(r["median"]))))]
            reason = (f"frame span {n_f} frames ({int(r['min'])} .. {int(r['max'])}) exceeds "
                      f"extract.max_sequence_frames = {cfg.max_sequence_frames:.0f}: frame "
                      f"{int(far['frame'])} (timestamp {int(far['timestamp'])}) is far from the sequence's other "
                      f"frames (median frame {float(r['median']):g}): a timestamp with an extra or missing digit?")
        elif mib > cfg.max_sequence_mib:
            reason = (f"its dense arrays would need ~{mib:.3g} MiB ({int(n_inst[seq])} instances x {n_f} frames, "
                      f"{int(n_rows[seq])} agent rows) > extract.max_sequence_mib = "
                      f"{cfg.max_sequence_mib:g}")
        else:
            continue
        out.append({"file": source, "field": "frame", "record": str(seq), "reason": reason,
                    "action": "dropped_sequence", "severity": "defect"})
    return out


def _offsets(hist: np.ndarray, hist_m: np.ndarray, fut: np.ndarray, fut_m: np.ndarray, origin: np.ndarray,
             window_start: np.ndarray, windows: pd.DataFrame, agents: pd.DataFrame, cfg: ExtractConfig
             ) -> tuple[np.ndarray, np.ndarray]:
    """float32 ``hist`` / ``fut`` relative to their window's ``origin`` (0 where masked); a
    ``ValueError`` naming the agent when float32 cannot hold an offset to ``position_resolution_m``."""
    win_of = np.repeat(np.arange(len(origin)), np.diff(window_start))  # (A,)
    out = []
    for name, pos, m in (("hist", hist, hist_m), ("fut", fut, fut_m)):
        rel = np.where(m[..., None], pos - origin[win_of][:, None], 0.0)  # (A, L, 2) float64
        rel32 = rel.astype(np.float32)
        err = np.abs(rel32.astype(np.float64) - rel).max(axis=(1, 2), initial=0.0)  # (A,)
        if len(err) and err.max() > cfg.position_resolution_m:
            a = int(np.argmax(err))
            w = windows.iloc[int(win_of[a])]
            raise ValueError(
                f"windows: field {name!r}: agent {agents['instance'].iat[a]!r} of sequence {w['sequence']!r} frame "
                f"{w['frame']} is {np.abs(rel[a]).max():.4g} m from its window's origin; float32 would round it by "
                f"{err[a]:.3g} m > extract.position_resolution_m={cfg.position_resolution_m} (an implausible track: "
                f"see ingest.max_range_m)")
        out.append(rel32)
    return out[0], out[1]
