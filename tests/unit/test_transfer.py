"""Transfer / joint experiment pieces: resampling interim tables, combining windows, run names,
and the transfer evaluation's data check (hand-made inputs, known answers)."""
from __future__ import annotations

import numpy as np
import pandas as pd
import pytest
from synth_windows import straight_windows

from pvi.experiments.combine import combine_splits, combine_windows
from pvi.experiments.resample import resample_factor, resample_interim
from pvi.train.evaluation import check_transfer_data
from pvi.train.tracking import run_name


def _tables(n_frames: int = 11, first: int = 3) -> dict[str, pd.DataFrame]:
    """One sequence at 10 Hz, frames first..first+n-1; agent 1 on every frame at x = frame, agent 2
    missing frame first+5."""
    frames = np.arange(first, first + n_frames)
    seqs = pd.DataFrame({"sequence": ["s"], "dt": [0.1], "n_frames": [n_frames]})
    fr = pd.DataFrame({"sequence": "s", "frame": frames, "timestamp": frames * 100_000, "t": (frames - first) * 0.1})
    a1 = pd.DataFrame({"sequence": "s", "frame": frames, "instance": "1", "x": frames.astype(float), "y": 0.0})
    f2 = frames[frames != first + 5]
    a2 = pd.DataFrame({"sequence": "s", "frame": f2, "instance": "2", "x": 0.0, "y": f2.astype(float)})
    return {"sequences": seqs, "frames": fr, "agents": pd.concat([a1, a2], ignore_index=True),
            "sensors": pd.DataFrame({"x": [1]})}


def test_resample_keeps_every_fifth_frame_from_the_first():
    out, summary = resample_interim(_tables(), target_dt=0.5, rel_tolerance=0.02)
    assert out["sequences"]["dt"].tolist() == [0.5]
    assert out["sequences"]["n_frames"].tolist() == [3]  # frames 3, 8, 13 -> 0, 1, 2
    assert out["frames"]["frame"].tolist() == [0, 1, 2]
    assert out["frames"]["timestamp"].tolist() == [300_000, 800_000, 1_300_000]
    a1 = out["agents"][out["agents"]["instance"] == "1"]
    assert a1["x"].tolist() == [3.0, 8.0, 13.0]  # positions at the kept timestamps, not interpolated
    a2 = out["agents"][out["agents"]["instance"] == "2"]
    assert a2["frame"].tolist() == [0, 2]  # its missing frame 8 stays missing
    assert out["sensors"].equals(_tables()["sensors"])  # other tables pass through
    assert summary["frames_kept"] == 3 and summary["frames_in"] == 11
    assert summary["agent_rows_kept"] == 5 and summary["agent_rows_in"] == 21


def test_resample_factor_errors_name_the_sequence():
    assert resample_factor(0.1, 0.5, 0.02, "x") == 5
    assert resample_factor(0.1001, 0.5, 0.02, "x") == 5
    with pytest.raises(ValueError, match="sequence 'q'.*does not divide"):
        resample_factor(0.3, 0.5, 0.02, "sequence 'q'")
    with pytest.raises(ValueError, match="must be > 0"):
        resample_factor(0.0, 0.5, 0.02, "sequence 'q'")


def test_combine_windows_offsets_rows_and_prefixes_sequences():
    a = straight_windows(n_windows=2, agents_per_window=2, dt=0.5, pred_len=6, seed=1, sequences=["0", "1"])
    b = straight_windows(n_windows=3, agents_per_window=1, dt=0.5, pred_len=6, seed=2, sequences=["0", "0", "2"])
    c = combine_windows({"nu": a, "eu": b})
    assert c.n_windows == 5 and c.n_agents == a.n_agents + b.n_agents
    assert c.window_start.tolist() == [*a.window_start.tolist(), *(b.window_start[1:] + a.n_agents).tolist()]
    assert c.windows["sequence"].tolist() == ["nu:0", "nu:1", "eu:0", "eu:0", "eu:2"]
    assert c.windows["window"].tolist() == [0, 1, 2, 3, 4]
    np.testing.assert_array_equal(c.hist[a.n_agents:], b.hist)
    np.testing.assert_array_equal(c.agents["window"].to_numpy()[a.n_agents:], b.agents["window"].to_numpy() + 2)
    splits = combine_splits({"nu": pd.DataFrame({"sequence": ["0", "1"], "split": ["train", "test"]}),
                             "eu": pd.DataFrame({"sequence": ["0", "2"], "split": ["train", "val"]})})
    assert c.split("train", splits).windows["sequence"].tolist() == ["nu:0", "eu:0", "eu:0"]
    with pytest.raises(ValueError, match="dt 0.1 s differs"):
        combine_windows({"nu": a, "eu": straight_windows(n_windows=2, dt=0.1, pred_len=6)})


def test_run_names_method_and_variant():
    cfg = {"dataset": "europvi", "method": "joint_beta_cvae", "pp": True, "pv": True, "visual": "none"}
    assert run_name(cfg) == "europvi/joint_beta_cvae+pp+pv"
    assert run_name({**cfg, "visual": "camera+lidar"}) == "europvi/joint_beta_cvae+pp+pv+camera+lidar"
    assert run_name({**cfg, "method": "cv", "pp": False, "pv": False}, dataset="nuscenes") == "nuscenes/cv"
    assert run_name(cfg, dataset="europvi_2hz", trained_on="nuscenes") == "europvi_2hz/joint_beta_cvae+pp+pv <- nuscenes"


def test_transfer_check_needs_the_models_frame_step():
    w = straight_windows(n_windows=2, dt=0.5, pred_len=6)
    obs = w.obs_len
    check_transfer_data({"dt": 0.5, "obs_len": obs, "pred_len": 6}, w, "cfg.json", "win")  # no error
    with pytest.raises(ValueError, match="win: windows have dt=0.1.*trained with dt=0.5"):
        check_transfer_data({"dt": 0.5, "obs_len": obs, "pred_len": 30}, straight_windows(n_windows=2, dt=0.1),
                            "cfg.json", "win")
    with pytest.raises(ValueError, match="pred_len=6.*pred_len=12"):
        check_transfer_data({"dt": 0.5, "obs_len": obs, "pred_len": 12}, w, "cfg.json", "win")


def test_transfer_check_refuses_another_observation_length():
    """Like with like in training too: a model trained on 10 observed positions (nuScenes in-domain,
    5 s) is refused on windows with 2, naming both."""
    w = straight_windows(n_windows=2, dt=0.5, pred_len=6)
    with pytest.raises(ValueError, match=f"win: windows have obs_len={w.obs_len} observed positions, the model of "
                                         "cfg.json was trained on obs_len=10"):
        check_transfer_data({"dt": 0.5, "obs_len": 10, "pred_len": 6}, w, "cfg.json", "win")
    with pytest.raises(ValueError, match="cfg.json: field 'obs_len' missing"):
        check_transfer_data({"dt": 0.5, "pred_len": 6}, w, "cfg.json", "win")
