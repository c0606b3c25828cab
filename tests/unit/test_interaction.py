"""Hand-computed cases for pvi.data.interaction."""
from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

from pvi.data import interaction as ia


def _agents(rows: list[tuple]) -> pd.DataFrame:
    """rows: (sequence, instance, cls, frame, x, y)."""
    df = pd.DataFrame(rows, columns=["sequence", "instance", "cls", "frame", "x", "y"])
    df["frame"] = df["frame"].astype("int64")
    return df


def _track(seq, inst, cls, frames, xy):
    return [(seq, inst, cls, int(f), float(p[0]), float(p[1])) for f, p in zip(frames, xy)]


def _seqs(dt=0.1, names=("s0",)):
    return pd.DataFrame({"sequence": list(names), "dt": [dt] * len(names)})


def test_closest_approach_known_answer():
    f = np.arange(10)
    ego = np.stack([f * 1.0, np.zeros(10)], 1)  # ego moves along x at 1 m/frame
    ped = np.stack([np.full(10, 4.0), np.full(10, 3.0)], 1)  # standing at (4, 3)
    far = np.stack([np.full(3, 100.0), np.zeros(3)], 1)
    rows = _track("s0", "ego", "ego", f, ego) + _track("s0", "7", "ped", f, ped)
    rows += _track("s1", "1", "bike", [0, 1, 2], far)  # no ego in s1
    rows += _track("s0", "9", "vehicle", f, ped)  # not a target class
    ca = ia.closest_approach(_agents(rows))
    assert list(zip(ca["sequence"], ca["instance"])) == [("s0", "7"), ("s1", "1")]
    ca = ca.set_index(["sequence", "instance"])
    assert len(ca) == 2
    assert ca.loc[("s0", "7"), "closest_approach_m"] == pytest.approx(3.0)
    assert ca.loc[("s0", "7"), "frame_at_closest"] == 4
    assert ca.loc[("s0", "7"), "cls"] == "ped"
    assert np.isnan(ca.loc[("s1", "1"), "closest_approach_m"])
    assert pd.isna(ca.loc[("s1", "1"), "frame_at_closest"])


def test_closest_approach_only_co_present_frames():
    # ego exists at frames 0..2 only; the ped comes closest (0 m) at frame 5 when the ego is gone
    ego = _track("s0", "ego", "ego", [0, 1, 2], [(0, 0)] * 3)
    ped = _track("s0", "p", "ped", [0, 1, 2, 5], [(10, 0), (9, 0), (8, 0), (0, 0)])
    ca = ia.closest_approach(_agents(ego + ped))
    assert ca["closest_approach_m"].iloc[0] == pytest.approx(8.0)
    assert ca["frame_at_closest"].iloc[0] == 2


def test_constant_velocity_gives_zero_accel():
    f = np.arange(20)
    xy = np.stack([0.13 * f + 2.0, -0.07 * f], 1)
    kin = ia.kinematics(_agents(_track("s0", "p", "ped", f, xy)), _seqs(0.1), smooth_s=0.5)
    ok = kin["ax"].notna()
    # window 5 frames: smoothed positions need 2 frames each side, derivatives one more
    assert ok.sum() == 20 - 2 * 3
    np.testing.assert_allclose(kin.loc[ok, ["ax", "ay"]].to_numpy(), 0.0, atol=1e-9)
    np.testing.assert_allclose(kin.loc[ok, "vx"], 1.3, rtol=1e-9)
    np.testing.assert_allclose(kin.loc[ok, "vy"], -0.7, rtol=1e-9)


def test_parabola_gives_known_accel():
    dt = 0.5
    f = np.arange(15)
    t = f * dt
    xy = np.stack([0.5 * 3.0 * t**2, 0.5 * -4.0 * t**2], 1)  # a = (3, -4): |a| = 5
    avd = ia.accel_vs_distance(_agents(_track("s0", "p", "ped", f, xy)), _seqs(dt), smooth_s=0.5)
    a = avd["accel"].dropna()
    assert len(a) == 13  # window 1 at 2 Hz: only the end frames lack a derivative
    np.testing.assert_allclose(a, 5.0, rtol=1e-9)
    assert avd["dist"].isna().all()  # no ego in the sequence


def test_parabola_smoothed_keeps_accel():
    # a centred moving average of a parabola is the parabola plus a constant: acceleration unchanged
    f = np.arange(30)
    t = f * 0.1
    xy = np.stack([t**2, np.zeros_like(t)], 1)  # a = 2
    kin = ia.kinematics(_agents(_track("s0", "p", "ped", f, xy)), _seqs(0.1), smooth_s=0.5)
    np.testing.assert_allclose(kin["ax"].dropna(), 2.0, rtol=1e-9)


def test_gaps_are_not_differenced():
    f = np.r_[np.arange(5), np.arange(10, 15)]  # gap 5..9
    xy = np.stack([f * 0.1 * 1.0, np.zeros(10)], 1)
    kin = ia.kinematics(_agents(_track("s0", "p", "ped", f, xy)), _seqs(0.1), smooth_s=0.1)
    # each run of 5 frames has derivatives at its 3 inner frames only
    assert kin["vx"].notna().sum() == 6
    assert list(kin.loc[kin["vx"].notna(), "frame"]) == [1, 2, 3, 11, 12, 13]
    np.testing.assert_allclose(kin["vx"].dropna(), 1.0)


def test_smoothing_window_odd():
    assert ia.smoothing_window(0.5, 0.1) == 5
    assert ia.smoothing_window(0.4, 0.1) == 5
    assert ia.smoothing_window(0.5, 0.5) == 1
    assert ia.smoothing_window(0.01, 0.5) == 1


def test_ego_rows_distance_to_nearest():
    f = np.arange(5)
    ego = _track("s0", "ego", "ego", f, [(0, 0)] * 5)
    p1 = _track("s0", "1", "ped", f, [(3, 4)] * 5)  # 5 m
    p2 = _track("s0", "2", "bike", [0, 1], [(0, 2), (0, 2)])  # 2 m at frames 0, 1
    avd = ia.accel_vs_distance(_agents(ego + p1 + p2), _seqs(0.1), smooth_s=0.1)
    e = avd[avd["cls"] == "ego"].set_index("frame")["dist"]
    np.testing.assert_allclose(e.to_numpy(), [2, 2, 5, 5, 5])
    p = avd[avd["instance"] == "1"]["dist"]
    np.testing.assert_allclose(p, 5.0)
    # ego at rest: zero acceleration on inner frames
    np.testing.assert_allclose(avd.loc[avd["cls"] == "ego", "accel"].dropna(), 0.0)
    assert list(avd.columns) == ["sequence", "instance", "cls", "frame", "dist", "accel"]


def test_binned_known_values():
    df = pd.DataFrame({"d": [0.0, 4.9, 5.0, 7.0, 30.0, np.nan, 1.0], "v": [1.0, 3.0, 10.0, 20.0, 5.0, 9.0, np.nan]})
    b = ia.binned(df, "v", "d", [0, 5, 12, 20])
    assert list(b["count"]) == [2, 2, 0]
    assert b["mean"].iloc[0] == pytest.approx(2.0)
    assert b["max"].iloc[1] == pytest.approx(20.0)
    assert b["median"].iloc[1] == pytest.approx(15.0)
    assert np.isnan(b["mean"].iloc[2])
    with pytest.raises(ValueError, match="increasing"):
        ia.binned(df, "v", "d", [5, 0])


def _braking_scene(decel: float, ped_xy: tuple[float, float]) -> pd.DataFrame:
    dt = 0.1
    f = np.arange(30)
    t = f * dt
    x = 8.0 * t - 0.5 * decel * t**2  # ego along +x decelerating
    ego = _track("s0", "ego", "ego", f, np.stack([x, np.zeros_like(x)], 1))
    ped = _track("s0", "p", "ped", f, [(x[i] + ped_xy[0], ped_xy[1]) for i in range(30)])
    quiet = _track("s1", "ego", "ego", f, np.stack([8.0 * t, np.zeros_like(t)], 1))
    return _agents(ego + ped + quiet)


def test_ego_braking_fraction():
    seqs = _seqs(0.1, ("s0", "s1"))
    # s0 brakes at 3 m/s^2 with a ped 5 m ahead; s1 cruises
    assert ia.ego_braking_fraction(_braking_scene(3.0, (5.0, 0.0)), seqs, 0.5, 1.0, 10.0) == pytest.approx(0.5)
    # ped behind the ego: does not count
    assert ia.ego_braking_fraction(_braking_scene(3.0, (-5.0, 0.0)), seqs, 0.5, 1.0, 10.0) == 0.0
    # ped ahead but beyond the radius
    assert ia.ego_braking_fraction(_braking_scene(3.0, (15.0, 0.0)), seqs, 0.5, 1.0, 10.0) == 0.0
    # deceleration below the threshold
    assert ia.ego_braking_fraction(_braking_scene(0.5, (5.0, 0.0)), seqs, 0.5, 1.0, 10.0) == 0.0
    # no ego at all
    no_ego = _agents(_track("s0", "p", "ped", [0, 1, 2], [(0, 0)] * 3))
    assert np.isnan(ia.ego_braking_fraction(no_ego, seqs, 0.5, 1.0, 10.0))


def test_bad_input_errors_name_field():
    rows = _track("s0", "p", "ped", [0, 1, 1], [(0, 0), (1, 0), (2, 0)])
    with pytest.raises(ValueError, match="'frame' duplicated"):
        ia.closest_approach(_agents(rows))
    rows = _track("s0", "p", "ped", [0, 1, 2], [(0, 0), (np.nan, 0), (2, 0)])
    with pytest.raises(ValueError, match="'x' is not finite"):
        ia.closest_approach(_agents(rows))
    rows = _track("s9", "p", "ped", [0, 1, 2], [(0, 0)] * 3)
    with pytest.raises(ValueError, match="no row for 's9'"):
        ia.kinematics(_agents(rows), _seqs(0.1), 0.5)
