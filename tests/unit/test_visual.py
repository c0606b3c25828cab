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
from test_models_cvae import EGO, TINY, one_thread, overfits, samples  # noqa: F401
from test_models_joint_cvae import OTHER, PED, assert_moves, changed, check_same_seed_same_weights, moved

REPO = Path(__file__).resolve().parents[2]
M = "joint_beta_cvae"
PX, C, G = 8, 2, 8  # fake crop size, BEV channels, BEV grid
CS = 3  # fake scene raster channels (grid G)
VTINY = {**TINY, "attn_hidden": 8, "visual_dim": 4, "camera_px": 8, "bev_px": 8, "bev_channels": C,
         "cnn_channels": [4, 4], "cnn_convs_per_block": 1}
SPLIT_OF = {"s0": "train", "s1": "val", "s2": "test"}


def fake_features(w, folder: Path, no_camera_every: int = 3, out_of_view_every: int = 4) -> pd.DataFrame:
    """A features folder for the target rows of ``w`` (full windows), in shuffled row order; targets
    whose row is a multiple of ``no_camera_every`` have no camera file, those whose row is 1 modulo
    ``out_of_view_every`` have one but are out of its view (``in_view`` false): both get an all-zero
    crop, as the render stage writes; crops / BEV encode their row."""
    rows = np.flatnonzero(w.is_target)
    rows = np.random.default_rng(0).permutation(rows)
    n = len(rows)
    has_camera = rows % no_camera_every != 0
    in_view = has_camera & (rows % out_of_view_every != 1)
    crops = np.zeros((n, PX, PX, 3), np.uint8)
    crops[in_view] = (rows[in_view, None, None, None] * 7 + np.arange(PX)[None, :, None, None]) % 251
    bev = (rows[:, None, None, None] / 100.0 + np.zeros((n, C, G, G))).astype(np.float16)
    has_scene = rows % 5 != 2
    scene = (has_scene[:, None, None, None] * (rows[:, None, None, None] / 50.0 + np.arange(CS)[None, :, None, None])
             + np.zeros((n, CS, G, G))).astype(np.float16)
    folder.mkdir(parents=True, exist_ok=True)
    index = pd.DataFrame({"row": rows.astype(np.int64), "window": w.agents["window"].to_numpy()[rows],
                          "instance": w.agents["instance"].to_numpy()[rows], "in_view": in_view,
                          "has_camera": has_camera, "has_lidar": np.ones(n, bool), "bev_points": np.full(n, 10),
                          "has_scene": has_scene})
    index.to_parquet(folder / "index.parquet", index=False)
    np.save(folder / "crops.npy", crops)
    np.save(folder / "bev.npy", bev)
    np.save(folder / "scene.npy", scene)
    (folder / "meta.json").write_text(json.dumps({"bev_channels": [f"c{i}" for i in range(C)], "out_px": PX, "grid": G,
                                                  "scene_channels": [f"s{i}" for i in range(CS)]}))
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
        # an out-of-view target's all-zero crop is no picture of it: masked like a missing camera
        assert bool(b.camera_mask[a]) == (i is not None and bool(index["has_camera"][i]) and bool(index["in_view"][i]))
        if b.camera_mask[a]:
            np.testing.assert_array_equal(b.camera[a].numpy(), (crops[i].transpose(2, 0, 1) / np.float32(255)).astype(np.float32))
        else:
            assert float(b.camera[a].abs().sum()) == 0.0
        if b.lidar_mask[a]:
            np.testing.assert_array_equal(b.lidar[a].numpy(), bev[i].astype(np.float32))
    assert b.camera_mask.any() and (~b.camera_mask & b.lidar_mask).any()  # both cases present
    out_of_view = np.array([(i := pos.get(int(r))) is not None and bool(index["has_camera"][i]) and not index["in_view"][i]
                            for r in src])
    assert out_of_view.any() and not b.camera_mask[torch.from_numpy(out_of_view)].any()
    # visual camera only: no lidar fields; pv false keeps the visual fields aligned with the rows
    cam = visual_batch(root, "val", "camera")
    assert cam.lidar is None and cam.camera is not None
    sel = b.select_agents(b.is_target)
    torch.testing.assert_close(sel.camera, b.camera[b.is_target])
    assert Batch.from_windows(part, "leak_free").camera is None
    # visual scene (SoPhie): each target's own scene raster, mask = has_scene; nothing else loaded
    sc = visual_batch(root, "val", "scene")
    assert sc.camera is None and sc.lidar is None and sc.scene.shape == (sc.n_agents, CS, G, G)
    scenes = np.load(root / "features/scene.npy")
    for a in range(sc.n_agents):
        i = pos.get(int(src[a]))
        assert bool(sc.scene_mask[a]) == (i is not None and bool(index["has_scene"][i]))
        if sc.scene_mask[a]:
            np.testing.assert_array_equal(sc.scene[a].numpy(), scenes[i].astype(np.float32))
        else:
            assert float(sc.scene[a].abs().sum()) == 0.0
    assert sc.scene_mask.any() and (~sc.scene_mask & sc.is_target).any()


@pytest.mark.parametrize("damage, match", [
    (lambda f: (f / "bev.npy").unlink(), "bev.npy: missing"),
    (lambda f: pd.read_parquet(f / "index.parquet").drop(columns="has_camera").to_parquet(f / "index.parquet"),
     "index.parquet: column 'has_camera' missing"),
    (lambda f: pd.read_parquet(f / "index.parquet").assign(row=0).to_parquet(f / "index.parquet"),
     "field 'row' repeats"),
    (lambda f: np.save(f / "crops.npy", np.zeros((2, PX, PX, 3), np.uint8)), "crops.npy: expected uint8"),
    (lambda f: (f / "meta.json").write_text("{"), "meta.json: not valid JSON"),
    (lambda f: (f / "meta.json").write_text(json.dumps({"bev_channels": ["a"]})), "'bev_channels' names 1 channels"),
    (lambda f: (f / "scene.npy").unlink(), "scene.npy: missing"),
    (lambda f: pd.read_parquet(f / "index.parquet").drop(columns="has_scene").to_parquet(f / "index.parquet"),
     "index.parquet: column 'has_scene' missing"),
    (lambda f: np.save(f / "scene.npy", np.zeros((2, CS, G, G), np.float16)), r"scene.npy: expected float \(N="),
    (lambda f: (f / "meta.json").write_text(json.dumps({"scene_channels": ["a"]})), "'scene_channels' names 1 channels"),
])
def test_bad_features_folders_are_clear_errors(data, damage, match):
    root, _, _ = data
    damage(root / "features")
    with pytest.raises((ValueError, FileNotFoundError), match=match):
        VisualFeatures.load(root / "features", "scene" if "scene" in match else "camera+lidar")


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
    # so does a target whose camera file exists but who is out of its view (its stored crop is black)
    _, _, index = data
    view = dict(zip(index["row"].tolist(), (index["has_camera"] & ~index["in_view"]).tolist()))
    part = load_split(root / "windows", root / "splits.parquet", "train", "leak_free")
    oov = torch.tensor([view.get(int(r), False) for r in part.agents["source_row"].to_numpy()[b.rows.numpy()]])
    assert oov.any()
    with torch.no_grad():
        cam = model.visual_features(b)[:, : VTINY["visual_dim"]]  # (A, D) camera part
    torch.testing.assert_close(cam[oov], model.visual_encoders["camera"].missing.expand(int(oov.sum()), -1))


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
    overfits(lambda s: vmodel(seed=s), b)
    check_same_seed_same_weights(lambda s: vmodel(seed=s), b)


# -- the stage scripts with --features ----------------------------------------------------------
def _script(name: str):
    spec = importlib.util.spec_from_file_location(f"pipeline_{name}_v", REPO / "pipeline" / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def scripts_in(root: Path, monkeypatch, section: str, run: str, spec: dict):
    """The train / evaluate scripts, run in ``root`` with a 1-epoch params.yaml holding ``spec`` as
    ``<section>.<run>`` and an MLflow store there."""
    import yaml

    params = yaml.safe_load((REPO / "params.yaml").read_text())
    params["train"].update(max_steps=1, batch_size=4, val_max_windows=None, seeds=[0])
    params["evaluate"]["batch_size"] = 4
    params[section] = {run: spec}
    (root / "params.yaml").write_text(yaml.safe_dump(params, sort_keys=False))
    (root / "dvc.yaml").write_text("stages: {}\n")
    monkeypatch.chdir(root)
    monkeypatch.setenv("MLFLOW_TRACKING_URI", f"sqlite:///{root / 'mlflow.db'}")
    return _script("train"), _script("evaluate")


def test_train_and_evaluate_scripts_with_features(data, monkeypatch):
    root, _, _ = data
    model = {k: v for k, v in VTINY.items() if k != "bev_channels"}  # null: taken from the data
    train, evaluate = scripts_in(root, monkeypatch, "visual_runs", "vis",
                                 {"method": M, "pp": True, "pv": True, "visual": "camera+lidar", "model": model})
    data_args = ["--dataset=europvi", "--run=vis", "--windows=windows", "--splits=splits.parquet"]
    assert train.main([*data_args, "--out=models/vis"]) == 1  # no --features: one clear error
    assert train.main([*data_args, "--features=features", "--out=models/vis", "--checkpoints=ckpt"]) == 0
    config = json.loads((root / "models/vis/seed_0/config.json").read_text())
    assert config["cfg"]["bev_channels"] == C and config["visual"] == "camera+lidar"
    assert evaluate.main([*data_args, "--model=models/vis", "--features=features", "--out=m.json"]) == 0
    metrics = json.loads((root / "m.json").read_text())
    assert np.isfinite(metrics["test/fde_3s_n20"])
    # the per-target parquet names the test data alone (windows + splits, what pairing checks) beside
    # the data_hash that includes the features
    from pvi.train import tracking
    from pvi.train.evaluation import TEST_HASH, read_targets

    _, meta = read_targets(root / "m.targets.parquet")
    assert meta[TEST_HASH] == tracking.data_hash(root / "windows", root / "splits.parquet") != metrics["data_hash"]
    # the features are part of the data identity: other features -> evaluate refuses the model
    np.save(root / "features/bev.npy", np.zeros((len(pd.read_parquet(root / "features/index.parquet")), C, G, G), np.float16))
    assert evaluate.main([*data_args, "--model=models/vis", "--features=features", "--out=m.json"]) == 1


def test_train_and_evaluate_scripts_with_scene_features(data, monkeypatch):
    """A scene_runs entry (SoPhie with its scene raster): trained and evaluated by the same scripts
    with --features; the raster's channels come from the data; tagged visual=scene."""
    root, _, _ = data
    model = {"embedding_dim": 4, "encoder_h_dim": 8, "decoder_h_dim": 12, "mlp_dim": 8, "bottleneck_dim": 4,
             "pool_hidden_dim": 8, "disc_h_dim": 8, "best_k": 2, "n_slots": 4, "scene_px": G,
             "scene_cnn_channels": [4], "physical_attn_hidden": 4}
    train, evaluate = scripts_in(root, monkeypatch, "scene_runs", "soph",
                                 {"method": "sophie", "pp": True, "pv": True, "visual": "scene", "model": model})
    data_args = ["--dataset=nuscenes", "--run=soph", "--windows=windows", "--splits=splits.parquet"]
    assert train.main([*data_args, "--features=features", "--out=models/soph", "--checkpoints=ckpt"]) == 0
    config = json.loads((root / "models/soph/seed_0/config.json").read_text())
    assert config["cfg"]["scene_channels"] == CS and config["visual"] == "scene"
    assert evaluate.main([*data_args, "--model=models/soph", "--features=features", "--out=m.json"]) == 0
    assert np.isfinite(json.loads((root / "m.json").read_text())["test/fde_3s_n20"])
    import mlflow

    runs = mlflow.MlflowClient().search_runs([mlflow.get_experiment_by_name("pvi").experiment_id], "tags.run = 'soph'")
    assert {r.info.run_name for r in runs} == {"nuscenes/sophie+pp+pv+scene"}
    assert {r.data.tags["visual"] for r in runs} == {"scene"}


# -- the paper's 256 px crop path (issue 9, point 6) -------------------------------------------------
KEYFRAME = REPO.parent / "shared" / "data" / "real" / "nuscenes-keyframe"


def test_paper_256px_crops_render_and_condition_the_model(tmp_path):
    """``render.out_px: 256`` (the paper's 256 x 256 crops, stored unresized) on the real nuScenes
    keyframe's pedestrians, then Joint-beta-cVAE + camera with ``camera_px: 256`` trains a step and
    samples from them; in-view crops are read, out-of-view ones take the missing embedding."""
    if not (KEYFRAME / "expected.json").exists():
        pytest.skip(f"real nuScenes keyframe fixture not found at {KEYFRAME}")
    from pvi.formats import build_reader
    from pvi.formats.common import write_tables
    from pvi.formats.ingest import reader_options
    from pvi.params import load_params
    from pvi.sensors.render import RenderConfig, render_dataset
    from test_sensors_render import write_windows

    params = load_params(REPO / "params.yaml")
    version = json.loads((KEYFRAME / "expected.json").read_text())["version"]
    t = build_reader("nuscenes", **(reader_options(params, "nuscenes") | {"version": version})).read(KEYFRAME)
    peds = t.agents[t.agents["cls"] == "ped"].head(6)  # a few targets
    rows = pd.DataFrame({"window": 0, "sequence": peds["sequence"], "frame": peds["frame"], "instance": peds["instance"],
                         "cls": "ped", "dist_to_ego": 0.0, "is_target": True})
    write_tables(t, tmp_path / "interim")
    cfg = dataclasses.replace(RenderConfig.from_params(params, "nuscenes"), out_px=256, workers=1,
                              map_version=version, map_res_m=0.1)
    render_dataset(write_windows(tmp_path / "rw", rows), tmp_path / "interim", KEYFRAME, tmp_path / "features",
                   cfg, progress=False)
    index = pd.read_parquet(tmp_path / "features" / "index.parquet")
    assert np.load(tmp_path / "features" / "crops.npy", mmap_mode="r").shape == (len(rows), 256, 256, 3)
    assert index["in_view"].any() and index["has_camera"].all()
    # a windows folder whose target rows are the rendered ones (one window, straight tracks)
    w = straight_windows(n_windows=1, agents_per_window=len(rows), seed=1)
    w.save(tmp_path / "windows")
    splits_for(w, {"s0": "train"}).to_parquet(tmp_path / "splits.parquet")
    index.assign(row=np.flatnonzero(w.is_target)[index["row"].to_numpy()]).to_parquet(tmp_path / "features" / "index.parquet")
    part = load_split(tmp_path / "windows", tmp_path / "splits.parquet", "train", "leak_free")
    b = Batch.from_windows(part, "leak_free", visual=VisualFeatures.load(tmp_path / "features", "camera"))
    assert b.camera.shape[-2:] == (256, 256)
    assert b.camera_mask[b.is_target].tolist() == index["in_view"].tolist()
    assert b.camera[b.camera_mask].amax() > 0 and b.camera[~b.camera_mask].abs().sum() == 0
    torch.manual_seed(0)
    model = build_model(M, {**VTINY, "camera_px": 256, "cnn_channels": [4, 4, 4, 4]}, True, True, "camera")
    opt = torch.optim.Adam(model.parameters(), lr=1e-3)
    loss = model.loss(b)["loss"]
    opt.zero_grad()
    loss.backward()
    assert model.visual_encoders["camera"].cnn.features[0].weight.grad.abs().sum() > 0  # the crops were read
    opt.step()
    assert torch.isfinite(samples(model, b, n=3)[:, b.is_target]).all()
