"""The paper tables, claims with intervals, the sanity rows, figures and REPORT.md on a hand-made
MLflow store (SQLite file in tmp_path) with known numbers: per-seed evaluate runs tagged as the
evaluate stage tags them, their metrics JSON files and per-target parquets (the means of the runs
are the means of the parquets), and the transfer / joint runs."""
from __future__ import annotations

import hashlib
import json
import math
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from pvi.data.schema import CLASS_ID
from pvi.metrics import aggregate
from pvi.report import figures as fig
from pvi.report.claims import (
    BEATS, FAILS, HOLDS, INCONCLUSIVE, NOT_EVALUATED, WORSE, ClaimConfig, check_claims, flagged, sanity,
)
from pvi.report.document import write_report
from pvi.report.intervals import IntervalConfig, TargetStore
from pvi.report.paper import paper_numbers, paper_table, table1, to_markdown_pairs, write_paper_table, write_table1
from pvi.report.results import (
    aggregate_seeds, collect_budget, collect_experiments, collect_other_protocol, collect_results, identity_from_name,
)
from pvi.train import tracking
from pvi.train.evaluation import write_targets

BINS = (0.0, 5.0, 8.0)
CFG = ClaimConfig(metric="fde_3s_n20", flat_max_rel_range=0.25, min_bin_targets=5, distance_bins_m=BINS,
                  intervals=IntervalConfig(confidence=0.95))
H = (1, 2, 3)
SEEDS = (0, 1, 2)
SEED_OFFSET = (-0.002, 0.0, 0.002)  # added to every target of a seed: the seeds' means differ by this
NOISE = 0.01  # per-target noise (zero mean over a seed's targets), independent between runs
# run key -> (method, pp, pv, visual, base FDE@3s on europvi, on nuscenes); FDE at h s = base * h / 3
RUNS = {
    "cv": ("cv", False, False, "none", 2.0, 1.0),
    "cv_sampled": ("cv_sampled", False, False, "none", 0.58, 0.150),
    "tpp_pp": ("trajectron_pp", True, False, "none", 0.60, 0.160),
    "tpp_pppv": ("trajectron_pp", True, True, "none", 0.54, 0.155),   # P-V gain 10 % vs 3.1 %: holds
    "jbcvae_pp": ("joint_beta_cvae", True, False, "none", 0.56, 0.140),
    "jbcvae_pppv": ("joint_beta_cvae", True, True, "none", 0.51, 0.130),  # beats tpp on both: holds
    "cvae": ("cvae", False, False, "none", 0.60, 0.150),
    "beta_cvae": ("beta_cvae", False, False, "none", 0.62, 0.17),    # worse than cvae: does not hold
}
# closest approach of the 60 targets: 10 in 0-5 m, 20 in 5-8 m, 30 beyond 8 m
APPROACH = np.repeat([2.0, 6.0, 20.0], [10, 20, 30])
# per-bin offsets of every in-domain run, zero mean over the targets: Euro-PVI highest at close
# approach (base + 0.3 at 0-5 m); nuScenes flat (+-0.005)
BIN_OFFSET = {"europvi": (0.3, 0.0, -0.1), "nuscenes": (0.005, 0.0, -0.005 / 3)}


COMMIT, OTHER_COMMIT = "f9d2caa6f00f2936d74233f9250e6309f502cf90", "4be22a4b" + "0" * 32  # the train runs' code


def _tags(**kw) -> dict[str, str]:
    return {k: str(v).lower() if isinstance(v, bool) else str(v) for k, v in kw.items()}


def _rng(*key) -> np.random.Generator:
    return np.random.default_rng(int.from_bytes(hashlib.sha256(repr(key).encode()).digest()[:4], "little"))


def _per_target(key: tuple, base: float, offsets: tuple[float, ...] | None = None) -> dict[int, dict[str, np.ndarray]]:
    """Per seed: every metric of 60 targets; the FDE@3s of seed s has mean base + SEED_OFFSET[s] (+ the
    bin offset in each closest-approach bin)."""
    rng = _rng(*key)
    bin_of = np.searchsorted(BINS, APPROACH, side="right") - 1  # 0, 1, 2
    shift = np.zeros(len(APPROACH)) if offsets is None else np.asarray(offsets)[bin_of]
    out = {}
    for s, off in zip(SEEDS, SEED_OFFSET):
        eps = rng.normal(size=len(APPROACH)) * NOISE
        for b in range(3):  # zero mean in every closest-approach bin (so overall too)
            eps[bin_of == b] -= eps[bin_of == b].mean()
        fde3 = base + off + shift + eps  # (60,)
        m = {}
        for h in H:
            m[f"fde_{h}s_n20"] = fde3 * h / 3
            m[f"ade_{h}s_n20"] = fde3 * h / 6
            m[f"fde_{h}s_n3"] = 2 * fde3 * h / 3
            m[f"nll_{h}s"] = np.full(len(APPROACH), -3.0 + h)
        out[s] = m
    return out


def _write(client, exp, metrics_dir: Path, json_path: Path, per_target, run_tags: dict, identity: dict) -> dict[int, str]:
    """Per-seed MLflow evaluate runs, the metrics JSON (means over seeds) and the per-target parquet."""
    from mlflow.entities import Metric

    cls = np.full(len(APPROACH), CLASS_ID["ped"])
    ids, tables, means = {}, [], {}
    for s, values in per_target.items():
        m = aggregate(values, cls, prefix="test", closest_approach=APPROACH, distance_bins_m=BINS)
        m["test/nll_n_targets"] = len(APPROACH)
        run = client.create_run(exp, tags=_tags(stage="evaluate", seed=s, **run_tags))
        client.log_batch(run.info.run_id, metrics=[Metric(k, float(v), 0, 0) for k, v in m.items()])
        client.set_terminated(run.info.run_id, "FINISHED")
        ids[s] = run.info.run_id
        means[s] = m
        tables.append(pd.DataFrame({"seed": s, "sequence": [f"q{i // 6}" for i in range(len(APPROACH))],
                                    "frame": np.arange(len(APPROACH)) % 6, "instance": [str(i) for i in range(len(APPROACH))],
                                    "window": np.arange(len(APPROACH)) // 6, "source_row": np.arange(len(APPROACH)),
                                    "cls": cls, "closest_approach": APPROACH,
                                    **{k: v.astype(np.float32) for k, v in values.items()}}))
    keys = means[SEEDS[0]]
    data = {k: round(float(np.mean([means[s][k] for s in SEEDS])), 4) for k in keys}
    targets = json_path.with_name(json_path.stem + ".targets.parquet")
    meta = {"data_hash": run_tags["data_hash"], "params_hash": run_tags["params_hash"], **identity}
    json_path.parent.mkdir(parents=True, exist_ok=True)
    json_path.write_text(json.dumps({**data, **meta, "seeds": list(SEEDS), "targets": targets.name}))
    write_targets(targets, pd.concat(tables, ignore_index=True), meta)
    return ids


@pytest.fixture(scope="module")
def store(tmp_path_factory):
    """(metrics folder, MLflow client) of the hand-made store; the env var points at it."""
    root = tmp_path_factory.mktemp("store")
    mp = pytest.MonkeyPatch()
    mp.setenv("MLFLOW_TRACKING_URI", f"sqlite:///{root / 'mlflow.db'}")
    (root / "dvc.yaml").write_text("stages: {}\n")
    mp.chdir(root)
    import mlflow
    from mlflow.entities import Metric, Param

    exp = tracking.setup_experiment()
    client = mlflow.MlflowClient()
    metrics_dir = root / "metrics"
    for ds_i, ds in enumerate(("europvi", "nuscenes")):
        for run, (method, pp, pv, visual, *base) in RUNS.items():
            offsets = BIN_OFFSET[ds]  # a per-target difficulty every method shares (paired differences cancel it)
            learned = method not in ("cv", "cv_sampled")
            train_ids = {}
            for s in SEEDS:
                commit = OTHER_COMMIT if (ds, run, s) == ("nuscenes", "tpp_pp", 2) else COMMIT
                train = client.create_run(exp, tags=_tags(stage="train", dataset=ds, run=run, seed=s, git_commit=commit))
                client.log_batch(train.info.run_id, metrics=[
                    Metric(k, v, 0, e) for e in range(3) for k, v in (("train/loss", 3.0 - e), ("val/fde_3s_n20", 1.0 - 0.1 * e))]
                    + [Metric("steps", 300.0 if learned else 0.0, 0, 0),
                       Metric("plateaued", float(learned and not (run == "tpp_pp" and s == 2)), 0, 0),
                       Metric("wall_time_s", 12.5, 0, 0)],
                    params=[Param("train.max_steps", "600" if learned else "0")])
                client.set_terminated(train.info.run_id, "FINISHED")
                train_ids[s] = train.info.run_id
            per_target = _per_target((ds, run), base[ds_i], offsets)
            for s in SEEDS:  # the evaluate runs name their seed's train run
                per_target[s]["_train"] = train_ids[s]
            tags = dict(dataset=ds, run=run, method=method, pp=pp, pv=pv, visual=visual, protocol="leak_free",
                        data_hash=f"d{ds}", params_hash=f"p{run}", experiment="in_domain")
            _write_with_train(client, exp, metrics_dir, metrics_dir / ds / f"{run}.json", per_target, tags,
                              {"run": run, "train_dataset": ds, "eval_dataset": ds, "experiment": "in_domain"})
    # a paper-protocol evaluation of one run on the same data (protocol gap), every seed
    _write(client, exp, root / "other", root / "other" / "x.json", _per_target(("paper",), 0.50),
           dict(dataset="europvi", run="jbcvae_pppv", method="joint_beta_cvae", pp=True, pv=True, visual="none",
                protocol="paper", data_hash="deuropvi", params_hash="other"), {})
    # transfer, on the Euro-PVI test windows at 2 Hz: Trajectron++ P-P+P-V trained on nuScenes (0.63) and
    # on Euro-PVI @ 2 Hz (0.54, the like-with-like reference); no Joint-beta-cVAE.  Joint: two evaluations
    # of one run trained on different sets share data and params hashes; the identity fields of their
    # JSONs (and the file names) tell them apart
    experiments = [("transfer", "europvi_2hz", train_set, "tpp_pppv", "trajectron_pp", True, base, "t")
                   for train_set, base in (("nuscenes", 0.63), ("europvi_2hz", 0.54))]
    experiments += [("joint", "nuscenes", train_set, "jbcvae_pp", "joint_beta_cvae", False, base, "j")
                    for train_set, base in (("nuscenes", 0.31), ("nuscenes+europvi", 0.30))]
    for experiment, eval_ds, train_set, run, method, pv, base, h in experiments:
        _write(client, exp, metrics_dir, metrics_dir / experiment / f"{train_set}-{run}.json",
               _per_target((experiment, train_set), base),
               dict(experiment=experiment, dataset=eval_ds, eval_dataset=eval_ds, train_dataset=train_set, run=run,
                    method=method, pp=True, pv=pv, visual="none", protocol="leak_free", data_hash=f"d{h}",
                    params_hash=f"p{h}"),
               {"run": run, "train_dataset": train_set, "eval_dataset": eval_ds, "experiment": experiment})
    yield metrics_dir, client
    mp.undo()


def _write_with_train(client, exp, metrics_dir, json_path, per_target, tags, identity):
    """``_write`` with each seed's evaluate run tagged with its train run."""
    train = {s: v.pop("_train") for s, v in per_target.items()}
    ids = _write(client, exp, metrics_dir, json_path, per_target, tags, identity)
    for s, rid in ids.items():
        client.set_tag(rid, "train_run_id", train[s])
    return ids


@pytest.fixture(scope="module")
def per_seed(store):
    metrics_dir, _ = store
    in_domain = collect_results(metrics_dir, list(RUNS), ["europvi", "nuscenes"])
    return pd.concat([in_domain, collect_experiments(metrics_dir)], ignore_index=True)


@pytest.fixture(scope="module")
def long(per_seed):
    return aggregate_seeds(per_seed)


@pytest.fixture(scope="module")
def targets(per_seed):
    return TargetStore(per_seed)


def test_experiment_identity_from_file_names():
    assert identity_from_name("joint", "nuscenes+europvi-jbcvae_pp") == {"train_dataset": "nuscenes+europvi", "run": "jbcvae_pp"}
    assert identity_from_name("joint", "nuscenes-jbcvae_pppv") == {"train_dataset": "nuscenes", "run": "jbcvae_pppv"}
    assert identity_from_name("transfer", "europvi_2hz-tpp_pp") == {"train_dataset": "europvi_2hz", "run": "tpp_pp"}
    assert identity_from_name("joint", "nodash") == {}
    assert identity_from_name("transfer", "tpp_pppv") == {"run": "tpp_pppv"}  # the layout before the 2 Hz reference


def test_joint_evaluations_with_equal_hashes_are_told_apart(long):
    joint = long[long["metric"] == "test/fde_3s_n20"]
    joint = joint[joint["run"] == "jbcvae_pp"]
    values = sorted(joint[joint["dataset"] == "nuscenes"]["value"].round(6).tolist())
    assert values == [0.14, 0.30, 0.31]  # in-domain, trained on nuScenes + Euro-PVI, on nuScenes


def test_collect_reads_every_seed_and_aggregates(per_seed, long):
    runs = per_seed.drop_duplicates("mlflow_run_id")
    assert len(runs) == (2 * len(RUNS) + 4) * len(SEEDS)  # every seed of every evaluation
    groups = long.drop_duplicates("group")
    assert len(groups) == 2 * len(RUNS) + 4
    tr = groups[(groups["experiment"] == "transfer") & (groups["train_dataset"] == "nuscenes")].iloc[0]
    assert (tr["dataset"], tr["method"], tr["group"]) == ("europvi_2hz", "trajectron_pp", "transfer:nuscenes>europvi_2hz/tpp_pppv")
    assert set(groups.loc[groups["experiment"] == "in_domain", "protocol"]) == {"leak_free"}
    row = long[(long["group"] == "in_domain:europvi>europvi/tpp_pppv") & (long["metric"] == "test/fde_3s_n20")].iloc[0]
    assert row["value"] == pytest.approx(0.54) and row["n_seeds"] == 3
    assert row["spread"] == pytest.approx(0.002)  # std of the seed means 0.538, 0.540, 0.542
    assert len(row["mlflow_run_id"].split(",")) == 3


def test_table3_rows_columns_and_paper_numbers(long, tmp_path):
    t = paper_table(long, "table3")
    spec = paper_numbers()["tables"]["table3"]
    assert len(t) == len(spec["rows"]) + 2  # + cv, cv_sampled: not paper rows
    assert t["label"].iloc[-2:].tolist() == ["cv (not in paper)", "cv_sampled (not in paper)"]
    jb = t[(t["label"] == "Joint-beta-cVAE") & (t["P-V"] == "yes")].iloc[0]
    assert jb["run"] == "jbcvae_pppv"
    assert jb["fde_3s_n20"] == pytest.approx(0.51) and jb["fde_1s_n20"] == pytest.approx(0.17)
    assert jb["sd:fde_3s_n20"] == pytest.approx(0.002)
    assert jb["paper:fde_3s_n20"] == pytest.approx(0.51) and jb["paper:nll_3s"] == pytest.approx(-0.05)
    sg = t[t["label"] == "Social-GAN"].iloc[0]
    assert sg["run"] == "n/a" and math.isnan(sg["fde_3s_n20"]) and sg["paper:fde_1s_n20"] == pytest.approx(0.14)
    md = to_markdown_pairs(t, "table3").splitlines()
    assert md[0].startswith("| Method | Run | P-P | P-V | Best of N=20 1s | Best of N=20 2s | Best of N=20 3s | KDE NLL 1s")
    text = "\n".join(md)
    assert "| Joint-beta-cVAE | jbcvae_pppv | yes | yes | 0.17±0.00 (0.09) | 0.34±0.00 (0.27) | 0.51±0.00 (0.51) | -2.00±0.00 (-3.75) |" in text
    assert "| Social-GAN | n/a | yes | -- | n/a (0.14) |" in text
    md_p, tex_p, csv_p = write_paper_table(t, "table3", tmp_path)
    tex = tex_p.read_text()
    assert r"\multicolumn{3}{c}{Best of N=20} & \multicolumn{3}{c}{KDE NLL}" in tex
    assert "Joint-beta-cVAE & yes & yes & 0.17 & 0.34 & 0.51 & -2.00 & -1.00 & 0.00" in tex
    assert pd.read_csv(csv_p)["paper:fde_3s_n20"].iloc[0] == pytest.approx(0.65)
    assert "mean ± standard deviation over seeds" in md_p.read_text()


def test_transfer_and_joint_tables_show_na_for_missing_runs(long):
    t4 = paper_table(long, "table4")
    assert t4["fde_3s_n20"].iloc[0] == pytest.approx(0.63)  # Trajectron++ trained on nuScenes
    assert math.isnan(t4["fde_3s_n20"].iloc[1])  # no Joint-beta-cVAE transfer run
    ref = t4[t4["label"].str.startswith("Trajectron++, trained on Euro-PVI @ 2 Hz")].iloc[0]
    assert ref["fde_3s_n20"] == pytest.approx(0.54) and math.isnan(ref["paper:fde_3s_n20"])
    joint = paper_table(long, "appendix_joint")
    assert joint["fde_3s_n20"].tolist() == pytest.approx([0.31, 0.30]) and joint["nuScenes"].tolist() == ["yes", "yes"]
    assert joint["Euro-PVI"].tolist() == ["--", "yes"]
    n3 = paper_table(long, "appendix_n3")
    assert n3["fde_3s_n3"].tolist() == pytest.approx([1.08, 1.02])


def test_claims_hold_fail_inconclusive_and_not_evaluated(long, targets):
    claims = {c.key: c for c in check_claims(long, targets, CFG)}
    jb = claims["jbcvae_beats_tpp"]
    assert jb.verdict == HOLDS and [p.verdict for p in jb.parts] == [HOLDS, HOLDS]
    europvi = jb.parts[0]
    assert europvi.label == "europvi: joint_beta_cvae+pp+pv vs trajectron_pp+pp+pv" and europvi.numbers == "0.5100 vs 0.5400"
    assert europvi.interval.estimate == pytest.approx(-0.03, abs=1e-6)
    assert europvi.interval.lo < -0.03 < europvi.interval.hi < 0  # the paired interval around -0.03, below 0
    assert europvi.interval.n_targets == {"europvi": 60} and europvi.interval.n_seeds == {
        "in_domain:europvi>europvi/jbcvae_pppv": 3, "in_domain:europvi>europvi/tpp_pppv": 3}
    assert claims["beta_cvae_beats_cvae"].verdict == FAILS  # 0.62 vs 0.60, 0.17 vs 0.15: excluded on the other side
    pv = claims["pv_gain_larger_on_europvi"]
    # trajectron_pp: (0.60 - 0.54) / 0.60 = 10 % vs (0.160 - 0.155) / 0.160 = 3.1 %; joint_beta_cvae 8.9 % vs 7.1 %
    assert {p.label: p.verdict for p in pv.parts}["trajectron_pp"] == HOLDS
    assert pv.parts[0].interval.estimate == pytest.approx(0.1 - 0.005 / 0.16, abs=1e-6)
    assert any("social_gan" in m for m in pv.missing) and pv.verdict == NOT_EVALUATED  # missing methods: never "holds"
    assert claims["camera_lidar_helps"].verdict == NOT_EVALUATED
    assert claims["camera_lidar_helps"].missing == ["in_domain:europvi/joint_beta_cvae(pp=true,pv=true,visual=camera+lidar)"]
    tr = claims["transfer_worse"]
    assert tr.verdict == NOT_EVALUATED
    assert tr.missing == [f"transfer:europvi_2hz/joint_beta_cvae(pp=true,pv=true,visual=none) trained on {t}"
                          for t in ("europvi_2hz", "nuscenes")]
    assert tr.parts[0].label == "trajectron_pp+pp+pv on europvi_2hz" and tr.parts[0].numbers == "0.5400 vs 0.6300"
    assert tr.parts[0].verdict == HOLDS
    # Euro-PVI: 0.81 at 0-5 m is the maximum; nuScenes: range 0.0067 / mean ~0.13 = 0.05 <= 0.25
    evd = claims["error_vs_distance"]
    assert evd.verdict == HOLDS and len(evd.parts) == 4
    assert "0-5m: 0.8100 (n=10)" in evd.parts[0].numbers
    again = {c.key: c for c in check_claims(long, targets, CFG)}  # seeded: the same intervals
    assert again["jbcvae_beats_tpp"].parts[0].interval == europvi.interval


def test_a_claim_with_a_difference_inside_the_noise_is_inconclusive(long, targets):
    """cvae and cv_sampled on nuScenes have the same mean (0.150): the interval contains 0."""
    rows = {r.group: r for r in sanity(long, targets, CFG)}
    same = rows["in_domain:nuscenes>nuscenes/cvae"]
    assert same.interval.lo < 0 < same.interval.hi and same.verdict == INCONCLUSIVE


def test_sanity_rows_and_marks(long, targets, tmp_path):
    rows = sanity(long, targets, CFG)
    by = {r.group: r for r in rows}
    assert not any(r.run in ("cv", "cv_sampled") for r in rows)  # baselines get no row
    assert by["in_domain:europvi>europvi/jbcvae_pppv"].verdict == BEATS  # 0.51 vs 0.58
    assert by["in_domain:europvi>europvi/tpp_pp"].verdict == WORSE  # 0.60 vs 0.58
    assert by["transfer:nuscenes>europvi_2hz/tpp_pppv"].note == "no cv_sampled evaluation on transfer:europvi_2hz"
    marks = {g: by[g].verdict for g in flagged(rows)}
    assert "in_domain:europvi>europvi/tpp_pp" in marks and "in_domain:europvi>europvi/jbcvae_pppv" not in marks
    t3 = paper_table(long, "table3", marks)
    tpp = t3[t3["run"] == "tpp_pp"].iloc[0]
    assert tpp["label"] == "Trajectron++ †" and tpp["sanity"] == WORSE
    assert t3[t3["run"] == "jbcvae_pppv"].iloc[0]["label"] == "Joint-beta-cVAE"
    md, tex, _ = write_paper_table(t3, "table3", tmp_path)
    assert "| Trajectron++ † | tpp_pp |" in md.read_text() and "† = does not beat sampled constant velocity" in md.read_text()
    assert r"Trajectron++ $^\dagger$ & yes & --" in tex.read_text()


def test_paired_comparisons_refuse_other_targets(per_seed, targets):
    with pytest.raises(ValueError, match="different test data"):
        targets.paired(["in_domain:europvi>europvi/cvae", "in_domain:nuscenes>nuscenes/cvae"], "fde_3s_n20")


def test_paired_comparisons_pair_a_visual_run_on_the_same_test_data(per_seed, tmp_path):
    """A camera / lidar run's data_hash also covers its features: pairing checks the test data's
    own hash (windows + splits, the parquet's test_data_hash), so it pairs with a run without
    features on the same windows and still refuses other windows."""
    from pvi.train.evaluation import TEST_HASH, read_targets

    store = TargetStore(per_seed)
    a, b = "in_domain:europvi>europvi/cvae", "in_domain:europvi>europvi/beta_cvae"
    df, meta = read_targets(store.paths[b])
    same, other = tmp_path / "same.targets.parquet", tmp_path / "other.targets.parquet"
    write_targets(same, df, {**meta, "data_hash": "dfeatures", TEST_HASH: meta["data_hash"]})
    write_targets(other, df, {**meta, "data_hash": "dfeatures", TEST_HASH: "dother"})
    store.hashes[b] = "dfeatures"
    store.paths[b] = str(same)
    mats, table = store.paired([a, b], "fde_3s_n20")
    assert mats[0].shape == mats[1].shape == (3, len(table)) and len(table) == 60
    store = TargetStore(per_seed)
    store.hashes[b], store.paths[b] = "dfeatures", str(other)
    with pytest.raises(ValueError, match="different test data"):
        store.paired([a, b], "fde_3s_n20")


def test_error_vs_distance_claim_fails_when_not_flat(long, tmp_path):
    """nuScenes beta-cVAE with +0.2 m in the 0-5 m bin: range / mean far above 0.25 -> does not hold."""
    from pvi.train.evaluation import read_targets

    store = TargetStore(long)
    group = "in_domain:nuscenes>nuscenes/beta_cvae"
    df, meta = read_targets(store.paths[group])
    df.loc[df["closest_approach"] < 5, "fde_3s_n20"] += 0.2
    path = tmp_path / "worse.targets.parquet"
    write_targets(path, df, meta)
    store.paths[group] = str(path)
    c = {c.key: c for c in check_claims(long, store, CFG)}["error_vs_distance"]
    part = next(p for p in c.parts if p.label == "nuscenes beta_cvae")
    assert part.verdict == FAILS and part.interval.lo > 0 and c.verdict == FAILS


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


def test_report_md_first_screen_and_protocol_gap(per_seed, long, targets, tmp_path):
    other = collect_other_protocol(per_seed[per_seed["experiment"] == "in_domain"], ("leak_free", "paper"))
    assert other["run"].unique().tolist() == ["jbcvae_pppv"] and sorted(other["seed"].unique()) == list(SEEDS)
    params = {"datasets": {"europvi": {"source": "simulated", "raw": "data/raw/europvi"},
                           "nuscenes": {"source": "real", "raw": "/data/nuscenes"}},
              "protocol": "leak_free",
              "train": {"max_steps": 600, "batch_size": 64, "val_every_steps": 50, "plateau_patience": 5,
                        "plateau_min_rel_improvement": 0.01, "seeds": list(SEEDS)},
              "evaluate": {"n_samples": [20, 3], "best_of": "agent", "nll_log_pdf_min": -20.0, "horizons_s": [1, 2, 3],
                           "nll_n_samples": 2000, "nll_max_windows": 200},
              "report": {"claims": {"confidence": 0.95}}}
    claims = check_claims(long, targets, CFG)
    rows = sanity(long, targets, CFG)
    budget = collect_budget(per_seed)
    trained = budget[budget["max_steps"] > 0]
    assert len(trained) == 2 * 6 * 3 and (trained["steps"] == 300).all()
    assert not trained.loc[(trained["run"] == "tpp_pp") & (trained["seed"] == 2), "plateaued"].iloc[0]
    path = write_report(tmp_path / "reports" / "REPORT.md", params, {"europvi": {"data": "simulated"}}, claims, long,
                        other, "fde_3s_n20", [tmp_path / "reports" / "tables" / "table3.md"], budget, rows)
    text = path.read_text()
    first = text.split("## Sanity")[0]  # the first screen: data, protocol, budget, seeds, intervals, verdicts
    assert "| Data | europvi: **SIMULATED**; nuscenes: **real** (`/data/nuscenes`) |" in first
    assert "KDE NLL from 2000 samples per target (Trajectron++: 2000) on the targets of a seeded subset of 200" in first
    assert "at most 600 optimiser steps of 64 windows, validation every 50 steps" in first
    assert "**34 of 36** distinct trainings (seeds) stopped on the plateau" in first
    assert "**NOT plateaued (budget ran out): europvi>europvi/tpp_pp seed 2 (300 steps), nuscenes>nuscenes/tpp_pp seed 2" in first
    assert "| Seeds | 3 per learned run (0, 1, 2)" in first and "Welch-Satterthwaite" in first and "Holm" in first
    # what each verdict rests on: the runs it compares plateaued / beat sampled CV, or which do not
    jb_row = next(line for line in first.splitlines() if line.startswith("| Joint-beta-cVAE beats Trajectron++"))
    assert jb_row.endswith("| plateaued: 4 of 4; beat cv_sampled: 3 of 4 (**not**: nuscenes>nuscenes/tpp_pppv) |")
    n = 2 * len(RUNS) * len(SEEDS)  # every in-domain seed's train run; one learned seed from another commit
    n_base = 2 * 2 * len(SEEDS)  # cv, cv_sampled on both datasets
    assert (f"| Code | **the train runs come from 2 commits**: `f9d2caa6f00f` ({n - 1} train runs: "
            f"{n - 1 - n_base} learned seeds, {n_base} baseline runs), `4be22a4b0000` (1 train runs: 1 learned seeds, "
            f"0 baseline runs) -- compare their rows with care |") in first
    assert "| Joint-beta-cVAE beats Trajectron++ on both datasets | **holds** | europvi: joint_beta_cvae+pp+pv vs" in first
    assert "| beta-cVAE beats cVAE on both datasets | **does not hold** |" in first
    assert "**not evaluated (missing runs: in_domain:europvi/joint_beta_cvae(pp=true,pv=true,visual=camera+lidar))**" in first
    assert f"**Sanity** (each learned run against sampled constant velocity, same test targets): " in first
    assert "- **nuscenes**: real data at `/data/nuscenes`" in text
    assert "| europvi | jbcvae_pppv | 0.5100 | 0.5000 | -0.0100 |" in text
    assert "| in_domain:europvi>europvi/tpp_pp | 300/300/300 | yes/yes/NO |" in text.replace("| 0/1/2 ", "")
    assert "- `reports/tables/table3.md`" in text
    none = write_report(tmp_path / "r2" / "REPORT.md", params, None, claims, long, other.iloc[0:0], "fde_3s_n20", [],
                        budget, rows)
    assert "dvc exp run -S protocol=paper" in none.read_text()


def _fig_cfg() -> fig.FigureConfig:
    return fig.FigureConfig(dpi=50, metric="fde_3s_n20", train_metric="train/loss",
                            select_metrics=("val/fde_3s_n20", "test/fde_3s_n20"), kin_examples=1, kin_smooth_s=0.3,
                            spike_accel_mps2=0.5, kin_context_s=2.0, qual_examples=1, qual_n_samples=4)


def test_error_vs_distance_and_curves_figures(per_seed, long, tmp_path):
    data = fig.error_vs_distance_data(long, "fde_3s_n20", ["europvi", "nuscenes"])
    assert data["distance_m"].tolist() == [0.0, 5.0, 8.0] and data["bin"].tolist() == ["ca_0-5m", "ca_5-8m", "ca_ge8m"]
    assert data["europvi_joint_beta_cvae"].tolist() == pytest.approx([0.81, 0.51, 0.41])
    png = fig.plot_error_vs_distance(data, "fde_3s_n20", tmp_path / "evd.png", 50)
    curves = fig.training_curves(per_seed, _fig_cfg())
    assert sorted(k for k in curves if k.startswith("europvi_tpp_pppv")) == [f"europvi_tpp_pppv_seed{s}" for s in SEEDS]
    assert curves["europvi_tpp_pppv_seed1"]["train_loss"].tolist() == [3.0, 2.0, 1.0]
    assert curves["europvi_tpp_pppv_seed1"]["select_metric"].tolist() == pytest.approx([1.0, 0.9, 0.8])
    assert curves["europvi_tpp_pppv_seed1"].columns.tolist() == ["step", "train_loss", "select_metric"]
    groups = fig.group_curves(curves)  # one figure row per dataset, one colour per run, a line per seed
    assert sorted(groups) == sorted({k.split("_", 1)[0] for k in curves})
    assert [d.attrs["seed"] for d in groups["europvi"]["tpp_pppv"]] == list(SEEDS)
    assert groups["europvi"]["tpp_pppv"][1]["train_loss"].tolist() == [3.0, 2.0, 1.0]
    assert sum(len(seeds) for runs in groups.values() for seeds in runs.values()) == sum(len(c) > 1 for c in curves.values())
    with pytest.raises(ValueError, match="no dataset / run / seed"):
        fig.group_curves({"x": pd.DataFrame({"step": [1, 2]})})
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
                  "protocol": "leak_free", "dataset": "europvi", "run": method, "seed": 0, "params_hash": "x",
                  "data_hash": "y"}
        (out / "config.json").write_text(json.dumps(config))
        train = client.create_run(exp, tags={"stage": "train"})
        for name in ("config.json", "model.pt"):
            client.log_artifact(train.info.run_id, str(out / name))
        rows.append(["europvi", method, method, "true", "true", "none", "test/fde_3s_n20", 1.0, f"eval-{method}",
                     "in_domain", "europvi", "leak_free", train.info.run_id, "y", 0, f"in_domain:europvi>europvi/{method}",
                     "", math.nan, 1])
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


def test_code_line_names_the_commit_of_every_trained_seed():
    from pvi.report.document import code_line

    one = pd.DataFrame({"git_commit": [COMMIT] * 3 + [""]})  # "" : an evaluation without a train run
    assert code_line(one) == "every train run of one commit: `f9d2caa6f00f` (3 train runs: 0 learned seeds, 3 baseline runs)"
    one["max_steps"] = [600.0, 600.0, 0.0, math.nan]  # two learned seeds and a baseline (as the Budget row counts)
    assert code_line(one) == "every train run of one commit: `f9d2caa6f00f` (3 train runs: 2 learned seeds, 1 baseline runs)"
    assert code_line(pd.DataFrame({"git_commit": [""]})) == "no train run found"
    assert code_line(pd.DataFrame(columns=["git_commit"])) == "no train run found"


def test_nll_rows_with_intervals_and_unequal_nll_targets(long, tmp_path):
    """Every in-domain evaluation's per-target NLL gets a row with its interval; a run whose NLL is
    missing on some targets is named in the report (it used to drop out silently)."""
    from pvi.report.claims import nll_rows
    from pvi.report.document import nll_section
    from pvi.train.evaluation import read_targets

    store = TargetStore(long)
    rows = {r.group: r for r in nll_rows(long, store, CFG, "nll_3s")}
    assert len(rows) == 2 * len(RUNS)
    jb = rows["in_domain:europvi>europvi/jbcvae_pppv"]
    assert jb.value == pytest.approx(0.0) and jb.n_targets == 60 and jb.interval.lo == pytest.approx(0.0)
    assert "- europvi: every run has its NLL on the same 60 targets." in nll_section(list(rows.values()))
    group = "in_domain:europvi>europvi/cvae"
    df, meta = read_targets(store.paths[group])
    df.loc[df["instance"].isin(["0", "1"]), "nll_3s"] = np.nan  # in every seed
    df.loc[(df["instance"] == "2") & (df["seed"] == 1), "nll_3s"] = np.nan  # in one seed
    path = tmp_path / "nan.targets.parquet"
    write_targets(path, df, meta)
    store = TargetStore(long)
    store.paths[group] = str(path)
    rows = {r.group: r for r in nll_rows(long, store, CFG, "nll_3s")}
    assert rows[group].n_targets == 57 and rows[group].note == "1 targets have nll_3s in some seeds only (left out)"
    text = "\n".join(nll_section(list(rows.values())))
    assert "- europvi: **not the same NLL targets**: most runs 60, europvi>europvi/cvae (57)" in text
    assert "| in_domain:europvi>europvi/cvae | +0.000 [+0.000, +0.000] (95 %) | 57 |" not in text  # "{:.3f}" format
    assert "| in_domain:europvi>europvi/cvae | 0.000 [0.000, 0.000] (95 %) | 57 |" in text


def test_budget_counts_each_training_once():
    """A transfer evaluation of an in-domain training shares its train run: counted once (the report
    said "11 of 99" for 87 distinct trainings)."""
    from pvi.report.document import budget_line

    rows = []
    for group, run_id, plat in (("in_domain:nuscenes>nuscenes/tpp_pppv", "t1", False),
                                ("transfer:nuscenes>europvi_2hz/tpp_pppv", "t1", False),
                                ("in_domain:europvi>europvi/tpp_pppv", "t2", True),
                                ("in_domain:europvi>europvi/cvae", "", True)):
        rows.append({"group": group, "experiment": group.split(":")[0], "dataset": "x", "train_dataset": "x",
                     "run": "r", "method": "m", "seed": 0, "max_steps": 600.0, "steps": 600.0, "plateaued": plat,
                     "wall_time_s": 1.0, "git_commit": "c", "train_run_id": run_id})
    params = {"train": {"max_steps": 600, "batch_size": 64, "val_every_steps": 50, "plateau_patience": 5,
                        "plateau_min_rel_improvement": 0.01}}
    line = budget_line(params, pd.DataFrame(rows))
    assert "**2 of 3** distinct trainings (seeds) stopped on the plateau" in line
    assert "NOT plateaued (budget ran out): nuscenes>nuscenes/tpp_pppv seed 0 (600 steps)" in line
    assert "europvi_2hz/tpp_pppv" not in line


def test_budget_table_shows_the_share_of_the_release_schedule():
    from pvi.report.document import budget_section, release_steps

    params = {"runs": {"tpp_pp": {}, "jbcvae_pp": {}}, "scene_runs": {"sophie_pp": {}}}
    paper = {"train.max_steps": 62000, "runs.tpp_pp.train.max_steps": 6200, "scene_runs.sophie_pp.train.max_steps": 20000}
    rel = release_steps(params, paper)
    assert rel == {"tpp_pp": 6200.0, "jbcvae_pp": 62000.0, "sophie_pp": 20000.0}
    budget = pd.DataFrame([{"group": "in_domain:europvi>europvi/tpp_pp", "run": "tpp_pp", "seed": s, "max_steps": 600.0,
                            "steps": st, "plateaued": False, "wall_time_s": 10.0} for s, st in ((0, 600.0), (1, 450.0), (2, 600.0))])
    text = "\n".join(budget_section(budget, rel))
    assert "| in_domain:europvi>europvi/tpp_pp | 0/1/2 | 600/450/600 | NO/NO/NO | 10/10/10 | 600 / 6200 = 9.7 % |" in text
    assert release_steps(params, None) == {}


def test_unconverged_and_below_baseline_runs_carry_their_training_evidence():
    """Issue 23: a run that did not plateau is named with its last improvement, and a sanity row says
    how its seeds trained (plateaued or not, the step of each seed's kept weights)."""
    from pvi.report.document import budget_line, training_evidence

    group = "in_domain:europvi>europvi/sgan_pp"
    rows = [{"group": group, "experiment": "in_domain", "dataset": "europvi", "train_dataset": "europvi", "run": "sgan_pp",
             "method": "social_gan", "seed": s, "max_steps": 600.0, "steps": steps, "selected_step": best,
             "plateaued": plat, "wall_time_s": 1.0, "git_commit": "c", "train_run_id": f"t{s}"}
            for s, steps, best, plat in ((0, 600.0, 550.0, False), (1, 400.0, 150.0, True), (2, 600.0, 600.0, False))]
    budget = pd.DataFrame(rows)
    params = {"train": {"max_steps": 600, "batch_size": 64, "val_every_steps": 50, "plateau_patience": 5,
                        "plateau_min_rel_improvement": 0.01}}
    line = budget_line(params, budget)
    assert "europvi>europvi/sgan_pp seed 0 (600 steps, last improvement at 550)" in line
    assert "seed 2 (600 steps, last improvement at 600)" in line
    assert training_evidence(group, budget) == "plateaued 1 of 3; best validation at step 550/150/600 of 600/400/600"
    assert training_evidence("in_domain:europvi>europvi/other", budget) == "--"
