"""Joint-beta-cVAE + {Camera, Lidar} with its pixels zeroed (issue 27, item 2): ``visual_pixels: zero``
replaces every crop and BEV by zeros at the model input and keeps their masks, so the run
``jbcvae_pppv_camlidar_blind`` gets the visual inputs' geometry (which targets are in the camera's
view, which have a BEV) and no vision.  With ``keep`` (the paper run) the pixels matter."""
from __future__ import annotations

import dataclasses

import pytest
import torch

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
