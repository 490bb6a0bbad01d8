"""How a built-in scene is observed: tracker noise, visibility, track categories, ids, the city frame.

Noise is what a tracker leaves after smoothing: AR(1) position noise of 1-3 cm and heading noise
of 0.01-0.02 rad per agent (twice that for pedestrians and cyclists), and a velocity column that
is the simulator's own velocity at each step plus AR(1) noise (``measured_velocity``), never a
difference of positions, so no step's value uses another step. Tracks are visible within the
ego's sensor range, some with dropouts, some cut at a random start or end (never the ego's or
the focal agent's). The scene is then rotated uniformly and translated by
``config.city_offset_m`` into city coordinates, and given dataset-style ids and timestamps.
"""

from __future__ import annotations

import math
import uuid
from typing import Callable

import numpy as np

from lengthbench.data.scene import DrivableArea, LaneSegment, PedestrianCrossing, Scene, Track, TrackCategory
from lengthbench.data.sim.config import (
    AV1_EGO_ID,
    AV1_MAP_IDS,
    AV1_SCENARIO_IDS,
    AV2_EGO_ID,
    AV2_MAP_IDS,
    CUT_AT_START_P,
    LANE_ID_RANGE,
    START_TIME_S,
    TRACK_ID_RANGE,
    TRACK_ID_SPREAD,
    VRU_HEADING_NOISE_FACTOR,
    SimConfig,
    draw_count,
)
from lengthbench.data.sim.focal import in_range
from lengthbench.data.sim.roads import RoadMap, midpoint_line
from lengthbench.data.sim.spawn import Stationary
from lengthbench.data.sim.stacking import Agents
from lengthbench.data.sim.styles import KIND_NAMES

__all__ = ["ar1_noise", "measured_velocity", "observe_scene"]

ToCity = Callable[[np.ndarray], np.ndarray]


def ar1_noise(rng: np.random.Generator, rows: int, steps: int, dims: int, rho: float, sigma: np.ndarray) -> np.ndarray:
    """Stationary AR(1) noise ``[rows, steps, dims]`` with per-row std ``sigma`` ``[rows]``."""
    eps = rng.standard_normal((steps, rows, dims))
    out = np.empty_like(eps)
    out[0] = eps[0]
    scale = math.sqrt(1.0 - rho * rho)
    for t in range(1, steps):
        out[t] = rho * out[t - 1] + scale * eps[t]
    return np.moveaxis(out, 0, 1) * sigma[:, None, None]


def measured_velocity(rng, config: SimConfig, speed: np.ndarray, heading: np.ndarray, moving: int) -> np.ndarray:
    """What a tracker reports per step: the true velocity (speed ``[T, N]`` of the ``moving`` agents
    along their path heading ``[M, T]``; stationary objects 0) plus AR(1) noise; ``[M, T, 2]``.

    Each step's value comes from the simulator's state at that step only, never from positions of
    other steps (a central difference of positions would leak the next step into the last
    observed one)."""
    rows, steps = heading.shape
    true_speed = np.zeros((rows, steps))
    true_speed[:moving] = speed.T
    true_velocity = true_speed[..., None] * np.stack([np.cos(heading), np.sin(heading)], axis=-1)
    sigma = rng.uniform(*config.vel_noise_mps, rows)
    return true_velocity + ar1_noise(rng, rows, steps, 2, config.vel_noise_rho, sigma)


def _visibility(rng, config: SimConfig, visible: np.ndarray, keep_full: np.ndarray) -> np.ndarray:
    """``[M, T]`` valid: in range, minus dropouts and late starts / early ends (not for ``keep_full``)."""
    valid = visible.copy()
    rows, steps = valid.shape
    for i in range(rows):
        if keep_full[i]:
            valid[i] = True
            continue
        if rng.random() < config.dropout_prob:
            for _ in range(draw_count(rng, config.dropouts_per_track)):
                start = int(rng.integers(0, steps))
                length = draw_count(rng, config.dropout_steps)
                valid[i, start:start + length] = False
        if rng.random() < config.partial_prob:
            cut = int(rng.integers(1, steps))
            if rng.random() < CUT_AT_START_P:
                valid[i, :cut] = False
            else:
                valid[i, cut:] = False
    return valid


def _categories(rng, config: SimConfig, valid, pos, focal: int, ego: int, moving_kind) -> list[TrackCategory]:
    """FOCAL_TRACK; SCORED_TRACK for up to ``num_scored`` fully observed moving agents nearest the
    focal one (within ``scored_radius_m`` at the last observed step); UNSCORED_TRACK for the
    other fully observed tracks; TRACK_FRAGMENT for the rest."""
    full = valid.all(1)
    categories = [TrackCategory.UNSCORED_TRACK if whole else TrackCategory.TRACK_FRAGMENT for whole in full]
    categories[focal] = TrackCategory.FOCAL_TRACK
    last_obs = config.num_observed - 1
    dist = np.linalg.norm(pos[:, last_obs] - pos[focal, last_obs], axis=-1)
    eligible = [i for i in np.argsort(dist)
                if full[i] and moving_kind[i] and i not in (focal, ego) and dist[i] < config.scored_radius_m]
    count = draw_count(rng, config.num_scored)
    for i in eligible[:count]:
        categories[i] = TrackCategory.SCORED_TRACK
    return categories


def _track_budget(config: SimConfig, valid: np.ndarray, categories: list[TrackCategory]) -> np.ndarray:
    """Tracks kept: at least 2 valid steps; beyond ``max_tracks``, the shortest fragments go first."""
    count = valid.sum(1)
    keep = count >= 2
    order = sorted(np.flatnonzero(keep), key=lambda i: (categories[i] != TrackCategory.TRACK_FRAGMENT, count[i]))
    for i in order[: max(0, int(keep.sum()) - config.max_tracks)]:
        keep[i] = False
    return keep


def _track_ids(rng, config: SimConfig, rows: int, ego: int) -> list[str]:
    numbers = int(rng.integers(*TRACK_ID_RANGE)) + rng.permutation(rows * TRACK_ID_SPREAD)[:rows]
    if config.map_style == "av1":
        ids = [f"00000000-0000-0000-0000-{int(number):012d}" for number in numbers]
        ids[ego] = AV1_EGO_ID
    else:
        ids = [str(int(number)) for number in numbers]
        ids[ego] = AV2_EGO_ID
    return ids


def _lanes(rng, config: SimConfig, road_map: RoadMap, to_city: ToCity) -> tuple[LaneSegment, ...]:
    """Map lanes in the city frame; centrelines are the 20-point midpoint the AV2 reader rebuilds."""
    base = int(rng.integers(*LANE_ID_RANGE))
    left = to_city(np.stack([lane.left for lane in road_map.lanes]))
    right = to_city(np.stack([lane.right for lane in road_map.lanes]))
    centre = midpoint_line(left, right)
    av1 = config.map_style == "av1"
    out = []
    for i, lane in enumerate(road_map.lanes):
        out.append(LaneSegment(
            id=base + i, centerline=centre[i],
            left_boundary=None if av1 else left[i], right_boundary=None if av1 else right[i],
            is_intersection=lane.is_intersection, lane_type=lane.lane_type,
            successors=tuple(base + s for s in lane.successors),
            predecessors=tuple(base + p for p in lane.predecessors),
            left_neighbor=None if lane.left_nb is None else base + lane.left_nb,
            right_neighbor=None if lane.right_nb is None else base + lane.right_nb,
            turn_direction=(lane.turn if lane.turn in ("LEFT", "RIGHT") else "NONE") if av1 else "NONE",
            has_traffic_control=bool(lane.traffic_control) if av1 else False,
        ))
    return tuple(out)


def _city_frame(rng, config: SimConfig) -> tuple[float, np.ndarray, ToCity]:
    """A uniform rotation ``theta``, its matrix ``[2, 2]`` and ``to_city`` (rotate, then translate)."""
    theta = float(rng.uniform(-math.pi, math.pi))
    offset = rng.uniform(*config.city_offset_m, 2) * rng.choice([-1.0, 1.0], 2)
    rot = np.array([[math.cos(theta), -math.sin(theta)], [math.sin(theta), math.cos(theta)]])

    def to_city(xy: np.ndarray) -> np.ndarray:
        return xy @ rot.T + offset

    return theta, rot, to_city


def observe_scene(rng, config: SimConfig, road_map: RoadMap, agents: Agents, stationary: Stationary, pos, heading,
                  speed, focal: int) -> tuple[Scene, str, dict[str, np.ndarray]]:
    """The observed Scene (city frame), the ego's track id and each kept track's noise-free
    positions ``[T, 2]`` (city frame), from the true local-frame ``pos`` ``[N, T, 2]``, ``heading``
    ``[N, T]`` and ``speed`` ``[T, N]`` of the moving agents."""
    steps = config.num_steps
    moving_count, static_count = len(agents.plans), len(stationary.object_type)
    ego = agents.ego
    # stationary objects join the moving ones as [M, T] arrays
    all_pos = np.concatenate([pos, np.repeat(stationary.xy[:, None], steps, 1)]) if static_count else pos
    all_heading = (np.concatenate([heading, np.repeat(stationary.heading[:, None], steps, 1)]) if static_count
                   else heading)
    kinds = [KIND_NAMES[plan.style.kind] for plan in agents.plans] + list(stationary.object_type)
    rows = len(kinds)
    vulnerable = np.array([kind in ("pedestrian", "cyclist") for kind in kinds])
    sigma_pos = rng.uniform(*config.pos_noise_m, rows)
    sigma_head = rng.uniform(*config.heading_noise_rad, rows) * np.where(vulnerable, VRU_HEADING_NOISE_FACTOR, 1.0)
    obs_pos = all_pos + ar1_noise(rng, rows, steps, 2, config.noise_rho, sigma_pos)
    obs_heading = all_heading + ar1_noise(rng, rows, steps, 1, config.noise_rho, sigma_head)[..., 0]
    keep_full = np.zeros(rows, dtype=bool)
    keep_full[[ego, focal]] = True
    valid = _visibility(rng, config, in_range(all_pos, all_pos[ego], config.sensor_range_m), keep_full)
    moving_kind = np.array([i < moving_count and not agents.plans[i].standing for i in range(rows)])
    categories = _categories(rng, config, valid, all_pos, focal, ego, moving_kind)
    keep = _track_budget(config, valid, categories)
    theta, rot, to_city = _city_frame(rng, config)
    ids = _track_ids(rng, config, rows, ego)
    city = str(rng.choice(list(config.cities)))
    lanes = _lanes(rng, config, road_map, to_city)
    start_ns = float(rng.integers(*START_TIME_S)) * 1e9
    if config.map_style == "av1":
        scenario_id, map_id = str(int(rng.integers(*AV1_SCENARIO_IDS))), AV1_MAP_IDS.get(city)
    else:
        scenario_id = str(uuid.UUID(int=int.from_bytes(rng.bytes(16), "big"), version=4))
        map_id = int(rng.integers(*AV2_MAP_IDS))
    # drawn last, so the positions keep their random stream
    velocity = measured_velocity(rng, config, speed, all_heading, moving_count)
    tracks, truth = [], {}
    for i in np.flatnonzero(keep):
        seen = valid[i]
        tracks.append(Track(
            track_id=ids[i], object_type="vehicle" if config.map_style == "av1" else kinds[i], category=categories[i],
            positions=np.where(seen[:, None], to_city(obs_pos[i]), 0.0),
            headings=np.where(seen, np.mod(obs_heading[i] + theta + math.pi, 2 * math.pi) - math.pi, 0.0),
            velocities=np.where(seen[:, None], velocity[i] @ rot.T, 0.0),
            valid=seen,
        ))
        truth[ids[i]] = to_city(all_pos[i])
    tracks.sort(key=lambda track: (track.track_id != ids[ego], track.track_id))
    first_id = int(lanes[-1].id) + 1
    scene = Scene(
        scenario_id=scenario_id, city=city, num_steps=steps, tracks=tuple(tracks), focal_track_id=ids[focal],
        lanes=lanes,
        ped_crossings=tuple(PedestrianCrossing(id=first_id + c, edge1=to_city(crossing.edge1),
                                               edge2=to_city(crossing.edge2))
                            for c, crossing in enumerate(road_map.crossings)),
        drivable_areas=tuple(DrivableArea(id=first_id + len(road_map.crossings) + k, boundary=to_city(polygon))
                             for k, polygon in enumerate(road_map.drivable)),
        timestamps_ns=start_ns + np.arange(steps, dtype=np.float64) * config.step_s * 1e9,
        map_id=map_id, source=f"sim:{config.name}",
    )
    return scene, ids[ego], truth
