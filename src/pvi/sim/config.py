"""Typed view of the ``simulate.<dataset>`` section of params.yaml.

Every knob of the simulator lives in params.yaml; this module only gives it types and checks it:
a missing key, an unknown key (a typo would otherwise be ignored silently), a range whose low end
exceeds its high end or a negative count raises ``ValueError`` naming the full key path
(``simulate.europvi.peds.speed_mps``).

Ranges are written ``[low, high]`` in params.yaml and drawn uniformly (integers inclusive).
"""
from __future__ import annotations

import dataclasses
import types
import typing
from dataclasses import dataclass
from typing import Any

Range = tuple[float, float]
IntRange = tuple[int, int]


@dataclass(frozen=True)
class WorldConfig:
    """The street segment: geometry and static contents (see ``pvi.sim.world``)."""

    curved_prob: float  # fraction of streets that are an arc rather than straight
    curvature_per_m: Range  # |kappa| of a curved street (1 / radius)
    street_width_m: Range  # carriageway width, kerb to kerb
    one_way_below_m: float  # carriageways narrower than this are one-way
    lane_width_m: float
    ego_kerb_lane_prob: float  # the ego drives in the kerb-side lane of its direction (multi-lane roads)
    sidewalk_width_m: Range  # per side
    plaza_width_m: Range  # open pedestrian area between sidewalk and facade, per side
    kerb_height_m: float
    margin_m: float  # the street extends this far before the ego's start and after its travel
    building_height_m: Range
    building_block_m: Range  # length of one facade segment along the street
    side_street_prob: float
    side_street_width_m: Range
    parking_side_prob: float  # probability that a side has a parking lane
    parking_lane_width_m: float
    parking_slot_m: float
    parked_car_prob: float  # per slot of a parking lane
    obstacles_per_seq: IntRange  # poles, bins, bollards, trees on the sidewalks
    crosswalks_per_seq: IntRange
    crosswalk_width_m: Range
    static_objects_per_seq: IntRange  # annotated barriers / traffic cones (nuScenes categories)


@dataclass(frozen=True)
class IdmConfig:
    """Longitudinal control of every vehicle (ego and others): IDM + time-to-collision yielding."""

    accel_mps2: float  # IDM maximum acceleration a
    comfort_decel_mps2: float  # IDM comfortable deceleration b
    max_decel_mps2: float  # physical braking limit
    min_gap_m: float  # IDM jam distance s0
    headway_s: float  # IDM time headway T
    delta: float  # IDM free-road exponent
    corridor_margin_m: float  # lateral margin of the vehicle's path corridor
    predict_horizon_s: float  # constant-velocity look-ahead for agents entering the corridor
    conflict_margin_s: float  # time margin around a predicted corridor occupation


@dataclass(frozen=True)
class EgoConfig:
    speed_mps: Range  # desired speed
    initial_speed_frac: Range  # initial speed as a fraction of the desired speed
    length_m: float
    width_m: float
    height_m: float
    rear_overhang_m: float  # rear bumper to the reference point (rear axle)
    yield_to_vru: bool  # yield to pedestrians at crosswalks and to predicted conflicts
    stop_prob: float  # fraction of sequences with a stop line (red light) ahead
    stop_duration_s: Range
    stop_distance_m: Range  # distance of that stop line from the ego's start
    pose_noise_m: float  # white noise on the recorded ego position


@dataclass(frozen=True)
class VehiclesConfig:
    """Other moving vehicles (cars, trucks) in the other lanes (nuScenes profile)."""

    per_seq: IntRange
    speed_mps: Range
    truck_prob: float
    spacing_m: Range  # initial distance between consecutive vehicles of a lane
    same_lane_prob: float  # probability that a vehicle drives in the ego's lane


@dataclass(frozen=True)
class PedsConfig:
    per_seq: IntRange
    speed_mps: Range  # heterogeneous desired walking speed
    radius_m: Range
    child_prob: float
    intent_weights: dict[str, float]  # walk / cross / turn / stand
    crosswalk_prob: float  # crossers that use a crosswalk when the street has one
    group_prob: float  # probability that a spawned pedestrian starts a walking group
    group_size: IntRange
    critical_gap_s: Range  # extra time a pedestrian wants beyond its crossing time
    decision_distance_m: float  # distance to the kerb at which the gap is judged
    hurry_factor: float  # speed-up while crossing in front of an approaching vehicle
    hurry_ttc_s: float  # a vehicle arriving within this time (plus crossing time) makes it hurry
    stand_duration_s: Range
    conflict_prob: float  # crossers timed to reach the kerb when the ego does (scene selection)
    conflict_time_s: Range  # when (after the first frame) that meeting is planned
    conflict_lead_s: Range  # the ego's (free-flow) time to the crossing when a timed crosser gets there
    approach_m: Range  # walk along the sidewalk before crossing (crossers that are not timed)
    spawn_behind_m: float  # spawn region along the street, relative to the ego's path
    spawn_ahead_m: float
    sidewalk_frac: Range  # lateral position on the sidewalk: 0 kerb .. 1 facade
    plaza_prob: float  # probability a pedestrian starts on the plaza instead of the sidewalk


@dataclass(frozen=True)
class BikesConfig:
    per_seq: IntRange
    speed_mps: Range
    intent_weights: dict[str, float]  # along / oncoming / merge / cross
    kerb_offset_m: float  # riding line distance from the kerb (or parked cars)
    swerve_m: float  # extra lateral distance when a vehicle overtakes
    overtake_slow: float  # speed factor while being overtaken closely
    critical_gap_s: Range
    ahead_m: Range  # initial distance ahead of the ego for "along" riders


@dataclass(frozen=True)
class SocialForceConfig:
    """Helbing-Molnar social force (accelerations per unit mass, m/s^2)."""

    tau_ped_s: float  # relaxation time to the desired velocity
    tau_bike_s: float
    ped_a: float  # agent-agent repulsion strength A
    ped_b_m: float  # agent-agent repulsion range B
    anisotropy: float  # lambda: weight of interactions behind the agent
    ped_anticipation_s: float  # agent-agent forces act on the predicted closest approach (<= this far ahead)
    contact_k: float  # body compression force per metre of overlap
    wall_a: float  # obstacles, parked cars, buildings
    wall_b_m: float
    vehicle_a: float  # moving vehicles (anticipatory, along their path)
    vehicle_b_m: float
    anticipation_s: float  # vehicle boxes are swept this far ahead along their velocity
    ego_reaction_gain: float  # scales every reaction of pedestrians/bicyclists to vehicles
    slow_near_vehicle: float  # max fractional slow-down of a walker next to a passing vehicle
    slow_range_m: float  # distance scale of that slow-down
    max_speed_factor: float  # speed cap as a multiple of the desired speed
    max_accel_ped_mps2: float  # cap of the driving force
    max_accel_bike_mps2: float
    max_total_accel_bike_mps2: float  # cap of a bicyclist's total acceleration (braking / swerving limit of a bike)
    group_a: float  # attraction to the group centroid
    lookahead_m: float  # carrot distance along the route


@dataclass(frozen=True)
class AnnotationConfig:
    range_m: float  # agents are annotated while within this distance of the ego
    noise_m: float  # white position noise at 0 m
    noise_per_m: float  # growth of the white noise with distance to the ego
    drift_m: float  # temporally correlated (AR(1)) noise std
    drift_tau_s: float
    dropout_prob: float  # per track: probability of one occlusion gap
    dropout_frames: IntRange
    moving_speed_mps: float  # nuScenes attribute pedestrian.moving above this speed


@dataclass(frozen=True)
class NuscenesExtraConfig:
    """Format details of the nuScenes profile (ignored by europvi)."""

    scenes_per_log: int
    scene_gap_s: Range
    map_extent_m: float  # square area per location holding the scenes (global frame)
    map_resolution_m: float  # metres per pixel of the semantic_prior PNG
    lidar_pts_per_m2_at_1m: float
    radar_pts_per_m2_at_1m: float
    log_gap_s: Range  # time between the last scene of a log and the next log
    cam_offset_us: IntRange  # CAM_FRONT timestamp before the LIDAR_TOP one
    keyframe_jitter_us: int  # uniform +- jitter of keyframe timestamps (0: exact 2 Hz)


@dataclass(frozen=True)
class CameraConfig:
    """The simulated front camera (``pvi.sim.camera``)."""

    jpeg_quality: int  # cv2 JPEG quality 0..100
    noise_sigma: float  # pixel noise std, grey levels (uniform, the same in the three channels)
    near_m: float  # near clipping plane
    tile_m: float  # faces are cut into tiles of at most this size (painter's order)
    max_range_m: float  # solids farther than this are not drawn
    # the rig (Euro-PVI; null in the nuScenes profile, which uses the real n015 calibration)
    width: int | None
    height: int | None
    hfov_deg: float | None  # horizontal field of view of the ideal pinhole
    translation_m: tuple[float, float, float] | None  # camera centre in the vehicle frame
    pitch_deg: float | None  # downward tilt of the optical axis


@dataclass(frozen=True)
class LidarConfig:
    """The simulated roof lidar (``pvi.sim.lidar``)."""

    beams: int
    elevation_deg: Range  # [lowest, highest] beam elevation
    azimuth_step_deg: float
    min_range_m: float  # returns closer than this (the own vehicle) are discarded
    max_range_m: float
    range_noise_m: float  # Gaussian range noise
    dropout_prob: float  # per return
    intensity_noise: float  # Gaussian, on the 0..255 intensity scale
    translation_m: tuple[float, float, float] | None  # Euro-PVI rig (null: nuScenes n015 calibration)
    yaw_deg: float | None


@dataclass(frozen=True)
class SensorsConfig:
    """Which frames get camera / lidar files and how they are rendered (``pvi.sim.sensors``)."""

    enabled: bool
    frame_offset: int  # first frame with sensor files (local frame index)
    frame_stride: int  # then every frame_stride-th frame
    skip_last_frames: int  # no sensor files in the last frames of a sequence (no window ends there)
    scenes_per_split: int | None  # nuScenes: the first N scenes of each split get files (null: all)
    camera: CameraConfig
    lidar: LidarConfig


@dataclass(frozen=True)
class LocationConfig:
    weight: float  # share of sequences (nuScenes: of logs) recorded there
    drive_side: str  # right | left (Boston right, Singapore left)
    utc_offset_h: int  # local time offset (log names and dates)
    vehicle: str  # recording vehicle name (nuScenes log.vehicle)


@dataclass(frozen=True)
class SimConfig:
    dataset: str
    n_files: dict[str, int]  # file/split -> number of sequences (train/valtest or train/val)
    locations: dict[str, LocationConfig]
    start_time_us: int
    gap_s: Range
    duration_s: Range
    dt_s: float
    frame_step_s: float
    burn_in_s: float
    origin_range_m: float
    world: WorldConfig
    ego: EgoConfig
    idm: IdmConfig
    vehicles: VehiclesConfig
    peds: PedsConfig
    bikes: BikesConfig
    social_force: SocialForceConfig
    annotation: AnnotationConfig
    sensors: SensorsConfig
    nuscenes: NuscenesExtraConfig | None

    @property
    def steps_per_frame(self) -> int:
        return int(round(self.frame_step_s / self.dt_s))


def _convert(tp: Any, value: Any, path: str) -> Any:
    """``value`` checked and converted to the annotated type ``tp``."""
    origin = typing.get_origin(tp)
    if dataclasses.is_dataclass(tp):
        return _build(tp, value, path)
    if tp is bool:
        if not isinstance(value, bool):
            raise ValueError(f"{path}: expected true/false, got {value!r}")
        return value
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ValueError(f"{path}: expected an integer, got {value!r}")
        return value
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ValueError(f"{path}: expected a number, got {value!r}")
        if value != value or value in (float("inf"), float("-inf")):
            raise ValueError(f"{path}: must be finite, got {value!r}")
        return float(value)
    if tp is str:
        if not isinstance(value, str):
            raise ValueError(f"{path}: expected a string, got {value!r}")
        return value
    if origin is tuple:
        args = typing.get_args(tp)
        if not isinstance(value, (list, tuple)) or len(value) != len(args):
            raise ValueError(f"{path}: expected a list [low, high], got {value!r}")
        out = tuple(_convert(a, v, f"{path}[{i}]") for i, (a, v) in enumerate(zip(args, value)))
        if len(out) == 2 and out[0] > out[1]:
            raise ValueError(f"{path}: low {out[0]} > high {out[1]}")
        return out
    if origin is dict:
        if not isinstance(value, dict):
            raise ValueError(f"{path}: expected a mapping, got {value!r}")
        _, vt = typing.get_args(tp)
        return {str(k): (v if vt is Any else _convert(vt, v, f"{path}.{k}")) for k, v in value.items()}
    if origin in (typing.Union, types.UnionType):
        args = [a for a in typing.get_args(tp) if a is not type(None)]
        if value is None:
            return None
        return _convert(args[0], value, path)
    raise TypeError(f"{path}: unsupported annotation {tp!r}")


def _build(cls: type, raw: Any, path: str) -> Any:
    if not isinstance(raw, dict):
        raise ValueError(f"{path}: expected a mapping, got {type(raw).__name__}")
    hints = typing.get_type_hints(cls)
    names = [f.name for f in dataclasses.fields(cls)]
    unknown = sorted(set(raw) - set(names))
    if unknown:
        raise ValueError(f"{path}: unknown keys {unknown} (expected some of {names})")
    missing = [n for n in names if n not in raw]
    if missing:
        raise ValueError(f"{path}: missing keys {missing}")
    return cls(**{n: _convert(hints[n], raw[n], f"{path}.{n}") for n in names})


def _check(cfg: SimConfig, path: str) -> None:
    """Cross-field checks that the types alone cannot express."""
    ratio = cfg.frame_step_s / cfg.dt_s
    if abs(ratio - round(ratio)) > 1e-9 or round(ratio) < 1:
        raise ValueError(f"{path}.frame_step_s: must be a positive multiple of dt_s ({cfg.dt_s})")
    for name, n in cfg.n_files.items():
        if n < 0:
            raise ValueError(f"{path}.n_{name}: must be >= 0, got {n}")
    for sub in ("peds", "bikes"):
        weights = getattr(cfg, sub).intent_weights
        if any(w < 0 for w in weights.values()) or sum(weights.values()) <= 0:
            raise ValueError(f"{path}.{sub}.intent_weights: need non-negative weights with a positive sum")
    for key in ("per_seq",):
        for sub in ("peds", "bikes", "vehicles"):
            lo, hi = getattr(getattr(cfg, sub), key)
            if lo < 0:
                raise ValueError(f"{path}.{sub}.{key}: must be >= 0")
    if not cfg.locations or sum(loc.weight for loc in cfg.locations.values()) <= 0:
        raise ValueError(f"{path}.locations: need at least one location with a positive weight")
    sen = cfg.sensors
    if sen.frame_offset < 0 or sen.frame_stride < 1 or sen.skip_last_frames < 0:
        raise ValueError(f"{path}.sensors: need frame_offset >= 0, frame_stride >= 1, skip_last_frames >= 0")
    if sen.lidar.beams < 1 or sen.lidar.azimuth_step_deg <= 0 or not 0 <= sen.lidar.dropout_prob < 1:
        raise ValueError(f"{path}.sensors.lidar: need beams >= 1, azimuth_step_deg > 0, 0 <= dropout_prob < 1")
    if not 0 <= sen.camera.jpeg_quality <= 100:
        raise ValueError(f"{path}.sensors.camera.jpeg_quality: 0..100, got {sen.camera.jpeg_quality}")
    rig = (sen.camera.width, sen.camera.height, sen.camera.hfov_deg, sen.camera.translation_m,
           sen.camera.pitch_deg, sen.lidar.translation_m, sen.lidar.yaw_deg)
    if cfg.nuscenes is None and any(v is None for v in rig):
        raise ValueError(f"{path}.sensors: the Euro-PVI rig needs camera width, height, hfov_deg, "
                         f"translation_m, pitch_deg and lidar translation_m, yaw_deg")
    if cfg.nuscenes is not None and any(v is not None for v in rig):
        raise ValueError(f"{path}.sensors: the nuScenes rig is the real n015 calibration; camera width, "
                         f"height, hfov_deg, translation_m, pitch_deg and lidar translation_m, yaw_deg must be null")
    for name, loc in cfg.locations.items():
        if loc.drive_side not in ("right", "left"):
            raise ValueError(f"{path}.locations.{name}.drive_side: right | left, got {loc.drive_side!r}")


FILES = {"europvi": ("train", "valtest"), "nuscenes": ("train", "val")}


def load_config(dataset: str, params: dict[str, Any]) -> SimConfig:
    """The checked ``SimConfig`` of ``dataset`` from the whole params dict."""
    if dataset not in FILES:
        raise ValueError(f"--dataset: unknown dataset {dataset!r} (expected one of {sorted(FILES)})")
    path = f"simulate.{dataset}"
    try:
        raw = dict(params["simulate"][dataset])
    except (KeyError, TypeError):
        raise ValueError(f"params.yaml: missing section {path}") from None
    n_files = {}
    for name in FILES[dataset]:
        key = f"n_{name}"
        if key not in raw:
            raise ValueError(f"{path}: missing key {key}")
        n_files[name] = _convert(int, raw.pop(key), f"{path}.{key}")
    raw["n_files"] = n_files
    raw["dataset"] = dataset
    raw.setdefault("nuscenes", None)
    if dataset == "nuscenes" and raw["nuscenes"] is None:
        raise ValueError(f"{path}: missing key nuscenes (format details)")
    cfg = _build(SimConfig, raw, path)
    _check(cfg, path)
    return cfg
