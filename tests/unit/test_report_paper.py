"""The paper tables, claims, figures and REPORT.md on a hand-made MLflow store (SQLite file in
tmp_path) with known numbers: evaluate runs tagged as the evaluate stage tags them, their metrics
JSON files, and the transfer / joint runs of the contract in NOTES-REPORT.md."""
from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from pvi.report import figures as fig
from pvi.report.claims import FAILS, HOLDS, NOT_EVALUATED, ClaimConfig, check_claims
from pvi.report.document import write_report
from pvi.report.paper import paper_numbers, paper_table, table1, to_markdown_pairs, write_paper_table, write_table1
from pvi.report.results import collect_experiments, collect_other_protocol, collect_results, identity_from_name
from pvi.train import tracking

CFG = ClaimConfig(metric="fde_3s_n20", flat_max_rel_range=0.25, min_bin_targets=5)
H = (1, 2, 3)
# run key -> (method, pp, pv, visual, base FDE@3s on europvi, on nuscenes); FDE at h s = base * h / 3
RUNS = {
    "cv": ("cv", False, False, "none", 2.0, 1.0),
    "tpp_pp": ("trajectron_pp", True, False, "none", 0.60, 0.160),
    "tpp_pppv": ("trajectron_pp", True, True, "none", 0.54, 0.155),   # P-V gain 0.06 vs 0.005: holds
    "jbcvae_pp": ("joint_beta_cvae", True, False, "none", 0.56, 0.140),
    "jbcvae_pppv": ("joint_beta_cvae", True, True, "none", 0.51, 0.130),  # beats tpp on both: holds
    "cvae": ("cvae", False, False, "none", 0.60, 0.20),
    "beta_cvae": ("beta_cvae", False, False, "none", 0.62, 0.17),    # worse than cvae on europvi: does not hold
}
CA = {"europvi": [0.9, 0.6, 0.5], "nuscenes": [0.15, 0.16, 0.15]}  # error per bin 0-5, 5-8, ge8 m


def _tags(**kw) -> dict[str, str]:
    return {k: str(v).lower() if isinstance(v, bool) else str(v) for k, v in kw.items()}


def _eval_run(client, exp: str, metrics: dict[str, float], **tags) -> str:
    from mlflow.entities import Metric

    run = client.create_run(exp, tags=_tags(stage="evaluate", **tags))
    client.log_batch(run.info.run_id, metrics=[Metric(k, v, 0, 0) for k, v in metrics.items()])
    client.set_terminated(run.info.run_id, "FINISHED")
    return run.info.run_id


def _metrics(base: float, ca: list[float] | None = None) -> dict[str, float]:
    m = {}
    for h in H:
        m[f"test/fde_{h}s_n20"] = base * h / 3
        m[f"test/ade_{h}s_n20"] = base * h / 6
        m[f"test/fde_{h}s_n3"] = 2 * base * h / 3
        m[f"test/nll_{h}s"] = -3.0 + h
    for (label, n), err in zip((("ca_0-5m", 10), ("ca_5-8m", 20), ("ca_ge8m", 30)), ca or []):
        m[f"test/{label}/fde_3s_n20"] = err
        m[f"test/{label}/n_targets"] = n
    m["test/ca_unknown/n_targets"] = 3
    return m


@pytest.fixture(scope="module")
def store(tmp_path_factory):
    """(metrics folder, MLflow client) of the hand-made store; the env var points at it."""
    root = tmp_path_factory.mktemp("store")
    mp = pytest.MonkeyPatch()
    mp.setenv("MLFLOW_TRACKING_URI", f"sqlite:///{root / 'mlflow.db'}")
    (root / "dvc.yaml").write_text("stages: {}\n")
    mp.chdir(root)
    import mlflow
    from mlflow.entities import Metric

    exp = tracking.setup_experiment()
    client = mlflow.MlflowClient()
    metrics_dir = root / "metrics"
    for ds_i, ds in enumerate(("europvi", "nuscenes")):
        for run, (method, pp, pv, visual, *base) in RUNS.items():
            ca = CA[ds] if method in ("joint_beta_cvae", "beta_cvae") else None
            m = _metrics(base[ds_i], ca)
            train = client.create_run(exp, tags=_tags(stage="train", dataset=ds, run=run))
            client.log_batch(train.info.run_id, metrics=[
                Metric(k, v, 0, e) for e in range(3) for k, v in (("train/loss", 3.0 - e), ("val/fde_3s_n20", 1.0 - 0.1 * e))])
            client.set_terminated(train.info.run_id, "FINISHED")
            _eval_run(client, exp, m, dataset=ds, run=run, method=method, pp=pp, pv=pv, visual=visual,
                      protocol="leak_free", data_hash=f"d{ds}", params_hash=f"p{run}", experiment="in_domain",
                      train_run_id=train.info.run_id)
            path = metrics_dir / ds / f"{run}.json"
            path.parent.mkdir(parents=True, exist_ok=True)
            path.write_text(json.dumps({**m, "data_hash": f"d{ds}", "params_hash": f"p{run}"}))
    # a paper-protocol evaluation of one run on the same data (protocol gap)
    _eval_run(client, exp, _metrics(0.50), dataset="europvi", run="jbcvae_pppv", method="joint_beta_cvae", pp=True,
              pv=True, visual="none", protocol="paper", data_hash="deuropvi", params_hash="other")
    # transfer: trained on nuScenes, evaluated on Euro-PVI; only Trajectron++ P-P+P-V
    t = _metrics(0.63)
    _eval_run(client, exp, t, experiment="transfer", dataset="europvi_2hz", eval_dataset="europvi_2hz",
              train_dataset="nuscenes", run="tpp_pppv", method="trajectron_pp", pp=True, pv=True, visual="none",
              protocol="leak_free", data_hash="dt", params_hash="pt")
    # joint: two evaluations of one run trained on different sets share data and params hashes;
    # the file names (as dvc.yaml writes them) tell them apart: the evaluate stage's JSON has no
    # train_dataset / run fields
    (metrics_dir / "joint").mkdir()
    for train_set, base in (("nuscenes", 0.31), ("nuscenes+europvi", 0.30)):
        j = _metrics(base)
        _eval_run(client, exp, j, experiment="joint", dataset="nuscenes", eval_dataset="nuscenes", train_dataset=train_set,
                  run="jbcvae_pp", method="joint_beta_cvae", pp=True, pv=False, visual="none", protocol="leak_free",
                  data_hash="dj", params_hash="pj")
        (metrics_dir / "joint" / f"{train_set}-jbcvae_pp.json").write_text(json.dumps(
            {**j, "data_hash": "dj", "params_hash": "pj"}))
    (metrics_dir / "transfer").mkdir()
    (metrics_dir / "transfer" / "tpp_pppv.json").write_text(json.dumps({**t, "data_hash": "dt", "params_hash": "pt"}))
    yield metrics_dir, client
    mp.undo()


@pytest.fixture(scope="module")
def long(store):
    metrics_dir, _ = store
    in_domain = collect_results(metrics_dir, list(RUNS), ["europvi", "nuscenes"])
    return pd.concat([in_domain, collect_experiments(metrics_dir)], ignore_index=True)


def test_experiment_identity_from_file_names():
    assert identity_from_name("joint", "nuscenes+europvi-jbcvae_pp") == {"train_dataset": "nuscenes+europvi", "run": "jbcvae_pp"}
    assert identity_from_name("joint", "nuscenes-jbcvae_pppv") == {"train_dataset": "nuscenes", "run": "jbcvae_pppv"}
    assert identity_from_name("joint", "nodash") == {}
    assert identity_from_name("transfer", "tpp_pppv") == {"run": "tpp_pppv"}


def test_joint_evaluations_with_equal_hashes_are_told_apart(long):
    joint = long[long["metric"] == "test/fde_3s_n20"]
    joint = joint[joint["run"] == "jbcvae_pp"]
    values = sorted(joint[joint["dataset"] == "nuscenes"]["value"].round(6).tolist())
    assert values == [0.14, 0.30, 0.31]  # in-domain, trained on nuScenes + Euro-PVI, on nuScenes


def test_collect_reads_in_domain_and_transfer(long):
    runs = long.drop_duplicates("mlflow_run_id")
    assert len(runs) == 2 * len(RUNS) + 3
    tr = runs[runs["experiment"] == "transfer"].iloc[0]
    assert (tr["dataset"], tr["train_dataset"], tr["method"]) == ("europvi_2hz", "nuscenes", "trajectron_pp")
    assert set(runs.loc[runs["experiment"] == "in_domain", "protocol"]) == {"leak_free"}


def test_table3_rows_columns_and_paper_numbers(long, tmp_path):
    t = paper_table(long, "table3")
    spec = paper_numbers()["tables"]["table3"]
    assert len(t) == len(spec["rows"]) + 1  # + cv, not a paper row
    assert t["label"].iloc[-1] == "cv (not in paper)"
    jb = t[(t["label"] == "Joint-beta-cVAE") & (t["P-V"] == "yes")].iloc[0]
    assert jb["run"] == "jbcvae_pppv"
    assert jb["fde_3s_n20"] == pytest.approx(0.51) and jb["fde_1s_n20"] == pytest.approx(0.17)
    assert jb["paper:fde_3s_n20"] == pytest.approx(0.51) and jb["paper:nll_3s"] == pytest.approx(-0.05)
    sg = t[t["label"] == "Social-GAN"].iloc[0]
    assert sg["run"] == "n/a" and math.isnan(sg["fde_3s_n20"]) and sg["paper:fde_1s_n20"] == pytest.approx(0.14)
    md = to_markdown_pairs(t, "table3").splitlines()
    assert md[0].startswith("| Method | Run | P-P | P-V | Best of N=20 1s | Best of N=20 2s | Best of N=20 3s | KDE NLL 1s")
    text = "\n".join(md)
    assert "| Joint-beta-cVAE | jbcvae_pppv | yes | yes | 0.17 (0.09) | 0.34 (0.27) | 0.51 (0.51) | -2.00 (-3.75) |" in text
    assert "| Social-GAN | n/a | yes | -- | n/a (0.14) |" in text
    md_p, tex_p, csv_p = write_paper_table(t, "table3", tmp_path)
    tex = tex_p.read_text()
    assert r"\multicolumn{3}{c}{Best of N=20} & \multicolumn{3}{c}{KDE NLL}" in tex
    assert "Joint-beta-cVAE & yes & yes & 0.17 & 0.34 & 0.51 & -2.00 & -1.00 & 0.00" in tex
    assert pd.read_csv(csv_p)["paper:fde_3s_n20"].iloc[0] == pytest.approx(0.65)


def test_transfer_and_joint_tables_show_na_for_missing_runs(long):
    t4 = paper_table(long, "table4")
    assert t4["fde_3s_n20"].iloc[0] == pytest.approx(0.63)  # Trajectron++ transfer
    assert math.isnan(t4["fde_3s_n20"].iloc[1])  # no Joint-beta-cVAE transfer run
    joint = paper_table(long, "appendix_joint")
    assert joint["fde_3s_n20"].tolist() == pytest.approx([0.31, 0.30]) and joint["nuScenes"].tolist() == ["yes", "yes"]
    assert joint["Euro-PVI"].tolist() == ["--", "yes"]
    n3 = paper_table(long, "appendix_n3")
    assert n3["fde_3s_n3"].tolist() == pytest.approx([1.08, 1.02])


def test_claims_hold_fail_and_not_evaluated(long):
    claims = {c.key: c for c in check_claims(long, CFG)}
    assert claims["jbcvae_beats_tpp"].verdict == HOLDS
    assert "europvi joint_beta_cvae 0.5100 < trajectron_pp 0.5400" in claims["jbcvae_beats_tpp"].details
    assert claims["beta_cvae_beats_cvae"].verdict == FAILS
    assert claims["pv_gain_larger_on_europvi"].verdict == HOLDS
    assert any("social_gan" in m for m in claims["pv_gain_larger_on_europvi"].missing)
    assert claims["camera_lidar_helps"].verdict == NOT_EVALUATED
    assert claims["camera_lidar_helps"].missing == ["in_domain:europvi/joint_beta_cvae(pp=true,pv=true,visual=camera+lidar)"]
    tr = claims["transfer_worse"]
    assert tr.verdict == NOT_EVALUATED and tr.missing == ["transfer/joint_beta_cvae(pp=true,pv=true,visual=none)"]
    assert "trajectron_pp trained on europvi 0.5400 < trained on nuscenes 0.6300" in tr.details
    # Euro-PVI: 0.9 at 0-5 m is the maximum; nuScenes: range 0.01 / mean 0.1533 = 0.065 <= 0.25
    assert claims["error_vs_distance"].verdict == HOLDS


def test_error_vs_distance_claim_fails_when_not_flat(long):
    worse = long.copy()
    worse.loc[(worse["dataset"] == "nuscenes") & (worse["metric"] == "test/ca_0-5m/fde_3s_n20"), "value"] = 0.5
    c = {c.key: c for c in check_claims(worse, CFG)}["error_vs_distance"]
    assert c.verdict == FAILS and any("relative range" in d and "> 0.25" in d for d in c.details)


def test_table1_paper_columns(tmp_path):
    stats = {"europvi": {"table1": {"sequences": 1077, "hours": 2.2049, "ped_tracks": 6177, "bike_tracks": 1581,
                                    "sensors": {"camera": {"files": True}, "lidar": {"files": False}}}, "data": "simulated"},
             "nuscenes": {"table1": {"sequences": 850, "hours": 4.72, "ped_tracks": 9142, "bike_tracks": 550,
                                     "sensors": {"camera": {"files": True}}}, "data": "real: /data/nuscenes"}}
    t = table1(stats)
    assert t["Dataset"].tolist() == ["europvi", "nuscenes"]
    md, tex, csv = write_table1(t, tmp_path)
    lines = md.read_text().splitlines()
    assert lines[2] == ("| Dataset | Location | Scenes | Length (h) | Pedestrians | Bicyclists | Front Camera | Lidar "
                        "| Seg. Maps | IMU | Data |")
    assert lines[4] == ("| europvi | n/a (Europe) | 1077 (1077) | 2.20 (2.20) | 6177 (6177) | 1581 (1581) | yes (yes) "
                        "| no (yes) | n/a (yes) | n/a (yes) | simulated |")
    assert "| nuscenes | n/a (North Am. & Asia) | 850 (1000) |" in lines[5]
    assert pd.read_csv(csv)["paper:Scenes"].tolist() == [1077, 1000]


def test_report_md_and_protocol_gap(long, tmp_path):
    other = collect_other_protocol(long[long["experiment"] == "in_domain"], ("leak_free", "paper"))
    assert other["run"].unique().tolist() == ["jbcvae_pppv"]
    params = {"datasets": {"europvi": {"source": "simulated", "raw": "data/raw/europvi"},
                           "nuscenes": {"source": "real", "raw": "/data/nuscenes"}},
              "protocol": "leak_free",
              "evaluate": {"n_samples": [20, 3], "best_of": "agent", "nll_log_pdf_min": -20.0, "horizons_s": [1, 2, 3]}}
    claims = check_claims(long, CFG)
    path = write_report(tmp_path / "reports" / "REPORT.md", params, {"europvi": {"data": "simulated"}}, claims, long,
                        other, "fde_3s_n20", [tmp_path / "reports" / "tables" / "table3.md"])
    text = path.read_text()
    assert "- **nuscenes**: real data at `/data/nuscenes`" in text
    assert "| Joint-beta-cVAE beats Trajectron++ on both datasets | **holds** |" in text
    assert "| beta-cVAE beats cVAE on both datasets | **does not hold** |" in text
    assert "**not evaluated (missing runs: in_domain:europvi/joint_beta_cvae(pp=true,pv=true,visual=camera+lidar))**" in text
    assert "| europvi | jbcvae_pppv | 0.5100 | 0.5000 | -0.0100 |" in text
    assert "- `reports/tables/table3.md`" in text
    none = write_report(tmp_path / "r2" / "REPORT.md", params, None, claims, long, other.iloc[0:0], "fde_3s_n20", [])
    assert "dvc exp run -S protocol=paper" in none.read_text()


def _fig_cfg() -> fig.FigureConfig:
    return fig.FigureConfig(dpi=50, metric="fde_3s_n20", train_metric="train/loss",
                            select_metrics=("val/fde_3s_n20", "test/fde_3s_n20"), kin_examples=1, kin_smooth_s=0.3,
                            spike_accel_mps2=0.5, kin_context_s=2.0, qual_examples=1, qual_n_samples=4)


def test_error_vs_distance_and_curves_figures(long, tmp_path):
    data = fig.error_vs_distance_data(long, "fde_3s_n20", ["europvi", "nuscenes"])
    assert data["distance_m"].tolist() == [0.0, 5.0, 8.0] and data["bin"].tolist() == ["ca_0-5m", "ca_5-8m", "ca_ge8m"]
    assert data["europvi_joint_beta_cvae"].tolist() == pytest.approx(CA["europvi"])
    png = fig.plot_error_vs_distance(data, "fde_3s_n20", tmp_path / "evd.png", 50)
    curves = fig.training_curves(long, _fig_cfg())
    assert curves["europvi_tpp_pppv"]["train_loss"].tolist() == [3.0, 2.0, 1.0]
    assert curves["europvi_tpp_pppv"]["select_metric"].tolist() == pytest.approx([1.0, 0.9, 0.8])
    png2 = fig.plot_training_curves(curves, tmp_path / "curves.png", 50)
    again = fig.plot_training_curves(curves, tmp_path / "curves2.png", 50)
    assert png.stat().st_size > 1000 and png2.read_bytes() == again.read_bytes()  # deterministic bytes
    empty = fig.plot_qualitative([], tmp_path / "q.png", _fig_cfg())  # no models: a placeholder, no crash
    assert empty.stat().st_size > 0


def test_spikes_are_local_maxima_above_threshold():
    v = np.array([0.0, 2.0, 1.0, 0.4, 0.6, 0.2, np.nan, 3.0, 1.0, 1.2, 1.2, 0.1, 5.0])
    assert fig.spikes(v, 0.5).tolist() == [1, 4, 9]  # 7: beside a gap; 12: the last value
    assert fig.spikes(v, 1.5).tolist() == [1]


def test_kinematics_figure_from_interim(tmp_path):
    """A pedestrian walking past the ego (closest at frame 20) in a hand-written interim folder."""
    folder = tmp_path / "interim" / "europvi"
    folder.mkdir(parents=True)
    frames = np.arange(41)
    rows = []
    for f in frames:
        rows.append(["s0", f, "ego", "ego", 0.5 * f, 0.0])
        rows.append(["s0", f, "7", "ped", 10.0, 20.0 - f + 0.3 * np.sin(f)])
    agents = pd.DataFrame(rows, columns=["sequence", "frame", "instance", "cls", "x", "y"])
    agents["timestamp"] = agents["frame"] * 100000
    agents["category"] = agents["cls"]
    for c in ("z", "yaw", "width", "length", "height"):
        agents[c] = np.nan
    agents.to_parquet(folder / "agents.parquet")
    pd.DataFrame({"dataset": ["europvi"], "sequence": ["s0"], "source_split": ["train"], "location": ["x"], "dt": [0.1],
                  "n_frames": [41], "has_ego": [True]}).to_parquet(folder / "sequences.parquet")
    ex = fig.kinematics_examples({"europvi": folder}, _fig_cfg())
    dist = np.hypot(0.5 * frames - 10.0, 20.0 - frames + 0.3 * np.sin(frames))
    assert len(ex) == 1 and ex[0]["instance"] == "7" and ex[0]["closest_m"] == pytest.approx(dist.min())
    s = ex[0]["series"]["ego"]
    assert s["t"].min() == pytest.approx(-2.0) and s["t"].max() == pytest.approx(2.0)
    assert np.nanmedian(s["speed"]) == pytest.approx(5.0, rel=1e-6)  # 0.5 m per 0.1 s
    png = fig.plot_kinematics(ex, tmp_path / "kin.png", _fig_cfg())
    assert png.stat().st_size > 1000


def test_qualitative_figure_samples_models_from_mlflow_artifacts(store, tmp_path):
    """Untrained Trajectron++ and Joint-beta-cVAE logged as train-run artifacts are loaded back
    (weights_only) and sampled on the test windows whose target comes closest to the ego."""
    import sys

    import torch
    import yaml

    import mlflow
    from pvi.models import build_model
    from pvi.report.results import RESULT_COLUMNS

    sys.path.insert(0, str(Path(__file__).parent))
    from synth_windows import straight_windows

    repo = Path(__file__).resolve().parents[2]
    models = yaml.safe_load((repo / "params.yaml").read_text())["models"]
    small = {"latent_dim": 4, "embed_dim": 8, "hidden": 8, "mlp_hidden": 8, "attn_hidden": 8, "history_dim": 8,
             "edge_dim": 8, "future_dim": 8, "decoder_dim": 8, "n_latent": 4, "p_z_x_hidden": 8, "q_z_xy_hidden": 8}
    models = {m: {k: small.get(k, v) for k, v in models[m].items()} for m in ("trajectron_pp", "joint_beta_cvae")}
    folder = tmp_path / "processed" / "europvi"
    w = straight_windows(n_windows=4, approaches=(3.0, 9.0, 1.5, float("nan")))
    w.save(folder / "windows")
    pd.DataFrame({"sequence": sorted(set(w.windows["sequence"])), "split": "test"}).to_parquet(folder / "splits.parquet")
    client, exp = store[1], tracking.setup_experiment()
    rows = []
    for method in ("trajectron_pp", "joint_beta_cvae"):
        torch.manual_seed(0)
        model = build_model(method, models[method], True, True, "none")
        out = tmp_path / method
        out.mkdir()
        torch.save(model.state_dict(), out / "model.pt")
        config = {"method": method, "cfg": models[method], "pp": True, "pv": True, "visual": "none",
                  "protocol": "leak_free", "dataset": "europvi", "run": method, "params_hash": "x", "data_hash": "y"}
        (out / "config.json").write_text(json.dumps(config))
        train = client.create_run(exp, tags={"stage": "train"})
        for name in ("config.json", "model.pt"):
            client.log_artifact(train.info.run_id, str(out / name))
        rows.append(["europvi", method, method, "true", "true", "none", "test/fde_3s_n20", 1.0, f"eval-{method}",
                     "in_domain", "europvi", "leak_free", train.info.run_id, "y"])
    long = pd.DataFrame(rows, columns=RESULT_COLUMNS)
    params = {"protocol": "leak_free", "seed": 1, "evaluate": {"batch_size": 4}}
    ex = fig.qualitative_samples(long, {"europvi": folder, "nuscenes": tmp_path / "none"}, params, _fig_cfg())
    assert len(ex) == 1 and ex[0]["windows"].n_windows == 1  # qual_examples = 1; nuscenes has no runs
    chosen = ex[0]["windows"]
    assert np.nanmin(chosen.agents["closest_approach"]) == pytest.approx(1.5)
    n_t = int(chosen.is_target.sum())
    assert {k: v.shape for k, v in ex[0]["samples"].items()} == {
        "trajectron_pp": (4, n_t, chosen.pred_len, 2), "joint_beta_cvae": (4, n_t, chosen.pred_len, 2)}
    again = fig.qualitative_samples(long, {"europvi": folder}, params, _fig_cfg())
    assert np.array_equal(again[0]["samples"]["joint_beta_cvae"], ex[0]["samples"]["joint_beta_cvae"])  # seeded
    png = fig.plot_qualitative(ex, tmp_path / "q.png", _fig_cfg())
    assert png.stat().st_size > 5000
    assert mlflow.get_tracking_uri().startswith("sqlite:")
