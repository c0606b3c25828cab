"""Window extraction on small hand-built tables (pvi.data.extract, pvi.data.tracks)."""
from __future__ import annotations

import hashlib
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from pvi.data import schema
from pvi.data.extract import ExtractConfig, extract_windows
from pvi.data.tracks import backward_derivative, central_derivative, read_interim
from pvi.data.windows import Windows

DT = 0.1


def make_tables(tracks: dict[str, tuple[str, list[int], np.ndarray]], n_frames: int, seq: str = "s0", dt: float = DT):
    """tracks: instance -> (cls, frames, xy (n, 2)).  Returns conformed (sequences, frames, agents)."""
    sequences = pd.DataFrame({
        "dataset": ["test"], "sequence": [seq], "source_split": ["train"], "location": ["x"],
        "dt": [dt], "n_frames": [n_frames], "has_ego": ["ego" in tracks],
    })  # fmt: skip
    f = np.arange(n_frames)
    ts = 1_000_000 + (f * dt * 1e6).round().astype(np.int64)
    frames = pd.DataFrame({"sequence": seq, "frame": f, "timestamp": ts, "t": f * dt,
                           "ego_x": 0.0, "ego_y": 0.0, "ego_z": 0.0, "ego_yaw": 0.0})  # fmt: skip
    rows = []
    for inst, (cls, fr, xy) in tracks.items():
        fr = np.asarray(fr)
        rows.append(pd.DataFrame({
            "sequence": seq, "frame": fr, "timestamp": ts[fr], "instance": inst, "cls": cls, "category": cls,
            "x": xy[:, 0], "y": xy[:, 1], "z": 0.0, "yaw": np.nan, "width": 0.5, "length": 0.5, "height": 1.7,
        }))  # fmt: skip
    agents = pd.concat(rows, ignore_index=True)
    return schema.conform(sequences, "sequences"), schema.conform(frames, "frames"), schema.conform(agents, "agents")


def line(frames, v=(1.0, 0.0), p0=(0.0, 0.0)):
    t = np.asarray(frames) * DT
    return np.stack([p0[0] + v[0] * t, p0[1] + v[1] * t], 1)


def base_scene():
    n = 20
    f = list(range(n))
    return make_tables({
        "ego": ("ego", f, line(f, (5.0, 0.0))),
        "3": ("ped", f, line(f, (1.0, 0.5), (2.0, 3.0))),
        "12": ("bike", list(range(6, 20)), line(range(6, 20), (0.0, 3.0), (10.0, -4.0))),
        "7": ("vehicle", f, line(f)),  # excluded by keep_classes
    }, n)  # fmt: skip


CFG = ExtractConfig(obs_len=3, pred_len=4, min_obs=2, stride=2)


def test_window_layout_and_order():
    w, summary = extract_windows(*base_scene(), CFG)
    # t local from min_obs-1 = 1 step 2 while t + 4 <= 19: 1, 3, ..., 15
    assert list(w.windows["frame"]) == [1, 3, 5, 7, 9, 11, 13, 15]
    assert summary["candidate_windows"] == 8 and summary["windows_dropped_no_target"] == 0
    # agents: ego, then "12" before "3" (string order); "12" exists from frame 6 on
    counts = np.diff(w.window_start)
    assert list(counts) == [2, 2, 2, 3, 3, 3, 3, 3]
    first = w.agents.iloc[w.window_start[3] : w.window_start[4]]
    assert list(first["instance"]) == ["ego", "12", "3"]
    assert list(first["cls"]) == ["ego", "bike", "ped"]
    assert w.cls[w.window_start[3]] == schema.CLASS_ID["ego"]
    assert summary["agent_rows_excluded_by_class"] == {"vehicle": 20}
    # hist of ped "3" in window at t=7: frames 5, 6, 7
    r = w.window_start[3] + 2
    np.testing.assert_allclose(w.world_hist()[r], line([5, 6, 7], (1.0, 0.5), (2.0, 3.0)), rtol=1e-6)
    np.testing.assert_allclose(w.world_fut()[r], line([8, 9, 10, 11], (1.0, 0.5), (2.0, 3.0)), rtol=1e-6)
    # stored relative to the window's origin: the ego's position at t (the window's first row)
    np.testing.assert_array_equal(w.origin[3], w.world_hist()[w.window_start[3], -1])
    np.testing.assert_allclose(w.hist[r], line([5, 6, 7], (1.0, 0.5), (2.0, 3.0)) - w.origin[3], atol=1e-6)
    np.testing.assert_array_equal(w.hist[w.window_start[3], -1], [0.0, 0.0])
    assert w.hist.dtype == np.float32 and w.hist.shape == (w.n_agents, 3, 2) and w.fut.shape == (w.n_agents, 4, 2)
    assert w.windows["timestamp"].iloc[0] == 1_000_000 + 100_000
    assert w.dt == pytest.approx(DT)


def test_masks_targets_and_min_obs():
    w, _ = extract_windows(*base_scene(), CFG)
    ag = w.agents
    # bike "12" first present at frame 6: at t=7 only 2 observed steps (6, 7) -> target (min_obs=2), mask [F, T, T]
    r = w.window_start[3] + 1
    assert list(w.hist_mask[r]) == [False, True, True]
    assert np.all(w.hist[r, 0] == 0)  # masked steps are 0
    assert w.is_target[r]
    # ego is never a target; ped with full future is
    assert not w.is_target[w.window_start[:-1]].any()
    assert w.is_target[(ag["instance"] == "3").to_numpy()].all()
    # dist_to_ego at t for the ped at t=1: ego (0.5, 0), ped (2.1, 3.05)
    r0 = w.window_start[0] + 1
    assert ag["dist_to_ego"].iloc[r0] == pytest.approx(np.hypot(1.6, 3.05))
    assert ag["dist_to_ego"].iloc[0] == 0.0


def test_min_obs_gap_and_future_rules():
    n = 12
    f = list(range(n))
    ped_gap = [0, 1, 2, 3, 5, 6, 7, 8, 9, 10, 11]  # missing frame 4
    ped_short = list(range(0, 7))  # ends at 6: no full future after t=3
    tabs = make_tables({"ego": ("ego", f, line(f)), "1": ("ped", ped_gap, line(ped_gap)),
                        "2": ("ped", ped_short, line(ped_short))}, n)  # fmt: skip
    cfg = ExtractConfig(obs_len=3, pred_len=3, min_obs=3, stride=1)
    w, summary = extract_windows(*tabs, cfg)
    by = {(int(w.windows["frame"].iloc[wi]), inst): r for r, (wi, inst) in enumerate(zip(w.agents["window"], w.agents["instance"]))}
    assert not w.is_target[by[(3, "1")]]  # future has the gap at frame 4
    assert list(w.fut_mask[by[(3, "1")]]) == [False, True, True]  # gap stays masked, not interpolated
    assert w.is_target[by[(7, "1")]]  # hist 5, 6, 7 after the gap: 3 contiguous steps
    assert w.is_target[by[(3, "2")]] and not w.is_target[by[(3, "1")]]
    # t = 4, 5, 6: ped 1 has < 3 contiguous observed steps since the gap, ped 2 no full future
    assert list(w.windows["frame"]) == [2, 3, 7, 8]
    assert summary["candidate_windows"] == 7 and summary["windows_dropped_no_target"] == 3
    # non-targets stay in their windows as context: ped 2 at t=7 is absent (track ended), ped 1 at t=3 present
    assert (3, "1") in by and (7, "2") not in by
    assert summary["windows_dropped_no_target"] == summary["candidate_windows"] - w.n_windows


def test_leak_free_features_see_no_future_paper_features_do():
    n = 12
    f = list(range(n))
    xy = line(f, (1.0, 0.0))
    xy2 = xy.copy()
    xy2[6:, 0] += 5.0  # change only the future of the window at t=5
    cfg = ExtractConfig(obs_len=3, pred_len=3, min_obs=3, stride=1)
    a, _ = extract_windows(*make_tables({"1": ("ped", f, xy)}, n), cfg)
    b, _ = extract_windows(*make_tables({"1": ("ped", f, xy2)}, n), cfg)
    wa = int(np.flatnonzero(a.windows["frame"] == 5)[0])
    ra, rb = a.window_start[wa], b.window_start[wa]
    np.testing.assert_array_equal(a.feats["vel_leak_free"][ra], b.feats["vel_leak_free"][rb])
    np.testing.assert_array_equal(a.feats["acc_leak_free"][ra], b.feats["acc_leak_free"][rb])
    assert not np.array_equal(a.feats["vel_paper"][ra], b.feats["vel_paper"][rb])
    # constant velocity: both protocols give v = (1, 0) and a = 0 on the unchanged scene
    np.testing.assert_allclose(a.feats["vel_leak_free"][ra], [[1, 0]] * 3, atol=1e-5)
    np.testing.assert_allclose(a.feats["vel_paper"][ra], [[1, 0]] * 3, atol=1e-5)
    np.testing.assert_allclose(a.feats["acc_paper"][ra], 0, atol=1e-4)
    assert sorted(a.feats) == ["acc_leak_free", "acc_paper", "vel_leak_free", "vel_paper"]


def test_derivative_rules_by_hand():
    p = np.array([[[0, 0], [0, 0], [1, 0], [3, 0], [6, 0]]], dtype=np.float64)  # (1, 5, 2)
    m = np.array([[False, True, True, True, True]])
    v = backward_derivative(p, m, 1.0)[0, :, 0]
    np.testing.assert_allclose(v, [0, 1, 1, 2, 3])  # first observed step copies the next value
    a = backward_derivative(backward_derivative(p, m, 1.0), m, 1.0)[0, :, 0]
    np.testing.assert_allclose(a, [0, 0, 0, 1, 1])
    g = central_derivative(p, m, 1.0)[0, :, 0]
    np.testing.assert_allclose(g, [0, 1, 1.5, 2.5, 3])  # np.gradient on the run [0, 1, 3, 6]
    np.testing.assert_allclose(g[1:], np.gradient(p[0, 1:, 0]))
    single = central_derivative(p, np.array([[False, False, True, False, False]]), 1.0)
    assert np.all(single == 0)


def test_save_load_roundtrip_and_deterministic_bytes(tmp_path: Path):
    w1, _ = extract_windows(*base_scene(), CFG)
    w2, _ = extract_windows(*base_scene(), CFG)
    w1.save(tmp_path / "a")
    w2.save(tmp_path / "b")

    def digest(folder: Path) -> dict[str, str]:
        return {p.name: hashlib.sha256(p.read_bytes()).hexdigest() for p in sorted(folder.iterdir())}

    assert digest(tmp_path / "a") == digest(tmp_path / "b")
    back = Windows.load(tmp_path / "a")
    np.testing.assert_array_equal(back.hist, w1.hist)
    np.testing.assert_array_equal(back.window_start, w1.window_start)
    assert back.agents.equals(w1.agents)
    assert list(back.agents.columns) == ["window", "instance", "cls", "dist_to_ego", "closest_approach"]
    assert list(back.windows.columns) == ["window", "sequence", "frame", "timestamp"]


def test_closest_approach_column():
    w, _ = extract_windows(*base_scene(), CFG)
    ag = w.agents
    ped = ag.loc[ag["instance"] == "3", "closest_approach"]
    # ped (2 + t, 3 + 0.5 t) vs ego (5 t, 0): min over frames 0..19 of the distance
    t = np.arange(20) * DT
    expect = np.hypot(2 + t - 5 * t, 3 + 0.5 * t).min()
    np.testing.assert_allclose(ped, expect)
    assert ag.loc[ag["instance"] == "ego", "closest_approach"].isna().all()


def test_bad_input_errors(tmp_path: Path):
    s, f, a = base_scene()
    a2 = a.copy()
    a2.loc[3, "cls"] = "alien"
    with pytest.raises(ValueError, match="field 'cls'"):
        extract_windows(s, f, a2, CFG, source="x/agents.parquet")
    a3 = a.copy()
    a3.loc[3, "y"] = np.inf
    with pytest.raises(ValueError, match=r"x/agents.parquet: field 'y' not finite"):
        extract_windows(s, f, a3, CFG, source="x/agents.parquet")
    a4 = pd.concat([a, a.iloc[[5]]], ignore_index=True)
    with pytest.raises(ValueError, match="field 'frame' duplicated"):
        extract_windows(s, f, a4, CFG)
    with pytest.raises(ValueError, match="min_obs"):
        ExtractConfig(obs_len=2, pred_len=3, min_obs=3, stride=1)
    with pytest.raises(ValueError, match="protocols"):
        ExtractConfig(obs_len=3, pred_len=3, min_obs=3, stride=1, protocols=("magic",))
    with pytest.raises(FileNotFoundError, match="sequences.parquet"):
        read_interim(tmp_path)


def test_lengths_in_seconds_are_frames_at_the_measured_step():
    """``<length>_s`` params become frames at the data's step; both or neither of a pair is an error."""
    cfg = ExtractConfig(obs_len_s=0.5, pred_len_s=3.0, min_obs_s=0.2, stride=5, clock_tolerance_steps=0.05)
    assert not cfg.in_frames
    f = cfg.at_step(0.1)
    assert (f.obs_len, f.pred_len, f.min_obs, f.stride, f.in_frames) == (5, 30, 2, 5, True)
    f = cfg.at_step(0.05 * (1 + 4e-4))  # drifting 20 Hz clock: 60.02 steps is 60
    assert (f.obs_len, f.pred_len, f.min_obs, f.stride) == (10, 60, 4, 5)
    with pytest.raises(ValueError, match=r"extract\.obs_len_s: 0\.5 s is 2\.500 steps.*0\.4 s or 0\.6 s"):
        cfg.at_step(0.2)
    with pytest.raises(ValueError, match="exactly one of 'pred_len' .* and 'pred_len_s'"):
        ExtractConfig(obs_len=5, pred_len=30, pred_len_s=3.0, min_obs=5, stride=5)
    with pytest.raises(ValueError, match="exactly one of 'stride'"):
        ExtractConfig(obs_len=5, pred_len=30, min_obs=5)
    with pytest.raises(ValueError, match="min_obs_s"):
        ExtractConfig(obs_len_s=0.5, pred_len=30, min_obs_s=1.0, stride=5)
    with pytest.raises(ValueError, match="positive number of seconds"):
        ExtractConfig(obs_len_s=float("nan"), pred_len=30, min_obs=5, stride=5)
    params = {"extract": {"europvi": {"obs_len": 5, "obs_len_s": 0.5, "pred_len": 30, "min_obs": 5, "stride": 5},
                          "clock_tolerance_steps": 0.05, "position_resolution_m": 0.001}}
    with pytest.raises(ValueError, match=r"extract\.europvi has both 'obs_len' \(frames\) and 'obs_len_s'"):
        ExtractConfig.from_params(params, "europvi")
    del params["extract"]["europvi"]["obs_len"], params["extract"]["europvi"]["stride"]
    with pytest.raises(KeyError, match=r"extract\.europvi\.stride \(frames\) or extract\.europvi\.stride_s"):
        ExtractConfig.from_params(params, "europvi")


def test_pipeline_script(tmp_path: Path, monkeypatch):
    import sys

    sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "pipeline"))
    import extract as stage  # pipeline/extract.py

    s, f, a = base_scene()
    interim = tmp_path / "interim"
    interim.mkdir()
    for name, df in (("sequences", s), ("frames", f), ("agents", a)):
        df.to_parquet(interim / f"{name}.parquet", index=False)
    params = tmp_path / "params.yaml"
    params.write_text("extract:\n  test: {obs_len: 3, pred_len: 4, min_obs: 2, stride: 2}\n  protocols: [leak_free]\n"
                      "  clock_tolerance_steps: 0.05\n  position_resolution_m: 0.001\n")
    monkeypatch.chdir(tmp_path)
    assert stage.main(["--dataset", "test", "--interim", str(interim), "--out", str(tmp_path / "w")]) == 0
    w = Windows.load(tmp_path / "w")
    assert w.n_windows == 8 and sorted(w.feats) == ["acc_leak_free", "vel_leak_free"]
    assert (tmp_path / "w" / "summary.json").exists()
    (interim / "agents.parquet").unlink()
    assert stage.main(["--dataset", "test", "--interim", str(interim), "--out", str(tmp_path / "w")]) == 1


def test_sequences_with_different_dt():
    a = make_tables({"1": ("ped", list(range(12)), line(range(12)))}, 12, seq="s0", dt=0.1)
    b = make_tables({"1": ("ped", list(range(12)), line(range(12)))}, 12, seq="s1", dt=0.12)
    s, f, ag = (pd.concat([x, y], ignore_index=True) for x, y in zip(a, b))
    cfg = ExtractConfig(obs_len=3, pred_len=3, min_obs=3, stride=1, dt_rel_tolerance=0.05)
    with pytest.raises(ValueError, match="dt_rel_tolerance") as err:
        extract_windows(s, f, ag, cfg)
    assert "'s0' (0.1 s)" in str(err.value) and "'s1' (0.12 s)" in str(err.value)  # names the sequences
    loose = ExtractConfig(obs_len=3, pred_len=3, min_obs=3, stride=1, dt_rel_tolerance=0.5)
    w, summary = extract_windows(s, f, ag, loose)
    assert w.dt == pytest.approx(0.11) and summary["dt_range"] == [0.1, 0.12]
    # each sequence is differentiated at its own dt: s1 positions advance 0.1 m per frame at 0.12 s
    r1 = w.window_start[int(np.flatnonzero(w.windows["sequence"] == "s1")[0])]
    np.testing.assert_allclose(w.feats["vel_leak_free"][r1, :, 0], 0.1 / 0.12, rtol=1e-5)
