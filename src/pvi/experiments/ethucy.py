"""ETH/UCY leave-one-out experiment (issue 5, section 2; README "Experiments").

For each held-out scene of ``ethucy_experiment.scenes`` (eth, hotel, univ, zara1, zara2), on the
Social-GAN / Trajectron++ folder layout ``<root>/<scene>/{train,val,test}/*.txt``: read the text
files (``pvi.formats.ethucy``, reader options ``ingest.ethucy``), extract windows with
``extract.ethucy`` (8 observed, 12 predicted positions at 0.4 s), split leave-one-out
(``pvi.data.splits.split_ethucy``), then train and evaluate every run of
``ethucy_experiment.runs`` with the pipeline's own ``train_run`` / ``evaluate_run`` (MLflow runs
``ethucy-<scene>/<method>[+variant]``, tag ``experiment=ethucy``).  Metrics: Best-of-N ADE / FDE
(N = ``ethucy_experiment.n_samples``, per-agent minimum, mean over agents) at the end of the
prediction (12 x 0.4 s = 4.8 s), per scene and their mean, written as ``ethucy.md`` / ``ethucy.csv``.

ETH/UCY has no ego vehicle: only P-P runs (``pv: false``) are accepted.

Each method trains with its published ETH/UCY settings where they differ from the Euro-PVI /
nuScenes ones: ``ethucy_experiment.method_settings.<method>`` (``model``: hyper-parameters,
``train``: optimiser overrides) is merged into every run of that method (e.g. Trajectron++'s
PEDESTRIAN-PEDESTRIAN attention radius of 3 m, ``experiments/pedestrians`` of the release, against
10 m in its nuScenes preprocessing).  The merged run is what the MLflow run and its params hash
record.
"""
from __future__ import annotations

import copy
import logging
from pathlib import Path
from typing import Any

import pandas as pd

from pvi.data.extract import ExtractConfig, extract_windows
from pvi.data.splits import split_ethucy
from pvi.formats import build_reader
from pvi.formats.ingest import reader_options
from pvi.models import MODELS
from pvi.models.base import config_from_dict
from pvi.train.evaluation import evaluate_run
from pvi.train.runs import run_section, run_spec, train_run

log = logging.getLogger(__name__)

DATASET = "ethucy"
EXPERIMENT = "ethucy"
MEAN_ROW = "mean"


def experiment_params(params: dict[str, Any]) -> tuple[dict[str, Any], dict[str, Any]]:
    """(the experiment's section, params with ``evaluate`` set to its Best-of-N at the last step and
    ``train.val_horizons_s`` to that step)."""
    cfg = params["ethucy_experiment"]
    ex = params["extract"][DATASET]
    frame_step = float(cfg["frame_step_s"])
    horizon = round(int(ex["pred_len"]) * frame_step, 6)
    out = copy.deepcopy(params)
    out["evaluate"] = {**params["evaluate"], "n_samples": [int(cfg["n_samples"])], "horizons_s": [horizon],
                       "best_of": cfg["best_of"]}
    out["train"] = {**params["train"], "val_horizons_s": [horizon]}  # model selection at 4.8 s (1 s is not a 0.4 s step)
    for run in cfg["runs"]:
        spec = run_spec(params, run)
        if spec.pv:
            raise ValueError(f"params.yaml: ethucy_experiment.runs: run {run!r} has pv: true (ETH/UCY has no ego; P-P only)")
    return cfg, with_method_settings(out, cfg)


SETTING_KEYS = ("model", "train")  # what ethucy_experiment.method_settings.<method> may override


def with_method_settings(params: dict[str, Any], cfg: dict[str, Any]) -> dict[str, Any]:
    """``params`` whose experiment runs have ``cfg["method_settings"][<their method>]`` merged into
    their ``model`` / ``train`` (a clear error naming the field for an unknown method, key or model
    hyper-parameter)."""
    settings = cfg.get("method_settings") or {}
    where = "params.yaml: ethucy_experiment.method_settings"
    for method, over in settings.items():
        if method not in MODELS:
            raise ValueError(f"{where}: unknown method {method!r} (known: {', '.join(sorted(MODELS))})")
        bad = sorted(set(over or {}) - set(SETTING_KEYS))
        if bad:
            raise ValueError(f"{where}.{method}: unknown key(s) {bad} (known: {', '.join(SETTING_KEYS)})")
    out = copy.deepcopy(params)
    for run in cfg["runs"]:
        section = run_section(out, run)
        spec = out[section][run]
        over = settings.get(spec["method"]) or {}
        merged = {**spec, **{k: {**(spec.get(k) or {}), **(over.get(k) or {})} for k in SETTING_KEYS if k in over}}
        config_from_dict(MODELS[spec["method"]].Config, merged.get("model"),
                         owner=f"{where}.{spec['method']}.model (run {run})")
        out[section][run] = merged
    return out


def run_leave_one_out(root: str | Path, out_dir: str | Path, params: dict[str, Any]) -> pd.DataFrame:
    """Train / evaluate every run on every held-out scene; returns the long table
    (scene, run, method, ade, fde, n_targets) and writes ``<out>/ethucy.{csv,md}``."""
    root, out_dir = Path(root), Path(out_dir)
    cfg, p = experiment_params(params)
    tables = build_reader(DATASET, **reader_options(params, DATASET)).read(root, scenes=cfg["scenes"])
    if len(tables.quarantine):
        log.warning("%s: %d quarantine rows (e.g. %s)", root, len(tables.quarantine),
                    tables.quarantine.iloc[0].to_dict())
    xcfg = ExtractConfig.from_params(p, DATASET)
    n, horizon = int(cfg["n_samples"]), p["evaluate"]["horizons_s"][0]
    rows = []
    for scene in cfg["scenes"]:
        splits, _ = split_ethucy(tables.sequences, scene, source=str(root))
        keep = tables.sequences["sequence"].isin(splits["sequence"])
        seqs = tables.sequences[keep]
        frames = tables.frames[tables.frames["sequence"].isin(seqs["sequence"])]
        agents = tables.agents[tables.agents["sequence"].isin(seqs["sequence"])]
        windows, summary = extract_windows(seqs, frames, agents, xcfg, source=f"{root}/{scene}")
        work = out_dir / "work" / scene
        windows.save(work / "windows")
        splits.to_parquet(work / "splits.parquet", index=False)
        log.info("%s: %d windows, %d targets", scene, summary["n_windows"], summary["n_targets"])
        for run in cfg["runs"]:
            ds = f"{DATASET}-{scene}"
            train_run(ds, run, work / "windows", work / "splits.parquet", work / "models" / run, p)
            m = evaluate_run(ds, run, work / "models" / run, work / "windows", work / "splits.parquet",
                             work / "metrics" / f"{run}.json", p, experiment=EXPERIMENT)
            rows.append({"scene": scene, "run": run, "method": run_spec(p, run).method,
                         "ade": m[f"test/ade_{horizon:g}s_n{n}"], "fde": m[f"test/fde_{horizon:g}s_n{n}"],
                         "n_targets": m["test/n_targets"]})
    table = pd.DataFrame(rows)
    write_table(table, out_dir, n, horizon)
    return table


def write_table(table: pd.DataFrame, out_dir: Path, n: int, horizon: float) -> None:
    """``ethucy.csv`` (long: one row per scene and run, plus the mean over scenes) and ``ethucy.md``
    (scenes as rows, ``ADE / FDE`` per run as columns, as the published tables)."""
    mean = table.groupby(["run", "method"], sort=False)[["ade", "fde"]].mean().reset_index()
    mean["scene"], mean["n_targets"] = MEAN_ROW, table.groupby("run", sort=False)["n_targets"].sum().to_numpy()
    long = pd.concat([table, mean[table.columns]], ignore_index=True)
    out_dir.mkdir(parents=True, exist_ok=True)
    long.round(4).to_csv(out_dir / "ethucy.csv", index=False)
    runs = list(dict.fromkeys(long["run"]))
    lines = [f"ETH/UCY leave-one-out, Best-of-{n} ADE / FDE (m) at {horizon:g} s (8 observed, 12 predicted at 0.4 s)", "",
             "| scene | " + " | ".join(runs) + " |", "|---|" + "---|" * len(runs)]
    for scene in dict.fromkeys(long["scene"]):
        cells = []
        for run in runs:
            r = long[(long["scene"] == scene) & (long["run"] == run)].iloc[0]
            cells.append(f"{r['ade']:.2f} / {r['fde']:.2f}")
        lines.append(f"| {scene} | " + " | ".join(cells) + " |")
    (out_dir / "ethucy.md").write_text("\n".join(lines) + "\n")
