"""Dataset statistics: the paper's Table 1 row and Fig. 3 measurements, per dataset.

For each dataset: sequences, hours, pedestrian / bicyclist tracks, which sensors exist; the
closest-approach distribution (Fig. 3 left); acceleration against distance (Fig. 3 right) for
pedestrians + bicyclists (grouped as the paper does, key ``ped_bike``) and for the ego; the ego
braking fraction; windows and targets per split.  See ``pvi.data.interaction`` for how
accelerations are approximated.

Departures from the paper: Fig. 3 right shows the maximum acceleration per distance; we report the
mean, median and maximum of per-frame smoothed accelerations per bin (the maximum is sensitive to
annotation noise), and the ratio ``accel_ratio_lt5_vs_12_20`` of mean acceleration within 5 m to
the mean between 12 and 20 m as a single number for "accelerations peak at close approach".
"""
from __future__ import annotations

import logging
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from pvi.data import interaction
from pvi.data.schema import TARGET_CLASSES, atomic_output
from pvi.data.tracks import read_interim
from pvi.data.windows import Windows

log = logging.getLogger(__name__)

DATASETS = ("europvi", "nuscenes", "ethucy")
SECONDS_PER_HOUR = 3600.0
# The near / far distance ranges of the accel_ratio_lt5_vs_12_20 statistic (its name fixes them).
RATIO_NEAR_M = (0.0, 5.0)
RATIO_FAR_M = (12.0, 20.0)
GROUPS = {"ped_bike": TARGET_CLASSES, "ego": ("ego",)}
MODALITIES = ("camera", "lidar")


@dataclass(frozen=True)
class StatsConfig:
    accel_smooth_s: float
    distance_bins_m: tuple[float, ...]
    brake_decel_mps2: float
    brake_radius_m: float
    closest_within_m: tuple[float, ...]
    figure_dpi: int
    json_digits: int
    plausible_step_s: tuple[float, float] | None = None  # extract.plausible_step_s (None: unchecked)
    max_sequence_frames: float = float("inf")  # extract.max_sequence_frames: longer spans left out of the hours

    def __post_init__(self) -> None:
        edges = set(float(b) for b in self.distance_bins_m)
        need = {*RATIO_NEAR_M, *RATIO_FAR_M}
        if not need <= edges:
            raise ValueError(f"params stats.distance_bins_m must include the edges {sorted(need)}, got {list(self.distance_bins_m)}")

    @classmethod
    def from_params(cls, params: dict) -> "StatsConfig":
        s = params["stats"]
        return cls(
            accel_smooth_s=float(s["accel_smooth_s"]),
            distance_bins_m=tuple(float(b) for b in s["distance_bins_m"]),
            brake_decel_mps2=float(s["brake_decel_mps2"]),
            brake_radius_m=float(s["brake_radius_m"]),
            closest_within_m=tuple(float(d) for d in s["closest_within_m"]),
            figure_dpi=int(s["figure_dpi"]),
            json_digits=int(s["json_digits"]),
            max_sequence_frames=float(params.get("extract", {}).get("max_sequence_frames", float("inf"))),
            plausible_step_s=(None if params.get("extract", {}).get("plausible_step_s") is None
                              else tuple(float(x) for x in params["extract"]["plausible_step_s"])),
        )


# ----------------------------------------------------------------------------------------------
# pieces


def table1_row(sequences: pd.DataFrame, frames: pd.DataFrame, agents: pd.DataFrame,
               sensors: pd.DataFrame, calibrations: pd.DataFrame, max_frames: float = float("inf"),
               source: str = "frames") -> dict[str, Any]:
    """Sequences, hours, ped / bike tracks and sensor availability (paper Table 1).

    Hours: per sequence ``(last frame - first frame + 1) * dt`` over the frames table (gaps
    included), summed; a sequence spanning more than ``max_frames`` is left out of the hours (with a
    warning: a corrupt timestamp, extract drops it).  Sensors: modality from the sensor rows' calibration (``calibrations.
    modality``); ``rows`` says rows exist, ``files`` says some row's file exists on disk.
    """
    span = frames.groupby("sequence", sort=True)["frame"].agg(["min", "max"])
    dt = sequences.drop_duplicates("sequence").set_index("sequence")["dt"].astype(float)
    n_span = span["max"] - span["min"] + 1
    long = n_span[n_span > max_frames]
    if len(long):  # one timestamp with an extra digit spans ~1e11 frames: thousands of hours
        log.warning("%s: %d sequence(s) span more than extract.max_sequence_frames = %.0f frames and are left "
                    "out of the hours (extract drops them too): %s", source, len(long), max_frames,
                    ", ".join(f"{k} ({v} frames)" for k, v in long.head(5).items()))
        n_span = n_span[n_span <= max_frames]
    dur = n_span * dt.reindex(n_span.index)
    tracks = agents[["sequence", "instance", "cls"]].drop_duplicates(["sequence", "instance"])
    mod = sensors.merge(calibrations[["calibration_id", "modality"]].drop_duplicates("calibration_id"),
                        on="calibration_id", how="left")  # fmt: skip
    sens: dict[str, Any] = {}
    for m in MODALITIES:
        rows = mod[mod["modality"] == m]
        n_exist = int(rows["exists"].astype(bool).sum())
        sens[m] = {"rows": bool(len(rows)), "files": n_exist > 0, "n_rows": int(len(rows)), "n_files": n_exist}
    sens["rows_without_modality"] = int(mod["modality"].isna().sum())
    return {
        "sequences": int(sequences["sequence"].nunique()),
        "hours": float(dur.sum() / SECONDS_PER_HOUR),
        "ped_tracks": int((tracks["cls"] == "ped").sum()),
        "bike_tracks": int((tracks["cls"] == "bike").sum()),
        "sensors": sens,
    }


def closest_approach_summary(ca: pd.DataFrame, within_m: tuple[float, ...]) -> dict[str, Any]:
    """Median, quartiles and the fraction within each distance of the finite closest approaches."""
    d = ca["closest_approach_m"].to_numpy(dtype=np.float64)
    fin = d[np.isfinite(d)]
    out: dict[str, Any] = {"tracks": int(len(d)), "tracks_never_with_ego": int((~np.isfinite(d)).sum())}
    if len(fin) == 0:
        return {**out, "median_m": None, "q25_m": None, "q75_m": None, **{f"frac_within_{w:g}m": None for w in within_m}}
    q25, q50, q75 = np.quantile(fin, [0.25, 0.5, 0.75])
    out.update({"median_m": float(q50), "q25_m": float(q25), "q75_m": float(q75)})
    out.update({f"frac_within_{w:g}m": float((fin < w).mean()) for w in within_m})
    return out


def _range_mean(table: pd.DataFrame, lo: float, hi: float) -> float:
    sel = table[(table["lo"] >= lo) & (table["hi"] <= hi) & (table["count"] > 0)]
    n = sel["count"].sum()
    return float((sel["mean"] * sel["count"]).sum() / n) if n else float("nan")


def accel_summary(avd: pd.DataFrame, bins: tuple[float, ...]) -> tuple[dict[str, Any], pd.DataFrame]:
    """Binned acceleration vs distance per group, the near/far ratio; plus the long table for plots."""
    out: dict[str, Any] = {}
    long = []
    for group, classes in GROUPS.items():
        sub = avd[avd["cls"].isin(classes)]
        table = interaction.binned(sub, "accel", "dist", list(bins))
        near, far = _range_mean(table, *RATIO_NEAR_M), _range_mean(table, *RATIO_FAR_M)
        out[group] = {
            "bins": table.to_dict(orient="list"),
            "accel_ratio_lt5_vs_12_20": near / far if far > 0 else float("nan"),
            "frames_with_accel": int(sub["accel"].notna().sum()),
        }
        long.append(table.assign(group=group))
    return out, pd.concat(long, ignore_index=True)


def split_counts(windows: Windows, splits: pd.DataFrame) -> dict[str, Any]:
    """Windows and targets (all, ped, bike) per split; windows of sequences without a split counted."""
    seq_split = splits.drop_duplicates("sequence").set_index("sequence")["split"]
    mapped = windows.windows["sequence"].map(seq_split)
    w_split = mapped.astype(object).where(mapped.notna(), "").to_numpy(dtype=str)  # (W,) "" = no split
    counts = np.diff(windows.window_start)  # (W,)
    a_split = np.repeat(w_split, counts)  # (A,)
    cls = windows.agents["cls"].to_numpy(dtype=str)
    tgt = np.asarray(windows.is_target, dtype=bool)
    out: dict[str, Any] = {}
    for s in sorted(splits["split"].unique()):
        in_s = a_split == s
        out[s] = {
            "windows": int((w_split == s).sum()),
            "targets": int((tgt & in_s).sum()),
            **{f"targets_{c}": int((tgt & in_s & (cls == c)).sum()) for c in TARGET_CLASSES},
        }
    out["windows_without_split"] = int((w_split == "").sum())
    return out


def dataset_stats(interim: Path, processed: Path | None, cfg: StatsConfig) -> tuple[dict[str, Any], dict[str, Any]]:
    """All statistics of one dataset, and the raw series the figures need."""
    t = read_interim(interim, ("sequences", "frames", "agents", "sensors", "calibrations"))
    seqs, agents = t["sequences"], t["agents"]
    if seqs.empty:
        raise ValueError(f"{interim / 'sequences.parquet'}: no sequences (ingest kept none: see "
                         f"{interim / 'quarantine.csv'}); no statistics of {interim.name}")
    dt = float(np.median(seqs["dt"].to_numpy(np.float64)))
    if cfg.plausible_step_s is not None and not (cfg.plausible_step_s[0] <= dt <= cfg.plausible_step_s[1]):
        from pvi.data.extract import STEP_SETTINGS

        raise ValueError(f"{interim / 'sequences.parquet'}: field 'dt': the measured frame step {dt:.6g} s is "
                         f"implausible for trajectory data (extract.plausible_step_s = {list(cfg.plausible_step_s)} s): "
                         f"speeds and accelerations would be wrong; check "
                         f"{STEP_SETTINGS.get(interim.name, STEP_SETTINGS[None])} and re-run ingest")
    ca = interaction.closest_approach(agents)
    avd = interaction.accel_vs_distance(agents, seqs, cfg.accel_smooth_s)
    accel, accel_long = accel_summary(avd, cfg.distance_bins_m)
    out: dict[str, Any] = {
        "table1": table1_row(seqs, t["frames"], agents, t["sensors"], t["calibrations"], cfg.max_sequence_frames,
                             str(interim / "frames.parquet")),
        "closest_approach": closest_approach_summary(ca, cfg.closest_within_m),
        "accel_vs_distance": accel,
        "ego_braking_fraction": interaction.ego_braking_fraction(
            agents, seqs, cfg.accel_smooth_s, cfg.brake_decel_mps2, cfg.brake_radius_m
        ),
        "splits": None,
    }
    if processed is not None and (processed / "windows" / "meta.json").exists() and (processed / "splits.parquet").exists():
        out["splits"] = split_counts(Windows.load(processed / "windows", mmap=True), pd.read_parquet(processed / "splits.parquet"))
        empty = sorted(k for k, v in out["splits"].items() if isinstance(v, dict) and v["targets"] == 0)
        if empty:  # (training / evaluation on it would fail or mean nothing)
            log.warning("%s: split(s) %s hold no prediction target (%s); check the split and extract params",
                        processed / "splits.parquet", empty, {k: out["splits"][k] for k in empty})
    else:
        log.warning("%s: no windows / splits.parquet under %s; split counts left out", interim.name, processed)
    return out, {"closest": ca["closest_approach_m"].to_numpy(dtype=np.float64), "accel": accel_long}


def rounded(obj: Any, digits: int) -> Any:
    """JSON-ready copy: floats rounded, NaN / inf -> None, numpy scalars -> Python."""
    if isinstance(obj, dict):
        return {str(k): rounded(v, digits) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [rounded(v, digits) for v in obj]
    if isinstance(obj, (np.integer,)):
        return int(obj)
    if isinstance(obj, (float, np.floating)):
        f = float(obj)
        return round(f, digits) if math.isfinite(f) else None
    if isinstance(obj, np.bool_):
        return bool(obj)
    return obj


# ----------------------------------------------------------------------------------------------
# figures


def _figure_module():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def plot_closest_approach_cdf(closest: dict[str, np.ndarray], path: Path, dpi: int, xmax: float) -> None:
    """Fig. 3 left: cumulative fraction of ped/bike tracks by closest approach, one line per dataset."""
    plt = _figure_module()
    fig, ax = plt.subplots(figsize=(5, 3.5))
    for name in sorted(closest):
        d = np.sort(closest[name][np.isfinite(closest[name])])
        if len(d):
            ax.step(d, np.arange(1, len(d) + 1) / len(d), where="post", label=name)
    ax.set_xlim(0, xmax)
    ax.set_ylim(0, 1)
    ax.set_xlabel("closest approach to the ego (m)")
    ax.set_ylabel("fraction of ped/bike tracks")
    ax.grid(alpha=0.3)
    if ax.get_legend_handles_labels()[0]:
        ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=dpi, format="png", metadata={"Software": None})
    plt.close(fig)


def plot_accel_vs_distance(accel: pd.DataFrame, path: Path, dpi: int) -> None:
    """Fig. 3 right: per distance bin, the maximum (top row, as the paper plots it) and the mean
    (bottom row: the maximum is set by a few frames, the mean shows the trend) acceleration, per
    group (pedestrians + bicyclists vs their distance to the ego; the ego vs its nearest one) and
    dataset.

    ``accel``: long table with columns dataset, group, lo, hi, count, mean, max, median.
    """
    plt = _figure_module()
    groups = list(GROUPS)
    fig, axes = plt.subplots(2, len(groups), figsize=(9, 6), sharex=True, squeeze=False)
    colours = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    titles = {"ped_bike": "pedestrians + bicyclists (vs distance to ego)", "ego": "ego (vs nearest ped/bike)"}
    for col, group in enumerate(groups):
        for row, stat in enumerate(("max", "mean")):
            ax = axes[row][col]
            for i, name in enumerate(sorted(accel["dataset"].unique())):
                t = accel[(accel["dataset"] == name) & (accel["group"] == group)]
                mid = (t["lo"] + t["hi"]) / 2
                ax.plot(mid, t[stat], "-o" if stat == "max" else "--s", color=colours[i % len(colours)], label=name)
            ax.set_title(f"{stat}: {titles[group]}", fontsize=9)
            ax.set_ylabel(f"{stat} acceleration (m/s²)")
            ax.grid(alpha=0.3)
            if row == 1:
                ax.set_xlabel("distance (m)")
    if axes[0][0].get_legend_handles_labels()[0]:
        axes[0][0].legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=dpi, format="png", metadata={"Software": None})
    plt.close(fig)


def data_source(params: dict[str, Any], dataset: str) -> str:
    """Where a dataset's raw logs came from: ``simulated`` or ``real: <path>`` (params ``datasets``)."""
    ds = (params.get("datasets") or {}).get(dataset)
    if ds is None:
        return "unknown (not in params datasets)"
    return "simulated" if ds.get("source") == "simulated" else f"real: {ds.get('raw')}"


def run_stats(interim_root: Path, processed_root: Path, figures: Path, cfg: StatsConfig) -> dict[str, Any]:
    """Statistics of every dataset folder present under ``interim_root``; writes the figures + CSV."""
    present = [d for d in DATASETS if (interim_root / d).is_dir()]
    if not present:
        raise FileNotFoundError(f"{interim_root}: none of the dataset folders {list(DATASETS)} exist (run ingest)")
    result: dict[str, Any] = {}
    closest: dict[str, np.ndarray] = {}
    accel_parts = []
    for name in present:
        log.info("stats: %s", name)
        result[name], series = dataset_stats(interim_root / name, processed_root / name, cfg)
        closest[name] = series["closest"]
        accel_parts.append(series["accel"].assign(dataset=name))
    figures.mkdir(parents=True, exist_ok=True)
    accel = pd.concat(accel_parts, ignore_index=True)[["dataset", "group", "lo", "hi", "count", "mean", "max", "median"]]
    # each file under a temporary name, renamed when whole (the folder holds other stages' figures too)
    with atomic_output(figures / "accel_vs_distance.csv") as tmp:
        accel.round(cfg.json_digits).to_csv(tmp, index=False, lineterminator="\n")
    with atomic_output(figures / "closest_approach_cdf.png") as tmp:
        plot_closest_approach_cdf(closest, tmp, cfg.figure_dpi, max(cfg.distance_bins_m))
    with atomic_output(figures / "accel_vs_distance.png") as tmp:
        plot_accel_vs_distance(accel, tmp, cfg.figure_dpi)
    return rounded(result, cfg.json_digits)


def summary_text(result: dict[str, Any]) -> str:
    """A readable multi-line summary of ``run_stats``' result."""
    lines = []
    for name, r in result.items():
        t1, ca = r["table1"], r["closest_approach"]
        lines.append(f"{name}: {t1['sequences']} sequences, {t1['hours']} h, {t1['ped_tracks']} ped / {t1['bike_tracks']} bike tracks, "
                     f"camera rows/files {t1['sensors']['camera']['rows']}/{t1['sensors']['camera']['files']}, "
                     f"lidar rows/files {t1['sensors']['lidar']['rows']}/{t1['sensors']['lidar']['files']}")  # fmt: skip
        fr = {k: v for k, v in ca.items() if k.startswith("frac_within")}
        lines.append(f"  closest approach: median {ca['median_m']} m (q25 {ca['q25_m']}, q75 {ca['q75_m']}), {fr}")
        for g, a in r["accel_vs_distance"].items():
            b = a["bins"]
            bins = ", ".join(f"[{lo:g},{hi:g}): mean {m} max {x} (n={n})" for lo, hi, m, x, n in zip(b["lo"], b["hi"], b["mean"], b["max"], b["count"]))
            lines.append(f"  accel {g}: ratio <5m / 12-20m = {a['accel_ratio_lt5_vs_12_20']}; {bins}")
        lines.append(f"  ego braking fraction: {r['ego_braking_fraction']}")
        if r["splits"]:
            lines.append(f"  splits: {r['splits']}")
    return "\n".join(lines)
