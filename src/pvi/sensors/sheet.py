"""Contact sheet ``reports/figures/sensor_samples.png``: camera crop beside BEV for targets of the
simulated Euro-PVI test split, plus one panel of the real nuScenes keyframe.

The crops are cut again from the raw images at full ``crop_px`` resolution (the stored crops are
``out_px``), with the same functions as the stage; a small cross marks the crop centre (the
projected box centre), so a reader can check the centring.  The BEV panel shows the channel
``max_height_above_ground_m`` with rows up = ego heading, the agent at the centre (cross).
"""
from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import pandas as pd  # noqa: E402

from pvi.data import schema  # noqa: E402
from pvi.sensors import lidar  # noqa: E402
from pvi.sensors.render import RenderConfig, render_targets  # noqa: E402

PANEL_COLS = 4  # (crop, BEV) pairs per sheet row
HEIGHT_CHANNEL = lidar.BEV_CHANNELS.index("max_height_above_ground_m")


def pick_targets(index: pd.DataFrame, sequences: set[str], n: int) -> pd.DataFrame:
    """``n`` targets of ``sequences`` in view with camera and lidar returns, evenly spread over the
    (sequence, frame, instance)-sorted candidates (deterministic)."""
    c = index[index["sequence"].isin(sequences) & index["in_view"] & index["has_camera"]
              & index["has_lidar"] & (index["bev_points"] > 0)]
    c = c.sort_values(["sequence", "frame", "instance"], kind="stable")
    if len(c) <= n:
        return c
    return c.iloc[np.linspace(0, len(c) - 1, n).round().astype(int)]


def real_keyframe_panel(root: Path, params: dict[str, Any]) -> tuple[pd.DataFrame, np.ndarray, np.ndarray] | str:
    """(index row, crop, BEV) of the nearest in-view pedestrian with lidar returns standing on the
    ground (box bottom within ``render.contact_sheet.real_max_base_m`` of the ego's ground, z = 0:
    the keyframe's nearest one stands on the bed of a truck, hidden from the camera by its side)
    of the real nuScenes keyframe at ``root``, or a message saying why there is none."""
    from pvi.formats import build_reader
    from pvi.formats.common import IngestError
    from pvi.formats.ingest import reader_options

    versions = sorted(p.name for p in root.glob("v1.0-*") if p.is_dir()) if root.is_dir() else []
    if not versions:
        return f"real keyframe not found at {root}"
    try:
        t = build_reader("nuscenes", **(reader_options(params, "nuscenes") | {"version": versions[0]})).read(root)
    except IngestError as e:
        return f"real keyframe unreadable: {e}"
    frames = t.frames.set_index(["sequence", "frame"])
    peds = t.agents[t.agents["cls"] == "ped"].copy()
    ego = frames.loc[list(zip(peds["sequence"], peds["frame"])), ["ego_x", "ego_y"]].to_numpy()
    peds["dist_to_ego"] = np.hypot(peds["x"].to_numpy() - ego[:, 0], peds["y"].to_numpy() - ego[:, 1])
    peds["row"], peds["window"] = np.arange(len(peds)), 0
    cfg = dataclasses.replace(RenderConfig.from_params(params, "nuscenes"), workers=1,
                              out_px=int(params["render"]["crop_px"]))
    idx, crops, bev, bad = render_targets(peds, t.sensors, t.calibrations, root, cfg)
    base = (peds["z"] - peds["height"] / 2).abs().to_numpy()
    on_ground = base <= float(params["render"]["contact_sheet"]["real_max_base_m"])
    ok = np.flatnonzero(idx["in_view"] & idx["has_camera"] & (idx["bev_points"] > 0) & on_ground)
    if not len(ok):
        if len(bad):  # the cause is a file, not the scene: say which
            r = bad.iloc[0]
            return (f"real keyframe {root}: {len(bad)} unusable sensor file(s), e.g. {r['file']}: {r['reason']}")
        gone = t.sensors[~t.sensors["exists"] & t.sensors["sensor"].isin([cfg.camera_sensor, cfg.lidar_sensor])]
        if len(gone):
            return f"real keyframe {root}: sensor file(s) missing: {', '.join(gone['path'])}"
        return f"real keyframe {root}: no pedestrian on the ground in view with lidar returns"
    i = ok[np.argmin(idx["dist_to_ego"].to_numpy()[ok])]
    return idx.iloc[[i]], crops[i], bev[i]


def draw_sheet(panels: list[tuple[str, np.ndarray | None, np.ndarray | None]], out: Path,
               bev_max_height_m: float, dpi: int) -> None:
    """Write the sheet: per panel a title, an RGB crop and a BEV (None: the title says why)."""
    rows = -(-len(panels) // PANEL_COLS)
    fig, axes = plt.subplots(rows, 2 * PANEL_COLS, figsize=(2.2 * 2 * PANEL_COLS, 2.5 * rows), squeeze=False)
    for ax in axes.ravel():
        ax.axis("off")
    for k, (title, img, bev) in enumerate(panels):
        a_img, a_bev = axes[k // PANEL_COLS, 2 * (k % PANEL_COLS)], axes[k // PANEL_COLS, 2 * (k % PANEL_COLS) + 1]
        a_img.set_title(title, fontsize=7, loc="left")
        if img is None:
            continue
        h = img.shape[0]
        a_img.imshow(img)
        a_img.plot([(h - 1) / 2], [(h - 1) / 2], marker="+", color="yellow", markersize=8, mew=1)
        if bev is not None:
            g = bev.shape[-1]
            a_bev.imshow(bev[HEIGHT_CHANNEL].astype(np.float32), cmap="viridis", vmin=0, vmax=bev_max_height_m)
            a_bev.plot([(g - 1) / 2], [(g - 1) / 2], marker="+", color="red", markersize=8, mew=1)
            a_bev.set_title("BEV max height (up = ego heading)", fontsize=6)
    fig.tight_layout()
    try:
        with schema.atomic_output(out) as tmp:  # whole or not at all (the earlier sheet kept on an error)
            fig.savefig(tmp, dpi=dpi, format="png", metadata={"Software": None})
    finally:
        plt.close(fig)


def contact_sheet(features_dir: Path, interim_dir: Path, raw_root: Path, windows_dir: Path,
                  splits: pd.DataFrame, params: dict[str, Any], dataset: str, out: Path) -> dict[str, Any]:
    """Build the contact sheet (module docstring) and return what it shows."""
    from pvi.sensors.render import targets_table

    sc = params["render"]["contact_sheet"]
    index = pd.read_parquet(features_dir / "index.parquet")
    seqs = set(splits.loc[splits["split"] == sc["split"], "sequence"])
    chosen = pick_targets(index, seqs, int(sc["n_targets"]))
    tabs = {t: pd.read_parquet(interim_dir / f"{t}.parquet") for t in ("agents", "sensors", "calibrations")}
    targets = targets_table(windows_dir, tabs["agents"]).set_index("row").loc[chosen["row"]].reset_index()
    cfg = dataclasses.replace(RenderConfig.from_params(params, dataset), workers=1,
                              out_px=int(params["render"]["crop_px"]))
    _, crops, _, _ = render_targets(targets, tabs["sensors"], tabs["calibrations"], raw_root, cfg)
    bev = np.load(features_dir / "bev.npy", mmap_mode="r")
    panels: list[tuple[str, np.ndarray | None, np.ndarray | None]] = []
    for k, (pos, r) in enumerate(chosen.iterrows()):  # pos: position in index.parquet = in bev.npy
        title = f"{r['cls']} {r['dist_to_ego']:.1f} m to ego\n{r['sequence']} f{r['frame']} #{r['instance']}"
        panels.append((title, crops[k], np.asarray(bev[pos])))
    if len(chosen) < int(sc["n_targets"]):
        panels.append((f"only {len(chosen)} {sc['split']} targets in view with lidar", None, None))
    real = real_keyframe_panel(Path(sc["real_keyframe"]), params)
    if isinstance(real, str):
        panels.append((real, None, None))
        real_note = real
    else:
        r_idx, r_crop, r_bev = real
        r = r_idx.iloc[0]
        panels.append((f"REAL nuScenes keyframe: {r['cls']} {r['dist_to_ego']:.1f} m to ego\n"
                       f"{r['sequence']} CAM_FRONT + LIDAR_TOP", r_crop, r_bev))
        real_note = f"{r['sequence']} pedestrian {r['instance']} at {r['dist_to_ego']:.1f} m"
    draw_sheet(panels, out, float(params["render"]["bev_max_height_m"]), int(sc["dpi"]))
    return {"targets": chosen[["sequence", "frame", "instance", "cls"]].to_dict("records"), "real": real_note}
