"""What happens in one sequence: the agents, their intents and routes, and the vehicles.

A ``Scenario`` is everything the engine needs, in unrolled street coordinates (see
``pvi.sim.world``).  ``spawn_scenario`` draws one at random from the profile; tests build them
by hand with ``AgentSpec`` / ``VehicleSpec``.

Intents (params ``peds.intent_weights`` / ``bikes.intent_weights``):

* pedestrians: ``walk`` along a sidewalk (alone or in a group), ``cross`` the street (at a
  crosswalk or mid-block between parked cars, judging the gap to vehicles at the kerb), ``turn``
  into / out of the side street, ``stand`` still for a while (waiting, chatting), then walk on;
* bicyclists: ``along`` (same direction as the ego, near the kerb), ``oncoming`` (the other
  direction; contraflow on one-way streets), ``merge`` (out of the side street or a driveway into
  the traffic ahead of the ego, judging the gap), ``cross`` the street.

Scene selection: a fraction ``peds.conflict_prob`` of the crossers is timed to reach the kerb
shortly before the ego does (Euro-PVI's co-pilot tagged such interactions while recording; the
nuScenes profile uses a small fraction).  Everything else is placed uniformly around the ego's path.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from pvi.sim.config import SimConfig
from pvi.sim.engine import MIN_SPEED_MPS
from pvi.sim.world import CAR_SIZE, END_CLEAR_M, SIDE_STREET_LENGTH_M, TRUCK_SIZE, World, draw, draw_int

FAR_M = 500.0  # the last waypoint of a route lies this far beyond the street (never reached)

# nuScenes pedestrian categories other than adult/child (rare), and typical box sizes (w, l, h).
PED_SIZE = {"adult": ((0.55, 0.8), (0.55, 0.85), (1.55, 1.9)), "child": ((0.4, 0.55), (0.4, 0.55), (1.0, 1.4))}
BIKE_SIZE = ((0.55, 0.7), (1.6, 1.85), (1.5, 1.85))  # bicycle with rider
CHILD_SPEED_FACTOR = 0.85
CHILD_RADIUS_FACTOR = 0.8
# Route shapes and placement rules (the geometry of the intents, not behaviour knobs)
KERB_WAIT_M = 0.3  # pedestrians wait this far behind the kerb (or the driveable band's edge)
BIKE_WAIT_M = 0.2
CROSS_TURN_FRAC = 0.3  # crossers turn towards the kerb at this fraction of the sidewalk width
MIN_APPROACH_M = 1.0  # a shorter walk to the kerb skips the turning waypoint
CROSS_CLEAR_M = 1.2  # a mid-block crossing keeps this far from parked cars and obstacles
FREE_SEARCH_M = (0.5, 12.0)  # step and reach of the search for a free crossing place
KERB_ZONE_M = 1.0  # obstacles within the parking width + this of the kerb block a crossing
PLAZA_EDGE_M = (0.5, 0.3)  # plaza walkers keep this far from the sidewalk / the facade
MIN_PLAZA_M = 1.0  # narrower plazas are not walked on
TURN_OUT_PROB = 0.5  # turners walk out of the side street (else into it)
TURN_START_M = ((3.0, 15.0), (3.0, 20.0))  # depth in the side street / distance before the corner
GROUP_SPACING_M = 0.75  # side-by-side spacing of group members
START_CLEAR_M = 0.25  # spawn positions keep this clearance to each other
SPAWN_END_CLEAR_M = 2.0  # agents start this far inside the modelled street
BIKE_RADIUS_PAD_M = 0.1  # bicycle radius = half its width + this (handlebars, rider)
MERGE_TIME_S = (0.5, 1.0)  # merging bicyclists reach the kerb between this long after the start and before the end
MERGE_AHEAD_M = (2.0, 15.0)  # ... this far ahead of the ego's front
MERGE_SIDE_STREET_PROB = 0.7
MERGE_DEPTH_M = 8.0  # start this deep in the side street
MERGE_RUNUP_M = 6.0  # start this far before a driveway on the sidewalk
MERGE_LENGTH_M = 4.0  # distance along the street to reach the riding line
ONCOMING_MEET_FRAC = (0.3, 1.0)  # oncoming bicyclists meet the ego this far into the sequence
ONCOMING_EXTRA_M = (0.0, 20.0)
PLACEMENT_TRIES = 20
RESPAWN_SHIFT_M = 2.0  # a start that overlaps is moved on by this much
VEHICLE_REAR_M = 1.0  # rear overhang of other vehicles
VEHICLE_INIT_FRAC = (0.8, 1.0)  # initial speed of other vehicles, fraction of their desired speed


@dataclass
class AgentSpec:
    """A pedestrian or bicyclist; ``route[0]`` is its start, later points are waypoints."""

    cls: str  # ped | bike
    category: str  # nuScenes category name
    route: np.ndarray  # (K, 2) unrolled (s, d)
    v0: float  # desired speed, m/s
    radius: float
    size: tuple[float, float, float]  # (w, l, h)
    intent: str = "walk"
    wait_wp: int = -1  # waypoint (index into route) where the gap is judged before going on
    cross_span: tuple[float, float] = (0.0, 0.0)  # d from / to of the crossing after wait_wp
    at_crosswalk: bool = False
    gap_s: float = 1.0  # critical gap beyond the crossing time
    stand_s: float = 0.0  # stands still this long (from the simulation start)
    group: int = -1
    kerb_sign: int = 0  # bicyclists: side of the kerb they keep to (-1 right, +1 left)


@dataclass
class VehicleSpec:
    """A vehicle on a lane; the reference point is the rear axle, ``rear`` m before the rear bumper."""

    kind: str  # ego | car | truck
    s0: float
    v_init: float
    v_des: float
    direction: int  # +1 like the ego, -1 oncoming
    d: float  # lane centre
    length: float
    width: float
    height: float
    rear: float
    stop_s: float = float("nan")  # stop line (red light) in its direction
    stop_until: float = float("-inf")  # time the light turns green
    yields: bool = True


@dataclass
class Scenario:
    world: World
    agents: list[AgentSpec]
    vehicles: list[VehicleSpec]  # vehicles[0] is the ego
    dt: float
    t0: float  # simulation start time; the first recorded frame is at t = 0
    n_frames: int
    steps_per_frame: int
    info: dict = field(default_factory=dict)


# --------------------------------------------------------------------------------- route helpers

def _far_s(world: World, direction: int) -> float:
    return world.s_max + FAR_M if direction > 0 else world.s_min - FAR_M


def _free_crossing(world: World, s: float, clear: float) -> bool:
    """No parked car / obstacle blocks a crossing at ``s`` on either kerb, no side street mouth."""
    kinds_block = world.boxes[:, 6] != 0  # everything except buildings
    b = world.boxes[kinds_block]
    near_kerb = np.abs(np.abs(b[:, 1]) - world.half_width) < world.parking_width + KERB_ZONE_M
    overlap = np.abs(b[:, 0] - s) < b[:, 2] + clear
    if np.any(near_kerb & overlap):
        return False
    return not (world.in_side_street_mouth(np.array(s), 0, KERB_ZONE_M)
                or world.in_side_street_mouth(np.array(s), 1, KERB_ZONE_M))


def _find_free(world: World, s: float, clear: float) -> float | None:
    """The free crossing place (``_free_crossing``) nearest to ``s``, or None."""
    step, reach = FREE_SEARCH_M
    for k in range(int(reach / step) + 1):
        for cand in (s + k * step, s - k * step):
            if world.s_min + END_CLEAR_M < cand < world.s_max - END_CLEAR_M and _free_crossing(world, cand, clear):
                return cand
    return None


def _kerb_wait_d(world: World, side: int, back: float) -> float:
    """d where a crosser waits: ``back`` m behind the kerb, or behind the driveable band's edge
    (between parked cars) when the side has a parking lane."""
    sign = World.side_sign(side)
    inner = world.parking_width if world.parking[side] else 0.0
    return sign * (world.half_width - inner + back)


def _ego_s(cfg: SimConfig, ego: VehicleSpec, t: float) -> float:
    """Estimate of the ego's reference position at recorded time ``t``: free flow at the desired
    speed, held at its red stop line (if any) until the light turns green."""
    t_sim = t + cfg.burn_in_s  # since the simulation start
    s_free = ego.s0 + ego.v_des * t_sim
    if not np.isfinite(ego.stop_s):
        return s_free
    line = ego.stop_s - (ego.length - ego.rear) - cfg.idm.min_gap_m
    t_reach = max(line - ego.s0, 0.0) / max(ego.v_des, MIN_SPEED_MPS)
    t_green = ego.stop_until + cfg.burn_in_s  # stop_until is in engine time (0 = first frame)
    t_go = max(t_reach, t_green)
    if t_sim <= t_reach:
        return s_free
    return line + ego.v_des * max(0.0, t_sim - t_go)


def _ped_size(rng: np.random.Generator, child: bool) -> tuple[float, float, float]:
    w, l, h = PED_SIZE["child" if child else "adult"]
    return (draw(rng, w), draw(rng, l), draw(rng, h))


def _pick(rng: np.random.Generator, weights: dict[str, float]) -> str:
    names = sorted(weights)
    p = np.array([weights[n] for n in names], dtype=np.float64)
    return names[int(rng.choice(len(names), p=p / p.sum()))]


# ---------------------------------------------------------------------------------- pedestrians

def _ped_route(cfg: SimConfig, world: World, rng: np.random.Generator, ego: VehicleSpec,
               duration: float, intent: str) -> tuple[np.ndarray, dict]:
    """Route (K, 2) and crossing details for one pedestrian of ``intent``."""
    pc = cfg.peds
    s_lo = _ego_s(cfg, ego, 0.0) - pc.spawn_behind_m
    s_hi = _ego_s(cfg, ego, duration) + pc.spawn_ahead_m
    s_lo, s_hi = max(s_lo, world.s_min + SPAWN_END_CLEAR_M), min(s_hi, world.s_max - SPAWN_END_CLEAR_M)
    side = int(rng.integers(2))
    sign = World.side_sign(side)
    direction = int(rng.choice([-1, 1]))
    frac = draw(rng, pc.sidewalk_frac)
    d_walk = float(world.sidewalk_d(side, frac))
    if world.plaza[side] > MIN_PLAZA_M and rng.random() < pc.plaza_prob:
        d_walk = sign * (world.half_width + world.sidewalk[side]
                         + rng.uniform(PLAZA_EDGE_M[0], world.plaza[side] - PLAZA_EDGE_M[1]))
    extra: dict = {}

    if intent == "cross":
        timed = rng.random() < pc.conflict_prob
        use_cw = bool(world.crosswalks) and rng.random() < pc.crosswalk_prob
        if timed:
            t_meet = min(draw(rng, pc.conflict_time_s), duration)
            lead = draw(rng, pc.conflict_lead_s)
            s_c = _ego_s(cfg, ego, t_meet) + ego.length - ego.rear + ego.v_des * lead
            if use_cw:
                s_c = min(world.crosswalks, key=lambda c: abs(c[0] - s_c))[0]
        elif use_cw:
            s_c = world.crosswalks[int(rng.integers(len(world.crosswalks)))][0]
            t_meet = None
        else:
            s_c = float(rng.uniform(s_lo, s_hi))
            t_meet = None
        at_cw = use_cw and world.crosswalk_at(s_c) >= 0
        if not at_cw:
            found = _find_free(world, s_c, CROSS_CLEAR_M)
            if found is None:
                intent = "walk"
            else:
                s_c = found
        if intent == "cross":
            v0 = draw(rng, pc.speed_mps)
            if t_meet is not None:
                approach = v0 * (t_meet + cfg.burn_in_s)
            else:
                approach = draw(rng, pc.approach_m)
            approach_dir = int(rng.choice([-1, 1]))  # walks towards the crossing point from this side
            s_start = s_c - approach_dir * approach
            s_start = float(np.clip(s_start, world.s_min + SPAWN_END_CLEAR_M, world.s_max - SPAWN_END_CLEAR_M))
            d_wait = _kerb_wait_d(world, side, KERB_WAIT_M)
            far = 1 - side
            d_far = float(world.sidewalk_d(far, draw(rng, pc.sidewalk_frac)))
            d_far_wait = _kerb_wait_d(world, far, KERB_WAIT_M)
            exit_dir = int(rng.choice([-1, 1]))
            route = np.array([  # straight across (the gap between parked cars is only that wide)
                [s_start, d_walk],
                [s_c, float(world.sidewalk_d(side, CROSS_TURN_FRAC))],
                [s_c, d_wait],
                [s_c, d_far_wait],
                [s_c, d_far],
                [_far_s(world, exit_dir), d_far],
            ])
            if approach < MIN_APPROACH_M:
                route = np.delete(route, 1, axis=0)
            extra = {"wait_wp": len(route) - 4, "cross_span": (d_wait, d_far_wait), "at_crosswalk": at_cw,
                     "v0": v0}
            return route, extra

    if intent == "turn" and world.side_street is not None:
        sx, wx, ss = world.side_street
        t_side = 0 if ss < 0 else 1
        sw = float(world.sidewalk[t_side])
        corner_s = sx - direction * (wx / 2 + sw / 2)
        deep = ss * (world.facade(t_side) + SIDE_STREET_LENGTH_M)
        d_side = ss * (world.half_width + sw / 2)
        if rng.random() < TURN_OUT_PROB:  # walk out of the side street and along the main street
            start_d = ss * (world.facade(t_side) + draw(rng, TURN_START_M[0]))
            route = np.array([[corner_s, start_d], [corner_s, d_side], [_far_s(world, -direction), d_side]])
        else:
            s_start = corner_s - direction * draw(rng, TURN_START_M[1])
            route = np.array([[s_start, d_side], [corner_s, d_side], [corner_s, deep + ss * FAR_M]])
        return route, extra

    # walk (and the first phase of stand)
    s_start = float(rng.uniform(s_lo, s_hi))
    route = np.array([[s_start, d_walk], [_far_s(world, direction), d_walk]])
    return route, extra


def spawn_peds(cfg: SimConfig, world: World, rng: np.random.Generator, ego: VehicleSpec,
               duration: float) -> list[AgentSpec]:
    pc = cfg.peds
    n = draw_int(rng, pc.per_seq)
    out: list[AgentSpec] = []
    group_id = 0
    while len(out) < n:
        intent = _pick(rng, pc.intent_weights)
        if intent == "turn" and world.side_street is None:
            intent = "walk"
        route, extra = _ped_route(cfg, world, rng, ego, duration, intent)
        if intent == "cross" and "wait_wp" not in extra:
            intent = "walk"
        size_n = 1
        if intent in ("walk", "cross", "turn") and rng.random() < pc.group_prob:
            size_n = min(draw_int(rng, pc.group_size), n - len(out))
        child = rng.random() < pc.child_prob
        v0 = extra.get("v0", draw(rng, pc.speed_mps)) * (CHILD_SPEED_FACTOR if child else 1.0)
        gap = draw(rng, pc.critical_gap_s)
        stand = draw(rng, pc.stand_duration_s) if intent == "stand" else 0.0
        gid = group_id if size_n > 1 else -1
        group_id += size_n > 1
        seg = route[1] - route[0]
        seg_u = seg / max(np.hypot(*seg), 1e-9)
        normal = np.array([-seg_u[1], seg_u[0]])
        for k in range(size_n):
            # group members walk abreast: offset across the first route segment, alternating sides
            off = 0.0 if k == 0 else (GROUP_SPACING_M * ((k + 1) // 2) * (1 if k % 2 else -1))
            if intent == "cross":  # crossers: side by side along the kerb, same kerb lines
                r = route + np.array([[off, 0.0]])
            else:
                r = route + off * normal[None, :]
            child_k = child if k == 0 else rng.random() < pc.child_prob
            category = "human.pedestrian.child" if child_k else "human.pedestrian.adult"
            radius = draw(rng, pc.radius_m) * (CHILD_RADIUS_FACTOR if child_k else 1.0)
            spec = AgentSpec(cls="ped", category=category, route=r, v0=v0, radius=radius,
                             size=_ped_size(rng, child_k), intent=intent, gap_s=gap, stand_s=stand, group=gid)
            if intent == "cross":
                spec.wait_wp = extra["wait_wp"]
                spec.cross_span = extra["cross_span"]
                spec.at_crosswalk = extra["at_crosswalk"]
            if _placeable(world, out, spec):
                out.append(spec)
            elif k == 0:
                break
        else:
            continue
        # the group leader could not be placed: draw a lone walker instead (counts stay exact)
        route, _ = _ped_route(cfg, world, rng, ego, duration, "walk")
        spec = AgentSpec(cls="ped", category="human.pedestrian.adult", route=route, v0=draw(rng, pc.speed_mps),
                         radius=draw(rng, pc.radius_m), size=_ped_size(rng, False), intent="walk")
        for _try in range(PLACEMENT_TRIES):
            if _placeable(world, out, spec):
                break
            route, _ = _ped_route(cfg, world, rng, ego, duration, "walk")
            spec.route = route
        out.append(spec)
    return out


def _placeable(world: World, placed: list[AgentSpec], spec: AgentSpec) -> bool:
    """The start of ``spec`` is clear of other agents' starts and of every box."""
    p = spec.route[0]
    for o in placed:
        if np.hypot(*(o.route[0] - p)) < o.radius + spec.radius + START_CLEAR_M:
            return False
    b = world.boxes
    if len(b):
        inside = (np.abs(p[0] - b[:, 0]) < b[:, 2] + spec.radius) & (np.abs(p[1] - b[:, 1]) < b[:, 3] + spec.radius)
        if np.any(inside):
            return False
    return True


# ----------------------------------------------------------------------------------- bicyclists

def _riding_line(world: World, direction: int, kerb_offset: float) -> tuple[float, int]:
    """(d, kerb sign) of the bicycle line for traffic in ``direction`` (+1 like the ego)."""
    lo, hi = world.road_band()
    right_kerb = (direction > 0) == (world.drive_side == "right")
    if len(world.lanes) == 1 and direction < 0:  # contraflow on a one-way street: the other kerb
        right_kerb = world.drive_side != "right"
    return (lo + kerb_offset, -1) if right_kerb else (hi - kerb_offset, 1)


def _bike_merge_route(cfg: SimConfig, world: World, rng: np.random.Generator, ego: VehicleSpec, duration: float,
                      intent: str) -> tuple[np.ndarray, dict, int] | None:
    """Route of a bicyclist entering the street (``merge``) or crossing it (``cross``): out of the
    side street when there is one (probability ``MERGE_SIDE_STREET_PROB``), else out of a driveway
    between parked cars, judging the gap at the kerb.  None when there is no free place."""
    bc = cfg.bikes
    t_m = float(rng.uniform(MERGE_TIME_S[0], max(duration - MERGE_TIME_S[1], MERGE_TIME_S[0] + 0.1)))
    s_m = _ego_s(cfg, ego, t_m) + ego.length + draw(rng, MERGE_AHEAD_M)
    if world.side_street is not None and rng.random() < MERGE_SIDE_STREET_PROB:
        sx, wx, from_sign = world.side_street
        side = 0 if from_sign < 0 else 1
        s_m = sx
        start = np.array([sx + rng.uniform(-wx / 4, wx / 4), from_sign * (world.facade(side) + MERGE_DEPTH_M)])
    else:
        found = _find_free(world, s_m, CROSS_CLEAR_M)
        if found is None:
            return None
        s_m = found
        side = int(rng.integers(2))
        from_sign = World.side_sign(side)
        start = np.array([s_m - MERGE_RUNUP_M, float(world.sidewalk_d(side, 0.5))])
    d_wait = _kerb_wait_d(world, side, BIKE_WAIT_M)
    if intent == "merge":
        direction = int(rng.choice([-1, 1])) if world.side_street is not None else 1
        d_t, ks = _riding_line(world, direction, bc.kerb_offset_m)
        route = np.array([start, [s_m, d_wait], [s_m + direction * MERGE_LENGTH_M, d_t], [_far_s(world, direction), d_t]])
        return route, {"wait_wp": 1, "cross_span": (d_wait, d_t)}, ks
    far = 1 - side
    d_far_wait = _kerb_wait_d(world, far, BIKE_WAIT_M)
    d_far = float(world.sidewalk_d(far, 0.5))
    route = np.array([start, [s_m, d_wait], [s_m + MERGE_LENGTH_M / 2, d_far_wait], [s_m + MERGE_LENGTH_M, d_far],
                      [_far_s(world, 1), d_far]])
    return route, {"wait_wp": 1, "cross_span": (d_wait, d_far_wait)}, -from_sign


def spawn_bikes(cfg: SimConfig, world: World, rng: np.random.Generator, ego: VehicleSpec,
                duration: float, placed: list[AgentSpec]) -> list[AgentSpec]:
    bc = cfg.bikes
    out: list[AgentSpec] = []
    for _ in range(draw_int(rng, bc.per_seq)):
        intent = _pick(rng, bc.intent_weights)
        v0 = draw(rng, bc.speed_mps)
        gap = draw(rng, bc.critical_gap_s)
        w, l, h = (draw(rng, r) for r in BIKE_SIZE)
        extra: dict = {}
        merged = _bike_merge_route(cfg, world, rng, ego, duration, intent) if intent in ("merge", "cross") else None
        if merged is not None:
            route, extra, ks = merged
        elif intent == "oncoming":
            d, ks = _riding_line(world, -1, bc.kerb_offset_m)
            meet = duration * draw(rng, ONCOMING_MEET_FRAC)  # roughly when it passes the ego
            s_start = _ego_s(cfg, ego, meet) + v0 * (meet + cfg.burn_in_s) + draw(rng, ONCOMING_EXTRA_M)
            route = np.array([[s_start, d], [_far_s(world, -1), d]])
        else:
            intent = "along"
            d, ks = _riding_line(world, 1, bc.kerb_offset_m)
            s_start = _ego_s(cfg, ego, 0.0) + ego.length + draw(rng, bc.ahead_m)
            route = np.array([[s_start, d], [_far_s(world, 1), d]])
        spec = AgentSpec(cls="bike", category="vehicle.bicycle", route=route, v0=v0, radius=w / 2 + BIKE_RADIUS_PAD_M,
                         size=(w, l, h), intent=intent, gap_s=gap, kerb_sign=ks, **extra)
        for _try in range(PLACEMENT_TRIES):
            if _placeable(world, placed + out, spec):
                break
            spec.route = spec.route.copy()
            spec.route[0, 0] += RESPAWN_SHIFT_M
        out.append(spec)
    return out


# ------------------------------------------------------------------------------------- vehicles

def draw_stop(cfg: SimConfig, rng: np.random.Generator) -> tuple[float, float] | None:
    """(stop line s, green time) of a red light ahead of the ego, or None."""
    e = cfg.ego
    if rng.random() >= e.stop_prob:
        return None
    return draw(rng, e.stop_distance_m), -cfg.burn_in_s + draw(rng, e.stop_duration_s)


def make_ego(cfg: SimConfig, world: World, rng: np.random.Generator, v_des: float,
             stop: tuple[float, float] | None = None) -> VehicleSpec:
    """The ego at s = 0 in its lane, desired speed ``v_des`` and red light ``stop`` (both drawn with
    the world: they set the street length and the signalised crosswalk)."""
    e = cfg.ego
    lane = world.lanes[world.ego_lane]
    spec = VehicleSpec(kind="ego", s0=0.0, v_init=v_des * draw(rng, e.initial_speed_frac), v_des=v_des,
                       direction=1, d=lane.d, length=e.length_m, width=e.width_m, height=e.height_m,
                       rear=e.rear_overhang_m, yields=e.yield_to_vru)
    if stop is not None:
        spec.stop_s, spec.stop_until = stop
    return spec


def spawn_vehicles(cfg: SimConfig, world: World, rng: np.random.Generator, ego: VehicleSpec) -> list[VehicleSpec]:
    vc = cfg.vehicles
    out: list[VehicleSpec] = []
    occupied: dict[int, list[tuple[float, float]]] = {world.ego_lane: [(ego.s0 - ego.rear, ego.s0 + ego.length)]}
    for _ in range(draw_int(rng, vc.per_seq)):
        if rng.random() < vc.same_lane_prob:
            li = world.ego_lane
        else:
            others = [i for i in range(len(world.lanes)) if i != world.ego_lane] or [world.ego_lane]
            li = others[int(rng.integers(len(others)))]
        lane = world.lanes[li]
        truck = rng.random() < vc.truck_prob
        size = TRUCK_SIZE if truck else CAR_SIZE
        length, width, height = (draw(rng, r) for r in size)
        v_des = draw(rng, vc.speed_mps)
        for _try in range(PLACEMENT_TRIES):
            s = float(rng.uniform(world.s_min + 2 * END_CLEAR_M, world.s_max - 2 * END_CLEAR_M))
            gap = draw(rng, vc.spacing_m)
            if all(s + length + gap < a or s - gap > b for a, b in occupied.get(li, [])):
                break
        else:
            continue
        occupied.setdefault(li, []).append((s - VEHICLE_REAR_M, s + length))
        stop_s, stop_until = float("nan"), float("-inf")
        if lane.direction > 0 and np.isfinite(ego.stop_s):
            stop_s, stop_until = ego.stop_s, ego.stop_until
        ref = VEHICLE_REAR_M if lane.direction > 0 else length - VEHICLE_REAR_M  # rear axle from the low-s end
        out.append(VehicleSpec(kind="truck" if truck else "car", s0=s + ref,
                               v_init=v_des * draw(rng, VEHICLE_INIT_FRAC), v_des=v_des, direction=lane.direction,
                               d=lane.d, length=length, width=width, height=height, rear=VEHICLE_REAR_M,
                               stop_s=stop_s, stop_until=stop_until))
    return out


def spawn_scenario(cfg: SimConfig, world: World, rng: np.random.Generator, ego: VehicleSpec,
                   duration: float) -> Scenario:
    """Agents and vehicles of one random sequence of ``duration`` seconds."""
    vehicles = [ego] + spawn_vehicles(cfg, world, rng, ego)
    peds = spawn_peds(cfg, world, rng, ego, duration)
    bikes = spawn_bikes(cfg, world, rng, ego, duration, peds)
    n_frames = int(round(duration / cfg.frame_step_s))
    return Scenario(world=world, agents=peds + bikes, vehicles=vehicles, dt=cfg.dt_s, t0=-cfg.burn_in_s,
                    n_frames=n_frames, steps_per_frame=cfg.steps_per_frame)
