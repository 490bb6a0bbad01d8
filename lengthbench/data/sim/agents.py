"""Agents of the built-in scenes: routes, per-agent styles, and the vectorised simulation.

Every moving agent (vehicle, bus, motorcyclist, cyclist, pedestrian) follows a fixed geometric
*path* (its route through the lane graph, or a sidewalk walk: a polyline with points every ``DS``
m along roads, every 5 m on the straight runs beyond the map) and is simulated in one dimension
along it: arc length ``s`` and speed ``v``. Path following is lateral tracking of the route
centreline with a small, persistent, arc-length-indexed offset (so a stopped car does not
drift); lane changes are part of the path (a quintic lateral blend between two parallel lanes
over 3.5-6 s of travel at the desired speed). Longitudinal control is IDM (Treiber et al. 2000)
against: the nearest leader found through the lane graph, stop lines of red signals, crosswalks
occupied by pedestrians, and a curvature speed envelope (each driver's comfortable lateral
acceleration, reached by braking at their comfortable deceleration). Integration is the
ballistic update at ``SIM_STEP_S`` = 0.2 s (exact for piecewise-constant acceleration; the step
doubles as a reaction time); the 10 Hz scenario is sampled from it exactly (``SimTrace.sample``).

Leaders through the lane graph, without per-agent objects: each agent's path records, for every
lane it touches, the path station where that lane's own arc length is zero and the lane
arc-length range it covers (``Agents.lane_pack``). Agent j at arc length u of lane L is at
station ``start[i, L] + u`` of agent i's path if u is in i's range. One ``[2N, N]`` gather per
step finds every leader. All paths live in one flat array; one ``searchsorted`` locates all agents.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Final, Optional

import numpy as np

from lengthbench.data.sim.roads import SIDEWALK_OFFSET_M, STOP_BACK_M, RoadMap, signal_red

if TYPE_CHECKING:  # pragma: no cover
    from lengthbench.data.sim.generate import SimConfig

__all__ = ["DS", "KIND_NAMES", "AgentPlan", "Agents", "spawn_agents", "stack_agents", "simulate", "Stationary",
           "spawn_stationary", "SIM_STEP_S", "SimTrace"]

DS: Final = 0.5  # spacing of path points along roads and sidewalks, metres
KIND_NAMES: Final = ("vehicle", "bus", "motorcyclist", "cyclist", "pedestrian")
VEHICLE, BUS, MOTO, CYCLIST, PED = range(5)
B_STOP_MPS2: Final = 4.0  # beyond this deceleration a driver runs a just-turned-red light (dilemma zone)
B_MAX_MPS2: Final = 8.0  # physical braking limit (dry asphalt, ~0.8 g)
FREE_RELAX_S: Final = 0.5  # relaxation time towards a lower desired speed (envelope tracking)
ENVELOPE_LOOKAHEAD_S: Final = 0.5
SIM_STEP_S: Final = 0.2  # integration step; 10 Hz output is sampled exactly from the ballistic update


# ---------------------------------------------------------------------------------------------
# Styles


@dataclass
class Style:
    """Persistent per-agent parameters (SI units)."""

    kind: int
    length: float
    v0: float  # desired speed
    a_max: float
    b_comf: float
    headway: float  # IDM time headway T
    s0: float  # IDM jam distance
    a_lat: float  # comfortable lateral acceleration (curve speed)
    aggressiveness: float = 0.5


def vehicle_style(rng: np.random.Generator, speed_limit: float, kind: int = VEHICLE) -> Style:
    """A driver: latent aggressiveness z ~ Beta(2, 2) couples speed, headway, accelerations."""
    z = float(rng.beta(2.0, 2.0))
    v0 = speed_limit * (0.85 + 0.3 * z) * float(rng.normal(1.0, 0.03))
    if rng.random() < 0.08:  # cautious / heavy vehicle: a slow leader others queue behind
        v0 *= float(rng.uniform(0.55, 0.75))
    style = Style(kind=kind, length=float(rng.uniform(4.2, 5.2)), v0=v0, a_max=1.0 + 1.5 * z,
                  b_comf=1.5 + 1.5 * z, headway=1.9 - 0.9 * z, s0=2.5 - 1.0 * z, a_lat=1.8 + 1.4 * z,
                  aggressiveness=z)
    if kind == BUS:
        style.length, style.v0, style.a_max = float(rng.uniform(11.0, 13.0)), 0.85 * style.v0, 0.8 + 0.4 * z
        style.a_lat = min(style.a_lat, 2.0)
    elif kind == MOTO:
        style.length, style.a_max = float(rng.uniform(2.0, 2.4)), 1.3 * style.a_max
    return style


def cyclist_style(rng: np.random.Generator) -> Style:
    z = float(rng.beta(2.0, 2.0))
    return Style(kind=CYCLIST, length=1.8, v0=3.5 + 3.0 * z, a_max=0.8 + 0.5 * z, b_comf=1.5, headway=1.0,
                 s0=1.5, a_lat=2.0, aggressiveness=z)


def pedestrian_style(rng: np.random.Generator) -> Style:
    z = float(rng.beta(2.0, 2.0))
    return Style(kind=PED, length=0.6, v0=1.0 + 0.6 * z, a_max=1.0, b_comf=1.5, headway=0.5, s0=0.4,
                 a_lat=5.0, aggressiveness=z)


# ---------------------------------------------------------------------------------------------
# Paths


@dataclass
class AgentPlan:
    """One moving agent before stacking: its path ``xy`` ``[P, 2]`` with arc length ``cum`` ``[P]``
    and, at each point, its primary/secondary lane (-1 = none) and the arc length along them."""

    style: Style
    xy: np.ndarray
    cum: np.ndarray
    lane1: np.ndarray
    lane2: np.ndarray
    u1: np.ndarray
    u2: np.ndarray
    s0: float
    start_lane: int = -1  # where it was spawned (lane, arc length on it), for spacing checks
    start_u: float = 0.0
    obstacles: list[tuple[int, float]] = field(default_factory=list)  # (column, path station)
    ped_crossing: Optional[tuple[int, float, float]] = None  # (crossing, s_in, s_out)
    turn: str = "NONE"
    lane_change: Optional[tuple[float, float]] = None  # path stations of the blend
    queued: bool = False
    v_init: Optional[float] = None
    brakes: bool = False
    pauses: bool = False
    standing: bool = False
    is_ego: bool = False


class _RawPath:
    """Accumulates path points with lane tags (no resampling: lookups search the arc length)."""

    def __init__(self) -> None:
        self.parts: list[tuple[np.ndarray, ...]] = []
        self.count = 0

    def add(self, xy, lane1, u1, lane2=-1, u2=0.0) -> int:
        """Append points (dropping a first point that repeats the last one); returns the raw index
        of ``xy[0]``."""
        n = len(xy)
        skip = 1 if self.parts and abs(self.parts[-1][0][-1] - xy[0]).sum() < 1e-9 else 0
        cols = [np.asarray(xy)]
        for value, dtype in ((lane1, np.int64), (u1, np.float64), (lane2, np.int64), (u2, np.float64)):
            value = np.asarray(value, dtype=dtype)
            cols.append(np.full(n, value) if value.ndim == 0 else value)
        self.parts.append(tuple(c[skip:] for c in cols))
        first = self.count - skip
        self.count += n - skip
        return first

    def last_point(self) -> tuple[np.ndarray, np.ndarray, int, float]:
        """Last point, the one before it, its lane and arc length on it."""
        xy = np.concatenate([p[0][-2:] for p in self.parts[-2:]])
        last = self.parts[-1]
        return xy[-1], xy[-2], int(last[1][-1]), float(last[2][-1])

    def finish(self, wobble: tuple[float, float, float, float]) -> tuple[np.ndarray, ...]:
        """``xy`` with a lateral tracking offset, ``cum``, ``lane1``, ``u1``, ``lane2``, ``u2``."""
        xy, lane1, u1, lane2, u2 = (np.concatenate(c) for c in zip(*self.parts))
        bias, amp, wavelength, phase = wobble
        cum = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(xy, axis=0).T))])
        if bias or amp:
            tangent = np.gradient(xy, axis=0)
            tangent /= np.maximum(np.hypot(*tangent.T), 1e-9)[:, None]
            offset = bias + amp * np.sin(cum * (2 * math.pi / wavelength) + phase)
            xy = xy + np.stack([-tangent[:, 1], tangent[:, 0]], -1) * offset[:, None]
            cum = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(xy, axis=0).T))])
        return xy, cum, lane1, u1, lane2, u2


def _smoothstep5(p: np.ndarray) -> np.ndarray:
    p = np.clip(p, 0.0, 1.0)
    return p**3 * (10 - 15 * p + 6 * p * p)


@dataclass
class _Leg:
    """Travel along one road: lane ``k`` (switching to ``k2`` over blend distances ``lc``)."""

    road: int
    direction: int
    k: int
    st_from: float
    st_to: float
    k2: Optional[int] = None
    lc: Optional[tuple[float, float]] = None  # blend start/end, metres of travel from st_from

    @property
    def length(self) -> float:
        return abs(self.st_to - self.st_from)


def _add_road_leg(raw: _RawPath, rm: RoadMap, leg: _Leg, lane_len: np.ndarray, crossings_out: list) -> int:
    """Points every ``DS`` m along the leg (lateral quintic blend during a lane change); returns the
    first index. Legs without a lane change are shared by many agents: cached on the map."""
    key = (leg.road, leg.direction, leg.k, leg.st_from, leg.st_to) if leg.lc is None else None
    if key is not None and key in rm.leg_cache:
        columns, crossings = rm.leg_cache[key]
    else:
        columns, crossings = _road_leg_points(rm, leg, lane_len)
        if key is not None:
            rm.leg_cache[key] = (columns, crossings)
    first = raw.add(*columns)
    crossings_out.extend((c, first + i) for c, i in crossings)
    return first


def _road_leg_points(rm: RoadMap, leg: _Leg, lane_len: np.ndarray) -> tuple[tuple[np.ndarray, ...], list]:
    road = rm.roads[leg.road]
    n = max(2, int(math.ceil(leg.length / DS)) + 1)
    dist = np.linspace(0.0, leg.length, n)
    stations = leg.st_from + leg.direction * dist
    o1 = road.lane_offset(leg.direction, leg.k)
    seg = road.segment_of(stations)
    if leg.lc is not None:
        o2 = road.lane_offset(leg.direction, leg.k2)
        p = (dist - leg.lc[0]) / max(leg.lc[1] - leg.lc[0], 1e-6)
        offset = o1 + (o2 - o1) * _smoothstep5(p)
        lanes_a, lanes_b = road.seg_lanes[(leg.direction, leg.k)][seg], road.seg_lanes[(leg.direction, leg.k2)][seg]
        first_half = p < 0.5
        lane1 = np.where(first_half, lanes_a, lanes_b)
        lane2 = np.where((p > 0) & (p < 1), np.where(first_half, lanes_b, lanes_a), -1)
    else:
        offset = np.full(n, o1)
        lane1 = road.seg_lanes[(leg.direction, leg.k)][seg]
        lane2 = np.full(n, -1)
    xy, _ = road.points(stations, offset)
    a, b = road.breaks[seg], road.breaks[seg + 1]
    along = (stations - a) if leg.direction == 1 else (b - stations)
    stretch1 = lane_len[lane1] / (b - a)
    stretch2 = lane_len[np.maximum(lane2, 0)] / (b - a)
    crossings = [(c, int(round(abs(rm.crossings[c].station - leg.st_from) / leg.length * (n - 1))))
                 for c in road.crossings
                 if min(leg.st_from, leg.st_to) <= rm.crossings[c].station <= max(leg.st_from, leg.st_to)]
    return (xy, lane1, along * stretch1, lane2, along * stretch2), crossings


def _extension(raw: _RawPath, point: np.ndarray, heading: float, length: float, lane: int, u_at_point: float,
               backwards: bool) -> None:
    """A straight run beyond the map (points every 5 m: straight lines need no more)."""
    d = np.linspace(length, 0.0, max(2, int(length // 5.0) + 1))[:-1] if backwards else \
        np.linspace(0.0, length, max(2, int(length // 5.0) + 1))[1:]
    sign = -1.0 if backwards else 1.0
    xy = point + sign * d[:, None] * np.array([math.cos(heading), math.sin(heading)])
    raw.add(xy, lane, u_at_point + sign * d)


# ---------------------------------------------------------------------------------------------
# Vehicle routes


def _turns_from(rm: RoadMap, arm: int) -> dict[str, list[int]]:
    turns: dict[str, list[int]] = {}
    for (a, k, turn), _ in rm.connectors.items():
        if a == arm and k >= 0:
            turns.setdefault(turn, []).append(k)
    return turns


def _choose_turn(rng: np.random.Generator, turns: dict[str, list[int]]) -> str:
    weights = {"LEFT": 0.25, "STRAIGHT": 0.5, "RIGHT": 0.25}
    names = sorted(turns)
    p = np.array([weights[t] for t in names])
    return names[int(rng.choice(len(names), p=p / p.sum()))]


def plan_vehicle(rng: np.random.Generator, rm: RoadMap, lane_len: np.ndarray, start_lane: int, u0: float,
                 style: Style, cfg: "SimConfig", is_cyclist: bool = False, turn: Optional[str] = None,
                 allow_lc: bool = True, forward_m: float = 300.0) -> Optional[AgentPlan]:
    """Route from ``start_lane`` (arc length ``u0``, negative = upstream of an entry lane) to beyond the map."""
    lane = rm.lanes[start_lane]
    road = rm.roads[lane.road]
    d, k = lane.direction, lane.k
    st_from = lane.a if d == 1 else lane.b
    st_end = road.length if d == 1 else 0.0
    legs: list[_Leg] = [_Leg(lane.road, d, k, st_from, st_end)]
    connector: Optional[int] = None
    chosen = "NONE"
    reaches_intersection = d == -1 and not road.open_start
    pos0 = max(u0, 0.0)  # metres of travel on the first leg at spawn
    if reaches_intersection:
        if is_cyclist:
            options = {t: [kk] for (a, kk, t) in rm.connectors if a == lane.road and kk == k}
            if k >= 0:
                options = {t: ks for t, ks in options.items() if t in ("STRAIGHT", "RIGHT")}
            if not options:
                return None
            chosen = turn or _choose_turn(rng, options)
            if chosen not in options:
                return None
        else:
            options = _turns_from(rm, lane.road)
            chosen = turn if turn in options else _choose_turn(rng, options)
            valid_k = sorted(options[chosen])
            if k not in valid_k:
                target = min(valid_k, key=lambda kk: abs(kk - k))
                room = legs[0].length - STOP_BACK_M - 5.0
                blend = _blend_length(rng, style)
                if allow_lc and abs(target - k) == 1 and rng.random() < cfg.mandatory_lc_prob and room - pos0 > blend * 0.7:
                    lo = max(0.0, pos0 - 0.3 * blend)  # may already be under way at spawn
                    start = float(np.clip(rng.uniform(lo, max(lo, room - blend)), 0.0, max(0.0, room - blend)))
                    legs[0].k2, legs[0].lc = target, (start, start + blend)
                    allow_lc = False
                else:
                    return plan_vehicle(rng, rm, lane_len, int(road.seg_lanes[(d, target)][road.segment_of(np.array([lane.a + 1e-3]))[0]]),
                                        u0, style, cfg, is_cyclist, chosen, allow_lc, forward_m)
    # a discretionary lane change on a multi-lane leg (not the cyclists'): on the approach (it must
    # keep a lane that allows the turn, so it is decided before the connector) or after the turn
    discretionary = allow_lc and not is_cyclist and rng.random() < cfg.discretionary_lc_prob
    if discretionary and legs[0].lc is None and rng.random() < 0.6:
        discretionary = not _discretionary_lc(rng, rm, legs[0], pos0, style, chosen)
    legs_after: list[_Leg] = []
    if reaches_intersection:
        final_k = legs[0].k2 if legs[0].k2 is not None else legs[0].k
        connector = rm.connectors[(lane.road, final_k, chosen)]
        c = rm.lanes[connector]
        legs_after = [_Leg(c.exit_road, 1, c.exit_k, 0.0, rm.roads[c.exit_road].length)]
        if discretionary and legs[0].lc is None:
            _discretionary_lc(rng, rm, legs_after[0], 10.0, style, "NONE")
    elif discretionary and legs[0].lc is None:
        _discretionary_lc(rng, rm, legs[0], pos0, style, "NONE")
    return _build_vehicle_path(rng, rm, lane_len, legs, connector, legs_after, u0, style, chosen, forward_m)


def _blend_length(rng: np.random.Generator, style: Style) -> float:
    return float(np.clip(style.v0 * rng.uniform(3.5, 6.0), 20.0, 70.0))


def _discretionary_lc(rng, rm: RoadMap, leg: _Leg, earliest: float, style: Style, turn: str) -> bool:
    """Plan a change to a neighbour lane on ``leg`` starting -1..10 s of travel after ``earliest``
    metres; with a ``turn`` ahead, only to a lane that still allows it. Returns whether it fits."""
    n = rm.roads[leg.road].n_lanes[leg.direction]
    options = [kk for kk in (leg.k - 1, leg.k + 1) if 0 <= kk < n]
    if turn != "NONE":
        allowed = set(_turns_from(rm, leg.road).get(turn, []))
        options = [kk for kk in options if kk in allowed]
    if not options or leg.k < 0:
        return False
    blend = _blend_length(rng, style)
    latest = leg.length - blend - (STOP_BACK_M + 5.0 if turn != "NONE" else 5.0)
    lo = max(earliest - style.v0, 0.0)
    hi = min(latest, earliest + style.v0 * 10.0)
    if hi <= lo:
        return False
    start = float(rng.uniform(lo, hi))
    leg.k2, leg.lc = int(rng.choice(options)), (start, start + blend)
    return True


def _build_vehicle_path(rng, rm: RoadMap, lane_len, legs, connector, legs_after, u0, style: Style, turn: str,
                        forward_m: float) -> AgentPlan:
    raw = _RawPath()
    road0 = rm.roads[legs[0].road]
    first_lane = rm.lanes[int(road0.seg_lanes[(legs[0].direction, legs[0].k)][
        road0.segment_of(np.array([legs[0].st_from + legs[0].direction * 1e-3]))[0]])]
    back = max(0.0, -u0) + 5.0
    heading0 = math.atan2(*(first_lane.centerline[1] - first_lane.centerline[0])[::-1])
    _extension(raw, first_lane.centerline[0], heading0, back, first_lane.idx, 0.0, backwards=True)
    crossings: list[tuple[int, int]] = []
    blend_marks: list[tuple[int, float, float]] = []
    stop_index = None
    connector_lane = rm.lanes[connector] if connector is not None else None
    road_legs = [(leg, False) for leg in legs] + [(leg, True) for leg in legs_after]
    for leg, after_connector in road_legs:
        if after_connector and stop_index is None:
            stop_index = raw.count - 1  # the intersection edge; the stop line is STOP_BACK_M before it
            dense = connector_lane.dense
            raw.add(dense, connector, np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(dense, axis=0).T))]))
        first = _add_road_leg(raw, rm, leg, lane_len, crossings)
        if leg.lc is not None:
            blend_marks.append((first, *leg.lc))
    end, prev, last_lane, last_u = raw.last_point()
    _extension(raw, end, math.atan2(end[1] - prev[1], end[0] - prev[0]), forward_m, last_lane, last_u,
               backwards=False)
    wobble = (float(np.clip(rng.normal(0, 0.08), -0.2, 0.2)), float(rng.uniform(0.0, 0.12)),
              float(rng.uniform(40.0, 120.0)), float(rng.uniform(0, 2 * math.pi)))
    xy, cum, lane1, u1, lane2, u2 = raw.finish(wobble)
    plan = AgentPlan(style=style, xy=xy, cum=cum, lane1=lane1, lane2=lane2, u1=u1, u2=u2, s0=back + u0,
                     start_lane=first_lane.idx, start_u=u0, turn=turn)
    for first, lc0, lc1 in blend_marks:
        plan.lane_change = (float(cum[first] + lc0), float(cum[first] + lc1))
    if stop_index is not None and connector_lane.group >= 0:
        plan.obstacles.append((connector_lane.group, float(cum[stop_index]) - STOP_BACK_M))
    for crossing, index in crossings:
        plan.obstacles.append((rm.n_groups + crossing, float(cum[index]) - 3.0))
        if rm.crossings[crossing].group >= 0:  # a mid-block signal: stop line 3.5 m before the crosswalk centre
            plan.obstacles.append((rm.crossings[crossing].group, float(cum[index]) - 3.5))
    return plan


# ---------------------------------------------------------------------------------------------
# Pedestrians


def _sidewalk_points(rm: RoadMap, road: int, stations: np.ndarray, sides: np.ndarray) -> np.ndarray:
    """Sidewalk centre points ``[n, 2]`` at ``stations`` on ``sides`` (+1 = right of the reference line)."""
    r = rm.roads[road]
    offsets = np.where(sides > 0, r.curb_offset(1) - SIDEWALK_OFFSET_M, r.curb_offset(-1) + SIDEWALK_OFFSET_M)
    return r.points(np.asarray(stations, dtype=np.float64), offsets)[0]


def plan_pedestrian(rng: np.random.Generator, rm: RoadMap, style: Style, cross: bool) -> AgentPlan:
    """A walk along a sidewalk, or a walk that crosses a crosswalk and continues on the other side."""
    if cross and rm.crossings:
        c = int(rng.integers(len(rm.crossings)))
        crossing = rm.crossings[c]
        r, sc = crossing.road, crossing.station
        side = int(rng.choice([-1, 1]))  # start on the right (+1 dir curb) or left sidewalk
        road = rm.roads[r]
        approach = float(rng.uniform(6.0, 30.0))
        toward = float(rng.choice([-1.0, 1.0])) if road.open_start else 1.0
        s_start = float(np.clip(sc + toward * approach, 0.0, road.length))
        s_exit = float(np.clip(sc - toward * rng.uniform(20.0, 40.0), 0.0, road.length)) if road.open_start \
            else float(sc + rng.uniform(20.0, 40.0))
        curb_a = crossing.ends[0] if side == 1 else crossing.ends[1]
        curb_b = crossing.ends[1] if side == 1 else crossing.ends[0]
        walk = _sidewalk_points(rm, r, np.array([s_start, sc, sc, s_exit]), np.array([side, side, -side, -side]))
        waypoints = [walk[0], walk[1], curb_a, curb_b, walk[2], walk[3]]
        crossing_between = (2, 3)
    else:
        r = int(rng.integers(len(rm.roads)))
        road = rm.roads[r]
        side = int(rng.choice([-1, 1]))
        s_a = float(rng.uniform(0.0, road.length))
        length = float(rng.uniform(30.0, 60.0))
        direction = float(rng.choice([-1.0, 1.0]))
        s_b = float(np.clip(s_a + direction * length, 0.0, road.length))
        waypoints = list(_sidewalk_points(rm, r, np.linspace(s_a, s_b, 8), np.full(8, side)))
        crossing_between = None
        c = -1
    pts = np.asarray(waypoints)
    # extend the last leg so the walk never ends inside the scenario
    tail = pts[-1] - pts[-2]
    tail = tail / max(np.linalg.norm(tail), 1e-9)
    pts = np.concatenate([pts, pts[-1:] + 40.0 * tail[None]])
    raw = _RawPath()
    raw.add(_round_corners(_densify(pts)), -1, 0.0)
    wobble = (0.0, float(rng.uniform(0.0, 0.1)), float(rng.uniform(8.0, 20.0)), float(rng.uniform(0, 2 * math.pi)))
    xy, cum, lane1, u1, lane2, u2 = raw.finish(wobble)
    plan = AgentPlan(style=style, xy=xy, cum=cum, lane1=lane1, lane2=lane2, u1=u1, u2=u2, s0=0.0)
    if crossing_between is not None:
        waypoint_cum = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(pts, axis=0).T))])
        s_in, s_out = float(waypoint_cum[crossing_between[0]]), float(waypoint_cum[crossing_between[1]])
        plan.ped_crossing = (c, s_in, s_out)
        plan.obstacles.append((rm.n_groups + len(rm.crossings) + c, s_in - 0.3))
        plan.s0 = float(rng.uniform(0.0, max(0.5, s_in - 1.0)))
    else:
        plan.s0 = float(rng.uniform(0.0, 10.0))
    return plan


def _densify(points: np.ndarray) -> np.ndarray:
    cum = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(points, axis=0), axis=1))])
    grid = np.arange(0.0, cum[-1] + 1e-9, DS)
    return np.stack([np.interp(grid, cum, points[:, 0]), np.interp(grid, cum, points[:, 1])], -1)


def _round_corners(points: np.ndarray, window: int = 5) -> np.ndarray:
    """Moving average (2 m at 0.5 m spacing) with fixed ends: walkers round corners."""
    if len(points) <= window:
        return points
    kernel = np.ones(window) / window
    pad = window // 2
    padded = np.concatenate([np.repeat(points[:1], pad, 0), points, np.repeat(points[-1:], pad, 0)])
    return np.stack([np.convolve(padded[:, i], kernel, mode="valid") for i in range(2)], -1)


# ---------------------------------------------------------------------------------------------
# Spawning


def _lane_lengths(rm: RoadMap) -> np.ndarray:
    """Centreline length of every lane ``[L]`` (all lanes have BOUNDARY_POINTS points here)."""
    centre = np.stack([l.centerline for l in rm.lanes])
    return np.hypot(*np.moveaxis(np.diff(centre, axis=1), -1, 0)).sum(1)


def _is_entry(rm: RoadMap, lane_idx: int) -> bool:
    return not rm.lanes[lane_idx].predecessors


def _too_close(rm: RoadMap, lane_len: np.ndarray, plans: list[AgentPlan], lane: int, u: float, gap: float) -> bool:
    """Whether a new agent at arc length ``u`` of ``lane`` starts within ``gap`` of another's start
    (same lane, or across a lane boundary to a successor or predecessor)."""
    successors = rm.lanes[lane].successors
    for other in plans:
        if other.start_lane < 0:
            continue
        if other.start_lane == lane:
            distance = abs(u - other.start_u)
        elif other.start_lane in successors:
            distance = lane_len[lane] - u + other.start_u
        elif lane in rm.lanes[other.start_lane].successors:
            distance = lane_len[other.start_lane] - other.start_u + u
        else:
            continue
        if distance < gap + other.style.length / 2:
            return True
    return False


def _moved_too_close(rm, lane_len, plans, plan: AgentPlan, lane: int, gap: float) -> bool:
    """A route that needed another lane moves the spawn there: check the spacing again."""
    return plan.start_lane != lane and _too_close(rm, lane_len, plans, plan.start_lane, plan.start_u, gap)


def spawn_agents(rng: np.random.Generator, rm: RoadMap, cfg: "SimConfig") -> list[AgentPlan]:
    """Ego first, then queues at red lights, vehicles, cyclists and pedestrians."""
    lane_len = _lane_lengths(rm)
    plans: list[AgentPlan] = []
    road_lanes = [l.idx for l in rm.lanes if not l.is_intersection and l.lane_type == "VEHICLE"]
    bike_lanes = [l.idx for l in rm.lanes if not l.is_intersection and l.lane_type == "BIKE"]
    _spawn_ego(rng, rm, cfg, lane_len, road_lanes, plans)
    _spawn_queues(rng, rm, cfg, lane_len, plans)
    n_vehicles = int(rng.integers(cfg.num_vehicles[0], cfg.num_vehicles[1] + 1))
    weights = np.array([lane_len[i] + (cfg.upstream_m if _is_entry(rm, i) else 0.0) for i in road_lanes])
    tries = 0
    while sum(p.style.kind in (VEHICLE, BUS, MOTO) for p in plans) < n_vehicles and tries < 4 * n_vehicles:
        tries += 1
        lane = road_lanes[int(rng.choice(len(road_lanes), p=weights / weights.sum()))]
        low = -cfg.upstream_m if _is_entry(rm, lane) else 0.0
        u0 = float(rng.uniform(low, lane_len[lane]))
        roll = rng.random()
        kind = BUS if roll < 0.05 else MOTO if roll < 0.07 else VEHICLE
        style = vehicle_style(rng, rm.roads[rm.lanes[lane].road].speed_limit, kind)
        if _too_close(rm, lane_len, plans, lane, u0, style.length / 2 + 6.0):
            continue
        plan = plan_vehicle(rng, rm, lane_len, lane, u0, style, cfg)
        if plan is not None and not _moved_too_close(rm, lane_len, plans, plan, lane, style.length / 2 + 6.0):
            plan.brakes = rng.random() < cfg.periodic_braker_prob
            plans.append(plan)
    n_cyclists = int(rng.integers(cfg.num_cyclists[0], cfg.num_cyclists[1] + 1))
    cyc_lanes = bike_lanes or [i for i in road_lanes if rm.lanes[i].k == 0]
    for _ in range(n_cyclists):
        lane = cyc_lanes[int(rng.integers(len(cyc_lanes)))]
        u0 = float(rng.uniform(-20.0 if _is_entry(rm, lane) else 0.0, lane_len[lane]))
        style = cyclist_style(rng)
        if _too_close(rm, lane_len, plans, lane, u0, 6.0):
            continue
        plan = plan_vehicle(rng, rm, lane_len, lane, u0, style, cfg, is_cyclist=True, allow_lc=False, forward_m=120.0)
        if plan is not None and not _moved_too_close(rm, lane_len, plans, plan, lane, 6.0):
            plans.append(plan)
    n_peds = int(rng.integers(cfg.num_pedestrians[0], cfg.num_pedestrians[1] + 1))
    for _ in range(n_peds):
        plan = plan_pedestrian(rng, rm, pedestrian_style(rng), cross=rng.random() < cfg.ped_cross_prob)
        plan.standing = rng.random() < cfg.ped_standing_prob
        plan.pauses = rng.random() < 0.5
        plans.append(plan)
    return plans


def _spawn_ego(rng, rm: RoadMap, cfg, lane_len, road_lanes, plans) -> None:
    """The ego drives towards the layout's centre: 15-80 m before the intersection, or 30-110 m
    before the middle of a corridor."""
    for _ in range(20):
        if rm.arms:
            road_index, direction = int(rng.choice(rm.arms)), -1
            road = rm.roads[road_index]
            station = float(min(rng.uniform(15.0, 80.0), road.length - 1.0))
        else:
            road_index, direction = 0, int(rng.choice([-1, 1]))
            road = rm.roads[0]
            station = road.length / 2 - direction * float(rng.uniform(30.0, 110.0))
        k = int(rng.integers(road.n_lanes[direction]))
        lane = int(road.seg_lanes[(direction, k)][road.segment_of(np.array([station]))[0]])
        l = rm.lanes[lane]
        u0 = (station - l.a) if direction == 1 else (l.b - station)
        plan = plan_vehicle(rng, rm, lane_len, lane, float(u0), vehicle_style(rng, road.speed_limit), cfg)
        if plan is not None:
            plan.is_ego = True
            plans.append(plan)
            return
    raise RuntimeError("could not place the ego vehicle")  # pragma: no cover - every layout has road lanes


def _spawn_queues(rng, rm: RoadMap, cfg, lane_len, plans) -> None:
    """Vehicles already stopped behind stop lines of approaches that are red at the first step."""
    if not rm.arms:
        return
    red0 = signal_red(rm, np.array([-cfg.warmup_s]))[:, 0]
    for arm in rm.arms:
        road = rm.roads[arm]
        for k in range(road.n_lanes[-1]):
            if rng.random() > cfg.queue_prob:
                continue
            lane = int(road.seg_lanes[(-1, k)][0])
            l = rm.lanes[lane]
            station = STOP_BACK_M + 0.5
            for _ in range(int(rng.integers(1, 5))):
                style = vehicle_style(rng, road.speed_limit)
                station += style.length / 2
                if station > l.b - 1.0:
                    break
                u0 = l.b - station
                if _too_close(rm, lane_len, plans, lane, u0, style.length / 2 + 1.0):
                    break
                plan = plan_vehicle(rng, rm, lane_len, lane, float(u0), style, cfg, allow_lc=False)
                if plan is None or not any(red0[g] for g, _ in plan.obstacles if g < rm.n_groups):
                    break
                if _moved_too_close(rm, lane_len, plans, plan, lane, style.length / 2 + 1.0):
                    break
                plan.queued, plan.v_init = True, 0.0
                plans.append(plan)
                station += style.length / 2 + style.s0 + float(rng.uniform(0.3, 1.5))


# ---------------------------------------------------------------------------------------------
# Stationary objects


@dataclass
class Stationary:
    """Parked vehicles, static objects and parked bicycles: ``xy`` ``[M, 2]``, ``heading`` ``[M]``."""

    xy: np.ndarray
    heading: np.ndarray
    object_type: list[str]


def spawn_stationary(rng: np.random.Generator, rm: RoadMap, cfg: "SimConfig") -> Stationary:
    xy, heading, kinds = [], [], []
    taken: list[tuple[int, int, float]] = []
    parked_roads = [i for i, r in enumerate(rm.roads) if r.parking_width > 0]
    for _ in range(int(rng.integers(cfg.num_parked[0], cfg.num_parked[1] + 1)) if parked_roads else 0):
        r = parked_roads[int(rng.integers(len(parked_roads)))]
        road = rm.roads[r]
        side = int(rng.choice([-1, 1]))
        station = float(rng.uniform(12.0, road.length - 5.0))
        if any(abs(station - rm.crossings[c].station) < 6.0 for c in road.crossings):
            continue
        if any(r == other_road and side == other_side and abs(station - other_station) < 6.5
               for other_road, other_side, other_station in taken):
            continue  # parked cars need their own 6.5 m of curb
        taken.append((r, side, station))
        p, ang = road.points(np.array([station]), road.parking_offset(side))
        xy.append(p[0])
        heading.append(float(ang[0]) + (0.0 if side == 1 else math.pi) + float(rng.normal(0, 0.03)))
        kinds.append("vehicle")
    for _ in range(int(rng.integers(cfg.num_static[0], cfg.num_static[1] + 1))):
        r = int(rng.integers(len(rm.roads)))
        road = rm.roads[r]
        side = int(rng.choice([-1, 1]))
        station = float(rng.uniform(0.0, road.length))
        offset = road.curb_offset(side) - side * float(rng.uniform(0.5, 3.0))
        p, ang = road.points(np.array([station]), offset)
        xy.append(p[0])
        heading.append(float(rng.uniform(-math.pi, math.pi)))
        kinds.append("riderless_bicycle" if rng.random() < 0.3 else "static")
    if not xy:
        return Stationary(np.zeros((0, 2)), np.zeros(0), [])
    return Stationary(np.asarray(xy), np.asarray(heading), kinds)


# ---------------------------------------------------------------------------------------------
# Stacking and simulation


@dataclass
class Agents:
    """All moving agents as flat arrays. N agents, F path points in all (agent i owns points
    ``first[i]..last[i]``), L lanes (+1 dummy for "none"), K obstacle columns, C crosswalks."""

    plans: list[AgentPlan]
    key: np.ndarray  # [F] arc length + i * PATH_KEY_STRIDE: one searchsorted locates every agent
    xy: np.ndarray  # [F, 2]
    tangent: np.ndarray  # [F, 2] unit tangent
    env: np.ndarray  # [F] curvature speed envelope (m/s)
    lanes12: np.ndarray  # [F, 2] primary and secondary lane, L = none
    first: np.ndarray  # [N]
    last: np.ndarray  # [N]
    lane_pack: np.ndarray  # [3, N, L+1]: path station of each lane's arc length 0, and the middle and
    #                        half-width of the lane arc-length range the path covers (NaN = not on it)
    obstacles: np.ndarray  # [N, K] path station, NaN = none
    path_end: np.ndarray  # [N] last usable station
    half_length: np.ndarray
    v0: np.ndarray  # [N, S] desired speed schedule
    a_max: np.ndarray
    b_comf: np.ndarray
    headway: np.ndarray
    s0_jam: np.ndarray
    s_init: np.ndarray
    v_init: np.ndarray
    v_frac: np.ndarray  # [N] initial speed as a fraction of the desired one
    is_ped: np.ndarray  # [N] bool
    ped_in: np.ndarray  # [N] crosswalk entry station (NaN = none)
    ped_out: np.ndarray
    ped_onehot: np.ndarray  # [N, C] bool
    cross_station: np.ndarray  # [N, C] vehicles: station of each crosswalk on the path (NaN = none)
    rows: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.intp))
    rows2: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.intp))
    offset: np.ndarray = field(default_factory=lambda: np.zeros(0))

    lane_table: np.ndarray = field(default_factory=lambda: np.zeros(0))
    rows2_range: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.intp))

    def __post_init__(self) -> None:
        self.rows = np.arange(len(self.s_init))
        self.rows2 = np.tile(self.rows, 2)
        self.rows2_range = np.arange(2 * len(self.s_init))
        self.offset = self.rows * PATH_KEY_STRIDE
        self.lane_table = np.ascontiguousarray(self.lane_pack.transpose(2, 0, 1))  # [L+1, 3, N]: fast row gathers

    def locate(self, s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Flat index of the path point at or before station ``s`` (``[N]`` or ``[N, T]``) and the
        fraction towards the next point."""
        extra = (slice(None),) + (None,) * (s.ndim - 1)
        i = np.searchsorted(self.key, s + self.offset[extra], side="right") - 1
        i = np.minimum(np.maximum(i, self.first[extra]), self.last[extra] - 1)
        k0, k1 = self.key[i], self.key[i + 1]
        return i, np.minimum(np.maximum((s + self.offset[extra] - k0) / np.maximum(k1 - k0, 1e-9), 0.0), 1.0)


PATH_KEY_STRIDE: Final = 1.0e5  # longer than any path (metres)
_ENVELOPE_STRIDE: Final = 1.0e7  # larger than any speed budget (m²/s²): keeps the reverse cummin per agent


def _speed_schedule(rng: np.random.Generator, plans: list[AgentPlan], times: np.ndarray) -> np.ndarray:
    """``[N, S]`` desired speeds: base speed, periodic brakers' slow-downs, pedestrians' pauses."""
    v0 = np.repeat(np.array([p.style.v0 for p in plans])[:, None], len(times), 1)
    for i, plan in enumerate(plans):
        if plan.brakes:  # slows to 30-70 % every 4-8 s for 1.5-3 s (a driver looking for an address...)
            period, depth, length = rng.uniform(4.0, 8.0), rng.uniform(0.3, 0.7), rng.uniform(1.5, 3.0)
            phase = np.mod(times + rng.uniform(0.0, period), period)
            v0[i, phase < length] *= depth
        if plan.standing:
            v0[i] = 0.0
        elif plan.pauses:  # pauses of 1-5 s, on average every 12 s
            t = times[0] + rng.exponential(12.0)
            while t < times[-1]:
                duration = rng.uniform(1.0, 5.0)
                v0[i, (times >= t) & (times < t + duration)] = 0.0
                t += duration + rng.exponential(12.0)
    return v0


def _flat_tangents(xy: np.ndarray, first: np.ndarray, last: np.ndarray) -> np.ndarray:
    """Unit tangents ``[F, 2]``: central differences inside each path, one-sided at its ends."""
    n = len(xy)
    agent = np.repeat(np.arange(len(first)), last - first + 1)
    nxt = np.minimum(np.arange(n) + 1, last[agent])
    prv = np.maximum(np.arange(n) - 1, first[agent])
    tangent = xy[nxt] - xy[prv]
    norm = np.hypot(*tangent.T)
    return np.where(norm[:, None] > 1e-9, tangent / np.maximum(norm, 1e-9)[:, None], np.array([1.0, 0.0]))


def _flat_envelope(cum, tangent, first, last, a_lat, b) -> np.ndarray:
    """Speed envelope ``[F]``: min over points ahead of sqrt(v_curve² + 2·b·distance) (braking at b)."""
    n = len(cum)
    agent = np.repeat(np.arange(len(first)), last - first + 1)
    ang = np.arctan2(tangent[:, 1], tangent[:, 0])
    nxt = np.minimum(np.arange(n) + 2, last[agent])
    prv = np.maximum(np.arange(n) - 2, first[agent])
    turn = np.abs(np.mod(ang[nxt] - ang[prv] + np.pi, 2 * np.pi) - np.pi)
    kappa = turn / np.maximum(cum[nxt] - cum[prv], 1e-6)
    budget = a_lat[agent] / np.maximum(kappa, 1e-4) + 2 * b[agent] * cum
    budget = np.minimum(budget, 1e6) + agent * _ENVELOPE_STRIDE
    ahead = np.minimum.accumulate(budget[::-1])[::-1] - agent * _ENVELOPE_STRIDE
    return np.sqrt(np.maximum(ahead - 2 * b[agent] * cum, 0.0))


def _lane_pack(plans: list[AgentPlan], n_lanes: int, agent: np.ndarray, cum, lane1, u1, lane2, u2) -> np.ndarray:
    """``[3, N, L+1]`` lane tables (see ``Agents.lane_pack``), from the first/last point on each lane."""
    width = n_lanes + 1
    start = np.full(len(plans) * width, np.nan)
    lo, hi = np.full_like(start, np.inf), np.full_like(start, -np.inf)
    for lanes, us in ((lane2, u2), (lane1, u1)):  # primary last: its lane_start wins
        keys = agent * width + lanes
        ids, f = np.unique(keys, return_index=True)
        _, l_rev = np.unique(keys[::-1], return_index=True)
        l = len(keys) - 1 - l_rev
        start[ids] = cum[f] - us[f]
        lo[ids] = np.minimum(lo[ids], cum[f])
        hi[ids] = np.maximum(hi[ids], cum[l])
    start = start.reshape(len(plans), width)
    lo, hi = lo.reshape(start.shape), hi.reshape(start.shape)
    start[:, n_lanes] = np.nan
    with np.errstate(invalid="ignore"):  # lanes off the path: inf - inf, NaN on purpose
        return np.stack([start, (lo + hi) / 2 - start, (hi - lo) / 2])


def stack_agents(rng: np.random.Generator, rm: RoadMap, plans: list[AgentPlan], times: np.ndarray) -> Agents:
    n_lanes, n_cross = len(rm.lanes), len(rm.crossings)
    n_cols = rm.n_groups + 2 * n_cross
    sizes = np.array([len(p.cum) for p in plans])
    last = np.cumsum(sizes) - 1
    first = last - sizes + 1
    agent = np.repeat(np.arange(len(plans)), sizes)
    cum = np.concatenate([p.cum for p in plans])
    xy = np.concatenate([p.xy for p in plans])
    lane1 = np.concatenate([p.lane1 for p in plans])
    lane2 = np.concatenate([p.lane2 for p in plans])
    lane1, lane2 = np.where(lane1 < 0, n_lanes, lane1), np.where(lane2 < 0, n_lanes, lane2)
    u1 = np.concatenate([p.u1 for p in plans])
    u2 = np.concatenate([p.u2 for p in plans])
    tangent = _flat_tangents(xy, first, last)
    a_lat = np.array([p.style.a_lat for p in plans])
    b = np.array([p.style.b_comf for p in plans])
    obstacles = np.full((len(plans), n_cols), np.nan)
    cross_station = np.full((len(plans), n_cross), np.nan)
    ped_in, ped_out = np.full(len(plans), np.nan), np.full(len(plans), np.nan)
    onehot = np.zeros((len(plans), n_cross), dtype=bool)
    for i, p in enumerate(plans):
        for col, s in p.obstacles:
            obstacles[i, col] = s if np.isnan(obstacles[i, col]) else min(obstacles[i, col], s)
            if rm.n_groups <= col < rm.n_groups + n_cross:
                cross_station[i, col - rm.n_groups] = s + 3.0
        if p.ped_crossing is not None:
            c, ped_in[i], ped_out[i] = p.ped_crossing
            onehot[i, c] = True
    return Agents(
        plans=plans, key=cum + agent * PATH_KEY_STRIDE, xy=xy, tangent=tangent,
        env=_flat_envelope(cum, tangent, first, last, a_lat, b), lanes12=np.stack([lane1, lane2], -1),
        first=first, last=last, lane_pack=_lane_pack(plans, n_lanes, agent, cum, lane1, u1, lane2, u2),
        obstacles=obstacles, path_end=cum[last] - 0.5,
        half_length=np.array([p.style.length / 2 for p in plans]),
        v0=_speed_schedule(rng, plans, times), a_max=np.array([p.style.a_max for p in plans]), b_comf=b,
        headway=np.array([p.style.headway for p in plans]), s0_jam=np.array([p.style.s0 for p in plans]),
        s_init=np.array([p.s0 for p in plans]),
        v_init=np.array([p.v_init if p.v_init is not None else -1.0 for p in plans]),
        v_frac=rng.uniform(0.7, 1.0, len(plans)),
        is_ped=np.array([p.style.kind == PED for p in plans]), ped_in=ped_in, ped_out=ped_out,
        ped_onehot=onehot, cross_station=cross_station,
    )


@dataclass
class SimTrace:
    """State at each simulation time ``[S, N]``: station, speed, the acceleration applied until the
    next time, and the gap to the leader (inf = none)."""

    s: np.ndarray
    v: np.ndarray
    a: np.ndarray
    gap: np.ndarray

    def sample(self, sim_times: np.ndarray, times: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Exact states at ``times`` ``[T]`` (within the simulated span) under the ballistic update:
        stations, speeds and gaps, ``[T, N]`` each."""
        k = np.minimum(np.searchsorted(sim_times, times + 1e-9, side="right") - 1, len(sim_times) - 1)
        tau = (times - sim_times[k])[:, None]
        s, v, acc = self.s[k], self.v[k], self.a[k]
        return _ballistic(s, v, acc, tau) + (self.gap[k],)


def _ballistic(s, v, acc, dt):
    """Constant acceleration over ``dt``, stopping (not reversing) when the speed reaches zero."""
    v_new = v + acc * dt
    stops = v_new < 0.0
    s_new = np.where(stops, s - v * v / (2.0 * np.minimum(acc, -1e-9)), s + (v + 0.5 * acc * dt) * dt)
    return s_new, np.maximum(v_new, 0.0)


def _leaders(ag: Agents, s: np.ndarray, idx: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Leader station on each agent's own path ``[N]`` (inf = none) and the leader's index ``[N]``.

    Row c < N of the ``[2N, N]`` search is agent c on its primary lane, c >= N agent c - N on its
    secondary lane (a lane change in progress occupies both); column i is the follower."""
    lanes = ag.lanes12[idx].T.ravel()  # [2N]
    table = ag.lane_table[lanes]  # [2N, 3, N]
    u = np.concatenate((s, s)) - table[ag.rows2_range, 0, ag.rows2]  # arc length of each occupant on its lane
    mapped = table[:, 0, :] + u[:, None]
    ok = (np.abs(u[:, None] - table[:, 1, :]) <= table[:, 2, :]) & (mapped > s)
    mapped = np.where(ok, mapped, np.inf)
    c = np.argmin(mapped, axis=0)
    return mapped[c, ag.rows], c % len(s)


def simulate(ag: Agents, red: np.ndarray, dts: np.ndarray) -> SimTrace:
    """Integrate all agents over ``S = len(dts)`` steps (ballistic update, IDM); ``red`` ``[G, S]``.

    Each step perceives leaders, signals and crosswalks once: the step (0.2 s) acts as a reaction time."""
    n, steps = len(ag.s_init), len(dts)
    n_groups, n_cross = red.shape[0], ag.cross_station.shape[1]
    crossers = bool(ag.ped_onehot.any())
    red_t = np.ascontiguousarray(red.T)
    v0_t = np.ascontiguousarray(ag.v0.T)
    s = ag.s_init.copy()
    out_s, out_v, out_a, out_gap = (np.empty((steps, n)) for _ in range(4))
    active = np.zeros(ag.obstacles.shape[1], dtype=bool)
    half = ag.half_length
    near_lo = -(half + 2.0)[:, None]
    inv_2b_stop = 1.0 / (2.0 * np.where(ag.is_ped, 10.0, B_STOP_MPS2))
    inv_sqrt_ab = 1.0 / (2.0 * np.sqrt(ag.a_max * ag.b_comf))
    free_floor = -1.2 * ag.b_comf
    a_max, headway, s0_jam, env, key, offset = ag.a_max, ag.headway, ag.s0_jam, ag.env, ag.key, ag.offset
    last = ag.last - 1
    v = _initial_speeds(ag, s, red[:, 0])
    for t in range(steps):
        idx = np.minimum(np.searchsorted(key, s + offset, side="right") - 1, last)
        lead_s, j = _leaders(ag, s, idx)
        gap = lead_s - s - half - half[j]
        # obstacles: red signals, occupied crosswalks (vehicles), approaching traffic (pedestrians)
        active[:n_groups] = red_t[t]
        if crossers:
            on = (s >= ag.ped_in) & (s <= ag.ped_out)
            active[n_groups:n_groups + n_cross] = ag.ped_onehot[on].any(0)
            ahead = ag.cross_station - s[:, None]
            near = (ahead > near_lo) & (ahead < np.maximum(10.0, 4.0 * v)[:, None]) & (v > 0.5)[:, None]
            active[n_groups + n_cross:] = near.any(0)
        to_obstacle = ag.obstacles - (s + half)[:, None]
        threshold = np.maximum(v * v * inv_2b_stop - 1.0, -0.5)  # past it, or too close to stop: ignore
        obstacle_gap = np.where(active & (to_obstacle > threshold[:, None]), to_obstacle, np.inf).min(1, initial=np.inf)
        # free-road term, with the curve envelope looked up slightly ahead
        look = np.minimum(np.searchsorted(key, s + ENVELOPE_LOOKAHEAD_S * v + offset, side="right") - 1, last)
        desired = np.minimum(v0_t[t], env[look])
        ratio = v / np.maximum(desired, 1e-3)
        ratio *= ratio
        free = np.where(v < desired, a_max * (1.0 - ratio * ratio),
                        np.maximum(free_floor, (desired - v) * (1.0 / FREE_RELAX_S)))
        # IDM interaction with the leader and with the nearest obstacle (a standing leader)
        vt, vk = v * headway, v * inv_sqrt_ab
        s_star_l = np.maximum(0.0, vt + vk * (v - v[j])) + s0_jam
        s_star_o = vt + vk * v + s0_jam
        inter = np.maximum(s_star_l / np.maximum(gap, 0.1), s_star_o / np.maximum(obstacle_gap, 0.1))
        acc = np.minimum(np.maximum(free - a_max * inter * inter, -B_MAX_MPS2), a_max)
        out_s[t], out_v[t], out_gap[t] = s, v, gap
        dt = dts[t]
        v_new = v + acc * dt
        s_new = s + (v + 0.5 * dt * acc) * dt
        stops = v_new < 0.0
        if stops.any():  # ballistic update: stop, do not reverse
            s_new[stops] = s[stops] - v[stops] ** 2 / (2.0 * acc[stops])
            v_new[stops] = 0.0
        at_end = s_new >= ag.path_end
        if at_end.any():  # pedestrians at the end of their walk stand still
            acc[at_end], s_new[at_end], v_new[at_end] = 0.0, s[at_end], 0.0
        out_a[t] = acc
        s, v = s_new, v_new
    return SimTrace(out_s, out_v, out_a, out_gap)


def _initial_speeds(ag: Agents, s: np.ndarray, red0: np.ndarray) -> np.ndarray:
    """Start at 70-100 % of the curve-limited desired speed, capped so every agent can still keep
    its headway to the leader and stop for a red light (the warm-up settles the rest)."""
    idx, _ = ag.locate(s)
    base = np.minimum(ag.v0[:, 0], ag.env[idx]) * ag.v_frac
    lead_s, j = _leaders(ag, s, idx)
    gap = lead_s - s - ag.half_length - ag.half_length[j]
    base = np.minimum(base, np.maximum(gap - ag.s0_jam, 0.0) / ag.headway)
    signal = ag.obstacles[:, : len(red0)]
    to_stop = np.where(red0[None, :], signal - s[:, None] - ag.half_length[:, None], np.inf)
    to_stop = np.where(to_stop > 0, to_stop, np.inf).min(1, initial=np.inf)
    base = np.minimum(base, np.sqrt(2.0 * ag.b_comf * np.maximum(to_stop - ag.s0_jam, 0.0)))
    return np.where(ag.v_init >= 0, ag.v_init, np.where(ag.is_ped, ag.v0[:, 0], base))
