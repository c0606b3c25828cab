"""The dose-response experiment's report (pvi.report.dose) on hand-made seed-aggregated long tables and
per-target parquets with a known answer: at gain 0 P-P+P-V equals P-P (+ zero-mean noise: the P-V gain
is exactly 0), at gain 2 P-P+P-V is 0.3 m better on every target (the P-V gain is 0.3, and so is the
interaction part gain(2) - gain(0))."""
from __future__ import annotations

import hashlib
import json
import math
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from pvi.experiments.dose import dataset_name
from pvi.report import dose as dr
from pvi.report.claims import ClaimConfig
from pvi.report.document import write_report
from pvi.report.intervals import HOLDS, INCONCLUSIVE, IntervalConfig, TargetStore
from pvi.report.results import BUDGET_COLUMNS, EXPERIMENTS, NOT_DATASET_DIRS
from pvi.train.evaluation import write_targets

CFG = ClaimConfig(metric="fde_3s_n20", flat_max_rel_range=0.25, min_bin_targets=5, distance_bins_m=(0.0, 5.0),
                  intervals=IntervalConfig(confidence=0.95))
SEEDS = (0, 1, 2)
N_SEQ, PER_SEQ = 20, 6  # 120 targets in 20 test sequences
RUNS = {"jbcvae_pp": ("joint_beta_cvae", False), "jbcvae_pppv": ("joint_beta_cvae", True),
        "tpp_pp": ("trajectron_pp", False), "tpp_pppv": ("trajectron_pp", True)}
PARAMS_RUNS = {k: {"method": m, "pp": True, "pv": pv, "visual": "none"} for k, (m, pv) in RUNS.items()}
BASE = {"joint_beta_cvae": 0.55, "trajectron_pp": 0.60}
PV_BETTER = {0.0: 0.0, 1.0: 0.1, 2.0: 0.3}  # how much P-P+P-V is better on every target, per gain
# seed offsets (added to every target of a seed): the same three numbers in another order for P-P+P-V,
# so the seeds vary but the mean over seeds is not moved
SEED_OFFSET = {False: (-0.01, 0.0, 0.01), True: (0.01, -0.01, 0.0)}
EFFECT = {0.0: (0.001, 0.0, 0.002, 0.0), 1.0: (0.25, 0.2, 0.3, 0.15), 2.0: (0.6, 0.5, 0.7, 0.4)}  # mean, lo, hi, share


def _rng(*key) -> np.random.Generator:
    return np.random.default_rng(int.from_bytes(hashlib.sha256(repr(key).encode()).digest()[:4], "little"))


def _params(gains=(0.0, 2.0), runs=tuple(RUNS)) -> dict:
    return {"dose": {"gains": list(gains), "runs": list(runs)}, "runs": PARAMS_RUNS}


def _hard(gain: float, method: str) -> np.ndarray:
    """Per-target difficulty shared by the P-P and P-P+P-V runs of a gain (the pairing), with a
    per-sequence part (the clusters)."""
    rng = _rng("hard", gain, method)
    seq = np.repeat(rng.normal(size=N_SEQ) * 0.1, PER_SEQ)
    return seq + rng.normal(size=N_SEQ * PER_SEQ) * 0.05


def build(folder: Path, gains=(0.0, 2.0), skip: tuple[str, ...] = (), extra_in_domain: bool = False) -> pd.DataFrame:
    """A seed-aggregated long table (the report's ``long``) of the dose evaluations and their per-target
    parquets; ``skip``: ``<dataset>/<run>`` left out."""
    rows = []
    n = N_SEQ * PER_SEQ
    for g in gains:
        ds = dataset_name(g)
        for run, (method, pv) in RUNS.items():
            if f"{ds}/{run}" in skip:
                continue
            hard = _hard(g, method)
            rng = _rng("noise", g, run)
            tables, means = [], []
            for s, off in zip(SEEDS, SEED_OFFSET[pv]):
                eps = rng.normal(size=n) * 0.02
                eps -= eps.mean()  # zero mean over a seed's targets: the means are exact
                fde = BASE[method] + hard + off + eps - (PV_BETTER[g] if pv else 0.0)
                means.append(fde.mean())
                # Best-of-3: twice the Best-of-20 errors (P-V gain twice as large); NLL: the Best-of-20 errors on the
                # targets of the even sequences only (the KDE subset), the rest NaN
                nll = np.where((np.arange(n) // PER_SEQ) % 2 == 0, fde, np.nan)
                tables.append(pd.DataFrame({"seed": s, "sequence": [f"q{i // PER_SEQ}" for i in range(n)],
                                            "frame": np.arange(n) % PER_SEQ, "instance": [str(i) for i in range(n)],
                                            "fde_3s_n20": fde, "fde_3s_n3": 2.0 * fde, "nll_3s": nll}))
            path = folder / "metrics" / "dose" / f"{ds}-{run}.targets.parquet"
            data_hash = f"d{ds}"  # the windows of one gain: the same test targets for both runs
            write_targets(path, pd.concat(tables, ignore_index=True), {"data_hash": data_hash, "params_hash": "p"})
            for metric, scale in (("fde_3s_n20", 1.0), ("fde_3s_n3", 2.0), ("nll_3s", math.nan)):
                rows.append({"experiment": "dose", "dataset": ds, "train_dataset": ds, "run": run, "method": method,
                             "pp": "true", "pv": str(pv).lower(), "visual": "none", "metric": f"test/{metric}",
                             "value": float(np.mean(means)) * scale, "spread": float(np.std(means, ddof=1)), "n_seeds": 3,
                             "group": f"dose:{ds}>{ds}/{run}", "targets": str(path), "data_hash": data_hash})
    if extra_in_domain:
        rows.append({"experiment": "in_domain", "dataset": "europvi", "train_dataset": "europvi", "run": "cv",
                     "method": "cv", "pp": "false", "pv": "false", "visual": "none", "metric": "test/fde_3s_n20",
                     "value": 1.0, "spread": 0.0, "n_seeds": 1, "group": "in_domain:europvi>europvi/cv", "targets": "",
                     "data_hash": "x"})
    return pd.DataFrame(rows)


def effects(folder: Path, gains=(0.0, 2.0)) -> Path:
    out = folder / "effects"
    out.mkdir(parents=True, exist_ok=True)
    for g in gains:
        mean, lo, hi, share = EFFECT[g]
        ds = dataset_name(g)
        (out / f"{ds}.json").write_text(json.dumps({
            "gain": g, "dataset": ds, "sequences": 100, "agent_branches": 1234, "horizons_s": [1.0, 2.0, 3.0],
            "mean_m": [mean / 3, mean / 2, mean], "median_m": [0, 0, mean / 2], "p90_m": [0, 0, 2 * mean],
            "share_above_0_5m": share, "cv_error_mean_m": [0.1, 0.3, 0.6], "mean_m_ci": [lo, hi]}))
    return out


@pytest.fixture
def case(tmp_path):
    long = build(tmp_path)
    return long, TargetStore(long), effects(tmp_path)


def test_known_answer_gain_and_interaction(case):
    long, store, eff = case
    res = dr.dose_response(long, store, CFG, _params(), eff)
    assert res.ran and res.gains == (0.0, 2.0) and not res.missing
    by = {(r.gain, r.method): r for r in res.rows}
    assert len(by) == 4
    for method in BASE:
        g0, g2 = by[(0.0, method)], by[(2.0, method)]
        assert g0.pv_gain.estimate == pytest.approx(0.0, abs=1e-9) and g0.gain_verdict == INCONCLUSIVE
        assert g2.pv_gain.estimate == pytest.approx(0.3, abs=1e-9) and g2.gain_verdict == HOLDS
        assert g0.interaction is None and g0.interaction_verdict == dr.NOT_EVALUATED
        assert g2.interaction.estimate == pytest.approx(0.3, abs=1e-9) and g2.interaction_verdict == HOLDS
        assert g2.pp == pytest.approx(BASE[method] + _hard(2.0, method).mean())
        # independent populations: the variances add, the interval is wider than either gain's own
        width = lambda iv: iv.hi - iv.lo  # noqa: E731
        assert width(g2.interaction) > max(width(g0.pv_gain), width(g2.pv_gain))
        assert g2.interaction.se == pytest.approx(math.hypot(g0.pv_gain.se, g2.pv_gain.se))
        assert set(g2.interaction.n_clusters) == {"europvi_g0.0", "europvi_g2.0"}
    assert res.effects[2.0].mean_m == pytest.approx(0.6) and res.effects[2.0].lo == pytest.approx(0.5)
    trend = {t.method: t for t in res.trends}
    assert trend["joint_beta_cvae"].order_by == "measured effect" and trend["joint_beta_cvae"].order == [0.0, 2.0]
    assert trend["joint_beta_cvae"].monotone and trend["joint_beta_cvae"].verdict == HOLDS


def test_section_markdown_table_and_figure(case, tmp_path):
    long, store, eff = case
    res = dr.dose_response(long, store, CFG, _params(), eff)
    res.figure = dr.plot(res, tmp_path / "reports" / "figures" / "report" / dr.FIGURE, 50)
    assert res.figure.exists() and res.figure.stat().st_size > 1000
    text = "\n".join(dr.dose_section(res, tmp_path / "reports"))
    assert text.startswith(dr.TITLE)
    assert ("| gain | ego effect @3s mean (m) [interval] | share > 0.5 m | method | P-P | P-P+P-V | "
            "P-V gain [95 % interval] | verdict | interaction part (gain - gain at 0) [interval] | verdict |") in text
    row2 = next(line for line in text.splitlines() if line.startswith("| 2 | ") and "joint_beta_cvae" in line)
    cells = [c.strip() for c in row2.strip("|").split("|")]
    assert cells[1] == "0.600 [0.500, 0.700]" and cells[2] == "40.0 %"
    assert cells[6].startswith("+0.300 [") and cells[7] == HOLDS and cells[8].startswith("+0.300 [") and cells[9] == HOLDS
    row0 = next(line for line in text.splitlines() if line.startswith("| 0 | ") and "trajectron_pp" in line)
    cells0 = [c.strip() for c in row0.strip("|").split("|")]
    assert cells0[6].startswith("+0.000 [") and cells0[7] == INCONCLUSIVE and cells0[8] == "--"
    assert "![Dose-response](figures/report/dose_response.png)" in text
    assert "its heading and its braking" in text
    assert "grows monotonically (every step > 0) in the estimates; the intervals say so" in text
    written = dr.write_tables(res, tmp_path / "tables")
    rec = json.loads(written[0].read_text())
    r2 = rec["rows"]["europvi_g2.0/joint_beta_cvae"]
    assert r2["pv_gain"]["verdict"] == HOLDS and r2["pv_gain"]["estimate"] == pytest.approx(0.3)
    assert r2["interaction"]["lo"] > 0 and rec["rows"]["europvi_g0.0/joint_beta_cvae"]["interaction"] is None
    assert rec["effects"]["europvi_g2.0"]["mean_m"] == pytest.approx(0.6) and rec["ran"] is True
    assert rec["trends"]["trajectron_pp"]["verdict"] == HOLDS
    assert "| 2 | 0.600 [0.500, 0.700] |" in written[1].read_text()


def test_not_run_line_without_dose_rows_or_gains(case, tmp_path):
    long, store, eff = case
    in_domain = build(tmp_path / "none", gains=(), extra_in_domain=True)
    for res in (dr.dose_response(in_domain, TargetStore(in_domain), CFG, _params(), eff),  # no dose rows
                dr.dose_response(long, store, CFG, _params(gains=()), eff),  # params dose.gains empty
                dr.dose_response(long, store, CFG, {"runs": PARAMS_RUNS}, eff)):  # no dose section at all
        assert not res.ran and not res.rows
        assert dr.dose_section(res) == [dr.TITLE, "", dr.NOT_RUN + ".", ""]
        assert dr.plot(res, tmp_path / "p.png", 50).stat().st_size > 0  # the placeholder figure
        written = dr.write_tables(res, tmp_path / "t")
        assert json.loads(written[0].read_text())["ran"] is False
    assert dr.NOT_RUN == "Not run in this profile: `make repro PROFILE=dose` runs it (README)"
    assert dr.dose_section(None) == [dr.TITLE, "", dr.NOT_RUN + ".", ""]


def test_missing_evaluations_and_effects_are_named_not_a_crash(tmp_path):
    long = build(tmp_path, gains=(0.0, 1.0, 2.0), skip=("europvi_g0.0/tpp_pppv", "europvi_g2.0/jbcvae_pp"))
    eff = effects(tmp_path, gains=(0.0, 1.0))  # no effect file of gain 2
    res = dr.dose_response(long, TargetStore(long), CFG, _params(gains=(0.0, 1.0, 2.0)), eff)
    by = {(r.gain, r.method): r for r in res.rows}
    assert by[(0.0, "trajectron_pp")].pv_gain is None and by[(2.0, "joint_beta_cvae")].pv_gain is None
    assert by[(1.0, "trajectron_pp")].pv_gain.estimate == pytest.approx(0.1)
    assert by[(1.0, "trajectron_pp")].interaction is None  # gain 0 of tpp missing
    assert by[(1.0, "joint_beta_cvae")].interaction.estimate == pytest.approx(0.1)
    assert len(res.missing) == 2 and "dose:europvi_g0.0/trajectron_pp(pp=true,pv=true,visual=none,run=tpp_pppv)" in res.missing
    assert any("europvi_g2.0" in n for n in res.notes)  # its effect file is missing
    trend = {t.method: t for t in res.trends}
    assert trend["joint_beta_cvae"].order_by == "measured effect" and trend["joint_beta_cvae"].order == [0.0, 1.0]
    assert trend["trajectron_pp"].order == [1.0, 2.0] and "gains without both evaluations" in trend["trajectron_pp"].note
    text = "\n".join(dr.dose_section(res))
    assert "**Missing evaluations**: " in text and "not evaluated (missing: dose:europvi_g2.0/joint_beta_cvae" in text
    assert "| 2 | n/a | n/a | joint_beta_cvae |" in text
    res.figure = dr.plot(res, tmp_path / "f.png", 50)  # gains without an effect: plotted against the gain
    assert res.figure.exists()


def test_a_further_pv_run_of_a_method_is_its_own_comparison_with_the_same_pp_run(case, tmp_path):
    """An ablation P-P+P-V run (here: Joint-beta-cVAE with the ego's plan, 0.05 m better than jbcvae_pppv on every
    target at gain 0 and 0.25 m at gain 2) gets its own rows against the method's P-P run; the pair's rows stay."""
    from pvi.train.evaluation import read_targets

    long, _, eff = case
    better = {0.0: 0.05, 2.0: 0.25}
    extra = []
    for g, d in better.items():
        rows = long[(long["dataset"] == dataset_name(g)) & (long["run"] == "jbcvae_pppv")].copy()
        table, meta = read_targets(rows["targets"].iloc[0])
        for c in ("fde_3s_n20", "fde_3s_n3", "nll_3s"):
            table[c] = table[c] - d * (2.0 if c == "fde_3s_n3" else 1.0)
        path = tmp_path / "metrics" / "dose" / f"{dataset_name(g)}-jbcvae_pppv_plan.targets.parquet"
        write_targets(path, table, meta)
        rows["run"], rows["targets"] = "jbcvae_pppv_plan", str(path)
        rows["group"] = rows["group"].str.replace("/jbcvae_pppv", "/jbcvae_pppv_plan")
        rows["value"] = rows["value"] - d * rows["metric"].map({"test/fde_3s_n20": 1.0, "test/fde_3s_n3": 2.0}).fillna(0)
        extra.append(rows)
    long = pd.concat([long, *extra], ignore_index=True)
    params = _params(runs=(*RUNS, "jbcvae_pppv_plan"))
    params["runs"] = {**PARAMS_RUNS, "jbcvae_pppv_plan": PARAMS_RUNS["jbcvae_pppv"]}
    res = dr.dose_response(long, TargetStore(long), CFG, params, eff)
    label = dr.comparison_label("joint_beta_cvae", "jbcvae_pppv_plan")
    by = {(r.gain, r.method): r for r in res.rows}
    assert len(by) == 6 and not res.missing and not res.notes
    for g, d in better.items():
        assert by[(g, label)].pv_gain.estimate == pytest.approx(PV_BETTER[g] + d, abs=1e-9)
        assert by[(g, label)].groups[0] == by[(g, "joint_beta_cvae")].groups[0]  # the same P-P evaluation
        assert by[(g, "joint_beta_cvae")].pv_gain.estimate == pytest.approx(PV_BETTER[g], abs=1e-9)
    assert by[(2.0, label)].interaction.estimate == pytest.approx(0.3 + 0.25 - 0.05, abs=1e-9)
    assert {t.method for t in res.trends} == {"joint_beta_cvae", "trajectron_pp", label}
    assert f"| {label} |" in "\n".join(dr.dose_section(res))
    assert dr.plot(res, tmp_path / "f.png", 50).exists()  # one series per comparison


def _budget(long: pd.DataFrame, change=lambda r, s: {}) -> pd.DataFrame:
    """collect_budget's table for every evaluation and seed of ``long``: plateaued at 300 of 600 steps, best
    validation at step 250; ``change(row, seed)`` gives the fields that differ."""
    return pd.DataFrame([{"group": r.group, "experiment": "dose", "dataset": r.dataset, "train_dataset": r.dataset,
                          "run": r.run, "method": r.method, "seed": s, "max_steps": 600, "steps": 300,
                          "selected_step": 250, "plateaued": True, "wall_time_s": 10.0, "git_commit": "a" * 40,
                          "train_run_id": f"{r.group}#{s}", **change(r, s)}
                         for r in long.drop_duplicates("group").itertuples() for s in SEEDS], columns=BUDGET_COLUMNS)


def test_write_report_places_the_section_after_the_claims(case, tmp_path):
    long, store, eff = case
    res = dr.dose_response(long, store, CFG, _params(), eff)
    res.figure = tmp_path / "reports" / "figures" / "report" / dr.FIGURE
    budget = _budget(long, lambda r, s: {"steps": 600, "plateaued": False}
                     if r.run == "tpp_pp" and r.dataset == "europvi_g2.0" and s == 2 else {})
    params = {"datasets": {"europvi": {"source": "simulated", "raw": "data/raw/europvi"}}, "protocol": "leak_free",
              "train": {"max_steps": 600, "batch_size": 64, "val_every_steps": 50, "plateau_patience": 5,
                        "plateau_min_rel_improvement": 0.01, "seeds": list(SEEDS)},
              "evaluate": {"n_samples": [20, 3], "best_of": "agent", "nll_log_pdf_min": -20.0, "horizons_s": [1, 2, 3],
                           "nll_n_samples": 2000, "nll_max_windows": 200},
              "report": {"claims": {"confidence": 0.95}}}
    path = write_report(tmp_path / "reports" / "REPORT.md", params, None, [], long, long.iloc[0:0], "fde_3s_n20", [],
                        budget, [], dose=res)
    text = path.read_text()
    assert text.index("## Claims of the paper, checked") < text.index(dr.TITLE) < text.index("## leak_free vs paper")
    row = next(line for line in text.splitlines() if line.startswith("| 2 | ") and "trajectron_pp" in line)
    assert row.split("|")[5].strip().endswith(dr.NOT_PLATEAU_MARK)  # P-P of tpp at gain 2: a seed did not plateau
    assert "not every seed stopped on the validation plateau" in text and "europvi_g2.0>europvi_g2.0/tpp_pp" in text
    plain = write_report(tmp_path / "r2" / "REPORT.md", params, None, [], long, long.iloc[0:0], "fde_3s_n20", [],
                         budget, [])
    assert dr.TITLE not in plain.read_text()  # no dose result: the report as before


def test_dose_is_an_experiment_folder_not_a_dataset():
    assert "dose" in EXPERIMENTS and "dose" in NOT_DATASET_DIRS


def test_the_pv_claim_says_which_parts_a_gain_can_be():
    """Issue 27: every P-V number the report prints says it can be interaction or what the ego tells
    about the scene besides it, and where the two are separated (the dose-response gain-0 row)."""
    from pvi.report.claims import PV_CLAIM, Claim
    from pvi.report.document import claims_section

    with_pv = "\n".join(claims_section([Claim(PV_CLAIM, "P-V gain larger on Euro-PVI")], "fde_3s_n20"))
    assert "besides interaction" in with_pv and "gain-0 row" in with_pv
    other = "\n".join(claims_section([Claim("transfer_worse", "transfer")], "fde_3s_n20"))
    assert "gain-0 row" not in other


def test_other_metrics_follow_the_evaluate_params():
    ev = {"evaluate": {"n_samples": [20, 3], "nll_n_samples": 2000}}
    assert dr.other_metrics("fde_3s_n20", ev) == ["fde_3s_n3", "nll_3s"]
    assert dr.other_metrics("ade_2s_n20", {"evaluate": {"n_samples": [20, 3], "nll_n_samples": 0}}) == ["ade_2s_n3"]
    assert dr.other_metrics("fde_3s_n3", {"evaluate": {"n_samples": [3], "nll_n_samples": 50}}) == ["nll_3s"]
    assert dr.other_metrics("nll_3s", ev) == []


def test_the_contrast_is_repeated_under_the_other_metrics(case, tmp_path):
    """Known answers: Best-of-3 errors are twice the Best-of-20 ones (P-V gain 0.6 at gain 2, interaction part
    0.6); the NLL column is the Best-of-20 error on half of the sequences (gain 0.3), NaN elsewhere."""
    long, store, eff = case
    params = {**_params(), "evaluate": {"n_samples": [20, 3], "nll_n_samples": 50}}
    res = dr.dose_response(long, store, CFG, params, eff)
    assert list(res.others) == ["fde_3s_n3", "nll_3s"]
    n3 = {(r.gain, r.method): r for r in res.others["fde_3s_n3"].rows}
    nll = {(r.gain, r.method): r for r in res.others["nll_3s"].rows}
    for method in BASE:
        assert n3[(2.0, method)].pv_gain.estimate == pytest.approx(0.6, abs=1e-9)
        assert n3[(2.0, method)].interaction.estimate == pytest.approx(0.6, abs=1e-9)
        assert n3[(0.0, method)].pv_gain.estimate == pytest.approx(0.0, abs=1e-9)
        # (the per-target noise is zero-mean over all targets, not over the NLL half: 0.3 to its ~0.002 sd)
        assert nll[(2.0, method)].pv_gain.estimate == pytest.approx(0.3, abs=0.01)
        assert nll[(2.0, method)].pv_gain.n_targets == {dataset_name(2.0): N_SEQ * PER_SEQ // 2}
        assert nll[(2.0, method)].gain_verdict == HOLDS
    assert res.others["fde_3s_n3"].others == {}  # one level only
    text = "\n".join(dr.dose_section(res, tmp_path))
    assert "The same contrast under the other test metrics" in text
    assert "| `fde_3s_n3` | 2 | joint_beta_cvae |" in text and "| `nll_3s` | 0 | trajectron_pp |" in text
    rec = dr.record(res)
    key = f"{dataset_name(2.0)}/joint_beta_cvae"
    assert rec["other_metrics"]["fde_3s_n3"][key]["pv_gain"]["estimate"] == pytest.approx(0.6, abs=1e-9)
    assert "other_metrics" not in dr.record(dr.dose_response(long, store, CFG, _params(), eff))  # no evaluate params


def test_failed_seeds_are_counted_against_the_median_of_their_run(case, tmp_path):
    """Known answer: Trajectron++ P-P at gain 2 has best validation values 0.50 / 0.52 / 0.63 (median 0.52:
    0.63 is 21.2 % above, failed), every other run 0.50 / 0.51 / 0.61 (0.61 is 19.6 % above the median 0.51:
    not failed); a run with one logged value gets no count; the failures are shown, not dropped."""
    long, store, eff = case
    res = dr.dose_response(long, store, CFG, _params(), eff)
    groups = list(long.drop_duplicates("group").itertuples())
    bad_group = next(r.group for r in groups if r.run == "tpp_pp" and r.dataset == dataset_name(2.0))
    one_group = next(r.group for r in groups if r.run == "jbcvae_pp" and r.dataset == dataset_name(0.0))
    def value(r, s):
        v = ((0.50, 0.52, 0.63) if r.group == bad_group else (0.50, 0.51, 0.61))[SEEDS.index(s)]
        return {"selected_value": v if r.group != one_group or s == 0 else math.nan}

    budget = _budget(long, value)
    failures = dr.seed_failures(res, budget)
    assert failures[bad_group] == (1, 3) and one_group not in failures
    assert {v for g, v in failures.items() if g != bad_group} == {(0, 3)}
    text = "\n".join(dr.dose_section(res, tmp_path, budget))
    row = next(line for line in text.splitlines() if line.startswith("| 2 | ") and "trajectron_pp" in line)
    assert row.rstrip().endswith("| 1 of 3 / 0 of 3 |")
    row0 = next(line for line in text.splitlines() if line.startswith("| 0 | ") and "joint_beta_cvae" in line)
    assert row0.rstrip().endswith("| n/a / 0 of 3 |")
    assert "Failed seeds: the seeds of a run whose best validation value" in text and "20 % above the median" in text
    js, md = dr.write_tables(res, tmp_path / "tables", budget)
    rec = json.loads(js.read_text())["rows"]
    assert rec[f"{dataset_name(2.0)}/trajectron_pp"]["failed_seeds"] == {"pp": [1, 3], "pv": [0, 3]}
    assert rec[f"{dataset_name(0.0)}/joint_beta_cvae"]["failed_seeds"] == {"pp": None, "pv": [0, 3]}
    assert "failed_seeds" not in json.loads(dr.write_tables(res, tmp_path / "t2")[0].read_text())["rows"][
        f"{dataset_name(2.0)}/trajectron_pp"]  # no budget: no column
    assert dr.FAILED_COLUMN in md.read_text()


def test_selected_value_is_the_selection_metric_at_the_kept_step(tmp_path, monkeypatch):
    """collect_budget's selected_value: the logged selection metric (val/fde_3s_n20 under leak_free,
    test/... under paper, from the run's params) at the step of selected_step, NaN when a part is missing."""
    import mlflow
    from mlflow.entities import Metric, Param

    from pvi.report.results import selected_value

    monkeypatch.setenv("MLFLOW_TRACKING_URI", f"sqlite:///{tmp_path / 'mlflow.db'}")
    client = mlflow.MlflowClient()
    exp = client.create_experiment("t")

    def run(protocol: str | None, selected: int | None, horizons: str = "[1.0, 3.0]"):
        r = client.create_run(exp)
        split = "test" if protocol == "paper" else "val"
        client.log_batch(r.info.run_id, metrics=[
            Metric(f"{split}/fde_{h}s_n5", v + (0.5 if h == 1 else 0.0), 0, step)
            for step, v in ((50, 0.9), (100, 0.7), (150, 0.8)) for h in (1, 3)]
            + ([Metric("selected_step", float(selected), 0, 0)] if selected is not None else []),
            params=[Param("train.val_horizons_s", horizons), Param("train.val_n_samples", "5")]
            + ([Param("protocol", protocol)] if protocol else []))
        return client.get_run(r.info.run_id)

    for protocol in ("leak_free", "paper"):
        r = run(protocol, 100)
        assert selected_value(client, r.info.run_id, r.data) == pytest.approx(0.7)
    for r in (run("leak_free", 75), run(None, 100), run("leak_free", None), run("leak_free", 100, "[1.0, 2.0]")):
        assert math.isnan(selected_value(client, r.info.run_id, r.data))
