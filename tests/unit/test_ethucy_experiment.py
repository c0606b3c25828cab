"""ETH/UCY leave-one-out experiment on five tiny hand-written scenes (1 training epoch)."""
from __future__ import annotations

import numpy as np
import pandas as pd
import pytest
import yaml

from pvi.experiments.ethucy import experiment_params, run_leave_one_out, write_table

SCENES = ["eth", "hotel", "univ", "zara1", "zara2"]
N_FRAMES = 24  # >= 8 observed + 12 predicted


def _write_scene_file(path, seed: int) -> None:
    """Three pedestrians walking straight lines at ~1.2 m/s, frame ids stepping 10 (0.4 s)."""
    rng = np.random.default_rng(seed)
    lines = []
    for ped in range(3):
        start, vel = rng.uniform(0, 10, 2), rng.normal(size=2)
        vel *= 1.2 / np.linalg.norm(vel)
        for k in range(N_FRAMES):
            x, y = start + vel * 0.4 * k
            lines.append((k * 10, ped + 1, x, y))
    lines.sort()
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text("".join(f"{f}\t{p}\t{x:.3f}\t{y:.3f}\n" for f, p, x, y in lines))


def _layout(root) -> None:
    """<root>/<held-out>/{train,val,test}/*.txt: test = the held-out scene, train/val = the others."""
    for i, held in enumerate(SCENES):
        _write_scene_file(root / held / "test" / f"{held}.txt", seed=i)
        for j, other in enumerate(s for s in SCENES if s != held):
            _write_scene_file(root / held / "train" / f"{other}_train.txt", seed=10 + j)
            _write_scene_file(root / held / "val" / f"{other}_val.txt", seed=20 + j)


@pytest.fixture
def params(monkeypatch, tmp_path):
    monkeypatch.setenv("MLFLOW_TRACKING_URI", f"sqlite:///{tmp_path / 'mlflow.db'}")
    p = yaml.safe_load(open("params.yaml"))
    p["runs"]["cvae_1ep"] = {"method": "cvae", "pp": False, "pv": False, "visual": "none",
                             "model": p["models"]["cvae"], "train": {"max_steps": 2, "val_every_steps": 1, "seeds": [0]}}
    p["ethucy_experiment"]["runs"] = ["cv", "cvae_1ep"]
    return p


def test_leave_one_out_on_tiny_scenes(tmp_path, params):
    root = tmp_path / "ethucy"
    _layout(root)
    table = run_leave_one_out(root, tmp_path / "out", params)
    assert table["scene"].tolist() == [s for s in SCENES for _ in range(2)]
    # 3 peds x (24 - 20 + 1) windows of the held-out scene's file
    assert (table["n_targets"] == 15).all()
    cv = table[table["run"] == "cv"]
    # straight lines: constant velocity is exact up to the 1 mm text rounding
    assert (cv["ade"] < 0.01).all() and (cv["fde"] < 0.01).all()
    assert (table["fde"] >= table["ade"] - 1e-4).all()  # FDE of a straight-line error is >= ADE
    csv = pd.read_csv(tmp_path / "out" / "ethucy.csv")
    mean = csv[(csv["scene"] == "mean") & (csv["run"] == "cvae_1ep")].iloc[0]
    assert mean["ade"] == pytest.approx(table[table["run"] == "cvae_1ep"]["ade"].mean(), abs=1e-4)
    md = (tmp_path / "out" / "ethucy.md").read_text()
    assert "| scene | cv | cvae_1ep |" in md and md.count("\n| ") == 7  # header + 5 scenes + mean
    import mlflow
    names = {r.info.run_name for r in mlflow.MlflowClient().search_runs(
        [mlflow.get_experiment_by_name("pvi").experiment_id], "tags.experiment = 'ethucy'")}
    assert names == {f"ethucy-{s}/{m}" for s in SCENES for m in ("cv", "cvae")}


def test_p_v_runs_are_refused(params):
    params["ethucy_experiment"]["runs"] = ["cv", "pv_run"]
    params["runs"]["pv_run"] = {**params["runs"]["cv"], "pv": True}
    with pytest.raises(ValueError, match="run 'pv_run' has pv: true"):
        experiment_params(params)


def test_table_layout_hand_made(tmp_path):
    t = pd.DataFrame({"scene": ["eth", "eth", "hotel", "hotel"], "run": ["a", "b", "a", "b"], "method": "m",
                      "ade": [1.0, 2.0, 3.0, 4.0], "fde": [2.0, 3.0, 4.0, 5.0], "n_targets": [1, 1, 2, 2]})
    write_table(t, tmp_path, 20, 4.8)
    md = (tmp_path / "ethucy.md").read_text().splitlines()
    assert md[-1] == "| mean | 2.00 / 3.00 | 3.00 / 4.00 |"
    assert md[-3] == "| eth | 1.00 / 2.00 | 2.00 / 3.00 |"


def test_each_method_trains_with_its_published_ethucy_settings(params):
    """Trajectron++ on ETH/UCY: the release's pedestrian attention radius of 3 m (its nuScenes
    preprocessing uses 10 m), from params; other methods and the in-domain runs are untouched."""
    params["ethucy_experiment"]["runs"] = ["cv", "sgan_pp", "tpp_pp"]
    assert params["runs"]["tpp_pp"]["model"]["ped_radius_m"] == 10.0  # the nuScenes / Euro-PVI setting
    _, p = experiment_params(params)
    assert p["runs"]["tpp_pp"]["model"]["ped_radius_m"] == 3.0
    assert p["runs"]["tpp_pp"]["train"]["lr"] == pytest.approx(1e-3)
    assert {k: v for k, v in p["runs"]["tpp_pp"]["model"].items() if k != "ped_radius_m"} == \
        {k: v for k, v in params["runs"]["tpp_pp"]["model"].items() if k != "ped_radius_m"}
    assert p["runs"]["sgan_pp"] == params["runs"]["sgan_pp"] and p["runs"]["tpp_pppv"] == params["runs"]["tpp_pppv"]
    assert params["runs"]["tpp_pp"]["model"]["ped_radius_m"] == 10.0  # the caller's params are not altered
    from pvi.train.runs import run_spec

    assert run_spec(p, "tpp_pp").model["ped_radius_m"] == 3.0  # what train_run builds the model from


@pytest.mark.parametrize("settings, match", [
    ({"trajectron": {"model": {}}}, "unknown method 'trajectron'"),
    ({"trajectron_pp": {"optim": {}}}, r"unknown key\(s\) \['optim'\]"),
    ({"trajectron_pp": {"model": {"radius": 3.0}}}, r"unknown config field\(s\) \['radius'\]"),
])
def test_bad_method_settings_are_clear_errors(params, settings, match):
    params["ethucy_experiment"]["runs"] = ["tpp_pp"]
    params["ethucy_experiment"]["method_settings"] = settings
    with pytest.raises(ValueError, match=match):
        experiment_params(params)
