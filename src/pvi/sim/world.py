"""The static world of one sequence: a street segment, its furniture, and its JSON description.

Geometry is built and simulated in *unrolled street coordinates* ``(s, d)``: ``s`` metres along the
street centreline (the ego drives towards +s), ``d`` metres to the left of it.  A sequence's world
frame is obtained by bending the street onto an arc of curvature ``kappa`` (0: straight) and then
applying a sequence-specific rotation and origin offset (``StreetFrame``), so recorded positions are
never trivially axis-aligned.  Approximation: forces are computed in the unrolled frame, so on a
curved street lengths along ``s`` at lateral offset ``d`` are off by the factor ``1 - kappa * d``
(below 1 % for the default radii and offsets).

The world holds: the carriageway (kerb to kerb, optional parking lanes on either side), sidewalks
and optional plazas on both sides, building blocks behind them, an optional perpendicular side
street (one side), zebra crosswalks, parked cars, street furniture (poles, bins, bollards, trees)
and annotated static objects (barriers, traffic cones, as nuScenes labels them).  Every solid thing
is an axis-aligned box in unrolled coordinates (``World.boxes``), which is all the social force needs.

World JSON schema (``pvi-sim-world/1``), all coordinates metres in the sequence's world frame
(the frame of the trajectories in ``train.json`` / the nuScenes global frame), z up, ground 0::

    {
      "schema": "pvi-sim-world/1",
      "dataset": "europvi" | "nuscenes", "sequence": "<seq id or scene name>", "frame": "world",
      "location": str, "drive_side": "right" | "left",
      "street_frame": {"curvature_per_m": float, "yaw_rad": float, "origin": [x, y],
                        "s_range": [s_min, s_max]},      # how (s, d) maps to world (see StreetFrame)
      "carriageway_width_m": float, "sidewalk_width_m": [right, left], "kerb_height_m": float,
      "lanes": [{"direction": +1 | -1, "width_m": float, "ego": bool,
                 "centerline": [[x, y, z], ...]}],        # direction +1: same as the ego
      "surfaces": [{"type": "carriageway" | "parking" | "sidewalk" | "plaza" | "side_street"
                             | "crosswalk",
                    "height_m": float, "polygon": [[x, y, z], ...]}],   # counter-clockwise
      "kerbs": [{"height_m": float, "polyline": [[x, y, z], ...]}],     # road-level edge
      "markings": [{"type": "centre_line" | "lane_line", "polyline": [[x, y, z], ...]}],
      "crosswalks": [{"width_m": float, "polygon": [[x, y, z], ...],
                      "stripes": [[[x, y, z] x 4], ...]}],               # painted zebra bars
      "buildings": [{"base_z": float, "height_m": float, "footprint": [[x, y, z], ...]}],
      "objects": [{"id": int, "kind": "parked_car" | "pole" | "bin" | "bollard" | "tree"
                          | "barrier" | "trafficcone",
                   "center": [x, y, z], "size": [w, l, h], "yaw": float,  # box centre, nuScenes
                   "annotated": bool}]                                   # size order [w, l, h]
    }

Curved edges are sampled every ``EDGE_STEP_M`` metres along ``s``.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np
import orjson

from pvi.sim.config import SimConfig

EDGE_STEP_M = 2.0  # sampling of curved polygon edges in the world JSON

# Box kinds.  Buildings and furniture are only seen by sensors and by the social force;
# parked cars, barriers and cones are also annotated in the nuScenes profile.
KINDS = ("building", "parked_car", "pole", "bin", "bollard", "tree", "barrier", "trafficcone")
KIND = {k: i for i, k in enumerate(KINDS)}
ANNOTATED_KINDS = ("parked_car", "barrier", "trafficcone")

# Typical object sizes (length, width, height) in metres: physical facts, not tuning knobs.
CAR_SIZE = ((4.2, 4.9), (1.75, 1.95), (1.45, 1.75))
TRUCK_SIZE = ((6.5, 9.5), (2.3, 2.55), (2.8, 3.6))
FURNITURE_SIZE = {
    "pole": (0.15, 0.15, 4.0),
    "bin": (0.6, 0.6, 1.0),
    "bollard": (0.2, 0.2, 0.9),
    "tree": (0.5, 0.5, 7.0),
}
BARRIER_SIZE = (0.5, 2.4, 1.0)  # length (thin axis), width (long axis), height
CONE_SIZE = (0.4, 0.4, 0.7)
FURNITURE_ZONE_M = (0.3, 0.7)  # street furniture stands this far from the kerb on the sidewalk
BUILDING_DEPTH_M = 12.0
SIDE_STREET_LENGTH_M = 40.0  # how far the side street is modelled beyond the facades
STRIPE_WIDTH_M = 0.5  # zebra bar width; bars repeat every 2 * STRIPE_WIDTH_M
CROSSWALK_CLEAR_M = 5.0  # no parking this close to a crosswalk or side street mouth
# Layout rules (geometry of the generated street, not behaviour knobs)
SIDE_STREET_SPAN = (0.15, 0.85)  # the side street lies this fraction into the ego's travel
CROSSWALK_SPAN = (0.1, 1.0)  # crosswalks lie this fraction into the ego's travel
PLACEMENT_TRIES = 20  # rejection-sampling attempts for a crosswalk / an obstacle
PASSING_CLEARANCE_M = 1.0  # a one-way street between parked cars keeps the ego's corridor plus this
MIN_BLOCK_M = 0.5  # building pieces shorter than this (next to the side street) are dropped
PARKING_GAP_M = 0.2  # minimum gap between a parked car and the end of its slot
PARKING_JITTER_M = 0.1  # lateral jitter of parked cars in their lane
OBSTACLE_CLEAR_M = (1.0, 0.5)  # furniture keeps clear of crosswalks / side street mouths
FURNITURE_MAX_FRAC = 0.4  # furniture stays in the kerb-side part of narrow sidewalks
STATIC_ROW = (2, 8)  # barriers / cones come in rows of this many
BARRIER_PROB = 0.5  # a row is barriers (else traffic cones)
BARRIER_SETBACK = (0.4, 0.3)  # barrier row at kerb + 0.4 * sidewalk + 0.3 m
CONE_SPACING_M = 2.0
BARRIER_GAP_M = 0.1  # between the barriers of a row
END_CLEAR_M = 5.0  # objects keep this far from the ends of the modelled street
CONE_SETBACK_M = 0.3  # cone row this far inside the driveable band
STOP_LINE_GAP_M = 1.0  # a signalised crosswalk starts this far beyond its stop line


@dataclass(frozen=True)
class StreetFrame:
    """Maps unrolled street coordinates (s, d) to the sequence's world frame.

    The centreline is an arc of curvature ``kappa`` starting at the street frame origin with
    heading 0 (straight when kappa == 0); the result is rotated by ``yaw`` and shifted by ``origin``.
    """

    kappa: float
    yaw: float
    origin: tuple[float, float]

    def bend(self, s: np.ndarray, d: np.ndarray) -> np.ndarray:
        """(..., 2) street-frame Cartesian positions of (s, d) before the rigid transform."""
        s, d = np.asarray(s, dtype=np.float64), np.asarray(d, dtype=np.float64)
        if self.kappa == 0.0:
            return np.stack([s, d], axis=-1)
        k = self.kappa
        a = k * s
        x = np.sin(a) / k - d * np.sin(a)
        y = (1.0 - np.cos(a)) / k + d * np.cos(a)
        return np.stack([x, y], axis=-1)

    def to_world(self, s: np.ndarray, d: np.ndarray) -> np.ndarray:
        """(..., 2) world xy of unrolled (s, d)."""
        p = self.bend(s, d)  # (..., 2)
        c, sn = np.cos(self.yaw), np.sin(self.yaw)
        x = c * p[..., 0] - sn * p[..., 1] + self.origin[0]
        y = sn * p[..., 0] + c * p[..., 1] + self.origin[1]
        return np.stack([x, y], axis=-1)

    def heading_to_world(self, s: np.ndarray, d: np.ndarray, heading: np.ndarray) -> np.ndarray:
        """World yaw of a direction with unrolled heading ``heading`` at (s, d) (exact for the arc)."""
        s, d, h = (np.asarray(v, dtype=np.float64) for v in (s, d, heading))
        local = np.arctan2(np.sin(h), (1.0 - self.kappa * d) * np.cos(h))
        return _wrap(self.yaw + self.kappa * s + local)


def _wrap(a: np.ndarray) -> np.ndarray:
    return (np.asarray(a) + np.pi) % (2.0 * np.pi) - np.pi


@dataclass
class Lane:
    d: float  # centre line, unrolled
    direction: int  # +1 same direction as the ego, -1 oncoming
    width: float


@dataclass
class World:
    """One sequence's street, in unrolled coordinates (see module docstring)."""

    s_min: float
    s_max: float
    half_width: float  # carriageway half width
    sidewalk: np.ndarray  # (2,) width per side; side 0 = right (d < 0), side 1 = left (d > 0)
    plaza: np.ndarray  # (2,)
    parking: np.ndarray  # (2,) bool: a parking lane along that kerb
    parking_width: float
    kerb_height: float
    lanes: list[Lane]
    ego_lane: int
    drive_side: str
    side_street: tuple[float, float, int] | None  # (s centre, width, side sign -1/+1)
    crosswalks: list[tuple[float, float]]  # (s centre, width along s)
    # boxes (M, 7): s, d, half extent along s, half extent along d, height, base z, kind
    boxes: np.ndarray
    box_yaw: np.ndarray  # (M,) heading of each box's length axis, unrolled (0 or pi/2 or pi)
    box_len: np.ndarray  # (M,) length, width as nuScenes means them (l along the heading)
    box_wid: np.ndarray
    frame: StreetFrame
    location: str
    meta: dict[str, Any] = field(default_factory=dict)

    @staticmethod
    def side_sign(side: int) -> int:
        return -1 if side == 0 else 1

    def facade(self, side: int) -> float:
        """|d| of the building facades on ``side``."""
        return self.half_width + float(self.sidewalk[side]) + float(self.plaza[side])

    def road_band(self) -> tuple[float, float]:
        """(d_low, d_high) of the driveable band (carriageway minus parking lanes)."""
        lo = -self.half_width + (self.parking_width if self.parking[0] else 0.0)
        hi = self.half_width - (self.parking_width if self.parking[1] else 0.0)
        return lo, hi

    def sidewalk_d(self, side: int, frac: float | np.ndarray) -> np.ndarray:
        """d of a point ``frac`` of the way from the kerb (0) to the outer sidewalk edge (1)."""
        return self.side_sign(side) * (self.half_width + np.asarray(frac) * float(self.sidewalk[side]))

    def in_side_street_mouth(self, s: np.ndarray, side: int, pad: float = 0.0) -> np.ndarray:
        if self.side_street is None or self.side_street[2] != self.side_sign(side):
            return np.zeros(np.shape(s), dtype=bool)
        sx, wx, _ = self.side_street
        return np.abs(np.asarray(s) - sx) < wx / 2.0 + float(self.sidewalk[side]) + pad

    def near_crosswalk(self, s: np.ndarray, pad: float) -> np.ndarray:
        s = np.asarray(s, dtype=np.float64)
        out = np.zeros(s.shape, dtype=bool)
        for sc, wc in self.crosswalks:
            out |= np.abs(s - sc) < wc / 2.0 + pad
        return out

    def crosswalk_at(self, s: float, pad: float = 0.0) -> int:
        """Index of the crosswalk covering ``s`` (within ``pad``), or -1."""
        for i, (sc, wc) in enumerate(self.crosswalks):
            if abs(s - sc) <= wc / 2.0 + pad:
                return i
        return -1

    def annotated_boxes(self) -> np.ndarray:
        """Indices of boxes that the nuScenes profile annotates (parked cars, barriers, cones)."""
        kinds = self.boxes[:, 6].astype(int)
        return np.flatnonzero(np.isin(kinds, [KIND[k] for k in ANNOTATED_KINDS]))

    def surface_height(self, s: np.ndarray, d: np.ndarray) -> np.ndarray:
        """Ground height under (s, d): 0 on carriageways (incl. the side street), kerb height elsewhere."""
        s, d = np.asarray(s, dtype=np.float64), np.asarray(d, dtype=np.float64)
        on_road = np.abs(d) <= self.half_width
        if self.side_street is not None:
            sx, wx, sign = self.side_street
            on_road |= (np.abs(s - sx) <= wx / 2.0) & (sign * d > 0)
        return np.where(on_road, 0.0, self.kerb_height)


def draw(rng: np.random.Generator, r: tuple[float, float]) -> float:
    """Uniform draw from a params range [low, high] (low when they are equal)."""
    return float(rng.uniform(r[0], r[1])) if r[1] > r[0] else float(r[0])


def draw_int(rng: np.random.Generator, r: tuple[int, int]) -> int:
    """Uniform integer draw from a params range [low, high], both inclusive."""
    return int(rng.integers(r[0], r[1] + 1))


def make_lanes(cfg: SimConfig, half_width: float, parking: np.ndarray, drive_side: str,
               rng: np.random.Generator) -> tuple[list[Lane], int]:
    """Lanes of the driveable band and the index of the ego's lane.

    Narrow carriageways (< ``one_way_below_m``) are one-way in the ego's direction with a single
    lane; wider ones are two-way, split at the band's middle, the ego's direction on the
    ``drive_side`` half; the ego takes the kerb-side lane of its direction with probability
    ``ego_kerb_lane_prob``, else one of the others.
    """
    w = cfg.world
    pw = w.parking_lane_width_m
    lo = -half_width + (pw if parking[0] else 0.0)
    hi = half_width - (pw if parking[1] else 0.0)
    band = hi - lo
    if 2.0 * half_width < w.one_way_below_m:
        return [Lane(d=(lo + hi) / 2.0, direction=1, width=band)], 0
    n = max(2, int(band // w.lane_width_m))
    n_ego = (n + 1) // 2
    lw = band / n
    centres = lo + lw * (np.arange(n) + 0.5)  # right to left
    # right-hand traffic: the ego's direction uses the right half (low d)
    if drive_side == "right":
        dirs = [1] * n_ego + [-1] * (n - n_ego)
        ego_choices = list(range(n_ego))
    else:
        dirs = [-1] * (n - n_ego) + [1] * n_ego
        ego_choices = list(range(n - n_ego, n))
    lanes = [Lane(d=float(c), direction=dd, width=lw) for c, dd in zip(centres, dirs)]
    kerb_lane = ego_choices[0] if drive_side == "right" else ego_choices[-1]
    if len(ego_choices) == 1 or rng.random() < w.ego_kerb_lane_prob:
        return lanes, kerb_lane
    return lanes, int(rng.choice([c for c in ego_choices if c != kerb_lane]))


def generate_world(cfg: SimConfig, rng: np.random.Generator, ego_travel_m: float,
                   location: str, drive_side: str, frame: StreetFrame, stop_line_s: float | None = None) -> World:
    """A random street for a sequence whose ego drives ``ego_travel_m`` from s = 0.

    ``stop_line_s``: a signalised crossing: a crosswalk just beyond that stop line.
    """
    w = cfg.world
    half = draw(rng, w.street_width_m) / 2.0
    sidewalk = np.array([draw(rng, w.sidewalk_width_m), draw(rng, w.sidewalk_width_m)])
    plaza = np.array([draw(rng, w.plaza_width_m), draw(rng, w.plaza_width_m)])
    parking = rng.random(2) < w.parking_side_prob
    # a narrow one-way street keeps at least one lane plus clearance between parked cars
    min_band = cfg.ego.width_m + 2.0 * cfg.idm.corridor_margin_m + PASSING_CLEARANCE_M
    if 2 * half - w.parking_lane_width_m * parking.sum() < min_band:
        parking[:] = False
    lanes, ego_lane = make_lanes(cfg, half, parking, drive_side, rng)
    s_min = -w.margin_m
    s_max = ego_travel_m + w.margin_m

    side_street = None
    if rng.random() < w.side_street_prob:
        sx = float(rng.uniform(*SIDE_STREET_SPAN) * ego_travel_m)
        if stop_line_s is not None:  # the light guards the junction: side street beyond the crosswalk
            sx = stop_line_s + STOP_LINE_GAP_M + w.crosswalk_width_m[1] + float(rng.uniform(1.0, 3.0)) + w.side_street_width_m[1] / 2
        side_street = (sx, draw(rng, w.side_street_width_m), int(rng.choice([-1, 1])))

    crosswalks: list[tuple[float, float]] = []
    if stop_line_s is not None:
        wc = draw(rng, w.crosswalk_width_m)
        crosswalks.append((stop_line_s + STOP_LINE_GAP_M + wc / 2, wc))
    for _ in range(draw_int(rng, w.crosswalks_per_seq)):
        for _try in range(PLACEMENT_TRIES):
            sc = float(rng.uniform(*CROSSWALK_SPAN) * ego_travel_m)
            wc = draw(rng, w.crosswalk_width_m)
            ok = all(abs(sc - o) > (wc + ow) / 2 + 2 * CROSSWALK_CLEAR_M for o, ow in crosswalks)
            if side_street is not None and stop_line_s is None:
                ok &= abs(sc - side_street[0]) > side_street[1] / 2 + wc / 2 + max(sidewalk) + PASSING_CLEARANCE_M
            if ok:
                crosswalks.append((sc, wc))
                break
    crosswalks.sort()

    world = World(
        s_min=s_min, s_max=s_max, half_width=half, sidewalk=sidewalk, plaza=plaza, parking=parking,
        parking_width=w.parking_lane_width_m, kerb_height=w.kerb_height_m, lanes=lanes,
        ego_lane=ego_lane, drive_side=drive_side, side_street=side_street, crosswalks=crosswalks,
        boxes=np.zeros((0, 7)), box_yaw=np.zeros(0), box_len=np.zeros(0), box_wid=np.zeros(0),
        frame=frame, location=location,
    )
    rows: list[tuple[float, ...]] = []  # s, d, hs, hd, h, base, kind, yaw, l, w

    def add(s: float, d: float, length: float, width: float, height: float, base: float,
            kind: str, yaw: float) -> None:
        along = abs(np.cos(yaw)) > 0.5  # the length axis runs along s
        hs, hd = (length / 2, width / 2) if along else (width / 2, length / 2)
        rows.append((s, d, hs, hd, height, base, KIND[kind], yaw, length, width))

    # building blocks behind the facades, interrupted by the side street
    for side in (0, 1):
        sign = World.side_sign(side)
        fac = world.facade(side)
        s = s_min - BUILDING_DEPTH_M
        while s < s_max + BUILDING_DEPTH_M:
            length = draw(rng, w.building_block_m)
            s0, s1 = s, s + length
            s = s1
            if side_street is not None and side_street[2] == sign:
                sx, wx, _ = side_street
                gap0, gap1 = sx - wx / 2 - sidewalk[side], sx + wx / 2 + sidewalk[side]
                if s1 > gap0 and s0 < gap1:  # clip the block to the parts outside the gap
                    parts = [(s0, min(s1, gap0)), (max(s0, gap1), s1)]
                else:
                    parts = [(s0, s1)]
            else:
                parts = [(s0, s1)]
            height = draw(rng, w.building_height_m)
            for a, b in parts:
                if b - a > MIN_BLOCK_M:
                    add((a + b) / 2, sign * (fac + BUILDING_DEPTH_M / 2), b - a, BUILDING_DEPTH_M,
                        height, w.kerb_height_m, "building", 0.0)

    # parked cars in the parking lanes, not in front of crosswalks or side street mouths
    for side in (0, 1):
        if not parking[side]:
            continue
        sign = World.side_sign(side)
        n_slots = int((s_max - s_min) // w.parking_slot_m)
        for k in range(n_slots):
            sc = s_min + (k + 0.5) * w.parking_slot_m
            if rng.random() >= w.parked_car_prob:
                continue
            if world.near_crosswalk(np.array(sc), CROSSWALK_CLEAR_M) or world.in_side_street_mouth(
                    np.array(sc), side, CROSSWALK_CLEAR_M):
                continue
            length = draw(rng, CAR_SIZE[0])
            width = draw(rng, CAR_SIZE[1])
            height = draw(rng, CAR_SIZE[2])
            slack = max(0.0, (w.parking_slot_m - length) / 2 - PARKING_GAP_M)
            s_car = sc + float(rng.uniform(-slack, slack))
            d_car = sign * (half - w.parking_lane_width_m / 2 - float(rng.uniform(-PARKING_JITTER_M, PARKING_JITTER_M)))
            yaw = 0.0 if (sign < 0) == (drive_side == "right") else np.pi
            add(s_car, d_car, length, width, height, 0.0, "parked_car", float(yaw))

    # street furniture in the furniture zone next to the kerb
    kinds = list(FURNITURE_SIZE)
    for _ in range(draw_int(rng, w.obstacles_per_seq)):
        side = int(rng.integers(2))
        sign = World.side_sign(side)
        for _try in range(PLACEMENT_TRIES):
            so = float(rng.uniform(s_min + END_CLEAR_M, s_max - END_CLEAR_M))
            if not (world.near_crosswalk(np.array(so), OBSTACLE_CLEAR_M[0])
                    or world.in_side_street_mouth(np.array(so), side, OBSTACLE_CLEAR_M[1])):
                break
        else:
            continue
        kind = kinds[int(rng.integers(len(kinds)))]
        length, width, height = FURNITURE_SIZE[kind]
        d_o = sign * (half + min(draw(rng, FURNITURE_ZONE_M), FURNITURE_MAX_FRAC * sidewalk[side]))
        add(so, d_o, length, width, height, w.kerb_height_m, kind, 0.0)

    # annotated static objects: a row of barriers on a sidewalk edge or cones along a lane line
    n_static = draw_int(rng, w.static_objects_per_seq)
    while n_static > 0:
        n_row = min(n_static, draw_int(rng, STATIC_ROW))
        n_static -= n_row
        side = int(rng.integers(2))
        sign = World.side_sign(side)
        if rng.random() < BARRIER_PROB:
            kind, (length, width, height), step = "barrier", BARRIER_SIZE, BARRIER_SIZE[1] + BARRIER_GAP_M
            d_r = sign * (half + BARRIER_SETBACK[0] * sidewalk[side] + BARRIER_SETBACK[1])
            yaw, base = np.pi / 2, w.kerb_height_m  # long axis along s
        else:
            kind, (length, width, height), step = "trafficcone", CONE_SIZE, CONE_SPACING_M
            d_r = sign * (half - (w.parking_lane_width_m if parking[side] else 0.0) - CONE_SETBACK_M)
            yaw, base = 0.0, 0.0
        s0 = float(rng.uniform(s_min + END_CLEAR_M, s_max - END_CLEAR_M - n_row * step))
        for k in range(n_row):
            add(s0 + k * step, float(d_r), length, width, height, base, kind, float(yaw))

    arr = np.array(rows, dtype=np.float64).reshape(-1, 10)
    world.boxes = arr[:, :7].copy()
    world.box_yaw = arr[:, 7].copy()
    world.box_len = arr[:, 8].copy()
    world.box_wid = arr[:, 9].copy()
    world.meta = {"ego_travel_m": ego_travel_m}
    return world


# ----------------------------------------------------------------------------------- JSON output

def _edge(s0: float, s1: float, kappa: float) -> np.ndarray:
    """s samples from s0 to s1, dense enough for a curved street."""
    if kappa == 0.0:
        return np.array([s0, s1])
    n = max(2, int(np.ceil(abs(s1 - s0) / EDGE_STEP_M)) + 1)
    return np.linspace(s0, s1, n)


def _rect(world: World, s0: float, s1: float, d0: float, d1: float, z: float) -> list[list[float]]:
    """Counter-clockwise polygon of the unrolled rectangle [s0, s1] x [d0, d1] in world xyz."""
    ss = _edge(s0, s1, world.frame.kappa)
    s_all = np.concatenate([ss, ss[::-1]])
    d_all = np.concatenate([np.full(len(ss), d0), np.full(len(ss), d1)])
    return _pts(world, s_all, d_all, z)


def _pts(world: World, s: np.ndarray, d: np.ndarray, z: float | np.ndarray) -> list[list[float]]:
    xy = world.frame.to_world(s, d)  # (n, 2)
    zz = np.broadcast_to(np.asarray(z, dtype=np.float64), (len(xy),))
    return np.round(np.column_stack([xy, zz]), 3).tolist()


def _line(world: World, s0: float, s1: float, d: float, z: float) -> list[list[float]]:
    ss = _edge(s0, s1, world.frame.kappa)
    return _pts(world, ss, np.full(len(ss), d), z)


def world_to_json(world: World, dataset: str, sequence: str) -> dict[str, Any]:
    """The world JSON of the module docstring (world-frame coordinates)."""
    f = world.frame
    s0, s1, hw, kh = world.s_min, world.s_max, world.half_width, world.kerb_height
    surfaces: list[dict[str, Any]] = [
        {"type": "carriageway", "height_m": 0.0, "polygon": _rect(world, s0, s1, -hw, hw, 0.0)}]
    kerbs, markings, crosswalks, buildings, objects = [], [], [], [], []
    pw = world.parking_width
    for side in (0, 1):
        sign = World.side_sign(side)
        if world.parking[side]:
            d_in = sign * (hw - pw)
            surfaces.append({"type": "parking", "height_m": 0.0,
                             "polygon": _rect(world, s0, s1, min(d_in, sign * hw), max(d_in, sign * hw), 0.0)})
        # sidewalk and plaza, split around a side street mouth
        spans = [(s0, s1)]
        if world.side_street is not None and world.side_street[2] == sign:
            sx, wx, _ = world.side_street
            spans = [(s0, sx - wx / 2), (sx + wx / 2, s1)]
        d_k, d_w, d_p = sign * hw, sign * (hw + world.sidewalk[side]), sign * world.facade(side)
        for a, b in spans:
            surfaces.append({"type": "sidewalk", "height_m": kh,
                             "polygon": _rect(world, a, b, min(d_k, d_w), max(d_k, d_w), kh)})
            if world.plaza[side] > 0:
                surfaces.append({"type": "plaza", "height_m": kh,
                                 "polygon": _rect(world, a, b, min(d_w, d_p), max(d_w, d_p), kh)})
            kerbs.append({"height_m": kh, "polyline": _line(world, a, b, d_k, 0.0)})
    if world.side_street is not None:
        sx, wx, sign = world.side_street
        side = 0 if sign < 0 else 1
        d_a, d_b = sign * hw, sign * (world.facade(side) + SIDE_STREET_LENGTH_M)
        lo, hi = min(d_a, d_b), max(d_a, d_b)
        surfaces.append({"type": "side_street", "height_m": 0.0,
                         "polygon": _rect(world, sx - wx / 2, sx + wx / 2, lo, hi, 0.0)})
        for edge in (sx - wx / 2, sx + wx / 2):
            out = -1 if edge < sx else 1
            sw = world.sidewalk[side]
            a, b = sorted((edge, edge + out * sw))
            surfaces.append({"type": "sidewalk", "height_m": kh, "polygon": _rect(world, a, b, lo, hi, kh)})
            ss = np.array([edge, edge])
            kerbs.append({"height_m": kh, "polyline": _pts(world, ss, np.array([d_a, d_b]), 0.0)})
    lanes_json = []
    for i, lane in enumerate(world.lanes):
        lanes_json.append({"direction": lane.direction, "width_m": round(lane.width, 3), "ego": i == world.ego_lane,
                           "centerline": _line(world, s0, s1, lane.d, 0.0)})
        if i > 0:
            prev = world.lanes[i - 1]
            kind = "centre_line" if prev.direction != lane.direction else "lane_line"
            markings.append({"type": kind, "polyline": _line(world, s0, s1, (prev.d + lane.d) / 2, 0.0)})
    for sc, wc in world.crosswalks:
        a, b = sc - wc / 2, sc + wc / 2
        stripes = []
        d = -hw + STRIPE_WIDTH_M / 2
        while d + STRIPE_WIDTH_M <= hw:
            stripes.append(_pts(world, np.array([a, b, b, a]), np.array([d, d, d + STRIPE_WIDTH_M, d + STRIPE_WIDTH_M]), 0.0))
            d += 2 * STRIPE_WIDTH_M
        poly = _rect(world, a, b, -hw, hw, 0.0)
        surfaces.append({"type": "crosswalk", "height_m": 0.0, "polygon": poly})
        crosswalks.append({"width_m": round(wc, 3), "polygon": poly, "stripes": stripes})
    for i, (s, d, hs, hd, h, base, kind, *_r) in enumerate(world.boxes):
        kind_name = KINDS[int(kind)]
        if kind_name == "building":
            buildings.append({"base_z": round(base, 3), "height_m": round(h, 3),
                              "footprint": _rect(world, s - hs, s + hs, d - hd, d + hd, base)})
            continue
        xy = f.to_world(np.array(s), np.array(d))
        yaw = float(f.heading_to_world(np.array(s), np.array(d), np.array(world.box_yaw[i])))
        objects.append({"id": i, "kind": kind_name,
                        "center": [round(float(xy[0]), 3), round(float(xy[1]), 3), round(base + h / 2, 3)],
                        "size": [round(float(world.box_wid[i]), 3), round(float(world.box_len[i]), 3), round(h, 3)],
                        "yaw": round(yaw, 5), "annotated": kind_name in ANNOTATED_KINDS})
    return {
        "schema": "pvi-sim-world/1",
        "dataset": dataset,
        "sequence": sequence,
        "frame": "world",
        "location": world.location,
        "drive_side": world.drive_side,
        "street_frame": {"curvature_per_m": f.kappa, "yaw_rad": f.yaw, "origin": list(f.origin),
                         "s_range": [s0, s1]},
        "carriageway_width_m": round(2 * hw, 3),
        "sidewalk_width_m": [round(float(x), 3) for x in world.sidewalk],
        "kerb_height_m": kh,
        "lanes": lanes_json,
        "surfaces": surfaces,
        "kerbs": kerbs,
        "markings": markings,
        "crosswalks": crosswalks,
        "buildings": buildings,
        "objects": objects,
    }


def dump_world(world_json: dict[str, Any]) -> bytes:
    """The world JSON as bytes (numpy scalars allowed in ``world_json``)."""
    return orjson.dumps(world_json, option=orjson.OPT_SERIALIZE_NUMPY)
