"""Routes of the built-in scenes' agents: vehicle and cyclist routes through the lane graph, walks.

A vehicle's route runs from its spawn lane (or upstream of an entry lane) to beyond the map:
along its road, through one intersection connector (its turn drawn from ``config.turn_weights``
over the turns its lane allows), and on along the exit road. A turn that needs another lane gets
a mandatory lane change on the approach when there is room, else the vehicle starts in that
lane; some vehicles also plan a discretionary change. Preparing a turn or a needed lane change
(``cues``) moves the driver inside its lane and caps its speed along the path. Pedestrians walk
along a sidewalk, or towards a crosswalk, across it and on along the other side.
"""

from __future__ import annotations

import math
from typing import Optional

import numpy as np

from lengthbench.data.sim.config import (
    AFTER_TURN_LC_M,
    CORNER_WINDOW,
    CROSSWALK_STOP_M,
    LATERAL_BIAS_M,
    LATERAL_BIAS_MAX_M,
    LATERAL_SWAY_M,
    LC_DURATION_S,
    LC_EARLY_S,
    LC_END_MARGIN_M,
    LC_LATE_S,
    LC_LENGTH_M,
    LC_MIN_ROOM_SHARE,
    LC_PREP_DECEL_MPS2,
    LC_UNDERWAY_SHARE,
    MIDBLOCK_STOP_M,
    PATH_BACK_M,
    PATH_STEP_M,
    PED_APPROACH_M,
    PED_CURB_WAIT_M,
    PED_EXIT_M,
    PED_START_M,
    PED_SWAY_M,
    PED_SWAY_WAVELENGTH_M,
    PED_TAIL_M,
    PED_WALK_M,
    ROUTE_BEYOND_MAP_M,
    SIDEWALK_OFFSET_M,
    STOP_BACK_M,
    SWAY_WAVELENGTH_M,
    TURNS,
    SimConfig,
)
from lengthbench.data.sim.cues import SpeedCap, lane_change_preparation, turn_approach, turn_speed
from lengthbench.data.sim.paths import AgentPlan, Leg, RawPath, add_extension, add_road_leg
from lengthbench.data.sim.roads import RoadMap
from lengthbench.data.sim.styles import Style

__all__ = ["plan_vehicle", "plan_pedestrian"]

_SIDEWALK_WAYPOINTS = 8  # a sidewalk walk follows the curb through 8 waypoints (then rounded)


# ---------------------------------------------------------------------------------------------
# Vehicles and cyclists


def _turns_from(road_map: RoadMap, arm: int) -> dict[str, list[int]]:
    turns: dict[str, list[int]] = {}
    for (entry, rank, turn), _ in road_map.connectors.items():
        if entry == arm and rank >= 0:
            turns.setdefault(turn, []).append(rank)
    return turns


def _choose_turn(rng: np.random.Generator, config: SimConfig, turns: dict[str, list[int]]) -> str:
    weights = dict(zip(TURNS, config.turn_weights, strict=True))
    names = sorted(turns)
    chances = np.array([weights[turn] for turn in names])
    if chances.sum() <= 0:  # the lane allows only turns weighted 0: take one of them
        chances = np.ones(len(names))
    return names[int(rng.choice(len(names), p=chances / chances.sum()))]


def plan_vehicle(rng: np.random.Generator, road_map: RoadMap, lane_len: np.ndarray, start_lane: int, u0: float,
                 style: Style, config: SimConfig, is_cyclist: bool = False, turn: Optional[str] = None,
                 allow_lc: bool = True, forward_m: float = ROUTE_BEYOND_MAP_M) -> Optional[AgentPlan]:
    """Route from ``start_lane`` (arc length ``u0``, negative = upstream of an entry lane) to beyond the map."""
    lane = road_map.lanes[start_lane]
    road = road_map.roads[lane.road]
    direction, rank = lane.direction, lane.rank
    st_from = lane.start if direction == 1 else lane.end
    st_end = road.length if direction == 1 else 0.0
    legs: list[Leg] = [Leg(lane.road, direction, rank, st_from, st_end)]
    connector: Optional[int] = None
    chosen = "NONE"
    reaches_intersection = direction == -1 and not road.open_start
    pos0 = max(u0, 0.0)  # metres of travel on the first leg at spawn
    if reaches_intersection:
        if is_cyclist:
            options = {t: [r] for (arm, r, t) in road_map.connectors if arm == lane.road and r == rank}
            if rank >= 0:
                options = {t: ranks for t, ranks in options.items() if t in ("STRAIGHT", "RIGHT")}
            if not options:
                return None
            chosen = turn or _choose_turn(rng, config, options)
            if chosen not in options:
                return None
        else:
            options = _turns_from(road_map, lane.road)
            chosen = turn if turn in options else _choose_turn(rng, config, options)
            valid_ranks = sorted(options[chosen])
            if rank not in valid_ranks:
                target = min(valid_ranks, key=lambda r: abs(r - rank))
                room = legs[0].length - STOP_BACK_M - LC_END_MARGIN_M
                blend = _blend_length(rng, style)
                if (allow_lc and abs(target - rank) == 1 and rng.random() < config.mandatory_lc_prob
                        and room - pos0 > blend * LC_MIN_ROOM_SHARE):
                    lo = max(0.0, pos0 - LC_UNDERWAY_SHARE * blend)  # may already be under way at spawn
                    start = float(np.clip(rng.uniform(lo, max(lo, room - blend)), 0.0, max(0.0, room - blend)))
                    legs[0].target_rank, legs[0].blend, legs[0].needed = target, (start, start + blend), True
                    allow_lc = False
                else:  # start in a lane that allows the turn
                    moved = int(road.seg_lanes[(direction, target)][road.segment_of(np.array([lane.start + 1e-3]))[0]])
                    return plan_vehicle(rng, road_map, lane_len, moved, u0, style, config, is_cyclist, chosen,
                                        allow_lc, forward_m)
    # a discretionary lane change on a multi-lane leg (not the cyclists'): on the approach (it must
    # keep a lane that allows the turn, so it is decided before the connector) or after the turn
    discretionary = allow_lc and not is_cyclist and rng.random() < config.discretionary_lc_prob
    if discretionary and legs[0].blend is None and rng.random() < config.approach_lc_prob:
        discretionary = not _discretionary_lc(rng, road_map, legs[0], pos0, style, chosen)
    legs_after: list[Leg] = []
    if reaches_intersection:
        final_rank = legs[0].target_rank if legs[0].target_rank is not None else legs[0].rank
        connector = road_map.connectors[(lane.road, final_rank, chosen)]
        connector_lane = road_map.lanes[connector]
        legs_after = [Leg(connector_lane.exit_road, 1, connector_lane.exit_rank, 0.0,
                          road_map.roads[connector_lane.exit_road].length)]
        if discretionary and legs[0].blend is None:
            _discretionary_lc(rng, road_map, legs_after[0], AFTER_TURN_LC_M, style, "NONE")
    elif discretionary and legs[0].blend is None:
        _discretionary_lc(rng, road_map, legs[0], pos0, style, "NONE")
    return _build_vehicle_path(rng, road_map, lane_len, legs, connector, legs_after, u0, style, chosen, forward_m,
                               config)


def _blend_length(rng: np.random.Generator, style: Style) -> float:
    return float(np.clip(style.v0 * rng.uniform(*LC_DURATION_S), *LC_LENGTH_M))


def _discretionary_lc(rng, road_map: RoadMap, leg: Leg, earliest: float, style: Style, turn: str) -> bool:
    """Plan a change to a neighbour lane on ``leg`` starting -1..10 s of travel after ``earliest``
    metres; with a ``turn`` ahead, only to a lane that still allows it. Returns whether it fits."""
    count = road_map.roads[leg.road].n_lanes[leg.direction]
    options = [r for r in (leg.rank - 1, leg.rank + 1) if 0 <= r < count]
    if turn != "NONE":
        allowed = set(_turns_from(road_map, leg.road).get(turn, []))
        options = [r for r in options if r in allowed]
    if not options or leg.rank < 0:
        return False
    blend = _blend_length(rng, style)
    latest = leg.length - blend - (STOP_BACK_M + LC_END_MARGIN_M if turn != "NONE" else LC_END_MARGIN_M)
    lo = max(earliest - style.v0 * LC_EARLY_S, 0.0)
    hi = min(latest, earliest + style.v0 * LC_LATE_S)
    if hi <= lo:
        return False
    start = float(rng.uniform(lo, hi))
    leg.target_rank, leg.blend = int(rng.choice(options)), (start, start + blend)
    return True


def _build_vehicle_path(rng, road_map: RoadMap, lane_len, legs, connector, legs_after, u0, style: Style, turn: str,
                        forward_m: float, config: SimConfig) -> AgentPlan:
    raw = RawPath()
    road0 = road_map.roads[legs[0].road]
    first_lane = road_map.lanes[int(road0.seg_lanes[(legs[0].direction, legs[0].rank)][
        road0.segment_of(np.array([legs[0].st_from + legs[0].direction * 1e-3]))[0]])]
    back = max(0.0, -u0) + PATH_BACK_M
    heading0 = math.atan2(*(first_lane.centerline[1] - first_lane.centerline[0])[::-1])
    add_extension(raw, first_lane.centerline[0], heading0, back, first_lane.idx, 0.0, backwards=True)
    crossings: list[tuple[int, int]] = []
    blend_marks: list[tuple[int, Leg]] = []
    stop_index = None
    connector_lane = road_map.lanes[connector] if connector is not None else None
    road_legs = [(leg, False) for leg in legs] + [(leg, True) for leg in legs_after]
    for leg, after_connector in road_legs:
        if after_connector and stop_index is None:
            stop_index = raw.count - 1  # the intersection edge; the stop line is STOP_BACK_M before it
            dense = connector_lane.dense
            raw.add(dense, connector, np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(dense, axis=0).T))]))
        first = add_road_leg(raw, road_map, leg, lane_len, crossings)
        if leg.blend is not None:
            blend_marks.append((first, leg))
    end, prev, last_lane, last_u = raw.last_point()
    add_extension(raw, end, math.atan2(end[1] - prev[1], end[0] - prev[0]), forward_m, last_lane, last_u,
                  backwards=False)
    wobble = (float(np.clip(rng.normal(0, LATERAL_BIAS_M), -LATERAL_BIAS_MAX_M, LATERAL_BIAS_MAX_M)),
              float(rng.uniform(*LATERAL_SWAY_M)), float(rng.uniform(*SWAY_WAVELENGTH_M)),
              float(rng.uniform(0, 2 * math.pi)))
    # the cues (config.MECHANISMS): preparing a turn and a needed lane change
    habits, connector_m = style.habits, 0.0
    turn_prep = None
    if stop_index is not None:
        connector_m = float(np.hypot(*np.diff(connector_lane.dense, axis=0).T).sum())
        turn_prep = turn_approach(habits, style.v0, turn, stop_index, connector_m, config)
    lc_preps = [(first, leg, lane_change_preparation(habits, style.v0, first, leg.blend,
                                                     float(np.sign(leg.target_rank - leg.rank)), config))
                for first, leg in blend_marks if leg.needed]
    shifts = tuple(shift for shift in [turn_prep] + [lc[0] for _, _, lc in lc_preps if lc is not None]
                   if shift is not None)
    xy, cum, lane1, u1, lane2, u2 = raw.finish(wobble, shifts)
    plan = AgentPlan(style=style, xy=xy, cum=cum, lane1=lane1, lane2=lane2, u1=u1, u2=u2, s0=back + u0,
                     start_lane=first_lane.idx, start_u=u0, turn=turn)
    for first, leg in blend_marks:
        plan.lane_change = (float(cum[first] + leg.blend[0]), float(cum[first] + leg.blend[1]))
        plan.lane_change_needed = leg.needed
    for first, leg, prep in lc_preps:  # slow down by lc_prep_slower while looking for the gap
        if prep is not None:
            begin, move = float(cum[first] + leg.blend[0]) - prep[1], float(cum[first] + leg.blend[0])
            target = style.v0 * (1.0 - habits.lc_prep_slower)
            full = min(begin + (style.v0**2 - target**2) / (2 * LC_PREP_DECEL_MPS2), move)
            plan.speed_caps.append(SpeedCap(start=begin, full=full, end=move + (leg.blend[1] - leg.blend[0]) / 2,
                                            speed=target, decel=LC_PREP_DECEL_MPS2))
    if stop_index is not None:
        plan.turn_edge = float(cum[stop_index])
        if turn_prep is not None:  # the turning speed, held through the turn (reached in dynamics)
            plan.speed_caps.append(SpeedCap(start=plan.turn_edge, full=plan.turn_edge, end=plan.turn_edge + connector_m,
                                            speed=turn_speed(habits, turn), decel=0.0))
    if stop_index is not None and connector_lane.group >= 0:
        plan.obstacles.append((connector_lane.group, float(cum[stop_index]) - STOP_BACK_M))
        plan.first_stop_line = float(raw.base_cum[stop_index]) - STOP_BACK_M
    for crossing, index in crossings:
        plan.obstacles.append((road_map.n_groups + crossing, float(cum[index]) - CROSSWALK_STOP_M))
        if road_map.crossings[crossing].group >= 0:  # a mid-block signal: its stop line is before the crosswalk
            plan.obstacles.append((road_map.crossings[crossing].group, float(cum[index]) - MIDBLOCK_STOP_M))
            plan.first_stop_line = min(plan.first_stop_line, float(raw.base_cum[index]) - MIDBLOCK_STOP_M)
    return plan


# ---------------------------------------------------------------------------------------------
# Pedestrians


def _sidewalk_points(road_map: RoadMap, road_index: int, stations: np.ndarray, sides: np.ndarray) -> np.ndarray:
    """Sidewalk centre points ``[n, 2]`` at ``stations`` on ``sides`` (+1 = right of the reference line)."""
    road = road_map.roads[road_index]
    offsets = np.where(sides > 0, road.curb_offset(1) - SIDEWALK_OFFSET_M, road.curb_offset(-1) + SIDEWALK_OFFSET_M)
    return road.points(np.asarray(stations, dtype=np.float64), offsets)[0]


def plan_pedestrian(rng: np.random.Generator, road_map: RoadMap, style: Style, cross: bool) -> AgentPlan:
    """A walk along a sidewalk, or a walk that crosses a crosswalk and continues on the other side."""
    if cross and road_map.crossings:
        crossing_index = int(rng.integers(len(road_map.crossings)))
        crossing = road_map.crossings[crossing_index]
        road_index, station = crossing.road, crossing.station
        side = int(rng.choice([-1, 1]))  # start on the right (+1 dir curb) or left sidewalk
        road = road_map.roads[road_index]
        approach = float(rng.uniform(*PED_APPROACH_M))
        toward = float(rng.choice([-1.0, 1.0])) if road.open_start else 1.0
        s_start = float(np.clip(station + toward * approach, 0.0, road.length))
        s_exit = float(np.clip(station - toward * rng.uniform(*PED_EXIT_M), 0.0, road.length)) if road.open_start \
            else float(station + rng.uniform(*PED_EXIT_M))
        curb_a = crossing.ends[0] if side == 1 else crossing.ends[1]
        curb_b = crossing.ends[1] if side == 1 else crossing.ends[0]
        walk = _sidewalk_points(road_map, road_index, np.array([s_start, station, station, s_exit]),
                                np.array([side, side, -side, -side]))
        waypoints = [walk[0], walk[1], curb_a, curb_b, walk[2], walk[3]]
        crossing_between = (2, 3)
    else:
        road_index = int(rng.integers(len(road_map.roads)))
        road = road_map.roads[road_index]
        side = int(rng.choice([-1, 1]))
        s_a = float(rng.uniform(0.0, road.length))
        length = float(rng.uniform(*PED_WALK_M))
        direction = float(rng.choice([-1.0, 1.0]))
        s_b = float(np.clip(s_a + direction * length, 0.0, road.length))
        stations = np.linspace(s_a, s_b, _SIDEWALK_WAYPOINTS)
        waypoints = list(_sidewalk_points(road_map, road_index, stations, np.full(_SIDEWALK_WAYPOINTS, side)))
        crossing_between = None
        crossing_index = -1
    pts = np.asarray(waypoints)
    # extend the last leg so the walk never ends inside the scenario
    tail = pts[-1] - pts[-2]
    tail = tail / max(np.linalg.norm(tail), 1e-9)
    pts = np.concatenate([pts, pts[-1:] + PED_TAIL_M * tail[None]])
    raw = RawPath()
    raw.add(_round_corners(_densify(pts)), -1, 0.0)
    wobble = (0.0, float(rng.uniform(*PED_SWAY_M)), float(rng.uniform(*PED_SWAY_WAVELENGTH_M)),
              float(rng.uniform(0, 2 * math.pi)))
    xy, cum, lane1, u1, lane2, u2 = raw.finish(wobble)
    plan = AgentPlan(style=style, xy=xy, cum=cum, lane1=lane1, lane2=lane2, u1=u1, u2=u2, s0=0.0)
    if crossing_between is not None:
        waypoint_cum = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(pts, axis=0).T))])
        s_in, s_out = float(waypoint_cum[crossing_between[0]]), float(waypoint_cum[crossing_between[1]])
        plan.ped_crossing = (crossing_index, s_in, s_out)
        plan.obstacles.append((road_map.n_groups + len(road_map.crossings) + crossing_index, s_in - PED_CURB_WAIT_M))
        plan.s0 = float(rng.uniform(0.0, max(0.5, s_in - 1.0)))  # at least 1 m before the curb, when there is room
    else:
        plan.s0 = float(rng.uniform(0.0, PED_START_M))
    return plan


def _densify(points: np.ndarray) -> np.ndarray:
    cum = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(points, axis=0), axis=1))])
    grid = np.arange(0.0, cum[-1] + 1e-9, PATH_STEP_M)
    return np.stack([np.interp(grid, cum, points[:, 0]), np.interp(grid, cum, points[:, 1])], -1)


def _round_corners(points: np.ndarray, window: int = CORNER_WINDOW) -> np.ndarray:
    """Moving average (2 m at 0.5 m spacing) with fixed ends: walkers round corners."""
    if len(points) <= window:
        return points
    kernel = np.ones(window) / window
    pad = window // 2
    padded = np.concatenate([np.repeat(points[:1], pad, 0), points, np.repeat(points[-1:], pad, 0)])
    return np.stack([np.convolve(padded[:, axis], kernel, mode="valid") for axis in range(2)], -1)
