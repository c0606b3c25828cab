"""Joint-beta-cVAE + {Camera, Lidar} with its pixels zeroed (issue 27, item 2): ``visual_pixels: zero``
replaces every crop and BEV by zeros at the model input and keeps their masks, so the run
``jbcvae_pppv_camlidar_blind`` gets the visual inputs' geometry (which targets are in the camera's
view, which have a BEV) and no vision.  With ``keep`` (the paper run) the pixels matter.  And the
north-up BEV (``render.bev_north``, read with ``bev_frame: north``; the run
``jbcvae_pppv_camlidar_north``): world axes, so it does not turn with the ego."""
from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
import torch
import yaml

from pvi.models import build_model
from pvi.params import load_params
from pvi.report.paper import ablations
from pvi.train.runs import run_spec
from test_models_cvae import one_thread, samples  # noqa: F401
from test_models_joint_cvae import changed
from test_visual import M, VTINY, data, visual_batch  # noqa: F401

BLIND, CAMLIDAR = "jbcvae_pppv_camlidar_blind", "jbcvae_pppv_camlidar"


def model_of(pixels: str, seed: int = 0):
    torch.manual_seed(seed)
    return build_model(M, {**VTINY, "visual_pixels": pixels}, True, True, "camera+lidar")


def loss_of(model, b) -> torch.Tensor:
    with torch.no_grad():
        torch.manual_seed(1)  # the posterior's draws: the same for every call
        return model.loss(b)["loss"]


def other_pixels(b):
    """The batch with every crop and BEV value replaced (random, not zero), the masks unchanged."""
    g = torch.Generator().manual_seed(5)
    return dataclasses.replace(b, camera=torch.rand(b.camera.shape, generator=g, dtype=b.camera.dtype),
                               lidar=3.0 * torch.rand(b.lidar.shape, generator=g, dtype=b.lidar.dtype))


def other_masks(b):
    """The batch with one target that has a crop / BEV marked as having none (its pixels unchanged)."""
    cam, lid = b.camera_mask.clone(), b.lidar_mask.clone()
    row = int(torch.nonzero(cam & lid)[0, 0])
    cam[row], lid[row] = False, False
    return dataclasses.replace(b, camera_mask=cam, lidar_mask=lid), row


def test_zero_pixel_values_never_reach_the_loss_or_the_samples(data):
    b = visual_batch(data[0])
    model = model_of("zero")
    px = other_pixels(b)
    assert changed(px.camera[b.camera_mask], b.camera[b.camera_mask]) > 0.1  # the pixels do differ
    torch.testing.assert_close(loss_of(model, px), loss_of(model, b), rtol=0, atol=0)
    torch.testing.assert_close(samples(model, px), samples(model, b), rtol=0, atol=0, equal_nan=True)


def test_zero_keeps_the_masks(data):
    b = visual_batch(data[0])
    model = model_of("zero")
    masked, row = other_masks(b)
    assert abs(float(loss_of(model, masked) - loss_of(model, b))) > 1e-7
    base, moved = samples(model, b), samples(model, masked)
    assert changed(base[:, row], moved[:, row]) > 1e-7
    # the present rows get the CNN's embedding of an all-zero image, the others the "missing" one
    with torch.no_grad():
        vis = model.visual_features(b)[:, : VTINY["visual_dim"]]  # (A, D) camera part
    miss = model.visual_encoders["camera"].missing.expand(int((~b.camera_mask).sum()), -1)
    torch.testing.assert_close(vis[~b.camera_mask], miss)
    assert changed(vis[b.camera_mask], model.visual_encoders["camera"].missing.expand(int(b.camera_mask.sum()), -1)) > 1e-6


def test_keep_reads_the_pixels(data):
    """The same checks fail with ``keep`` (the paper run): the test can fail."""
    b = visual_batch(data[0])
    model = model_of("keep")
    px = other_pixels(b)
    assert abs(float(loss_of(model, px) - loss_of(model, b))) > 1e-7
    assert changed(samples(model, px)[:, b.is_target], samples(model, b)[:, b.is_target]) > 1e-7


def test_the_blind_run_is_the_camlidar_run_with_zero_pixels_and_an_ablation():
    """params.yaml: the two runs differ in ``visual_pixels`` alone (config.json's ``cfg`` is the
    run's model section, so it records the option); the blind run is listed in paper_numbers.json
    ablations (the same tags as the paper's camera + lidar row)."""
    params = load_params()
    blind, cl = run_spec(params, BLIND), run_spec(params, CAMLIDAR)
    assert blind.model["visual_pixels"] == "zero" and cl.model["visual_pixels"] == "keep"
    assert {k: v for k, v in blind.model.items() if k != "visual_pixels"} == \
        {k: v for k, v in cl.model.items() if k != "visual_pixels"}
    assert (blind.method, blind.pp, blind.pv, blind.visual, blind.train) == (cl.method, cl.pp, cl.pv, cl.visual, cl.train)
    assert BLIND in ablations() and CAMLIDAR not in ablations()
    assert build_model(M, VTINY, True, True, "camera+lidar").cfg.visual_pixels == "keep"  # the dataclass default
    with pytest.raises(ValueError, match=r"models\.joint_beta_cvae\.visual_pixels: 'blank' unknown"):
        build_model(M, {**VTINY, "visual_pixels": "blank"}, True, True, "camera+lidar")


# -- the north-up BEV (render.bev_north, models.joint_beta_cvae_visual.bev_frame) ------------------
NORTH = "jbcvae_pppv_camlidar_north"
PEDS = np.array([[3.0, 5.0, 0.875], [-6.0, 4.5, 0.875]])  # target box centres: on the 0.125 m cell lattice
EGO_XY = (-20.0, -1.5)
LIDAR_T = [1.2, 0.0, 1.85]  # the lidar in the vehicle frame (no rotation)
HEADINGS = {"east": [1.0, 0.0, 0.0, 0.0], "north": [math.sqrt(0.5), 0.0, 0.0, math.sqrt(0.5)]}


def world_points() -> np.ndarray:
    """(N, 4) world x, y, z, intensity: an asymmetric cloud around each target, every point within
    0.03 m of a BEV cell centre (so float32 sensor coordinates never move one across a cell edge),
    0.6-2.8 m above the ground (no ground candidates: the height rule, heights exact)."""
    rng = np.random.default_rng(3)
    res = 0.125
    parts = []
    for c in PEDS[:, :2]:
        cells = rng.integers(-20, 20, size=(300, 2))
        cells = cells[cells[:, 0] + 2 * cells[:, 1] > -10]  # asymmetric: a rotation shows
        xy = c + (cells + 0.5) * res + rng.uniform(-0.03, 0.03, size=cells.shape)
        parts.append(np.c_[xy, rng.uniform(0.6, 2.8, len(xy)), rng.uniform(0, 100, len(xy))])
    return np.concatenate(parts)


def render_heading(root: Path, heading: str, north: bool = True) -> tuple[np.ndarray, np.ndarray | None, dict]:
    """Render the two targets from one lidar sweep of the SAME world points, the ego at EGO_XY with
    ``heading``; returns bev.npy, bev_north.npy (None when not written) and the summary."""
    from pvi.data import schema
    from pvi.formats.common import Tables, write_tables
    from pvi.sensors.geometry import Pose, sensor_to_world
    from pvi.sensors.render import RenderConfig, render_dataset
    from pvi.sim.lidar import write_pcd
    from test_sensors_render import write_windows

    seq, t, q = "train/0", [EGO_XY[0], EGO_XY[1], 0.0], HEADINGS[heading]
    raw = root / "raw"
    pts = world_points()
    to_world = sensor_to_world(Pose.from_tq(t, q), Pose.from_tq(LIDAR_T, [1.0, 0.0, 0.0, 0.0]))
    path = f"sensors/{seq}/lidar/0.pcd"
    write_pcd(raw / path, np.c_[to_world.inverse_apply(pts[:, :3]), pts[:, 3]])
    sensors = [dict(sequence=seq, frame=0, timestamp=0, sensor="lidar", path=path, calibration_id="lid",
                    exists=True, ego_translation=t, ego_rotation=q)]
    cal = pd.DataFrame([dict(calibration_id="lid", sensor="lidar", modality="lidar", translation=LIDAR_T,
                             rotation=[1.0, 0.0, 0.0, 0.0], intrinsic=[], width=0, height=0)])
    agents = [dict(sequence=seq, frame=0, instance="ego", cls="ego", x=t[0], y=t[1], z=0.0)]
    agents += [dict(sequence=seq, frame=0, instance=f"p{i}", cls="ped", x=p[0], y=p[1], z=p[2]) for i, p in enumerate(PEDS)]
    ag = pd.DataFrame(agents).assign(timestamp=0, category="x", yaw=0.0, width=0.6, length=0.6, height=1.75)
    seqs = pd.DataFrame([dict(dataset="europvi", sequence=seq, source_split="train", location="unknown", dt=0.1,
                              n_frames=1, has_ego=True)])
    rows = pd.DataFrame([dict(window=0, sequence=seq, frame=0, instance=a["instance"], cls=a["cls"],
                              dist_to_ego=math.hypot(a["x"] - t[0], a["y"] - t[1]), is_target=a["cls"] == "ped")
                         for a in agents])
    write_tables(Tables(sequences=schema.conform(seqs, "sequences"), frames=schema.empty("frames"),
                        agents=schema.conform(ag, "agents"), sensors=schema.conform(pd.DataFrame(sensors), "sensors"),
                        calibrations=schema.conform(cal, "calibrations"), quarantine=schema.empty("quarantine")),
                 root / "interim")
    cfg = dataclasses.replace(RenderConfig.from_params(load_params(), "europvi"), workers=1, scene_source="lidar",
                              bev_north=north)
    out = root / "out"
    summary = render_dataset(write_windows(root / "windows", rows), root / "interim", raw, out, cfg, progress=False)
    north_file = out / "bev_north.npy"
    return np.load(out / "bev.npy"), (np.load(north_file) if north_file.exists() else None), summary


def test_the_north_up_bev_does_not_turn_with_the_ego(tmp_path):
    """The same world seen from an ego heading east and one heading north: the north-up BEVs are
    identical; the ego-heading BEVs turn with the ego (the east one is the north-up one turned by
    90 degrees, the north one is the north-up one)."""
    bev_e, north_e, summary = render_heading(tmp_path / "e", "east")
    bev_n, north_n, _ = render_heading(tmp_path / "n", "north")
    assert bev_e.shape == north_e.shape == (len(PEDS), 3, 40, 40) and summary["has_lidar"] == len(PEDS)
    assert float(north_e[:, 1].astype(np.float32).sum()) > 100  # the points are in the rasters
    np.testing.assert_array_equal(north_n, north_e)  # no ego heading in the north-up raster
    np.testing.assert_array_equal(bev_n, north_n)  # an ego heading north sees it north-up
    np.testing.assert_array_equal(bev_e, np.rot90(north_e, 1, axes=(-2, -1)))  # heading east: turned by 90 degrees
    assert float(np.abs(bev_e.astype(np.float32) - bev_n.astype(np.float32)).max()) > 0.5  # the check can fail
    assert "bev_north_axes" in summary and summary["params"]["bev_north"] is True


def test_without_bev_north_no_file_and_a_stale_one_is_removed(tmp_path):
    (tmp_path / "out").mkdir()
    np.save(tmp_path / "out" / "bev_north.npy", np.zeros(3))
    bev, north, summary = render_heading(tmp_path, "east", north=False)
    assert north is None and bev.shape == (len(PEDS), 3, 40, 40) and "bev_north_axes" not in summary


def test_bev_frame_north_reads_bev_north_npy(data):
    from pvi.data.features import VisualFeatures

    root, _, _ = data
    feats = root / "features"
    with pytest.raises(FileNotFoundError, match=r"bev_north.npy: missing .*render.bev_north: true"):
        VisualFeatures.load(feats, "camera+lidar", "north")
    ego = np.load(feats / "bev.npy")
    np.save(feats / "bev_north.npy", (ego + 1.0).astype(np.float16))
    assert np.array_equal(VisualFeatures.load(feats, "camera+lidar", "north").bev, ego + 1.0)
    assert np.array_equal(VisualFeatures.load(feats, "camera+lidar").bev, ego)  # the default: the ego frame
    with pytest.raises(ValueError, match="bev_frame 'south' unknown"):
        VisualFeatures.load(feats, "camera+lidar", "south")
    # a run reads the file of its model's bev_frame (load_visual: train, evaluate, the bench)
    from pvi.train.runs import RunSpec, load_visual

    def spec(frame):
        return RunSpec(method=M, pp=True, pv=True, visual="camera+lidar", model={**VTINY, "bev_frame": frame})

    assert np.array_equal(load_visual(spec("north"), "r", feats).bev, ego + 1.0)
    assert np.array_equal(load_visual(spec("ego"), "r", feats).bev, ego)


def test_the_north_run_is_the_camlidar_run_with_the_north_up_bev():
    params = load_params()
    north, cl = run_spec(params, NORTH), run_spec(params, CAMLIDAR)
    assert north.model["bev_frame"] == "north" and cl.model["bev_frame"] == "ego"  # in config.json's cfg
    assert {k: v for k, v in north.model.items() if k != "bev_frame"} == {k: v for k, v in cl.model.items() if k != "bev_frame"}
    assert NORTH in ablations()
    assert params["render"]["bev_north"] is True  # the default run renders what the north run reads
    dvc = yaml.safe_load((Path(__file__).resolve().parents[2] / "dvc.yaml").read_text())
    assert "render.bev_north" in dvc["stages"]["render"]["do"]["params"]
    with pytest.raises(ValueError, match=r"models\.joint_beta_cvae\.bev_frame: 'south' unknown"):
        build_model(M, {**VTINY, "bev_frame": "south"}, True, True, "camera+lidar")
