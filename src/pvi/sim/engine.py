"""The simulation loop: social-force agents and IDM vehicles reacting to each other.

Pedestrians and bicyclists (``N`` agents) move by a Helbing-Molnar social force, integrated with
semi-implicit Euler at ``dt``:

    dv/dt = (v_des * e - v) / tau                        driving force (capped)
          + sum_j A exp((r_ij - d_ij) / B) w(phi) n_ij    other agents (anisotropic)
          + sum_box A_w exp((r - d) / B_w) n               buildings, parked cars, furniture
          + g * sum_veh A_v exp((r - d) / B_v) n           vehicles, boxes swept ahead by v * tau_a
          + contact k * overlap                            body compression (never scaled)

``e`` points to a carrot ``lookahead_m`` ahead on the current route segment; the desired speed
``v_des = v0 * f`` carries the decisions: stand (f = 0), slow down to the kerb and wait until the
gap to every approaching vehicle is acceptable (time-to-arrival > time to clear its lane +
critical gap; at crosswalks a vehicle that can still stop comfortably is expected to yield),
stop before entering a lane when a vehicle comes, hurry across (``hurry_factor``) when one
approaches while in its lane, slow down next to a passing vehicle, keep abreast in a group;
bicyclists also keep a safe headway behind vehicles and swerve towards the kerb (and slow) when a
vehicle comes up behind them.  ``g = ego_reaction_gain`` scales the continuous reactions; at
``g = 0`` the pedestrians and bicyclists ignore the ego altogether (``hide_ego``: no force, gap
judgement, stop, hurry or slow-down sees it, and they do not bump into it), the other vehicles'
continuous reactions are off and their decisions stay; the ego still drives and yields to them.

Vehicles (``V``, the ego first) drive along their lane centre with the Intelligent Driver Model;
the leader is the most constraining of: the vehicle ahead in the lane, any agent inside the
path corridor ahead, any agent predicted (constant velocity, ``predict_horizon_s``) to occupy the
corridor when the vehicle gets there (yielding), pedestrians waiting at a crosswalk ahead that
the vehicle can still stop for, and a red stop line.  The braking limit is ``max_decel_mps2``.
Approximations: vehicles never change lane or overtake; only pedestrians/bicyclists are 2-D.
"""
from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from pvi.sim.config import SimConfig

if TYPE_CHECKING:  # the scenario module uses this module's constants
    from pvi.sim.scenario import Scenario

STATE_GO, STATE_WAIT, STATE_CROSS, STATE_STAND = 0, 1, 2, 3
# what constrains a vehicle (Rollout.veh_lead)
LEAD_NONE, LEAD_VEHICLE, LEAD_AGENT, LEAD_PREDICTED, LEAD_CROSSWALK, LEAD_STOP_LINE = -1, 0, 1, 2, 3, 4
LEAD_MIN_INTERACTION = 0.05  # IDM interaction term above which a leader counts as constraining
ARRIVE_TOL_M = {"ped": 0.4, "bike": 1.0}  # a waypoint counts as reached within this distance
STOPPED_MPS = 0.5  # a vehicle slower than this counts as stopped for gap acceptance
ENTER_STOP_M = 0.8  # a crosser decides to stop this far before entering a lane
OVERTAKE_LATERAL_M = 1.0  # lateral overlap (beyond the half widths) for "being overtaken"
OVERTAKE_TIME_S = 2.0  # a vehicle within this time gap behind counts as overtaking
FORCE_RANGE_M = 5.0  # static boxes farther than this exert no force
LANE_SAME_D_M = 0.5  # vehicles whose lane centres are this close share a lane
BESIDE_M = 0.5  # an agent this far behind the front bumper (beside the car) no longer leads it
TOWARD_MIN_MPS = 0.05  # lateral speed below which an agent is not predicted to enter a corridor
MIN_SPEED_MPS = 0.1  # floor of speeds in divisions (times to arrival, IDM free term)
SPAN_START_M = 0.3  # a crosser counts as crossing from this far behind its kerb line ...
SPAN_END_M = 0.1  # ... until this close to the far one
BIKE_PATH_MARGIN_M = 0.3  # lateral margin of a bicyclist's path (vehicles ahead in it)
HEADING_MIN_MPS = 0.1  # slower agents look where they want to go (anisotropy)
CROSSWALK_MATCH_M = 0.5  # a wait point within this of a crosswalk belongs to it
MIN_GAP_M = 0.1  # floor of IDM gaps (a leader at or behind the bumper: full braking)
ALONG_COS = 0.5  # a route segment closer than 60 degrees to the street axis runs "along" it
EPS = 1e-9


@dataclass
class Rollout:
    """True (noise-free) states at the recorded frames, unrolled coordinates."""

    t: np.ndarray  # (F,) seconds since the first recorded frame
    agent_pos: np.ndarray  # (F, N, 2)
    agent_vel: np.ndarray  # (F, N, 2)
    agent_state: np.ndarray  # (F, N) int8: STATE_*
    veh_s: np.ndarray  # (F, V) reference point along the street
    veh_v: np.ndarray  # (F, V) speed along the vehicle's direction
    veh_acc: np.ndarray  # (F, V) commanded acceleration
    veh_lead: np.ndarray  # (F, V) int8: LEAD_* of the most constraining leader


def _box_distance(p: np.ndarray, c: np.ndarray, h: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Signed distance (N, M) from points p (N, 2) to axis-aligned boxes (M, 2 centre, 2 half
    extents), and the unit normal (N, M, 2) pointing from the box towards the point."""
    rel = p[:, None, :] - c[None, :, :]  # (N, M, 2)
    q = np.abs(rel) - h[None, :, :]  # (N, M, 2)
    out = np.maximum(q, 0.0)  # (N, M, 2)
    d_out = np.sqrt((out ** 2).sum(-1))  # (N, M)
    inside = d_out <= 0.0
    sgn = np.where(rel >= 0, 1.0, -1.0)  # (N, M, 2)
    n_out = sgn * out / np.maximum(d_out, EPS)[..., None]
    axis_x = q[..., 0] >= q[..., 1]  # (N, M)
    n_in = np.stack([np.where(axis_x, sgn[..., 0], 0.0), np.where(axis_x, 0.0, sgn[..., 1])], axis=-1)
    dist = np.where(inside, np.max(q, axis=-1), d_out)
    normal = np.where(inside[..., None], n_in, n_out)
    return dist, normal


class Engine:
    """Steps one ``Scenario``; ``run()`` returns the ``Rollout``."""

    def __init__(self, scn: Scenario, cfg: SimConfig):
        self.scn, self.cfg = scn, cfg
        w = scn.world
        ag = scn.agents
        n = len(ag)
        self.n = n
        self.is_bike = np.array([a.cls == "bike" for a in ag], dtype=bool)
        k = max([len(a.route) for a in ag], default=2)
        self.route = np.zeros((n, k, 2))
        for i, a in enumerate(ag):
            r = np.asarray(a.route, dtype=np.float64)
            self.route[i, : len(r)] = r
            self.route[i, len(r):] = r[-1]
        self.n_wp = np.array([len(a.route) for a in ag], dtype=np.int64)
        self.wp = np.ones(n, dtype=np.int64)
        self.pos = self.route[:, 0, :].copy() if n else np.zeros((0, 2))
        self.v0 = np.array([a.v0 for a in ag], dtype=np.float64)
        self.rad = np.array([a.radius for a in ag], dtype=np.float64)
        self.wait_wp = np.array([a.wait_wp for a in ag], dtype=np.int64)
        self.span = np.array([a.cross_span for a in ag], dtype=np.float64).reshape(n, 2)
        self.at_cw = np.array([a.at_crosswalk for a in ag], dtype=bool)
        self.gap = np.array([a.gap_s for a in ag], dtype=np.float64)
        self.stand_until = np.array([scn.t0 + a.stand_s if a.stand_s > 0 else -np.inf for a in ag])
        self.group = np.array([a.group for a in ag], dtype=np.int64)
        self.kerb_sign = np.array([a.kerb_sign for a in ag], dtype=np.float64)
        self.tol = np.array([ARRIVE_TOL_M[a.cls] for a in ag], dtype=np.float64)
        self.accepted = np.zeros(n, dtype=bool)
        # start moving along the first segment at the desired speed (standing agents at rest)
        seg = self.route[:, 1] - self.route[:, 0] if n else np.zeros((0, 2))
        u = seg / np.maximum(np.linalg.norm(seg, axis=-1, keepdims=True), EPS)
        moving = (self.stand_until < scn.t0) & ~((self.wait_wp == 1))
        self.vel = u * (self.v0 * moving)[:, None]
        sf = cfg.social_force
        self.tau = np.where(self.is_bike, sf.tau_bike_s, sf.tau_ped_s)
        self.max_acc = np.where(self.is_bike, sf.max_accel_bike_mps2, sf.max_accel_ped_mps2)
        # crosswalk of each crosser (for vehicles yielding to waiting pedestrians)
        self.cw_s = np.full(n, np.nan)
        self.cw_w = np.zeros(n)
        for i, a in enumerate(ag):
            if a.at_crosswalk and a.wait_wp >= 0:
                ci = w.crosswalk_at(float(a.route[a.wait_wp, 0]), CROSSWALK_MATCH_M)
                if ci >= 0:
                    self.cw_s[i], self.cw_w[i] = w.crosswalks[ci]
        # static boxes
        self.box_c = w.boxes[:, 0:2].copy()
        self.box_h = w.boxes[:, 2:4].copy()
        # vehicles
        vs = scn.vehicles
        self.vs = np.array([v.s0 for v in vs], dtype=np.float64)
        self.vv = np.array([v.v_init for v in vs], dtype=np.float64)
        self.vdes = np.array([v.v_des for v in vs], dtype=np.float64)
        self.vdir = np.array([v.direction for v in vs], dtype=np.float64)
        self.vd = np.array([v.d for v in vs], dtype=np.float64)
        self.vlen = np.array([v.length for v in vs], dtype=np.float64)
        self.vwid = np.array([v.width for v in vs], dtype=np.float64)
        self.vrear = np.array([v.rear for v in vs], dtype=np.float64)
        self.vyield = np.array([v.yields for v in vs], dtype=bool)
        self.vstop_s = np.array([v.stop_s for v in vs], dtype=np.float64)
        self.vstop_until = np.array([v.stop_until for v in vs], dtype=np.float64)
        self.vacc = np.zeros(len(vs))
        self.vlead = np.full(len(vs), LEAD_NONE)
        self.state = np.zeros(n, dtype=np.int8)
        self._cw_waiting = np.zeros(n, dtype=bool)
        self._swerve = np.zeros(n)
        self._self_far = np.eye(n) * 1e6

    # ------------------------------------------------------------------------------ vehicles
    def _vehicle_step(self, t: float) -> None:
        idm = self.cfg.idm
        s, v, dirn, d = self.vs, self.vv, self.vdir, self.vd
        nv = len(s)
        front = s + dirn * (self.vlen - self.vrear)  # (V,)
        rear_b = s - dirn * self.vrear
        gaps, lead_v, kinds = [], [], []
        # 1. vehicles ahead in the same lane
        same = (np.abs(d[:, None] - d[None, :]) < LANE_SAME_D_M) & (dirn[:, None] == dirn[None, :]) & ~np.eye(nv, dtype=bool)
        ahead = dirn[:, None] * (s[None, :] - s[:, None]) > 0
        g = dirn[:, None] * (rear_b[None, :] - front[:, None])  # (V, V)
        gaps.append(np.where(same & ahead, g, np.inf))
        lead_v.append(np.broadcast_to(v[None, :], (nv, nv)))
        kinds.append(np.full(nv, LEAD_VEHICLE))
        if self.n:
            p, vel, r = self.pos, self.vel, self.rad
            halfc = self.vwid[:, None] / 2 + idm.corridor_margin_m + r[None, :]  # (V, N)
            rel = p[None, :, 1] - d[:, None]  # (V, N)
            inside = np.abs(rel) < halfc
            # 2. agents inside the corridor ahead
            g2 = dirn[:, None] * (p[None, :, 0] - front[:, None]) - r[None, :]
            gaps.append(np.where(inside & (g2 > -BESIDE_M), g2, np.inf))
            lead_v.append(dirn[:, None] * vel[None, :, 0])
            kinds.append(np.full(self.n, LEAD_AGENT))
            # 3. predicted corridor occupation (yielding)
            toward = -np.sign(rel) * vel[None, :, 1]  # lateral speed towards the lane centre
            safe = np.maximum(toward, EPS)
            t_in = (np.abs(rel) - halfc) / safe
            t_out = (np.abs(rel) + halfc) / safe
            s_conf = p[None, :, 0] + vel[None, :, 0] * t_in
            g3 = dirn[:, None] * (s_conf - front[:, None]) - r[None, :]
            vj = np.maximum(v, STOPPED_MPS)[:, None]
            t_arr = g3 / vj
            t_pass = (g3 + self.vlen[:, None] + 2 * r[None, :]) / vj
            conflict = (~inside & (toward > TOWARD_MIN_MPS) & (t_in < idm.predict_horizon_s) & (g3 > 0)
                        & (t_arr < t_out + idm.conflict_margin_s) & (t_pass > t_in - idm.conflict_margin_s)
                        & self.vyield[:, None])
            gaps.append(np.where(conflict, g3, np.inf))
            lead_v.append(np.zeros((nv, self.n)))
            kinds.append(np.full(self.n, LEAD_PREDICTED))
            # 4. pedestrians waiting at (or about to step onto) a crosswalk ahead
            waiting = self._cw_waiting
            if np.any(waiting):
                near_edge = self.cw_s[None, :] - dirn[:, None] * self.cw_w[None, :] / 2
                g4 = dirn[:, None] * (near_edge - front[:, None]) - 1.0
                can_stop = g4 > v[:, None] ** 2 / (2 * idm.comfort_decel_mps2)
                ok = waiting[None, :] & can_stop & (g4 > 0) & self.vyield[:, None]
                gaps.append(np.where(ok, g4, np.inf))
                lead_v.append(np.zeros((nv, self.n)))
                kinds.append(np.full(self.n, LEAD_CROSSWALK))
        # 5. red stop line
        g5 = dirn * (self.vstop_s - front)
        red = np.isfinite(self.vstop_s) & (t < self.vstop_until) & (g5 > 0)
        gaps.append(np.where(red, g5, np.inf)[:, None])
        lead_v.append(np.zeros((nv, 1)))
        kinds.append(np.full(1, LEAD_STOP_LINE))

        gap = np.concatenate(gaps, axis=1)  # (V, C)
        vl = np.concatenate(lead_v, axis=1)
        a, b = idm.accel_mps2, idm.comfort_decel_mps2
        s_star = idm.min_gap_m + np.maximum(0.0, v[:, None] * idm.headway_s
                                            + v[:, None] * (v[:, None] - vl) / (2 * np.sqrt(a * b)))
        inter = np.where(np.isfinite(gap), (s_star / np.maximum(gap, MIN_GAP_M)) ** 2, 0.0)
        free = (v / np.maximum(self.vdes, MIN_SPEED_MPS)) ** idm.delta
        worst = inter.argmax(axis=1)
        kind_all = np.concatenate(kinds)
        self.vlead = np.where(inter.max(axis=1) > LEAD_MIN_INTERACTION, kind_all[worst], LEAD_NONE)
        acc = a * (1.0 - free - inter.max(axis=1))
        acc = np.clip(acc, -idm.max_decel_mps2, a)
        v_new = np.maximum(v + acc * self.scn.dt, 0.0)
        self.vacc = (v_new - v) / self.scn.dt
        self.vv = v_new
        self.vs = s + dirn * v_new * self.scn.dt

    # -------------------------------------------------------------------------------- agents
    def _route_geometry(self) -> tuple[np.ndarray, ...]:
        ar = np.arange(self.n)
        tgt = self.route[ar, self.wp]
        prev = self.route[ar, self.wp - 1]
        seg = tgt - prev
        length = np.maximum(np.linalg.norm(seg, axis=-1), EPS)
        u = seg / length[:, None]
        proj = ((self.pos - prev) * u).sum(-1)
        dist_t = np.linalg.norm(tgt - self.pos, axis=-1)
        return tgt, prev, u, length, proj, dist_t

    def _ahead_of_vehicles(self, p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(N, V) how far each agent is ahead of each vehicle's front bumper (along the vehicle's
        direction), and the vehicle's time to get there at its current speed."""
        front = self.vs + self.vdir * (self.vlen - self.vrear)
        along = self.vdir[None, :] * (p[:, None, 0] - front[None, :])
        return along, np.maximum(along, 0) / np.maximum(self.vv[None, :], MIN_SPEED_MPS)

    def _expects_yield(self, along: np.ndarray) -> np.ndarray:
        """(N, V) at a crosswalk a vehicle that can still stop comfortably is expected to yield."""
        idm = self.cfg.idm
        return self.at_cw[:, None] & (along > self.vv[None, :] ** 2 / (2 * idm.comfort_decel_mps2) + idm.min_gap_m)

    def _gap_ok(self, cand: np.ndarray) -> np.ndarray:
        """(N,) for the agents in ``cand``: no vehicle conflicts with crossing now."""
        p, r = self.pos, self.rad
        hw = self.vwid / 2 + self.cfg.idm.corridor_margin_m  # (V,)
        lo = np.minimum(self.span[:, 0], self.span[:, 1])
        hi = np.maximum(self.span[:, 0], self.span[:, 1])
        relevant = (self.vd[None, :] + hw[None, :] > lo[:, None]) & (self.vd[None, :] - hw[None, :] < hi[:, None])
        along, tta = self._ahead_of_vehicles(p)
        not_passed = along > -(self.vlen[None, :] + r[:, None])
        stopped = (self.vv[None, :] < STOPPED_MPS) & (along > 0)
        t_clear = (np.abs(self.vd[None, :] - p[:, None, 1]) + hw[None, :] + r[:, None]) / np.maximum(self.v0, MIN_SPEED_MPS)[:, None]
        conflict = relevant & not_passed & ~stopped & ~self._expects_yield(along) & (tta < t_clear + self.gap[:, None])
        return cand & ~conflict.any(axis=1)

    def _agent_step(self, t: float) -> None:
        if self.cfg.social_force.ego_reaction_gain == 0 and len(self.vs):
            hide_ego(self, t)  # the agents ignore the ego altogether
        else:
            self._react(t)

    def _react(self, t: float) -> None:
        """The pedestrians' and bicyclists' step, seeing every vehicle."""
        c, sf, pc, bc = self.cfg, self.cfg.social_force, self.cfg.peds, self.cfg.bikes
        dt, n = self.scn.dt, self.n
        gain = sf.ego_reaction_gain
        tgt, prev, u, length, proj, dist_t = self._route_geometry()
        hold = (self.wp == self.wait_wp) & ~self.accepted
        arrived = (dist_t < self.tol) | (proj >= length)
        adv = arrived & ~hold & (self.wp < self.n_wp - 1)
        if np.any(adv):
            self.wp = self.wp + adv
            tgt, prev, u, length, proj, dist_t = self._route_geometry()
            hold = (self.wp == self.wait_wp) & ~self.accepted

        p, vel, r = self.pos, self.vel, self.rad
        front = self.vs + self.vdir * (self.vlen - self.vrear)  # (V,)
        moving_v = self.vv > STOPPED_MPS
        f = np.ones(n)
        standing = t < self.stand_until
        f[standing] = 0.0

        # --- kerb: judge the gap, slow down and wait while it is not acceptable
        approaching = hold & (dist_t < pc.decision_distance_m)
        ok = self._gap_ok(approaching) if np.any(approaching) else np.zeros(n, dtype=bool)
        self.accepted |= ok
        approaching &= ~ok
        hold &= ~ok
        ramp = np.sqrt(np.maximum(dist_t - self.tol, 0.0) / pc.decision_distance_m)  # smooth stop at the kerb
        f = np.where(approaching, np.minimum(f, ramp), f)
        self._cw_waiting = approaching & self.at_cw

        # --- crossing: stop before a lane with a vehicle coming, hurry when in its lane
        cdir = np.sign(self.span[:, 1] - self.span[:, 0])
        crossing = (self.accepted & (self.wait_wp >= 0) & ((p[:, 1] - self.span[:, 0]) * cdir > -SPAN_START_M)
                    & ((self.span[:, 1] - p[:, 1]) * cdir > SPAN_END_M))
        hurry = np.zeros(n, dtype=bool)
        stop = np.zeros(n, dtype=bool)
        if np.any(crossing) and len(self.vs):
            hw = self.vwid / 2 + c.idm.corridor_margin_m
            e_near = (self.vd[None, :] - cdir[:, None] * (hw[None, :] + r[:, None]) - p[:, None, 1]) * cdir[:, None]
            e_far = (self.vd[None, :] + cdir[:, None] * (hw[None, :] + r[:, None]) - p[:, None, 1]) * cdir[:, None]
            along, tta = self._ahead_of_vehicles(p)
            not_passed = along > -self.vlen[None, :]
            t_clear = np.maximum(e_far, 0) / np.maximum(self.v0, MIN_SPEED_MPS)[:, None]
            threat = moving_v[None, :] & not_passed & crossing[:, None]
            in_lane = (e_near <= 0) & (e_far > 0)
            hurry = (threat & in_lane & (tta < t_clear + pc.hurry_ttc_s)).any(axis=1)
            stop = (threat & (e_near > 0) & (e_near < ENTER_STOP_M) & ~self._expects_yield(along)
                    & (tta < t_clear + self.gap[:, None])).any(axis=1)
        f = np.where(hurry, np.maximum(f, 1.0 + gain * (pc.hurry_factor - 1.0)), f)
        f = np.where(stop, 0.0, f)

        # --- vehicle boxes (swept ahead) for forces, the walkers' slow-down and the bicyclists
        forces = np.zeros((n, 2))
        if len(self.vs):
            nv = len(self.vs)
            sweep = self.vv * sf.anticipation_s
            mid = self.vs + self.vdir * (self.vlen / 2 - self.vrear)
            # the swept boxes (forces) and the bodies (slow-down), in one distance call
            vc = np.concatenate([np.stack([mid + self.vdir * sweep / 2, self.vd], -1), np.stack([mid, self.vd], -1)])
            vh = np.concatenate([np.stack([self.vlen / 2 + sweep / 2, self.vwid / 2], -1),
                                 np.stack([self.vlen / 2, self.vwid / 2], -1)])  # (2V, 2)
            dist_all, n_all = _box_distance(p, vc, vh)  # (N, 2V)
            dist_v, n_v, dist_body = dist_all[:, :nv], n_all[:, :nv], dist_all[:, nv:]
            # moving vehicles: anticipatory reaction (scaled by the gain); stopped ones are obstacles
            react = gain * sf.vehicle_a * np.exp((r[:, None] - dist_v) / sf.vehicle_b_m)
            block = sf.wall_a * np.exp((r[:, None] - dist_v) / sf.wall_b_m)
            mag = np.where(moving_v[None, :], react, block) + sf.contact_k * np.maximum(r[:, None] - dist_v, 0.0)
            forces += (mag[..., None] * n_v).sum(axis=1)
            walkers = ~self.is_bike & ~crossing & ~standing
            near = np.where(moving_v[None, :], dist_body, np.inf).min(axis=1)
            f = np.where(walkers, f * (1.0 - gain * sf.slow_near_vehicle * np.exp(-near / sf.slow_range_m)), f)
            # bicyclists: headway behind vehicles ahead, swerve and slow when overtaken
            if np.any(self.is_bike):
                bdir = np.where(np.abs(u[:, 0]) > ALONG_COS, np.sign(u[:, 0]), 0.0)  # riding along the street
                lat = np.abs(p[:, None, 1] - self.vd[None, :])
                overlap = lat < self.vwid[None, :] / 2 + r[:, None] + BIKE_PATH_MARGIN_M
                same = self.vdir[None, :] == bdir[:, None]
                rear_b = self.vs - self.vdir * self.vrear
                gap_b = bdir[:, None] * (rear_b[None, :] - p[:, None, 0]) - r[:, None]
                gap_min = np.where(overlap & same & (gap_b > -1.0), gap_b, np.inf).min(axis=1)
                head = np.clip((gap_min - c.idm.min_gap_m) / (c.idm.headway_s * np.maximum(self.v0, MIN_SPEED_MPS)), 0.0, 1.0)
                f = np.where(self.is_bike & (bdir != 0), np.minimum(f, head), f)
                close_lat = lat < self.vwid[None, :] / 2 + r[:, None] + OVERTAKE_LATERAL_M
                behind = bdir[:, None] * (p[:, None, 0] - front[None, :])
                over = (same & moving_v[None, :] & (behind > 0) & close_lat
                        & (behind < self.vv[None, :] * OVERTAKE_TIME_S + c.idm.min_gap_m)).any(axis=1)
                over &= self.is_bike & (bdir != 0)
                # an oncoming vehicle (moving or not) in the bicyclist's path: keep to the kerb too
                ahead_o = bdir[:, None] * (front[None, :] - p[:, None, 0])
                closing = np.maximum(self.vv[None, :], 0.0) + np.linalg.norm(vel, axis=-1)[:, None]
                meet = ((self.vdir[None, :] == -bdir[:, None]) & close_lat & (ahead_o > -self.vlen[None, :])
                        & (ahead_o < closing * OVERTAKE_TIME_S + c.idm.min_gap_m)).any(axis=1)
                meet &= self.is_bike & (bdir != 0)
                f = np.where(over, f * (1.0 - gain * (1.0 - bc.overtake_slow)), f)
                # passing an oncoming vehicle is a matter of safety (not scaled by the reaction gain)
                self._swerve = self.kerb_sign * np.where(meet, bc.swerve_m, np.where(over, gain * bc.swerve_m, 0.0))
            else:
                self._swerve = np.zeros(n)
        else:
            self._swerve = np.zeros(n)

        # --- groups keep abreast: the ones ahead of the group centroid slow down
        in_group = self.group >= 0
        if np.any(in_group):
            g = np.where(in_group, self.group, 0)
            cnt = np.bincount(g, weights=in_group.astype(float))
            cx = np.bincount(g, weights=p[:, 0] * in_group) / np.maximum(cnt, 1)
            cy = np.bincount(g, weights=p[:, 1] * in_group) / np.maximum(cnt, 1)
            ahead = ((p[:, 0] - cx[g]) * u[:, 0] + (p[:, 1] - cy[g]) * u[:, 1])
            f = np.where(in_group, f * np.clip(1.0 - sf.group_a * ahead, 0.5, 1.5), f)

        # --- desired direction: carrot on the current segment (plus swerve)
        # the carrot runs on past the target onto the next segment (rounded corners), except at a
        # kerb where the agent must stop and at the end of the route
        along = np.maximum(proj, 0.0) + sf.lookahead_m
        carrot = prev + u * np.minimum(along, length)[:, None]
        nxt = self.route[np.arange(n), np.minimum(self.wp + 1, self.n_wp - 1)]
        seg2 = nxt - tgt
        len2 = np.linalg.norm(seg2, axis=-1)
        spill = np.clip(along - length, 0.0, len2)
        turn = ~hold & (spill > 0) & (len2 > EPS)
        carrot = np.where(turn[:, None], tgt + seg2 / np.maximum(len2, EPS)[:, None] * spill[:, None], carrot)
        carrot[:, 1] += self._swerve
        to_c = carrot - p
        nc = np.linalg.norm(to_c, axis=-1)
        e = np.where(nc[:, None] > 1e-6, to_c / np.maximum(nc, EPS)[:, None], u)
        v_des = (self.v0 * f)[:, None] * e
        drive = (v_des - vel) / self.tau[:, None]
        dn = np.linalg.norm(drive, axis=-1)
        drive *= np.minimum(1.0, self.max_acc / np.maximum(dn, EPS))[:, None]
        forces += drive

        # --- other agents
        if n > 1:
            # collision prediction (Zanlungo et al. 2011): the pair's relative position at their
            # time of closest approach, clipped to [0, ped_anticipation_s], sets distance and direction
            diff = p[:, None, :] - p[None, :, :]  # (N, N, 2)
            dv = vel[:, None, :] - vel[None, :, :]  # (N, N, 2)
            t_ca = -(diff * dv).sum(-1) / np.maximum((dv ** 2).sum(-1), EPS)
            t_ca = np.clip(t_ca, 0.0, sf.ped_anticipation_s)
            diff_p = diff + dv * t_ca[..., None]
            dist_now = np.sqrt((diff ** 2).sum(-1))
            self_far = self._self_far  # (N, N) 1e6 on the diagonal: no self-interaction
            dist = np.minimum(np.sqrt((diff_p ** 2).sum(-1)), dist_now) + self_far  # (N, N)
            nij = np.where((diff_p ** 2).sum(-1, keepdims=True) > 1e-12, diff_p, diff)
            nij = nij / np.maximum(np.linalg.norm(nij, axis=-1, keepdims=True), EPS)
            rij = r[:, None] + r[None, :]
            contact = np.maximum(rij - (dist_now + self_far), 0.0)
            heading = vel / np.maximum(np.linalg.norm(vel, axis=-1, keepdims=True), EPS)
            heading = np.where(np.linalg.norm(vel, axis=-1, keepdims=True) > HEADING_MIN_MPS, heading, e)
            cos_phi = -(nij * heading[:, None, :]).sum(-1)
            w = sf.anisotropy + (1 - sf.anisotropy) * (1 + cos_phi) / 2
            mag = sf.ped_a * np.exp((rij - dist) / sf.ped_b_m) * w
            forces += (mag[..., None] * nij).sum(axis=1)
            forces += ((sf.contact_k * contact)[..., None] * diff / (dist_now + self_far)[..., None]).sum(axis=1)

        # --- static boxes
        dist_static = np.full(n, np.inf)
        if len(self.box_c):
            dist_b, n_b = _box_distance(p, self.box_c, self.box_h)
            dist_static = dist_b.min(axis=1)
            mag = sf.wall_a * np.exp((r[:, None] - dist_b) / sf.wall_b_m) + sf.contact_k * np.maximum(r[:, None] - dist_b, 0.0)
            mag = np.where(dist_b < FORCE_RANGE_M, mag, 0.0)
            forces += (mag[..., None] * n_b).sum(axis=1)

        # bicyclists cannot brake or swerve harder than a bike can (the repulsions are pedestrian-sized)
        fn = np.linalg.norm(forces, axis=-1)
        forces *= np.where(self.is_bike, np.minimum(1.0, sf.max_total_accel_bike_mps2 / np.maximum(fn, EPS)), 1.0)[:, None]
        vel_new = vel + dt * forces
        cap = self.v0 * np.maximum(f, 1.0) * sf.max_speed_factor
        sp = np.linalg.norm(vel_new, axis=-1)
        vel_new *= np.minimum(1.0, cap / np.maximum(sp, EPS))[:, None]
        pos_new = p + dt * vel_new
        risky = dist_static < sp * dt + 0.05  # only these can have ended inside a box
        if np.any(risky):
            pos_new[risky], vel_new[risky] = self._project_out(pos_new[risky], vel_new[risky])
        self.pos, self.vel = pos_new, vel_new
        state = np.full(n, STATE_GO, dtype=np.int8)
        state[crossing] = STATE_CROSS
        state[hold & (dist_t < pc.decision_distance_m) | stop] = STATE_WAIT
        state[standing] = STATE_STAND
        self.state = state

    def _project_out(self, p: np.ndarray, v: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Safety net: an agent whose centre ended inside a static box is put back on its face."""
        if not len(self.box_c):
            return p, v
        dist, nrm = _box_distance(p, self.box_c, self.box_h)
        inside = dist < 0
        if not np.any(inside):
            return p, v
        for i, j in zip(*np.nonzero(inside)):
            p[i] = p[i] - nrm[i, j] * (dist[i, j] - 1e-3)
            vn = (v[i] * nrm[i, j]).sum()
            if vn < 0:
                v[i] = v[i] - vn * nrm[i, j]
        return p, v

    # ----------------------------------------------------------------------------------- run
    @property
    def n_burn(self) -> int:
        """Steps of the burn-in before the first recorded frame (at ``scn.t0`` < 0)."""
        return int(round(-self.scn.t0 / self.scn.dt))

    @property
    def n_steps(self) -> int:
        """Steps from ``scn.t0`` to the last recorded frame, both counted."""
        return self.n_burn + (self.scn.n_frames - 1) * self.scn.steps_per_frame + 1

    def step(self, k: int, agent_step: Callable[["Engine", float], None] | None = None) -> None:
        """Advance the state from step ``k`` (time ``scn.t0 + k * dt``) to step ``k + 1``: the vehicles,
        then the pedestrians and bicyclists (``agent_step(engine, t)`` instead of their own step, for a
        counterfactual such as bench/interaction_strength.py's ego hidden from them)."""
        t = self.scn.t0 + k * self.scn.dt
        self._vehicle_step(t)
        if self.n:
            if agent_step is None:
                self._agent_step(t)
            else:
                agent_step(self, t)

    def run(self) -> Rollout:
        """Step from ``scn.t0`` to the last frame, recording every ``steps_per_frame``-th step after the
        burn-in (call once per Engine)."""
        scn = self.scn
        spf = scn.steps_per_frame
        n_burn, n_steps = self.n_burn, self.n_steps
        nf, n, nv = scn.n_frames, self.n, len(self.vs)
        out_p = np.zeros((nf, n, 2))
        out_v = np.zeros((nf, n, 2))
        out_st = np.zeros((nf, n), dtype=np.int8)
        out_s = np.zeros((nf, nv))
        out_vv = np.zeros((nf, nv))
        out_a = np.zeros((nf, nv))
        out_l = np.full((nf, nv), LEAD_NONE, dtype=np.int8)
        for k in range(n_steps):
            rec = k - n_burn
            if rec >= 0 and rec % spf == 0:
                fi = rec // spf
                out_p[fi], out_v[fi], out_st[fi] = self.pos, self.vel, self.state
                out_s[fi], out_vv[fi], out_a[fi], out_l[fi] = self.vs, self.vv, self.vacc, self.vlead
            if k < n_steps - 1:
                self.step(k)
        return Rollout(t=np.arange(nf) * scn.dt * spf, agent_pos=out_p, agent_vel=out_v, agent_state=out_st,
                       veh_s=out_s, veh_v=out_vv, veh_acc=out_a, veh_lead=out_l)


FAR_M = 1e7  # where the hidden ego is put for the agents' step (beyond every range)


def hide_ego(eng: Engine, t: float) -> None:
    """The agents' step with the ego (vehicle 0) out of their sight: moved ``FAR_M`` along the street
    and stopped for that step only, so no force, gap judgement, hurry, stop or slow-down sees it
    (``ego_reaction_gain`` 0, and the counterfactual of ``pvi.sim.counterfactual``)."""
    vs, vv = eng.vs, eng.vv
    eng.vs, eng.vv = vs.copy(), vv.copy()
    eng.vs[0], eng.vv[0] = FAR_M, 0.0
    try:
        eng._react(t)
    finally:
        eng.vs, eng.vv = vs, vv


def simulate(scn: Scenario, cfg: SimConfig) -> Rollout:
    """Run ``scn`` to its last recorded frame."""
    return Engine(scn, cfg).run()
