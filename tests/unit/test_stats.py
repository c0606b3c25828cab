"""Dataset statistics (pvi.data.stats) and the stats stage end to end on tiny interim folders."""
from __future__ import annotations

import hashlib
import json
import sys
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from pvi.data import schema
from pvi.data import stats as st
from pvi.data.extract import ExtractConfig, extract_windows

ROOT = Path(__file__).resolve().parents[2]
DT = 0.1
N_FRAMES = 50


def scene_tables(dataset: str, seqs: list[str], ped_offset_y: float, brake: bool, sensors_exist: bool):
    """Ego along +x at 5 m/s (optionally braking at 3 m/s^2 from frame 10); per sequence two
    pedestrians standing where the ego is at frame 25 and one bicyclist where it is at frame 45,
    all ``ped_offset_y`` from the ego's line, so every closest approach is ``ped_offset_y``."""
    f = np.arange(N_FRAMES)
    t = f * DT
    ts = 1_000_000 + (f * 100_000).astype(np.int64)
    ego_x = 5.0 * t
    if brake:  # 5 m/s until t = 1 s, then 3 m/s^2 deceleration down to 2 m/s at t = 2 s
        tb = t - 1.0
        ego_x = np.where(t <= 1, 5.0 * t, np.where(t <= 2, 5.0 + 5.0 * tb - 1.5 * tb**2, 8.5 + 2.0 * (t - 2.0)))
    seq_rows, fr_rows, ag_rows, se_rows = [], [], [], []
    for s in seqs:
        src = s.split("/")[0]
        seq_rows.append({"dataset": dataset, "sequence": s, "source_split": src, "location": "x", "dt": DT,
                         "n_frames": N_FRAMES, "has_ego": True})  # fmt: skip
        fr_rows.append(pd.DataFrame({"sequence": s, "frame": f, "timestamp": ts, "t": t, "ego_x": ego_x,
                                     "ego_y": 0.0, "ego_z": 0.0, "ego_yaw": 0.0}))  # fmt: skip
        for inst, cls, x0, sign in (("ego", "ego", None, 0), ("1", "ped", ego_x[25], 1), ("2", "ped", ego_x[25], -1), ("3", "bike", ego_x[45], 1)):
            x = ego_x if x0 is None else np.full(N_FRAMES, x0)
            y = np.zeros(N_FRAMES) if x0 is None else np.full(N_FRAMES, sign * ped_offset_y)
            ag_rows.append(pd.DataFrame({"sequence": s, "frame": f, "timestamp": ts, "instance": inst, "cls": cls,
                                         "category": cls, "x": x, "y": y, "z": 0.0, "yaw": np.nan, "width": 1.0,
                                         "length": 1.0, "height": 1.0}))  # fmt: skip
        for sensor, exists in (("CAM_FRONT", sensors_exist), ("LIDAR_TOP", False)):
            se_rows.append(pd.DataFrame({"sequence": s, "frame": f, "timestamp": ts, "sensor": sensor,
                                         "path": [f"{sensor}/{s}_{i}" for i in f], "calibration_id": sensor,
                                         "exists": exists, "ego_translation": [[0.0, 0.0, 0.0]] * len(f),
                                         "ego_rotation": [[1.0, 0.0, 0.0, 0.0]] * len(f)}))  # fmt: skip
    cal = pd.DataFrame({"calibration_id": ["CAM_FRONT", "LIDAR_TOP"], "sensor": ["CAM_FRONT", "LIDAR_TOP"],
                        "modality": ["camera", "lidar"], "translation": [[0.0] * 3] * 2,
                        "rotation": [[1.0, 0, 0, 0]] * 2, "intrinsic": [[1.0] * 9, []], "width": [1, 0], "height": [1, 0]})  # fmt: skip
    q = schema.empty("quarantine")
    return {
        "sequences": schema.conform(pd.DataFrame(seq_rows), "sequences"),
        "frames": schema.conform(pd.concat(fr_rows), "frames"),
        "agents": schema.conform(pd.concat(ag_rows), "agents"),
        "sensors": schema.conform(pd.concat(se_rows), "sensors"),
        "calibrations": schema.conform(cal, "calibrations"),
        "quarantine": q,
    }


def write_interim(root: Path, name: str, tables: dict) -> Path:
    d = root / name
    d.mkdir(parents=True)
    for k, df in tables.items():
        df.to_parquet(d / f"{k}.parquet", index=False)
    return d


CFG = st.StatsConfig(accel_smooth_s=0.3, distance_bins_m=(0, 5, 8, 12, 20, 30, 50), brake_decel_mps2=1.0,
                     brake_radius_m=10.0, closest_within_m=(8.0, 20.0), figure_dpi=50, json_digits=4)  # fmt: skip


def test_table1_row_by_hand():
    t = scene_tables("europvi", ["train/0", "train/1", "valtest/1"], 3.0, False, True)
    row = st.table1_row(t["sequences"], t["frames"], t["agents"], t["sensors"], t["calibrations"])
    assert row["sequences"] == 3
    assert row["hours"] == pytest.approx(3 * N_FRAMES * DT / 3600)
    assert row["ped_tracks"] == 6 and row["bike_tracks"] == 3
    assert row["sensors"]["camera"] == {"rows": True, "files": True, "n_rows": 150, "n_files": 150}
    assert row["sensors"]["lidar"] == {"rows": True, "files": False, "n_rows": 150, "n_files": 0}
    assert row["sensors"]["rows_without_modality"] == 0


def test_closest_approach_summary_by_hand():
    ca = pd.DataFrame({"closest_approach_m": [1.0, 2.0, 3.0, 4.0, 30.0, np.nan]})
    s = st.closest_approach_summary(ca, (8.0, 20.0))
    assert s["tracks"] == 6 and s["tracks_never_with_ego"] == 1
    assert s["median_m"] == pytest.approx(3.0)
    assert s["q25_m"] == pytest.approx(2.0) and s["q75_m"] == pytest.approx(4.0)
    assert s["frac_within_8m"] == pytest.approx(0.8) and s["frac_within_20m"] == pytest.approx(0.8)


def test_accel_ratio_by_hand():
    avd = pd.DataFrame({
        "cls": ["ped", "bike", "ped", "ped", "ego", "ego", "ego"],
        "dist": [2.0, 3.0, 15.0, 40.0, 1.0, 13.0, 19.0],
        "accel": [4.0, 2.0, 1.0, 9.0, 6.0, 1.0, 3.0],
    })  # fmt: skip
    out, long = st.accel_summary(avd, (0, 5, 8, 12, 20, 30, 50))
    assert out["ped_bike"]["accel_ratio_lt5_vs_12_20"] == pytest.approx(3.0)
    assert out["ego"]["accel_ratio_lt5_vs_12_20"] == pytest.approx(3.0)
    assert out["ped_bike"]["bins"]["max"][5] == pytest.approx(9.0)
    assert set(long["group"]) == {"ped_bike", "ego"} and len(long) == 12
    with pytest.raises(ValueError, match="must include the edges"):
        st.StatsConfig(0.5, (0, 10, 20), 1.0, 10.0, (8.0,), 50, 4)


def test_rounded_json_ready():
    r = st.rounded({"a": np.float64(1.234567), "b": [np.nan, np.int64(3)], "c": np.bool_(True)}, 3)
    assert r == {"a": 1.235, "b": [None, 3], "c": True}
    json.dumps(r, allow_nan=False)


def test_stats_stage_end_to_end_deterministic(tmp_path: Path, monkeypatch):
    interim, processed = tmp_path / "interim", tmp_path / "processed"
    eu = scene_tables("europvi", ["train/0", "train/1", "valtest/1", "valtest/2"], 3.0, True, True)
    ns = scene_tables("nuscenes", ["train/a", "val/b"], 25.0, False, False)
    write_interim(interim, "europvi", eu)
    write_interim(interim, "nuscenes", ns)
    # processed windows + splits for europvi only (nuscenes: split counts left out)
    w, _ = extract_windows(eu["sequences"], eu["frames"], eu["agents"], ExtractConfig(5, 10, 5, 5))
    w.save(processed / "europvi" / "windows")
    # valtest/2 has no split row (as ETH/UCY sequences of other scenes' folders): counted, not an error
    splits = pd.DataFrame({"sequence": ["train/0", "train/1", "valtest/1"], "split": ["train", "train", "val"]})
    splits.to_parquet(processed / "europvi" / "splits.parquet", index=False)

    sys.path.insert(0, str(ROOT / "pipeline"))
    import stats as stage  # pipeline/stats.py

    (tmp_path / "params.yaml").write_text(
        "stats: {accel_smooth_s: 0.3, distance_bins_m: [0, 5, 8, 12, 20, 30, 50], brake_decel_mps2: 1.0,"
        " brake_radius_m: 10.0, closest_within_m: [8.0, 20.0], figure_dpi: 50, json_digits: 4}\n"
    )
    monkeypatch.chdir(tmp_path)
    digests = []
    for run in ("a", "b"):
        out, figs = tmp_path / run / "stats.json", tmp_path / run / "figs"
        assert stage.main(["--interim", str(interim), "--processed", str(processed), "--out", str(out), "--figures", str(figs)]) == 0
        files = [out, *sorted(figs.iterdir())]
        digests.append({p.name: hashlib.sha256(p.read_bytes()).hexdigest() for p in files})
    assert digests[0] == digests[1]
    assert set(digests[0]) == {"stats.json", "closest_approach_cdf.png", "accel_vs_distance.png", "accel_vs_distance.csv"}

    r = json.loads((tmp_path / "a" / "stats.json").read_text())
    assert sorted(r) == ["europvi", "nuscenes"]
    eu_r, ns_r = r["europvi"], r["nuscenes"]
    assert eu_r["table1"]["sequences"] == 4 and eu_r["table1"]["ped_tracks"] == 8
    assert eu_r["closest_approach"]["median_m"] == pytest.approx(3.0)
    assert eu_r["closest_approach"]["frac_within_8m"] == pytest.approx(1.0)
    assert ns_r["closest_approach"]["median_m"] == pytest.approx(25.0)
    assert ns_r["closest_approach"]["frac_within_20m"] == pytest.approx(0.0)
    # europvi ego brakes with pedestrians ahead in every sequence; nuscenes ego cruises
    assert eu_r["ego_braking_fraction"] == pytest.approx(1.0)
    assert ns_r["ego_braking_fraction"] == pytest.approx(0.0)
    assert ns_r["table1"]["sensors"]["camera"]["files"] is False
    # split counts: every window of a sequence lands in its split; targets are the 3 ped/bike tracks
    sp = eu_r["splits"]
    assert sp["train"]["windows"] + sp["val"]["windows"] + sp["windows_without_split"] == w.n_windows
    assert sp["windows_without_split"] == sp["val"]["windows"] > 0 and "test" not in sp
    assert sp["train"]["windows"] == 2 * sp["val"]["windows"]
    assert sp["val"]["targets"] == sp["val"]["targets_ped"] + sp["val"]["targets_bike"] > 0
    assert ns_r["splits"] is None
    csv = pd.read_csv(tmp_path / "a" / "figs" / "accel_vs_distance.csv")
    assert list(csv.columns) == ["dataset", "group", "lo", "hi", "count", "mean", "max", "median"]
    assert len(csv) == 2 * 2 * 6
    # missing interim root
    assert stage.main(["--interim", str(tmp_path / "none"), "--processed", str(processed),
                       "--out", str(tmp_path / "x.json"), "--figures", str(tmp_path / "f")]) == 1  # fmt: skip


def test_data_source_says_simulated_or_real_path():
    from pvi.data.stats import data_source

    params = {"datasets": {"europvi": {"source": "simulated", "raw": "data/raw/europvi"},
                           "nuscenes": {"source": "real", "raw": "/data/nuscenes"}}}
    assert data_source(params, "europvi") == "simulated"
    assert data_source(params, "nuscenes") == "real: /data/nuscenes"
    assert data_source(params, "ethucy").startswith("unknown")
