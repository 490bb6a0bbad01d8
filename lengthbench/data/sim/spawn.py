"""Who is in a built-in scene at the start: the ego, queues at red lights, traffic, walkers, parked objects.

The ego drives towards the layout's centre. Approaches that are red at the first simulated
step may hold a queue of stopped cars; then vehicles (cars, buses, motorcycles), cyclists and
pedestrians are placed with some spacing, vehicles also upstream of the entry lanes so they
drive in during the scene, never past the stop line of a signal on their route. Some drivers slow
down irregularly (``config.slowdown_prob``; ``cues``). Parked cars, static objects and riderless
bicycles stand still.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from lengthbench.data.sim.config import (
    CYCLIST_BEYOND_MAP_M,
    CYCLIST_UPSTREAM_M,
    EGO_ATTEMPTS,
    PARKED_CROSSING_GAP_M,
    PARKED_CURB_M,
    PARKED_FROM_M,
    PARKED_HEADING_NOISE_RAD,
    QUEUE_EXTRA_GAP_M,
    QUEUE_SPACING_M,
    QUEUE_STOP_GAP_M,
    SPAWN_GAP_M,
    SPAWN_TRIES_PER_VEHICLE,
    STATIC_CURB_M,
    STOP_BACK_M,
    SimConfig,
    draw_count,
)
from lengthbench.data.sim.paths import AgentPlan
from lengthbench.data.sim.roads import RoadMap, signal_red
from lengthbench.data.sim.routes import plan_pedestrian, plan_vehicle
from lengthbench.data.sim.styles import AgentKind, cyclist_style, pedestrian_style, vehicle_style

__all__ = ["spawn_agents", "Stationary", "spawn_stationary"]

_MOTOR_VEHICLES = (AgentKind.VEHICLE, AgentKind.BUS, AgentKind.MOTORCYCLIST)


def _lane_lengths(road_map: RoadMap) -> np.ndarray:
    """Centreline length of every lane ``[L]`` (all lanes have BOUNDARY_POINTS points here)."""
    centre = np.stack([lane.centerline for lane in road_map.lanes])
    return np.hypot(*np.moveaxis(np.diff(centre, axis=1), -1, 0)).sum(1)


def _is_entry(road_map: RoadMap, lane_idx: int) -> bool:
    return not road_map.lanes[lane_idx].predecessors


def _too_close(road_map: RoadMap, lane_len: np.ndarray, plans: list[AgentPlan], lane: int, along: float,
               gap: float) -> bool:
    """Whether a new agent at arc length ``along`` of ``lane`` starts within ``gap`` of another's start
    (same lane, or across a lane boundary to a successor or predecessor)."""
    successors = road_map.lanes[lane].successors
    for other in plans:
        if other.start_lane < 0:
            continue
        if other.start_lane == lane:
            distance = abs(along - other.start_u)
        elif other.start_lane in successors:
            distance = lane_len[lane] - along + other.start_u
        elif lane in road_map.lanes[other.start_lane].successors:
            distance = lane_len[other.start_lane] - other.start_u + along
        else:
            continue
        if distance < gap + other.style.length / 2:
            return True
    return False


def _past_stop_line(plan: AgentPlan) -> bool:
    """Whether the agent would start with its front past a signal's stop line on its route (it
    would be committed to drive on, red or not: agents start before their stop lines). Measured on
    the unshifted route, so no mechanism switch changes who is spawned."""
    return plan.s0 + plan.style.length / 2 > plan.first_stop_line


def _moved_too_close(road_map, lane_len, plans, plan: AgentPlan, lane: int, gap: float) -> bool:
    """A route that needed another lane moves the spawn there: check the spacing again."""
    return plan.start_lane != lane and _too_close(road_map, lane_len, plans, plan.start_lane, plan.start_u, gap)


def spawn_agents(rng: np.random.Generator, road_map: RoadMap, config: SimConfig) -> list[AgentPlan]:
    """Ego first, then queues at red lights, vehicles, cyclists and pedestrians."""
    lane_len = _lane_lengths(road_map)
    plans: list[AgentPlan] = []
    road_lanes = [lane.idx for lane in road_map.lanes if not lane.is_intersection and lane.lane_type == "VEHICLE"]
    bike_lanes = [lane.idx for lane in road_map.lanes if not lane.is_intersection and lane.lane_type == "BIKE"]
    _spawn_ego(rng, road_map, config, lane_len, plans)
    _spawn_queues(rng, road_map, config, lane_len, plans)
    _spawn_vehicles(rng, road_map, config, lane_len, road_lanes, plans)
    cyclist_lanes = bike_lanes or [i for i in road_lanes if road_map.lanes[i].rank == 0]
    for _ in range(draw_count(rng, config.num_cyclists)):
        lane = cyclist_lanes[int(rng.integers(len(cyclist_lanes)))]
        u0 = float(rng.uniform(-CYCLIST_UPSTREAM_M if _is_entry(road_map, lane) else 0.0, lane_len[lane]))
        style = cyclist_style(rng)
        if _too_close(road_map, lane_len, plans, lane, u0, SPAWN_GAP_M):
            continue
        plan = plan_vehicle(rng, road_map, lane_len, lane, u0, style, config, is_cyclist=True, allow_lc=False,
                            forward_m=CYCLIST_BEYOND_MAP_M)
        if (plan is not None and not _moved_too_close(road_map, lane_len, plans, plan, lane, SPAWN_GAP_M)
                and not _past_stop_line(plan)):
            plans.append(plan)
    for _ in range(draw_count(rng, config.num_pedestrians)):
        plan = plan_pedestrian(rng, road_map, pedestrian_style(rng), cross=rng.random() < config.ped_cross_prob)
        plan.standing = rng.random() < config.ped_standing_prob
        plan.pauses = rng.random() < config.ped_pause_prob
        plans.append(plan)
    return plans


def _spawn_vehicles(rng, road_map: RoadMap, config: SimConfig, lane_len, road_lanes, plans) -> None:
    """Cars, buses and motorcycles on road lanes (and upstream of entry lanes) until the drawn count."""
    target = draw_count(rng, config.num_vehicles)
    weights = np.array([lane_len[i] + (config.upstream_m if _is_entry(road_map, i) else 0.0) for i in road_lanes])
    tries = 0
    while (sum(plan.style.kind in _MOTOR_VEHICLES for plan in plans) < target
           and tries < SPAWN_TRIES_PER_VEHICLE * target):
        tries += 1
        lane = road_lanes[int(rng.choice(len(road_lanes), p=weights / weights.sum()))]
        low = -config.upstream_m if _is_entry(road_map, lane) else 0.0
        u0 = float(rng.uniform(low, lane_len[lane]))
        roll = rng.random()
        kind = (AgentKind.BUS if roll < config.bus_prob
                else AgentKind.MOTORCYCLIST if roll < config.bus_prob + config.motorcycle_prob else AgentKind.VEHICLE)
        style = vehicle_style(rng, road_map.roads[road_map.lanes[lane].road].speed_limit, config, kind)
        gap = style.length / 2 + SPAWN_GAP_M
        if _too_close(road_map, lane_len, plans, lane, u0, gap):
            continue
        plan = plan_vehicle(rng, road_map, lane_len, lane, u0, style, config)
        if (plan is not None and not _moved_too_close(road_map, lane_len, plans, plan, lane, gap)
                and not _past_stop_line(plan)):
            plan.slows_down = rng.random() < config.slowdown_prob
            plans.append(plan)


def _spawn_ego(rng, road_map: RoadMap, config: SimConfig, lane_len, plans) -> None:
    """The ego drives towards the layout's centre: 15-80 m before the intersection, or 30-110 m
    before the middle of a corridor."""
    for _ in range(EGO_ATTEMPTS):
        if road_map.arms:
            road_index, direction = int(rng.choice(road_map.arms)), -1
            road = road_map.roads[road_index]
            station = float(min(rng.uniform(*config.ego_approach_m), road.length - 1.0))
        else:
            road_index, direction = 0, int(rng.choice([-1, 1]))
            road = road_map.roads[0]
            station = road.length / 2 - direction * float(rng.uniform(*config.ego_corridor_m))
        rank = int(rng.integers(road.n_lanes[direction]))
        lane = int(road.seg_lanes[(direction, rank)][road.segment_of(np.array([station]))[0]])
        segment = road_map.lanes[lane]
        u0 = (station - segment.start) if direction == 1 else (segment.end - station)
        plan = plan_vehicle(rng, road_map, lane_len, lane, float(u0), vehicle_style(rng, road.speed_limit, config),
                            config)
        if plan is not None:
            plan.is_ego = True
            plans.append(plan)
            return
    raise RuntimeError("could not place the ego vehicle")  # pragma: no cover - every layout has road lanes


def _spawn_queues(rng, road_map: RoadMap, config: SimConfig, lane_len, plans) -> None:
    """Vehicles already stopped behind stop lines of approaches that are red at the first step."""
    if not road_map.arms:
        return
    red0 = signal_red(road_map, np.array([-config.warmup_s]))[:, 0]
    for arm in road_map.arms:
        road = road_map.roads[arm]
        for rank in range(road.n_lanes[-1]):
            if rng.random() > config.queue_prob:
                continue
            lane = int(road.seg_lanes[(-1, rank)][0])
            segment = road_map.lanes[lane]
            station = STOP_BACK_M + QUEUE_STOP_GAP_M
            for _ in range(draw_count(rng, config.queue_length)):
                style = vehicle_style(rng, road.speed_limit, config)
                station += style.length / 2
                if station > segment.end - 1.0:
                    break
                u0 = segment.end - station
                gap = style.length / 2 + QUEUE_SPACING_M
                if _too_close(road_map, lane_len, plans, lane, u0, gap):
                    break
                plan = plan_vehicle(rng, road_map, lane_len, lane, float(u0), style, config, allow_lc=False)
                if plan is None or not any(red0[group] for group, _ in plan.obstacles if group < road_map.n_groups):
                    break
                if _moved_too_close(road_map, lane_len, plans, plan, lane, gap):
                    break
                plan.queued, plan.v_init = True, 0.0
                plans.append(plan)
                station += style.length / 2 + style.s0 + float(rng.uniform(*QUEUE_EXTRA_GAP_M))


# ---------------------------------------------------------------------------------------------
# Stationary objects


@dataclass
class Stationary:
    """Parked vehicles, static objects and parked bicycles: ``xy`` ``[M, 2]``, ``heading`` ``[M]``."""

    xy: np.ndarray
    heading: np.ndarray
    object_type: list[str]


def spawn_stationary(rng: np.random.Generator, road_map: RoadMap, config: SimConfig) -> Stationary:
    xy, heading, kinds = [], [], []
    taken: list[tuple[int, int, float]] = []
    parked_roads = [i for i, road in enumerate(road_map.roads) if road.parking_width > 0]
    for _ in range(draw_count(rng, config.num_parked) if parked_roads else 0):
        road_index = parked_roads[int(rng.integers(len(parked_roads)))]
        road = road_map.roads[road_index]
        side = int(rng.choice([-1, 1]))
        station = float(rng.uniform(PARKED_FROM_M[0], road.length - PARKED_FROM_M[1]))
        if any(abs(station - road_map.crossings[c].station) < PARKED_CROSSING_GAP_M for c in road.crossings):
            continue
        if any(road_index == other_road and side == other_side and abs(station - other_station) < PARKED_CURB_M
               for other_road, other_side, other_station in taken):
            continue  # parked cars need their own stretch of curb
        taken.append((road_index, side, station))
        point, angle = road.points(np.array([station]), road.parking_offset(side))
        xy.append(point[0])
        facing = float(angle[0]) + (0.0 if side == 1 else math.pi)
        heading.append(facing + float(rng.normal(0, PARKED_HEADING_NOISE_RAD)))
        kinds.append("vehicle")
    for _ in range(draw_count(rng, config.num_static)):
        road = road_map.roads[int(rng.integers(len(road_map.roads)))]
        side = int(rng.choice([-1, 1]))
        station = float(rng.uniform(0.0, road.length))
        offset = road.curb_offset(side) - side * float(rng.uniform(*STATIC_CURB_M))
        point, _ = road.points(np.array([station]), offset)
        xy.append(point[0])
        heading.append(float(rng.uniform(-math.pi, math.pi)))
        kinds.append("riderless_bicycle" if rng.random() < config.riderless_bicycle_prob else "static")
    if not xy:
        return Stationary(np.zeros((0, 2)), np.zeros(0), [])
    return Stationary(np.asarray(xy), np.asarray(heading), kinds)
