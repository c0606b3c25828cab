"""From true simulated states to what an annotated recording contains (``SeqLog``).

* Positions go to the sequence's world frame (``StreetFrame``); an agent's z is the box centre
  (ground under it + half its height); the ego's position is its reference point (rear axle) at
  ground level, its yaw the lane heading.
* An object is annotated at a frame while it is within ``annotation.range_m`` of the ego.
* Annotation noise: isotropic xy noise = white noise of std ``noise_m + noise_per_m * distance``
  plus a smooth drift of std ``drift_m`` and correlation time ``drift_tau_s`` (box fits are
  correlated from frame to frame); static objects get the same noise.
* Occlusion: with probability ``dropout_prob`` a track loses ``dropout_frames`` consecutive
  interior frames (kept at least one frame on either side).
* ``meta["truth"]``: the noise-free boxes of every moving agent and vehicle at every frame (also
  outside the annotation range), for the simulated sensors.
* nuScenes-only fields are approximations from distance alone (not counted from the simulated lidar):
  visibility level, ``num_lidar_pts`` / ``num_radar_pts`` (Poisson, mean ~ density * box face
  area / distance^2; radar only for vehicles and bicycles).
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from pvi.sim.config import SimConfig
from pvi.sim.engine import Rollout
from pvi.sim.scenario import Scenario
from pvi.sim.world import KINDS

POS_DECIMALS = 4  # positions are written (and tabled) to 0.1 mm
ROT_DECIMALS = 9  # quaternion components
VIS_FALLOFF = 0.6  # visible fraction lost between 0 m and the annotation range
HEADING_MIN_SPEED_MPS = 0.2  # below this speed an agent keeps its last heading
VISIBILITY_BINS = (0.4, 0.6, 0.8)  # visible-fraction edges of nuScenes levels 1..4
VISIBILITY_NOISE = 0.2  # std of the per-instance visible-fraction offset
DRIFT_KERNEL_SIGMAS = 3.0  # the drift's Gaussian kernel is truncated at this many stds


@dataclass
class SeqLog:
    """One annotated sequence in world coordinates; instances are indexed 0..I-1 (ego excluded)."""

    dataset: str
    split: str  # train | valtest | val
    seq_id: str  # europvi: "<seq_idx>"; nuscenes: scene name
    location: str
    timestamps: np.ndarray  # (F,) int64 microseconds
    ego_xyz: np.ndarray  # (F, 3)
    ego_yaw: np.ndarray  # (F,)
    ego_speed: np.ndarray  # (F,)
    inst_cls: list[str]  # ped | bike | vehicle | other
    inst_category: list[str]  # nuScenes category name
    inst_size: np.ndarray  # (I, 3) w, l, h
    inst_kind: list[str]  # agent | vehicle | parked | static
    ann_frame: np.ndarray  # (A,) int64, sorted by (frame, instance)
    ann_inst: np.ndarray  # (A,) int64
    ann_xyz: np.ndarray  # (A, 3)
    ann_yaw: np.ndarray  # (A,)
    ann_speed: np.ndarray  # (A,) true speed (attributes)
    ann_vis: np.ndarray  # (A,) int8 visibility level 1..4
    ann_lidar: np.ndarray  # (A,) int64
    ann_radar: np.ndarray  # (A,) int64
    world: dict[str, Any]
    description: str = ""
    meta: dict[str, Any] = field(default_factory=dict)

    @property
    def n_frames(self) -> int:
        return len(self.timestamps)


def yaw_quaternions(yaw: np.ndarray) -> list[list[float]]:
    """Rounded [w, x, y, z] quaternions of rotations by ``yaw`` about +z (w >= 0 for |yaw| <= pi)."""
    h = np.asarray(yaw, dtype=np.float64) / 2
    q = np.column_stack([np.cos(h), np.zeros_like(h), np.zeros_like(h), np.sin(h)])
    return np.round(q, ROT_DECIMALS).tolist()


def _headings(vel: np.ndarray, initial: np.ndarray) -> np.ndarray:
    """(F, N) unrolled heading from velocity (F, N, 2), holding the last one while slow."""
    f, n = vel.shape[:2]
    out = np.zeros((f, n))
    cur = initial.copy()
    speed = np.linalg.norm(vel, axis=-1)
    ang = np.arctan2(vel[..., 1], vel[..., 0])
    for k in range(f):
        cur = np.where(speed[k] > HEADING_MIN_SPEED_MPS, ang[k], cur)
        out[k] = cur
    return out


def _noise(rng: np.random.Generator, shape: tuple[int, int], dist: np.ndarray, cfg: SimConfig) -> np.ndarray:
    """(F, I, 2) annotation noise for distances ``dist`` (F, I) to the ego.

    White part: std ``noise_m + noise_per_m * dist``.  Drift: white noise convolved with a
    Gaussian of std ``drift_tau_s`` (a smooth stationary process, scaled to std ``drift_m``), the
    slowly varying bias of fitted boxes; unlike an AR(1) process it has bounded derivatives, so it
    does not swamp accelerations.
    """
    an = cfg.annotation
    f, i = shape
    white = rng.standard_normal((f, i, 2)) * (an.noise_m + an.noise_per_m * dist)[..., None]
    if an.drift_m <= 0 or f == 0:
        return white
    sigma = an.drift_tau_s / cfg.frame_step_s  # kernel std in frames
    half = int(np.ceil(DRIFT_KERNEL_SIGMAS * sigma))
    k = np.exp(-0.5 * (np.arange(-half, half + 1) / max(sigma, 1e-9)) ** 2)
    k /= np.sqrt((k ** 2).sum())  # unit variance of the filtered white noise
    eps = rng.standard_normal((f + 2 * half, i, 2))
    drift = np.zeros((f, i, 2))
    for j, kj in enumerate(k):
        drift += kj * eps[j: j + f]
    return white + an.drift_m * drift


def _dropouts(rng: np.random.Generator, visible: np.ndarray, cfg: SimConfig) -> np.ndarray:
    """``visible`` (F, I) with one occlusion gap in a random subset of tracks."""
    an = cfg.annotation
    vis = visible.copy()
    draws = rng.random(vis.shape[1])
    lens = rng.integers(an.dropout_frames[0], an.dropout_frames[1] + 1, size=vis.shape[1])
    starts = rng.random(vis.shape[1])
    for j in np.flatnonzero(draws < an.dropout_prob):
        frames = np.flatnonzero(vis[:, j])
        room = len(frames) - 2 - int(lens[j])
        if room < 0:
            continue
        a = frames[1 + int(starts[j] * (room + 1))]
        vis[a: a + int(lens[j]), j] = False
        vis[frames[-1], j] = True  # the gap never swallows the last frame
    return vis


def _visibility(rng: np.random.Generator, dist: np.ndarray, range_m: float) -> np.ndarray:
    """(F, I) int8 visibility level from distance plus a per-instance offset."""
    offset = rng.normal(0.0, VISIBILITY_NOISE, size=dist.shape[1])
    frac = np.clip(1.0 - VIS_FALLOFF * dist / range_m + offset[None, :], 0.0, 1.0)
    return (np.searchsorted(np.array(VISIBILITY_BINS), frac, side="right") + 1).astype(np.int8)


def annotate(scn: Scenario, roll: Rollout, cfg: SimConfig, rng: np.random.Generator, *, dataset: str,
             split: str, seq_id: str, start_us: int, world_json: dict[str, Any]) -> SeqLog:
    """The annotated ``SeqLog`` of one simulated sequence (see the module docstring)."""
    w, fr, an = scn.world, scn.world.frame, cfg.annotation
    nf = scn.n_frames
    frame_us = int(round(cfg.frame_step_s * 1e6))
    timestamps = start_us + np.arange(nf, dtype=np.int64) * frame_us
    if cfg.nuscenes is not None and cfg.nuscenes.keyframe_jitter_us > 0:
        j = cfg.nuscenes.keyframe_jitter_us
        timestamps = timestamps + rng.integers(-j, j + 1, size=nf)
        timestamps[0] = start_us

    ego = scn.vehicles[0]
    es, ed = roll.veh_s[:, 0], np.full(nf, ego.d)
    ego_xy = fr.to_world(es, ed)  # (F, 2)
    if cfg.ego.pose_noise_m > 0:
        ego_xy = ego_xy + rng.normal(0.0, cfg.ego.pose_noise_m, size=ego_xy.shape)
    ego_yaw = fr.heading_to_world(es, ed, np.zeros(nf))
    ego_xyz = np.column_stack([ego_xy, np.zeros(nf)])

    # candidates: (F, I) unrolled positions, headings, speeds, sizes
    cls, cats, sizes, kinds = [], [], [], []
    pos_l, head_l, speed_l, base_l = [], [], [], []
    if scn.agents:
        p = roll.agent_pos  # (F, N, 2)
        init = np.array([np.arctan2(*(a.route[1] - a.route[0])[::-1]) for a in scn.agents])
        pos_l.append(p)
        head_l.append(_headings(roll.agent_vel, init))
        speed_l.append(np.linalg.norm(roll.agent_vel, axis=-1))
        base_l.append(w.surface_height(p[..., 0], p[..., 1]))
        for a in scn.agents:
            cls.append(a.cls)
            cats.append(a.category)
            sizes.append(a.size)
            kinds.append("agent")
    others = scn.vehicles[1:]
    if others:
        vs = roll.veh_s[:, 1:]  # (F, V-1)
        vdir = np.array([v.direction for v in others], dtype=np.float64)
        vlen = np.array([v.length for v in others])
        vrear = np.array([v.rear for v in others])
        cs = vs + vdir[None, :] * (vlen / 2 - vrear)[None, :]
        cd = np.broadcast_to(np.array([v.d for v in others])[None, :], cs.shape)
        pos_l.append(np.stack([cs, cd], axis=-1))
        head_l.append(np.broadcast_to(np.where(vdir > 0, 0.0, np.pi)[None, :], cs.shape))
        speed_l.append(roll.veh_v[:, 1:])
        base_l.append(np.zeros(cs.shape))
        for v in others:
            cls.append("vehicle")
            cats.append("vehicle.truck" if v.kind == "truck" else "vehicle.car")
            sizes.append((v.width, v.length, v.height))
            kinds.append("vehicle")
    if dataset == "nuscenes":
        idx = w.annotated_boxes()
        if len(idx):
            b = w.boxes[idx]
            pos_l.append(np.broadcast_to(b[None, :, 0:2], (nf, len(idx), 2)))
            head_l.append(np.broadcast_to(w.box_yaw[idx][None, :], (nf, len(idx))))
            speed_l.append(np.zeros((nf, len(idx))))
            base_l.append(np.broadcast_to(b[None, :, 5], (nf, len(idx))))
            for j, row in zip(idx, b):
                kind = KINDS[int(row[6])]
                if kind == "parked_car":
                    cls.append("vehicle"), cats.append("vehicle.car"), kinds.append("parked")
                else:
                    cls.append("other"), kinds.append("static")
                    cats.append("movable_object.barrier" if kind == "barrier" else "movable_object.trafficcone")
                sizes.append((w.box_wid[j], w.box_len[j], row[4]))
    if pos_l:
        pos = np.concatenate(pos_l, axis=1)  # (F, I, 2)
        head = np.concatenate(head_l, axis=1)
        speed = np.concatenate(speed_l, axis=1)
        base = np.concatenate(base_l, axis=1)
    else:
        pos, head, speed, base = np.zeros((nf, 0, 2)), np.zeros((nf, 0)), np.zeros((nf, 0)), np.zeros((nf, 0))
    size_arr = np.array(sizes, dtype=np.float64).reshape(-1, 3)
    ni = pos.shape[1]
    xy = fr.to_world(pos[..., 0], pos[..., 1])  # (F, I, 2)
    yaw = fr.heading_to_world(pos[..., 0], pos[..., 1], head)
    dist = np.linalg.norm(xy - ego_xy[:, None, :], axis=-1)  # (F, I)
    visible = dist <= an.range_m
    is_agent = np.array([k == "agent" for k in kinds], dtype=bool)
    vis_agents = _dropouts(rng, visible[:, is_agent], cfg)
    visible[:, is_agent] = vis_agents
    z = base + size_arr[None, :, 2] / 2
    moving = np.array([k in ("agent", "vehicle") for k in kinds], dtype=bool)
    truth = {"cls": [cls[j] for j in np.flatnonzero(moving)],  # true boxes the sensors see
             "center": np.concatenate([xy[:, moving], z[:, moving, None]], axis=-1),  # (F, N, 3)
             "size": size_arr[moving], "yaw": yaw[:, moving]}
    xy = xy + _noise(rng, (nf, ni), dist, cfg)
    level = _visibility(rng, dist, an.range_m)
    nus = cfg.nuscenes
    if nus is not None:
        face = size_arr[:, 2] * (size_arr[:, 0] + size_arr[:, 1]) / 2  # (I,) mean side area
        d2 = np.maximum(dist, 1.0) ** 2
        lidar = rng.poisson(nus.lidar_pts_per_m2_at_1m * face[None, :] / d2)
        radar_cls = np.array([c in ("vehicle", "bike") for c in cls], dtype=bool)
        radar = rng.poisson(nus.radar_pts_per_m2_at_1m * face[None, :] / d2) * radar_cls[None, :]
    else:
        lidar = radar = np.zeros((nf, ni), dtype=np.int64)

    keep = np.nonzero(visible)  # frame-major order: sorted by (frame, instance)
    annotated = np.unique(keep[1])
    # renumber instances so that never-annotated ones disappear
    remap = np.full(ni, -1, dtype=np.int64)
    remap[annotated] = np.arange(len(annotated))
    fi, ii = keep
    return SeqLog(
        dataset=dataset, split=split, seq_id=seq_id, location=w.location, timestamps=timestamps,
        ego_xyz=ego_xyz, ego_yaw=ego_yaw, ego_speed=roll.veh_v[:, 0].copy(),
        inst_cls=[cls[j] for j in annotated], inst_category=[cats[j] for j in annotated],
        inst_size=size_arr[annotated], inst_kind=[kinds[j] for j in annotated],
        ann_frame=fi.astype(np.int64), ann_inst=remap[ii],
        ann_xyz=np.column_stack([xy[fi, ii], z[fi, ii]]), ann_yaw=yaw[fi, ii], ann_speed=speed[fi, ii],
        ann_vis=level[fi, ii], ann_lidar=lidar[fi, ii].astype(np.int64), ann_radar=radar[fi, ii].astype(np.int64),
        world=world_json, meta={"truth": truth},
    )
