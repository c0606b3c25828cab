"""Visual features (pvi.data.features) and Joint-beta-cVAE + {Camera, Lidar}: the render stage's
folder contract on a fake folder, Batch visual fields, the model's acceptance checks, and the
train -> evaluate scripts with --features."""
from __future__ import annotations

import dataclasses
import importlib.util
import json
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
import torch

from pvi.data.features import VisualFeatures
from pvi.models import Batch, build_model
from pvi.train.runs import load_split
from synth_windows import splits_for, straight_windows
from test_models_cvae import EGO, TINY, one_thread, overfit, samples  # noqa: F401
from test_models_joint_cvae import OTHER, PED, assert_moves, changed, check_same_seed_same_weights, moved

REPO = Path(__file__).resolve().parents[2]
M = "joint_beta_cvae"
PX, C, G = 8, 2, 8  # fake crop size, BEV channels, BEV grid
VTINY = {**TINY, "attn_hidden": 8, "visual_dim": 4, "camera_px": 8, "bev_px": 8, "bev_channels": C,
         "cnn_channels": [4, 4], "cnn_convs_per_block": 1}
SPLIT_OF = {"s0": "train", "s1": "val", "s2": "test"}


def fake_features(w, folder: Path, no_camera_every: int = 3) -> pd.DataFrame:
    """A features folder for the target rows of ``w`` (full windows), in shuffled row order; targets
    whose row is a multiple of ``no_camera_every`` have no crop (zeros); crops / BEV encode their row."""
    rows = np.flatnonzero(w.is_target)
    rows = np.random.default_rng(0).permutation(rows)
    n = len(rows)
    has_camera = rows % no_camera_every != 0
    crops = np.zeros((n, PX, PX, 3), np.uint8)
    crops[has_camera] = (rows[has_camera, None, None, None] * 7 + np.arange(PX)[None, :, None, None]) % 251
    bev = (rows[:, None, None, None] / 100.0 + np.zeros((n, C, G, G))).astype(np.float16)
    folder.mkdir(parents=True, exist_ok=True)
    index = pd.DataFrame({"row": rows.astype(np.int64), "window": w.agents["window"].to_numpy()[rows],
                          "instance": w.agents["instance"].to_numpy()[rows], "in_view": has_camera,
                          "has_camera": has_camera, "has_lidar": np.ones(n, bool), "bev_points": np.full(n, 10)})
    index.to_parquet(folder / "index.parquet", index=False)
    np.save(folder / "crops.npy", crops)
    np.save(folder / "bev.npy", bev)
    (folder / "meta.json").write_text(json.dumps({"bev_channels": [f"c{i}" for i in range(C)], "out_px": PX, "grid": G}))
    return index


@pytest.fixture
def data(tmp_path):
    w = straight_windows(n_windows=9, agents_per_window=3, seed=4)
    w.save(tmp_path / "windows")
    splits_for(w, SPLIT_OF).to_parquet(tmp_path / "splits.parquet")
    index = fake_features(w, tmp_path / "features")
    return tmp_path, w, index


def visual_batch(root: Path, split: str = "train", visual: str = "camera+lidar") -> Batch:
    part = load_split(root / "windows", root / "splits.parquet", split, "leak_free")
    return Batch.from_windows(part, "leak_free", visual=VisualFeatures.load(root / "features", visual))


# -- the features folder ------------------------------------------------------------------------
def test_batch_visual_fields_are_the_rows_own_crops_and_bev(data):
    root, w, index = data
    b = visual_batch(root, "val")
    part = load_split(root / "windows", root / "splits.parquet", "val", "leak_free")
    src = part.agents["source_row"].to_numpy()  # full-windows rows of the split's agents
    crops, bev = np.load(root / "features/crops.npy"), np.load(root / "features/bev.npy")
    pos = {int(r): i for i, r in enumerate(index["row"])}
    assert b.camera.shape == (b.n_agents, 3, PX, PX) and b.lidar.shape == (b.n_agents, C, G, G)
    for a in range(b.n_agents):
        i = pos.get(int(src[a]))
        assert bool(b.lidar_mask[a]) == (i is not None) == bool(w.is_target[src[a]])
        assert bool(b.camera_mask[a]) == (i is not None and bool(index["has_camera"][i]))
        if b.camera_mask[a]:
            np.testing.assert_array_equal(b.camera[a].numpy(), (crops[i].transpose(2, 0, 1) / np.float32(255)).astype(np.float32))
        else:
            assert float(b.camera[a].abs().sum()) == 0.0
        if b.lidar_mask[a]:
            np.testing.assert_array_equal(b.lidar[a].numpy(), bev[i].astype(np.float32))
    assert b.camera_mask.any() and (~b.camera_mask & b.lidar_mask).any()  # both cases present
    # visual camera only: no lidar fields; pv false keeps the visual fields aligned with the rows
    cam = visual_batch(root, "val", "camera")
    assert cam.lidar is None and cam.camera is not None
    sel = b.select_agents(b.is_target)
    torch.testing.assert_close(sel.camera, b.camera[b.is_target])
    assert Batch.from_windows(part, "leak_free").camera is None


@pytest.mark.parametrize("damage, match", [
    (lambda f: (f / "bev.npy").unlink(), "bev.npy: missing"),
    (lambda f: pd.read_parquet(f / "index.parquet").drop(columns="has_camera").to_parquet(f / "index.parquet"),
     "index.parquet: column 'has_camera' missing"),
    (lambda f: pd.read_parquet(f / "index.parquet").assign(row=0).to_parquet(f / "index.parquet"),
     "field 'row' repeats"),
    (lambda f: np.save(f / "crops.npy", np.zeros((2, PX, PX, 3), np.uint8)), "crops.npy: expected uint8"),
    (lambda f: (f / "meta.json").write_text("{"), "meta.json: not valid JSON"),
    (lambda f: (f / "meta.json").write_text(json.dumps({"bev_channels": ["a"]})), "'bev_channels' names 1 channels"),
])
def test_bad_features_folders_are_clear_errors(data, damage, match):
    root, _, _ = data
    damage(root / "features")
    with pytest.raises((ValueError, FileNotFoundError), match=match):
        VisualFeatures.load(root / "features")


# -- the model ------------------------------------------------------------------------------------
def vmodel(pp=True, pv=True, seed=0, visual="camera+lidar"):
    torch.manual_seed(seed)
    return build_model(M, VTINY, pp, pv, visual)


def test_shapes_samples_and_missing_input_error(data):
    root, _, _ = data
    b = visual_batch(root)
    model = vmodel()
    assert model.visual_dim == 2 * VTINY["visual_dim"] and set(model.visual_encoders) == {"camera", "lidar"}
    terms = model.loss(b)
    assert set(terms) == {"loss", "nll", "kl", "ade"} and torch.isfinite(terms["loss"])
    out = samples(model, b, n=5)
    assert out.shape == (5, b.n_agents, b.pred_len, 2) and torch.isfinite(out).all()
    tgt = b.is_target
    assert changed(out[0, tgt], out[1, tgt]) > 1e-4  # n different futures
    torch.testing.assert_close(samples(model, b, n=5), out, rtol=0, atol=0)  # seeded
    with pytest.raises(ValueError, match="no camera input"):
        model.loss(dataclasses.replace(b, camera=None, camera_mask=None))


def test_the_targets_crop_and_bev_condition_its_prediction_missing_rows_do_not(data):
    root, _, _ = data
    b = visual_batch(root)
    model = vmodel(pp=False, pv=False)  # no interactions: only the agent's own inputs count
    row = int(torch.nonzero(b.camera_mask)[0, 0])
    other_img = b.camera.clone()
    other_img[row] = 1.0 - other_img[row]
    base = samples(model, b)
    changed_crop = samples(model, dataclasses.replace(b, camera=other_img))
    assert changed(base[:, row], changed_crop[:, row]) > 1e-7
    others = torch.arange(b.n_agents) != row
    torch.testing.assert_close(base[:, others], changed_crop[:, others], rtol=0, atol=0, equal_nan=True)
    bev = b.lidar.clone()
    bev[row] += 3.0
    assert changed(base[:, row], samples(model, dataclasses.replace(b, lidar=bev))[:, row]) > 1e-7
    # a row without a crop gets the learned "missing" embedding: its pixels are never read
    miss = int(torch.nonzero(~b.camera_mask & b.is_target)[0, 0])
    junk = b.camera.clone()
    junk[miss] = 0.7
    torch.testing.assert_close(samples(model, dataclasses.replace(b, camera=junk)), base, rtol=0, atol=0, equal_nan=True)


def test_pp_pv_flags_hold_with_visual_input(data):
    root, _, _ = data
    b = visual_batch(root)
    assert int(b.cls[0]) == EGO and int(b.window_start[1]) > OTHER  # rows 0 (ego), PED, OTHER: window 0
    ego_moved, other_moved = moved(b, 0, (3.0, -4.0)), moved(b, OTHER, (3.0, -4.0))
    assert_moves(vmodel(True, True), b, ego_moved, expect=True)
    assert_moves(vmodel(True, False), b, ego_moved, expect=False)
    assert_moves(vmodel(False, True), b, other_moved, expect=False)
    assert_moves(vmodel(True, True), b, other_moved, expect=True)
    assert PED < OTHER


def test_overfits_eight_windows_and_same_seed_same_weights(tmp_path):
    w = straight_windows(n_windows=8, agents_per_window=3, seed=6)
    w.save(tmp_path / "windows")
    splits_for(w, {f"s{i}": "train" for i in range(3)}).to_parquet(tmp_path / "splits.parquet")
    fake_features(w, tmp_path / "features")
    b = visual_batch(tmp_path)
    assert b.n_windows == 8
    first, last = overfit(vmodel(), b, steps=150, lr=1e-2)
    assert last["loss"] < 0.5 * first["loss"] and last["ade"] < 0.5 * first["ade"]
    check_same_seed_same_weights(lambda s: vmodel(seed=s), b)


# -- the stage scripts with --features ----------------------------------------------------------
def _script(name: str):
    spec = importlib.util.spec_from_file_location(f"pipeline_{name}_v", REPO / "pipeline" / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_train_and_evaluate_scripts_with_features(data, monkeypatch):
    import yaml

    root, _, _ = data
    params = yaml.safe_load((REPO / "params.yaml").read_text())
    params["train"].update(max_steps=1, batch_size=4, val_max_windows=None, seeds=[0])
    params["evaluate"]["batch_size"] = 4
    model = {k: v for k, v in VTINY.items() if k != "bev_channels"}  # null: taken from the data
    params["visual_runs"] = {"vis": {"method": M, "pp": True, "pv": True, "visual": "camera+lidar", "model": model}}
    (root / "params.yaml").write_text(yaml.safe_dump(params, sort_keys=False))
    (root / "dvc.yaml").write_text("stages: {}\n")
    monkeypatch.chdir(root)
    monkeypatch.setenv("MLFLOW_TRACKING_URI", f"sqlite:///{root / 'mlflow.db'}")
    data_args = ["--dataset=europvi", "--run=vis", "--windows=windows", "--splits=splits.parquet"]
    train, evaluate = _script("train"), _script("evaluate")
    assert train.main([*data_args, "--out=models/vis"]) == 1  # no --features: one clear error
    assert train.main([*data_args, "--features=features", "--out=models/vis", "--checkpoints=ckpt"]) == 0
    config = json.loads((root / "models/vis/seed_0/config.json").read_text())
    assert config["cfg"]["bev_channels"] == C and config["visual"] == "camera+lidar"
    assert evaluate.main([*data_args, "--model=models/vis", "--features=features", "--out=m.json"]) == 0
    metrics = json.loads((root / "m.json").read_text())
    assert np.isfinite(metrics["test/fde_3s_n20"])
    # the features are part of the data identity: other features -> evaluate refuses the model
    np.save(root / "features/bev.npy", np.zeros((len(pd.read_parquet(root / "features/index.parquet")), C, G, G), np.float16))
    assert evaluate.main([*data_args, "--model=models/vis", "--features=features", "--out=m.json"]) == 1
