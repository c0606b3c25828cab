"""Camera images and lidar sweeps of a simulated sequence, written in each dataset's layout.

Euro-PVI layout (ours: the release's sensor layout is not public), per sequence
``<raw>/sensors/<file>/<seq_idx>/``::

    pose.json          {"frame": "world", "poses": {"<ts>": {"translation": [x, y, z],
                                                            "rotation": [w, x, y, z]}}}   vehicle -> world
    calibration.json   {"camera": {"modality": "camera", "translation": [3], "rotation": [4],
                                   "intrinsic": [[3 x 3]], "width": W, "height": H},
                        "lidar":  {"modality": "lidar", "translation": [3], "rotation": [4]}}
                       sensor -> vehicle; camera optical frame x right, y down, z forward
    camera/<ts>.jpg    front camera image at timestamp <ts> (the same strings as train.json)
    lidar/<ts>.pcd     lidar sweep: binary PCD, FIELDS x y z intensity (float32), lidar frame

Sensor frames: local frame indices ``frame_offset, frame_offset + frame_stride, ...`` up to
``n_frames - 1 - skip_last_frames`` (the default matches extract's Euro-PVI windows: their last
observed frames are 4, 9, 14, ... and no window ends in the last ``pred_len`` frames).

nuScenes: the CAM_FRONT ``.jpg`` and LIDAR_TOP ``.pcd.bin`` of every key frame of the first
``scenes_per_split`` scenes of each split, at the ``filename`` of their sample_data records,
rendered from the ego pose of that record (the camera's is its own, a few ms before the lidar's)
with the agents interpolated to the record's timestamp.  The other scenes' records point
at files that do not exist (ingest lists them as ``missing_file``).

What the sensors see: the world JSON plus the true (noise-free) boxes of the moving agents and
vehicles (``pvi.sim.scene``); the image is flat-shaded synthetic rendering, not a photograph.
"""
from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import orjson

from pvi.sim.annotate import SeqLog
from pvi.sim.camera import encode_jpeg, render_camera
from pvi.sim.config import SensorsConfig
from pvi.sim.lidar import LidarSpec, cast_lidar, nuscenes_bin, write_pcd
from pvi.sim.rig import Camera, Lidar, forward_camera_rotation, pinhole, pose_matrix, yaw_rotation
from pvi.sim.scene import Scene, scene_from_world, with_agents

CALIBRATION_FILE = "calibration.json"
CAMERA_DIR, LIDAR_DIR = "camera", "lidar"


def sensor_frames(n_frames: int, cfg: SensorsConfig) -> np.ndarray:
    """Local frame indices that get sensor files."""
    if not cfg.enabled:
        return np.zeros(0, np.int64)
    return np.arange(cfg.frame_offset, n_frames - cfg.skip_last_frames, cfg.frame_stride, dtype=np.int64)


def europvi_rig(cfg: SensorsConfig) -> tuple[Camera, Lidar]:
    """The Euro-PVI camera and lidar of the params (``simulate.europvi.sensors``)."""
    c, li = cfg.camera, cfg.lidar
    cam = Camera(int(c.width), int(c.height), pinhole(int(c.width), int(c.height), float(c.hfov_deg)),
                 tuple(c.translation_m), tuple(forward_camera_rotation(float(c.pitch_deg))))
    return cam, Lidar(tuple(li.translation_m), tuple(yaw_rotation(float(li.yaw_deg))))


def scene_at(static: Scene, log: SeqLog, frame: int, t_us: int | None = None) -> Scene:
    """The static scene plus the true moving boxes of ``log`` at local ``frame``, or, with
    ``t_us``, linearly interpolated (extrapolated at the ends) to that timestamp."""
    tr = log.meta["truth"]
    centre, yaw = tr["center"][frame], tr["yaw"][frame]
    ts = log.timestamps
    if t_us is not None and t_us != ts[frame] and len(ts) > 1:
        a = int(np.clip(np.searchsorted(ts, t_us) - 1, 0, len(ts) - 2))
        w = (t_us - ts[a]) / (ts[a + 1] - ts[a])
        centre = tr["center"][a] + w * (tr["center"][a + 1] - tr["center"][a])
        dyaw = (tr["yaw"][a + 1] - tr["yaw"][a] + np.pi) % (2 * np.pi) - np.pi
        yaw = tr["yaw"][a] + w * dyaw
    return with_agents(static, tr["cls"], centre, tr["size"], yaw)


def camera_jpeg(scene: Scene, pose: np.ndarray, cam: Camera, cfg: SensorsConfig, rng: np.random.Generator) -> bytes:
    """The JPEG of one camera frame (``cfg.camera`` style)."""
    c = cfg.camera
    img = render_camera(scene, pose, cam, near_m=c.near_m, tile_m=c.tile_m, max_range_m=c.max_range_m,
                        noise_sigma=c.noise_sigma, rng=rng)
    return encode_jpeg(img, c.jpeg_quality)


def write_europvi_sensors(seq_dir: Path, log: SeqLog, pose_doc: dict[str, Any], cfg: SensorsConfig,
                          rng: np.random.Generator) -> list[Path]:
    """calibration.json, camera/<ts>.jpg and lidar/<ts>.pcd of one sequence; the ego pose of each
    frame is the one written to ``pose.json`` (``pose_doc``), so the files' calibration chain is exact."""
    frames = sensor_frames(log.n_frames, cfg)
    if not len(frames):
        return []
    cam, lidar = europvi_rig(cfg)
    seq_dir.mkdir(parents=True, exist_ok=True)
    cal = seq_dir / CALIBRATION_FILE
    cal.write_bytes(orjson.dumps({"camera": cam.to_json(), "lidar": lidar.to_json()}))
    written = [cal]
    static = scene_from_world(log.world)
    spec = LidarSpec.from_config(cfg.lidar)
    for f in frames:
        ts = str(int(log.timestamps[f]))
        p = pose_doc["poses"][ts]
        scene, pose = scene_at(static, log, int(f)), pose_matrix(p["translation"], p["rotation"])
        jpg, pts = camera_jpeg(scene, pose, cam, cfg, rng), cast_lidar(scene, pose, lidar, spec, rng)
        jp, pp = seq_dir / CAMERA_DIR / f"{ts}.jpg", seq_dir / LIDAR_DIR / f"{ts}.pcd"
        jp.parent.mkdir(exist_ok=True)
        jp.write_bytes(jpg)
        write_pcd(pp, pts)
        written += [jp, pp]
    return written


def write_nuscenes_sensors(root: Path, log: SeqLog, recs: dict[str, list[dict]], cfg: SensorsConfig,
                           rng: np.random.Generator) -> list[Path]:
    """The CAM_FRONT / LIDAR_TOP files of one scene's key frames at their sample_data filenames."""
    if not cfg.enabled:
        return []
    from pvi.sim import nuscenes as nu  # the writer of the records (and the real n015 calibration)

    cc, lc = nu.CALIBRATION["CAM_FRONT"], nu.CALIBRATION["LIDAR_TOP"]
    cam = Camera(cc["width"], cc["height"], np.asarray(cc["camera_intrinsic"], dtype=np.float64),
                 tuple(cc["translation"]), tuple(cc["rotation"]))
    lidar = Lidar(tuple(lc["translation"]), tuple(lc["rotation"]))
    channel_of = {nu.token(f"sensor/{ch}"): ch for ch in nu.CHANNELS}
    cs_channel = {r["token"]: channel_of[r["sensor_token"]] for r in recs["calibrated_sensor"]}
    poses = {r["token"]: pose_matrix(r["translation"], r["rotation"]) for r in recs["ego_pose"]}
    sample_frame = {r["token"]: k for k, r in enumerate(recs["sample"])}
    static = scene_from_world(log.world)
    spec = LidarSpec.from_config(cfg.lidar)
    written = []
    for sd in recs["sample_data"]:
        ch = cs_channel[sd["calibrated_sensor_token"]]
        scene = scene_at(static, log, sample_frame[sd["sample_token"]], int(sd["timestamp"]))
        pose = poses[sd["ego_pose_token"]]
        path = root / sd["filename"]
        path.parent.mkdir(parents=True, exist_ok=True)
        if ch == "CAM_FRONT":
            path.write_bytes(camera_jpeg(scene, pose, cam, cfg, rng))
        else:
            path.write_bytes(nuscenes_bin(cast_lidar(scene, pose, lidar, spec, rng)))
        written.append(path)
    return written
