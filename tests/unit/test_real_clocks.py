"""Real clocks through the whole chain: ingest -> extract -> split -> train -> evaluate, the transfer
evaluation (nuScenes-trained model on Euro-PVI @ 2 Hz) and joint training (combine).

Real keyframe periods are not the nominal ones (the real nuScenes scene-0061 measures 0.499896 s),
logs drift by 0.01-0.04 % and jitter by a few hundred microseconds.  Before the clock tolerance
(``extract.clock_tolerance_steps``) the train stage stopped with "horizon 3.0 s is not a positive
whole number of 0.49975 s steps", the transfer check allowed 1e-6 relative and combine 1e-9.
"""
from __future__ import annotations

import copy

import numpy as np
import pandas as pd
import pytest
from real_data import Clock, europvi_release, nuscenes_release

from pvi.data.extract import ExtractConfig, extract_windows
from pvi.data.splits import make_splits
from pvi.data.tracks import read_interim
from pvi.data.windows import Windows
from pvi.experiments.combine import combine_splits, combine_windows
from pvi.experiments.resample import resample_interim
from pvi.formats import build_reader, write_tables
from pvi.formats.ingest import reader_options
from pvi.params import load_params
from pvi.train.evaluation import evaluate_run
from pvi.train.runs import train_run
from real_data import REPO

NUSCENES_CLOCK = Clock(period_s=0.499896, drift=-3e-4, jitter_us=300)  # 0.49975 s measured
EUROPVI_CLOCK = Clock(period_s=0.1, drift=2e-4, jitter_us=300)  # 0.10002 s measured


@pytest.fixture
def params(monkeypatch, tmp_path):
    monkeypatch.setenv("MLFLOW_TRACKING_URI", f"sqlite:///{tmp_path / 'mlflow.db'}")
    p = copy.deepcopy(load_params(REPO / "params.yaml"))
    p["split"]["europvi_require_all_val_ids"] = False
    p["split"]["nuscenes_val_fraction"] = 0.25  # 1 of the 4 official train scenes
    return p


def _stage_data(ds: str, raw, work, params, section: str | None = None, interim=None):
    """ingest (unless ``interim`` is given) + extract (+ split) like the stages; returns the folder."""
    out = work / ds
    if interim is None:
        tables = build_reader(ds, **reader_options(params, ds)).read(raw)
        write_tables(tables, out / "interim")
        interim = out / "interim"
    p = copy.deepcopy(params)
    if section:
        p["extract"] = {**p["extract"], ds: params[section]["extract"]}
    t = read_interim(interim)
    w, _ = extract_windows(t["sequences"], t["frames"], t["agents"], ExtractConfig.from_params(p, ds))
    w.save(out / "windows")
    splits, _ = make_splits(ds, t["sequences"], params)
    splits.to_parquet(out / "splits.parquet", index=False)
    return out


def test_drifting_jittered_clocks_train_evaluate_transfer_combine(tmp_path, params):
    nu = nuscenes_release(tmp_path / "raw_nu", NUSCENES_CLOCK, seed=1)
    eu = europvi_release(tmp_path / "raw_eu", EUROPVI_CLOCK, seed=2)
    work = tmp_path / "work"
    nu_dir = _stage_data("nuscenes", nu.root, work, params)
    eu_dir = _stage_data("europvi", eu.root, work, params)

    # the measured frame step is recorded (the median step), the data are intact
    w_nu, w_eu = Windows.load(nu_dir / "windows"), Windows.load(eu_dir / "windows")
    for w, rel in ((w_nu, nu), (w_eu, eu)):
        steps = [np.sort(np.diff(ts))[(len(ts) - 2) // 2] / 1e6 for ts, _ in (s["ego"] for s in rel.tracks.values())]
        assert w.dt == pytest.approx(float(np.median(steps)), abs=1e-9)  # the median of the measured steps
    assert abs(w_nu.dt - 0.5) > 1e-4 and abs(w_nu.dt - 0.499896 * (1 - 3e-4)) < 3e-4
    assert w_nu.clock_tolerance_steps == params["extract"]["clock_tolerance_steps"]
    t_nu = read_interim(nu_dir / "interim")
    assert len(t_nu["sequences"]) == len(nu.tracks) == 6 and len(t_nu["frames"]) == 6 * 16
    assert t_nu["agents"].groupby(["sequence", "instance"]).ngroups == 6 * 4  # 3 peds + ego per scene
    q = pd.read_parquet(nu_dir / "interim" / "quarantine.parquet")
    assert (q["severity"] == "info").all()  # jitter and absent sensor files only: nothing dropped

    # train (cv: validated once at 1, 2, 3 s) and evaluate in-domain at 1, 2, 3 s on both datasets
    for ds, d in (("nuscenes", nu_dir), ("europvi", eu_dir)):
        m = {}
        for run in ("cv", "cv_sampled"):
            train_run(ds, run, d / "windows", d / "splits.parquet", work / "models" / ds / run, params)
            m[run] = evaluate_run(ds, run, work / "models" / ds / run, d / "windows", d / "splits.parquet",
                                  work / "metrics" / ds / f"{run}.json", params)
            assert m[run]["test/n_targets"] > 0 and m[run]["test/fde_3s_n3"] >= m[run]["test/fde_3s_n20"]
        # straight lines sampled at the real (jittered) instants: constant velocity at the measured
        # dt is exact to the jitter (300 us x 1.3 m/s per step) -- one step off would be 0.65 m
        assert m["cv"]["test/fde_3s_n20"] < 0.01 and m["cv"]["test/ade_1s_n20"] < 0.01

    # transfer: a model trained on nuScenes windows with the transfer observation, on Euro-PVI resampled
    # to 2 Hz (0.50010 s vs 0.49975 s)
    rs, _ = resample_interim(read_interim(eu_dir / "interim"), 0.5, params["transfer"]["resample"]["rel_tolerance"])
    (work / "eu2").mkdir()
    for name, df in rs.items():
        df.to_parquet(work / "eu2" / f"{name}.parquet", index=False)
    eu2 = _stage_data("europvi", None, work / "transfer", params, section="transfer", interim=work / "eu2")
    nu2 = _stage_data("nuscenes", None, work / "transfer-nuscenes", params, section="transfer", interim=nu_dir / "interim")
    assert Windows.load(eu2 / "windows").dt == pytest.approx(5 * w_eu.dt)
    assert Windows.load(nu2 / "windows").obs_len == Windows.load(eu2 / "windows").obs_len != w_nu.obs_len
    train_run("nuscenes", "cv_sampled", nu2 / "windows", nu2 / "splits.parquet", work / "models" / "transfer-nu", params)
    m = evaluate_run("nuscenes", "cv_sampled", work / "models" / "transfer-nu", eu2 / "windows",
                     eu2 / "splits.parquet", work / "metrics" / "transfer.json", params, experiment="transfer",
                     eval_dataset="europvi_2hz")
    assert m["test/n_targets"] > 0
    with pytest.raises(ValueError, match="obs_len"):  # the in-domain nuScenes model: another observation
        evaluate_run("nuscenes", "cv_sampled", work / "models" / "nuscenes" / "cv_sampled", eu2 / "windows",
                     eu2 / "splits.parquet", work / "metrics" / "transfer2.json", params, experiment="transfer",
                     eval_dataset="europvi_2hz")

    # joint training: nuScenes + Euro-PVI @ 2 Hz windows combined, trained, evaluated on nuScenes
    j_nu = _stage_data("nuscenes", None, work / "joint", params, section="joint", interim=nu_dir / "interim")
    j_eu = _stage_data("europvi", None, work / "joint", params, section="joint", interim=work / "eu2")
    parts = {"nuscenes": Windows.load(j_nu / "windows"), "europvi_2hz": Windows.load(j_eu / "windows")}
    both = combine_windows(parts)
    assert both.dt == parts["nuscenes"].dt and both.n_windows == sum(w.n_windows for w in parts.values())
    np.testing.assert_array_equal(both.origin, np.concatenate([w.origin for w in parts.values()]))
    comb = work / "combined"
    both.save(comb / "windows")
    combine_splits({"nuscenes": pd.read_parquet(j_nu / "splits.parquet"),
                    "europvi_2hz": pd.read_parquet(j_eu / "splits.parquet")}).to_parquet(comb / "splits.parquet")
    train_run("nuscenes+europvi_2hz", "cv_sampled", comb / "windows", comb / "splits.parquet",
              work / "models" / "joint", params)
    m = evaluate_run("nuscenes+europvi_2hz", "cv_sampled", work / "models" / "joint", j_nu / "windows",
                     j_nu / "splits.parquet", work / "metrics" / "joint.json", params, experiment="joint",
                     eval_dataset="nuscenes")
    assert m["test/n_targets"] > 0


def test_frame_steps_further_apart_than_the_tolerance_are_still_refused(tmp_path, params):
    """The tolerance is stated, not unlimited: 2 Hz windows against a 2.5 Hz model."""
    from pvi.train.evaluation import check_transfer_data

    nu = nuscenes_release(tmp_path / "raw", Clock(period_s=0.4), seed=3)
    p = copy.deepcopy(params)  # 5 s is 12.5 steps of 0.4 s: the lengths in frames
    p["extract"]["nuscenes"] = {"obs_len": 10, "pred_len": 6, "min_obs": 2, "stride": 1}
    d = _stage_data("nuscenes", nu.root, tmp_path / "w", p)
    w = Windows.load(d / "windows")
    with pytest.raises(ValueError, match=r"windows have dt=0\.4.*trained with dt=0\.499896.*clock tolerance"):
        check_transfer_data({"dt": 0.499896, "obs_len": w.obs_len, "pred_len": w.pred_len}, w, tmp_path / "config.json", d)
    check_transfer_data({"dt": 0.4 * (1 + 5e-4), "obs_len": w.obs_len, "pred_len": w.pred_len}, w,
                        tmp_path / "config.json", d)
    parts = {"a": w, "b": Windows.load(d / "windows")}
    parts["b"].dt = 0.5
    with pytest.raises(ValueError, match="windows 'b': dt 0.5 s differs"):
        combine_windows(parts)


@pytest.mark.parametrize("period_s", [0.05, 0.025])
def test_europvi_at_another_frame_rate_gets_the_papers_windows(tmp_path, params, period_s):
    """Euro-PVI recorded at 20 Hz or 40 Hz: the same 0.5 s observed + 3 s predicted windows as the
    10 Hz release (extract.europvi lengths in seconds), trained and evaluated at 1, 2, 3 s.  With the
    lengths in frames, 20 Hz windows held 0.25 s + 1.5 s and evaluation at 3 s stopped with an error."""
    clock = Clock(period_s=period_s, drift=2e-4, jitter_us=int(3e3 * period_s))
    eu = europvi_release(tmp_path / "raw", clock, n_frames=int(round(5.0 / period_s)), seed=4)
    d = _stage_data("europvi", eu.root, tmp_path / "w", params)
    w = Windows.load(d / "windows")
    assert w.dt == pytest.approx(period_s * (1 + 2e-4), rel=1e-4)
    assert (w.obs_len, w.pred_len) == (round(0.5 / period_s), round(3.0 / period_s))
    assert w.hist_mask[w.is_target].all()  # min_obs_s 0.5 s: a target has the whole observation
    frames = w.windows.groupby("sequence")["frame"].apply(lambda f: np.diff(f.to_numpy()))
    assert all((np.asarray(f) == round(0.5 / period_s)).all() for f in frames)  # stride_s 0.5 s
    train_run("europvi", "cv", d / "windows", d / "splits.parquet", tmp_path / "models" / "cv", params)
    m = evaluate_run("europvi", "cv", tmp_path / "models" / "cv", d / "windows", d / "splits.parquet",
                     tmp_path / "metrics" / "cv.json", params)
    assert m["test/n_targets"] > 0 and m["test/fde_3s_n20"] < 0.01  # straight walks: constant velocity is exact


def test_europvi_lengths_in_seconds_off_the_measured_step_are_named(tmp_path, params):
    """15 Hz: 0.5 s is 7.5 steps (5 Hz: 2.5); the error names the param, the step and the nearest
    durations, and a duration on the step is accepted."""
    eu = europvi_release(tmp_path / "raw", Clock(period_s=1 / 15), n_frames=80, seed=5)
    with pytest.raises(ValueError, match=r"extract\.europvi\.obs_len_s: 0\.5 s is 7\.500 steps of the data's "
                                         r"measured frame step 0\.066667 s.*0\.466669 s or 0\.533336 s"):  # 66667 us x 7, x 8
        _stage_data("europvi", eu.root, tmp_path / "w", params)
    p = copy.deepcopy(params)
    p["extract"]["europvi"] = {**p["extract"]["europvi"], "obs_len_s": 0.4667, "min_obs_s": 0.4667,
                               "stride_s": 0.4667}  # 7 steps: accepted within the clock tolerance
    d = _stage_data("europvi", eu.root, tmp_path / "w2", p)
    assert (Windows.load(d / "windows").obs_len, Windows.load(d / "windows").pred_len) == (7, 45)


def test_nuscenes_format_at_5_hz_gets_the_same_horizons(tmp_path, params):
    """nuScenes-format tables with 5 Hz keyframes (as other datasets publish in this format): 5 s
    observed + 3 s predicted are 25 + 15 keyframes (extract.nuscenes lengths in seconds; in frames,
    10 + 6 keyframes would be 2 s + 1.2 s and evaluation at 3 s would stop)."""
    nu = nuscenes_release(tmp_path / "raw", Clock(period_s=0.2, drift=1e-4, jitter_us=200), n_samples=45, seed=6)
    d = _stage_data("nuscenes", nu.root, tmp_path / "w", params)
    w = Windows.load(d / "windows")
    assert w.dt == pytest.approx(0.2 * (1 + 1e-4), rel=1e-4) and (w.obs_len, w.pred_len) == (25, 15)
    train_run("nuscenes", "cv", d / "windows", d / "splits.parquet", tmp_path / "models" / "cv", params)
    m = evaluate_run("nuscenes", "cv", tmp_path / "models" / "cv", d / "windows", d / "splits.parquet",
                     tmp_path / "metrics" / "cv.json", params)
    assert m["test/n_targets"] > 0 and m["test/fde_3s_n20"] < 0.01
