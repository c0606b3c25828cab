"""Report figures (PNG, deterministic: no timestamps in the files) and the data of the `dvc plots`.

* ``error_vs_distance``: paper Fig. 6, Best-of-N error (params ``report.claims.metric``) per
  closest-approach bin (``test/ca_<bin>/...``) for Joint-beta-cVAE (P-P + P-V) and beta-cVAE on both
  datasets; x = the bin's lower edge.  Data: one wide CSV (distance_m, bin, ``<dataset>_<method>``).
* ``training_curves``: per in-domain run and seed, the MLflow metric history of its train run (the
  evaluate run's ``train_run_id`` tag): the training loss and the selection metric per validation.
  Data: one CSV per run and seed (step, train_loss, select_metric).  Figure: one row per dataset,
  training loss (symlog: the methods' losses differ in scale and sign) and selection metric, one
  colour per run, one thin line per seed; the selection axis is cut at 2.5x the largest final
  value so the first validations do not flatten the rest.
* ``kinematics``: paper Fig. 2, speed and acceleration norms (``pvi.data.interaction.kinematics``,
  smoothed) over time of a pedestrian / bicyclist and the ego, for the tracks with the closest
  approaches to the ego; spikes = local maxima of the acceleration norm above
  ``report.kinematics.spike_accel_mps2``.  Read from the interim tracks.
* ``qualitative``: Best-of-N predictions of Trajectron++ (red) and Joint-beta-cVAE (blue), both
  P-P + P-V, on the test windows whose target comes closest to the ego: all samples thin, the best
  one thick, the ground truth green, other agents grey, the ego black.  The models are the first
  seed's train runs' MLflow artifacts (config.json, model.pt, loaded with ``weights_only``), sampled here with a
  seed from params ``seed`` (so the samples are not the evaluate stage's).  No map is drawn (the
  windows carry no map).
"""
from __future__ import annotations

import logging
import math
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Mapping

import numpy as np
import pandas as pd

from pvi.data.stats import _figure_module
from pvi.report.claims import BETA, CA_BIN, JBCVAE, TPP
from pvi.report.paper import METRIC_PREFIX, select_run, source_runs
from pvi.report.results import IN_DOMAIN

log = logging.getLogger(__name__)

SAVE = {"metadata": {"Software": None}}  # no matplotlib version in the PNG: same inputs -> same bytes


@dataclass(frozen=True)
class FigureConfig:
    """params ``report`` (figure parts)."""

    dpi: int
    metric: str  # error-vs-distance metric (report.claims.metric)
    train_metric: str  # training-curve loss (MLflow key)
    select_metrics: tuple[str, ...]  # selection metric candidates, the first one logged is used
    kin_examples: int  # Fig. 2 tracks per dataset
    kin_smooth_s: float
    spike_accel_mps2: float
    kin_context_s: float  # seconds shown either side of the closest approach
    qual_examples: int  # qualitative windows per dataset
    qual_n_samples: int


def figure_config(params: Mapping[str, Any]) -> FigureConfig:
    r = params["report"]
    k, q, c = r["kinematics"], r["qualitative"], r["curves"]
    return FigureConfig(dpi=int(r["figure_dpi"]), metric=str(r["claims"]["metric"]), train_metric=str(c["train_metric"]),
                        select_metrics=tuple(c["select_metrics"]), kin_examples=int(k["examples_per_dataset"]),
                        kin_smooth_s=float(k["smooth_s"]), spike_accel_mps2=float(k["spike_accel_mps2"]),
                        kin_context_s=float(k["context_s"]), qual_examples=int(q["examples_per_dataset"]),
                        qual_n_samples=int(q["n_samples"]))


def _save(fig: Any, path: Path, dpi: int) -> Path:
    plt = _figure_module()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.tight_layout()
    fig.savefig(path, dpi=dpi, **SAVE)
    plt.close(fig)
    return path


def _placeholder(path: Path, text: str, dpi: int) -> Path:
    """A figure that says why it is empty (a missing run is never a crash)."""
    plt = _figure_module()
    fig, ax = plt.subplots(figsize=(6, 2))
    ax.axis("off")
    ax.text(0.5, 0.5, text, ha="center", va="center", wrap=True, fontsize=9)
    log.warning("%s: %s", path, text)
    return _save(fig, path, dpi)


# ----------------------------------------------------------------------------------------------
# Fig. 6


def ca_bins(long: pd.DataFrame, group: str, metric: str, min_targets: int) -> list[tuple[float, float, int]]:
    """(bin lower edge, metric, n_targets) of the populated closest-approach bins of an evaluation
    (``test/ca_<bin>/<metric>`` of the seed-aggregated table), by distance."""
    vals = long[long["group"] == group].set_index("metric")["value"]
    out = []
    for name, value in vals.items():
        parts = name.removeprefix(METRIC_PREFIX).split("/")
        if len(parts) != 2 or parts[1] != metric or not (m := CA_BIN.match(parts[0])):
            continue
        lo = float(m["lo"] or m["ge"] or 0.0) if not m["lt"] else -math.inf
        n = int(vals.get(f"{METRIC_PREFIX}{parts[0]}/n_targets", 0))
        if n >= min_targets:
            out.append((lo, float(value), n))
    return sorted(out)


def error_vs_distance_data(long: pd.DataFrame, metric: str, datasets: list[str]) -> pd.DataFrame:
    """Wide table: distance_m (bin lower edge), bin, one column ``<dataset>_<method>`` per series
    (means over seeds)."""
    series: dict[str, dict[str, float]] = {}
    labels: dict[float, str] = {}
    for sel in (JBCVAE, BETA):
        for ds in datasets:
            gid = select_run(source_runs(long, {"experiment": IN_DOMAIN, "dataset": ds}), sel, "error vs distance")
            col = f"{ds}_{sel['method']}"
            series[col] = {}
            if gid is None:
                continue
            for lo, err, _ in ca_bins(long, gid, metric, 1):
                series[col][lo] = err
            for name in long.loc[long["group"] == gid, "metric"]:
                m = CA_BIN.match(name.split("/")[1]) if name.count("/") == 2 else None
                if m and not m["lt"]:
                    labels[float(m["lo"] or m["ge"])] = name.split("/")[1]
    xs = sorted(labels)
    data = {"distance_m": xs, "bin": [labels[x] for x in xs]}
    data.update({col: [vals.get(x, math.nan) for x in xs] for col, vals in series.items()})
    return pd.DataFrame(data)


def plot_error_vs_distance(data: pd.DataFrame, metric: str, path: Path, dpi: int) -> Path:
    plt = _figure_module()
    series = [c for c in data.columns if c not in ("distance_m", "bin") and data[c].notna().any()]
    if not series:
        return _placeholder(path, "Fig. 6: no runs of joint_beta_cvae (P-P+P-V) or beta_cvae with closest-approach bins", dpi)
    fig, ax = plt.subplots(figsize=(5.5, 3.5))
    for col in series:
        ax.plot(data["distance_m"], data[col], "-o" if col.startswith("europvi") else "--s", label=col)
    ax.set_xlabel("closest approach to the ego, bin lower edge (m)")
    ax.set_ylabel(f"{metric} (m)")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7)
    return _save(fig, path, dpi)


# ----------------------------------------------------------------------------------------------
# training curves


def training_curves(long: pd.DataFrame, cfg: FigureConfig) -> dict[str, pd.DataFrame]:
    """``<dataset>_<run>_seed<k>`` -> (step, train_loss, select_metric) from the MLflow history of
    each seed's train run (``long``: the per-seed table, its ``train_run_id``); each frame's
    ``attrs`` hold its ``dataset``, ``run`` and ``seed``."""
    import mlflow
    from mlflow.exceptions import MlflowException

    client = mlflow.MlflowClient()
    out: dict[str, pd.DataFrame] = {}
    runs = long[long["experiment"] == IN_DOMAIN].drop_duplicates(["dataset", "run", "seed"])
    for r in runs.itertuples(index=False):
        if r.train_run_id in ("", "unknown"):
            log.warning("%s/%s seed %s: evaluate run has no train_run_id; no training curve", r.dataset, r.run, r.seed)
            continue
        try:
            loss = {m.step: m.value for m in client.get_metric_history(r.train_run_id, cfg.train_metric)}
            select: dict[int, float] = {}
            for key in cfg.select_metrics:
                select = {m.step: m.value for m in client.get_metric_history(r.train_run_id, key)}
                if select:
                    break
        except MlflowException as exc:
            raise LookupError(f"{r.dataset}/{r.run}: train run {r.train_run_id} not readable in MLflow ({exc})") from exc
        steps = sorted(set(loss) | set(select))
        frame = pd.DataFrame({"step": steps, "train_loss": [loss.get(s, math.nan) for s in steps],
                              "select_metric": [select.get(s, math.nan) for s in steps]})
        frame.attrs.update(dataset=str(r.dataset), run=str(r.run), seed=int(r.seed))
        out[f"{r.dataset}_{r.run}_seed{r.seed}"] = frame
    return out


def group_curves(curves: Mapping[str, pd.DataFrame]) -> dict[str, dict[str, list[pd.DataFrame]]]:
    """dataset -> run -> the seeds' curves (by seed), of the curves with more than one point."""
    out: dict[str, dict[str, list[pd.DataFrame]]] = {}
    for name, d in curves.items():
        if not {"dataset", "run", "seed"} <= set(d.attrs):
            raise ValueError(f"training curve {name}: no dataset / run / seed in its attrs (made by training_curves)")
        if len(d) > 1:
            out.setdefault(d.attrs["dataset"], {}).setdefault(d.attrs["run"], []).append(d)
    return {ds: {run: sorted(v, key=lambda d: d.attrs["seed"]) for run, v in sorted(runs.items())}
            for ds, runs in sorted(out.items())}


def plot_training_curves(curves: Mapping[str, pd.DataFrame], path: Path, dpi: int) -> Path:
    plt = _figure_module()
    groups = group_curves(curves)
    if not groups:
        return _placeholder(path, "Training curves: no run validated more than once", dpi)
    names = sorted({run for runs in groups.values() for run in runs})
    cmap = plt.get_cmap("tab20")
    colour = {run: cmap(i % 20) for i, run in enumerate(names)}
    fig, axes = plt.subplots(len(groups), 2, figsize=(11, 3.4 * len(groups)), squeeze=False)
    for (ds, runs), (ax_loss, ax_sel) in zip(groups.items(), axes):
        finals = []
        for run, seeds in runs.items():
            for i, d in enumerate(seeds):
                label = f"{run} ({len(seeds)} seed{'s' if len(seeds) > 1 else ''})" if i == 0 else None
                ax_loss.plot(d["step"], d["train_loss"], color=colour[run], lw=0.7, label=label)
                ax_sel.plot(d["step"], d["select_metric"], color=colour[run], lw=0.7, label=label)
                last = d["select_metric"].dropna()
                if len(last):
                    finals.append(float(last.iloc[-1]))
        ax_loss.set_yscale("symlog")
        if finals and max(finals) > 0:
            ax_sel.set_ylim(0, 2.5 * max(finals))
        for ax, title in ((ax_loss, "training loss (mean since the last validation; symlog)"),
                          (ax_sel, "selection metric (val Best-of-N FDE, m)")):
            ax.set_title(f"{ds}: {title}", fontsize=9)
            ax.set_xlabel("optimiser step")
            ax.grid(alpha=0.3)
        ax_sel.legend(fontsize=6, loc="center left", bbox_to_anchor=(1.01, 0.5), frameon=False)
    return _save(fig, path, dpi)


# ----------------------------------------------------------------------------------------------
# Fig. 2


def spikes(values: np.ndarray, threshold: float) -> np.ndarray:
    """Indices of the local maxima of ``values`` above ``threshold`` (greater than the previous
    value, at least the next; both neighbours finite, so no spike at an edge or beside a gap)."""
    v = np.asarray(values, dtype=np.float64)
    if len(v) < 3:
        return np.zeros(0, dtype=np.int64)
    with np.errstate(invalid="ignore"):
        mid = (v[1:-1] > v[:-2]) & (v[1:-1] >= v[2:]) & (v[1:-1] > threshold)
    return np.flatnonzero(mid) + 1


def kinematics_examples(interim: Mapping[str, Path], cfg: FigureConfig) -> list[dict[str, Any]]:
    """Per dataset, the ``kin_examples`` ped/bike tracks with the smallest closest approach:
    dataset, sequence, instance, cls, closest approach, and the agent's and ego's time series."""
    from pvi.data import interaction
    from pvi.data.tracks import read_interim

    examples = []
    for ds, folder in interim.items():
        if not Path(folder).is_dir():
            log.warning("%s: interim folder not found; no Fig. 2 example of %s (run the ingest stage)", folder, ds)
            continue
        t = read_interim(folder, ("sequences", "agents"))
        ca = interaction.closest_approach(t["agents"]).dropna(subset=["closest_approach_m"])
        ca = ca.sort_values(["closest_approach_m", "sequence", "instance"], kind="stable").head(cfg.kin_examples)
        for row in ca.itertuples(index=False):
            agents = t["agents"][t["agents"]["sequence"] == row.sequence]
            kin = interaction.kinematics(agents, t["sequences"], cfg.kin_smooth_s)
            dt = float(t["sequences"].set_index("sequence").at[row.sequence, "dt"])
            t0 = int(row.frame_at_closest)
            series = {}
            for who, keep in (("agent", kin["instance"] == row.instance), ("ego", kin["cls"] == "ego")):
                k = kin[keep & ((kin["frame"] - t0).abs() * dt <= cfg.kin_context_s)]
                series[who] = pd.DataFrame({"t": (k["frame"].to_numpy() - t0) * dt,
                                            "speed": np.hypot(k["vx"], k["vy"]).to_numpy(),
                                            "accel": np.hypot(k["ax"], k["ay"]).to_numpy()})
            examples.append({"dataset": ds, "sequence": row.sequence, "instance": row.instance, "cls": row.cls,
                             "closest_m": float(row.closest_approach_m), "series": series})
    return examples


def plot_kinematics(examples: list[dict[str, Any]], path: Path, cfg: FigureConfig) -> Path:
    plt = _figure_module()
    if not examples:
        return _placeholder(path, "Fig. 2: no ped/bike track ever co-present with the ego", cfg.dpi)
    fig, axes = plt.subplots(len(examples), 2, figsize=(9, 2.3 * len(examples)), squeeze=False)
    colours = {"agent": "#791919", "ego": "#526C97"}
    for i, ex in enumerate(examples):
        for j, (col, unit) in enumerate((("speed", "m/s"), ("accel", "m/s²"))):
            ax = axes[i][j]
            for who, s in ex["series"].items():
                label = ex["cls"] if who == "agent" else "ego"
                ax.plot(s["t"], s[col], color=colours[who], label=label)
                if col == "accel":
                    idx = spikes(s["accel"].to_numpy(), cfg.spike_accel_mps2)
                    ax.plot(s["t"].to_numpy()[idx], s["accel"].to_numpy()[idx], "x", color=colours[who], ms=8)
            ax.axvline(0.0, color="grey", lw=0.8, ls=":")
            ax.set_ylabel(f"|{'v' if col == 'speed' else 'a'}| ({unit})", fontsize=8)
            ax.grid(alpha=0.3)
            if j == 0:
                ax.set_title(f"{ex['dataset']} {ex['sequence']} #{ex['instance']}: closest {ex['closest_m']:.2f} m", fontsize=8)
                ax.legend(fontsize=7)
        axes[i][1].set_title(f"spikes (x): local maxima > {cfg.spike_accel_mps2:g} m/s²", fontsize=8)
    for ax in axes[-1]:
        ax.set_xlabel("time from closest approach (s)")
    return _save(fig, path, cfg.dpi)


# ----------------------------------------------------------------------------------------------
# qualitative examples


def _load_from_mlflow(train_run_id: str, dst: Path) -> tuple[Any, dict[str, Any]]:
    import mlflow
    from mlflow.exceptions import MlflowException

    from pvi.train.evaluation import load_model

    for name in ("config.json", "model.pt"):
        try:
            mlflow.artifacts.download_artifacts(run_id=train_run_id, artifact_path=name, dst_path=str(dst))
        except (MlflowException, OSError) as exc:
            raise LookupError(f"MLflow train run {train_run_id}: artifact {name} not found ({exc})") from exc
    return load_model(dst, "cpu")


def qualitative_samples(long: pd.DataFrame, processed: Mapping[str, Path], params: Mapping[str, Any],
                        cfg: FigureConfig) -> list[dict[str, Any]]:
    """Per dataset with both models: the test windows whose target comes closest to the ego, with
    each model's samples of that target."""
    from pvi.models import sample_targets
    from pvi.train.runs import load_split
    from pvi.train.seeding import PURPOSE_EVALUATE, derive_seed

    out = []
    for ds, folder in processed.items():
        runs = source_runs(long, {"experiment": IN_DOMAIN, "dataset": ds})
        ids = {sel["method"]: select_run(runs, sel, "qualitative") for sel in (TPP, JBCVAE)}
        # the first seed's train run (``long`` is the seed-aggregated table)
        train_ids = {m: runs.loc[runs["group"] == gid, "train_run_id"].iloc[0] for m, gid in ids.items() if gid}
        if len(train_ids) < 2 or "unknown" in train_ids.values():
            log.warning("%s: qualitative figure needs trained trajectron_pp and joint_beta_cvae (P-P+P-V) runs", ds)
            continue
        w = load_split(folder / "windows", folder / "splits.parquet", "test", params["protocol"])
        ca = w.agents["closest_approach"].to_numpy(dtype=float)
        rows = np.flatnonzero(w.is_target & np.isfinite(ca))
        rows = rows[np.argsort(ca[rows], kind="stable")]
        chosen = list(dict.fromkeys(int(w.agents["window"].iat[r]) for r in rows))[: cfg.qual_examples]
        sub = w.select(np.array(chosen, dtype=np.int64))
        samples = {}
        for method, rid in train_ids.items():
            with tempfile.TemporaryDirectory() as tmp:
                model, config = _load_from_mlflow(rid, Path(tmp))
            samples[method] = sample_targets(model, sub, config["protocol"], cfg.qual_n_samples,
                                             int(params["evaluate"]["batch_size"]),
                                             derive_seed(int(params["seed"]), PURPOSE_EVALUATE), "cpu")
        out.append({"dataset": ds, "windows": sub, "samples": samples})
    return out


def plot_qualitative(examples: list[dict[str, Any]], path: Path, cfg: FigureConfig) -> Path:
    from pvi.data.schema import CLASS_ID

    plt = _figure_module()
    panels = []
    for ex in examples:
        w = ex["windows"]
        targets = np.flatnonzero(w.is_target)
        for win in range(w.n_windows):
            lo, hi = w.window_start[win], w.window_start[win + 1]
            ca = w.agents["closest_approach"].to_numpy(dtype=float)
            in_win = [i for i, t in enumerate(targets) if lo <= t < hi]
            best = min(in_win, key=lambda i: (ca[targets[i]], i))
            panels.append((ex, win, best))
    if not panels:
        return _placeholder(path, "Qualitative: needs trained trajectron_pp and joint_beta_cvae (P-P+P-V) runs", cfg.dpi)
    fig, axes = plt.subplots(1, len(panels), figsize=(4.2 * len(panels), 4.2), squeeze=False)
    colours = {"trajectron_pp": "red", "joint_beta_cvae": "blue"}
    for ax, (ex, win, ti) in zip(axes[0], panels):
        w = ex["windows"]
        t_row = np.flatnonzero(w.is_target)[ti]
        for a in range(w.window_start[win], w.window_start[win + 1]):
            h = w.hist[a][w.hist_mask[a]]
            f = w.fut[a][w.fut_mask[a]]
            colour = "black" if w.cls[a] == CLASS_ID["ego"] else "0.6"
            ax.plot(h[:, 0], h[:, 1], "-", color=colour, lw=1.5)
            ax.plot(f[:, 0], f[:, 1], ":", color=colour, lw=1)
        for method, s in ex["samples"].items():
            err = np.linalg.norm(s[:, ti, -1] - w.fut[t_row, -1], axis=-1)
            for k in range(s.shape[0]):
                ax.plot(s[k, ti, :, 0], s[k, ti, :, 1], "-", color=colours[method], lw=0.4, alpha=0.5)
            b = int(np.argmin(err))
            ax.plot(s[b, ti, :, 0], s[b, ti, :, 1], "-", color=colours[method], lw=2, label=f"{method} best of {s.shape[0]}")
        ax.plot(w.fut[t_row, :, 0], w.fut[t_row, :, 1], "-", color="green", lw=2, label="ground truth")
        ax.set_aspect("equal", adjustable="datalim")
        ax.set_title(f"{ex['dataset']} {w.windows['sequence'].iat[win]} frame {w.windows['frame'].iat[win]}", fontsize=8)
        ax.legend(fontsize=6)
    return _save(fig, path, cfg.dpi)
