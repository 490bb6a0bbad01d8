"""How a built-in scene is observed: tracker noise, visibility, track categories, ids, the city frame.

Noise is what a tracker leaves after smoothing: AR(1) position noise of 1-3 cm and heading noise
of 0.01-0.02 rad per agent (twice that for pedestrians and cyclists), and a velocity column that
is the simulator's own velocity at each step plus AR(1) noise (``measured_velocity``), never a
difference of positions, so no step's value uses another step.

Visibility is a tracker's: agents are seen within the ego's sensor range (80 m) and, up to
``far_range_m`` (125 m), only in short glimpses; some are occluded for 0.8-4 s (parked cars and
static objects more often), some have short dropouts, some are cut at a random start or end
(entering or leaving the view). A track lost for 0.5 s or more comes back under a new id, and
pieces of fewer than 8 steps are never confirmed, so most tracks are fragments, as in AV2 (never
the ego's or the focal agent's). Which pieces are confirmed is decided over the whole scenario,
future steps included (the 8 steps, and the track budget dropping the shortest fragments by total
length), as in a dataset built by offline tracking: an agent that first appears in the last
observed steps is in the input only if it stays visible afterwards (about 8-11 % of the agents
visible at the last observed step, measured on 20 scenes of each dataset, December 2026). Every
observation length sees the same agents, so this does not favour a length; it is a channel from
the future into which agents exist, and it stays as it is because changing it would change every
built-in scene and record. The scene is then rotated uniformly and translated by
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
    substreams,
)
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


_MAX_GLIMPSES = 24  # far glimpses drawn per track (at >= 7 steps each, more never fit in a scenario)


def _windows(starts: np.ndarray, lengths: np.ndarray, steps: int) -> np.ndarray:
    """``[M, T]`` bool: steps inside any of the windows ``[start, start + length)`` ``[M, K]``."""
    t = np.arange(steps)[None, None, :]
    return ((t >= starts[..., None]) & (t < (starts + lengths)[..., None])).any(1)


def _counted(rng: np.random.Generator, rows: int, prob: float, count: tuple[int, int], length: tuple[int, int],
             steps: int) -> np.ndarray:
    """``[M, T]`` bool: with ``prob`` per row, ``count`` windows of ``length`` steps at uniform starts."""
    hit = rng.random(rows) < prob
    number = rng.integers(count[0], count[1] + 1, rows) * hit
    starts = rng.integers(0, steps, (rows, count[1]))
    lengths = rng.integers(length[0], length[1] + 1, (rows, count[1]))
    return _windows(starts, np.where(np.arange(count[1])[None] < number[:, None], lengths, 0), steps)


def _glimpses(rng: np.random.Generator, rows: int, steps: int, config: SimConfig) -> np.ndarray:
    """``[M, T]`` bool: short detection windows (``far_glimpse_steps`` long, exponential gaps of mean
    ``far_glimpse_gap_s``), what a tracker makes of an agent at the edge of its range."""
    lengths = rng.integers(config.far_glimpse_steps[0], config.far_glimpse_steps[1] + 1, (rows, _MAX_GLIMPSES))
    gaps = 1 + rng.exponential(config.far_glimpse_gap_s / config.step_s, (rows, _MAX_GLIMPSES)).astype(np.int64)
    starts = np.cumsum(gaps + lengths, axis=1) - lengths - 1  # the first gap may be 0 steps
    return _windows(starts, lengths, steps)


def _visibility(rng, config: SimConfig, distance: np.ndarray, keep_full: np.ndarray,
                stationary: np.ndarray) -> np.ndarray:
    """``[M, T]`` valid from the distance to the ego ``[M, T]``: seen within ``sensor_range_m``, in
    glimpses up to ``far_range_m``; minus occlusions (more often for ``stationary`` objects), short
    dropouts and late starts / early ends; ``keep_full`` rows are seen throughout. The numbers drawn
    do not depend on the distances, so the stream does not depend on the motion."""
    rows, steps = distance.shape
    far = (distance > config.sensor_range_m) & (distance <= config.far_range_m)
    valid = (distance <= config.sensor_range_m) | (far & _glimpses(rng, rows, steps, config))
    occlusion_prob = np.where(stationary, config.stationary_occlusion_prob, config.occlusion_prob)
    hidden = _counted(rng, rows, 1.0, config.occlusions_per_track, config.occlusion_steps, steps)
    hidden &= (rng.random(rows) < occlusion_prob)[:, None]
    hidden |= _counted(rng, rows, config.dropout_prob, config.dropouts_per_track, config.dropout_steps, steps)
    cut, at_start = rng.integers(1, steps, rows), rng.random(rows) < CUT_AT_START_P
    partial = rng.random(rows) < config.partial_prob
    before_cut = np.arange(steps)[None] < cut[:, None]
    hidden |= partial[:, None] & np.where(at_start[:, None], before_cut, ~before_cut)
    return np.where(keep_full[:, None], True, valid & ~hidden)


def _split_tracks(config: SimConfig, valid: np.ndarray, keep_full: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Tracks as a tracker reports them: each row's valid steps ``[M, T]`` cut wherever it is lost for
    ``split_gap_steps`` or more (it comes back under a new id); pieces shorter than
    ``min_track_steps`` are dropped (never confirmed), except ``keep_full`` rows. Returns each
    track's owner row ``[P]`` and valid steps ``[P, T]``."""
    owners, pieces = [], []
    steps = valid.shape[1]
    for i, row in enumerate(valid):
        seen = np.flatnonzero(row)
        if len(seen) == 0:
            continue
        breaks = np.flatnonzero(np.diff(seen) > config.split_gap_steps) + 1
        for part in np.split(seen, breaks):
            if len(part) >= config.min_track_steps or keep_full[i]:
                piece = np.zeros(steps, dtype=bool)
                piece[part] = True
                owners.append(i)
                pieces.append(piece)
    return np.asarray(owners, dtype=np.intp), np.asarray(pieces, dtype=bool).reshape(len(pieces), steps)


def _categories(rng, config: SimConfig, valid, pos, owner, focal: int, ego: int, moving_kind) -> list[TrackCategory]:
    """FOCAL_TRACK; SCORED_TRACK for up to ``num_scored`` fully observed moving agents nearest the
    focal one (within ``scored_radius_m`` at the last observed step); UNSCORED_TRACK for the
    other fully observed tracks; TRACK_FRAGMENT for the rest. ``valid`` ``[P, T]`` are the tracks,
    ``owner`` ``[P]`` their rows of ``pos`` ``[M, T, 2]``."""
    full = valid.all(1)
    categories = [TrackCategory.UNSCORED_TRACK if whole else TrackCategory.TRACK_FRAGMENT for whole in full]
    focal_track = int(np.flatnonzero(owner == focal)[0])
    categories[focal_track] = TrackCategory.FOCAL_TRACK
    last_obs = config.num_observed - 1
    dist = np.linalg.norm(pos[owner, last_obs] - pos[focal, last_obs], axis=-1)
    eligible = [k for k in np.argsort(dist, kind="stable") if full[k] and moving_kind[owner[k]]
                and owner[k] not in (focal, ego) and dist[k] < config.scored_radius_m]
    count = draw_count(rng, config.num_scored)
    for k in eligible[:count]:
        categories[k] = TrackCategory.SCORED_TRACK
    return categories


def _track_budget(config: SimConfig, valid: np.ndarray, categories: list[TrackCategory]) -> np.ndarray:
    """Tracks kept: beyond ``max_tracks``, the shortest fragments go first."""
    count = valid.sum(1)
    keep = np.ones(len(valid), dtype=bool)
    order = sorted(range(len(valid)), key=lambda k: (categories[k] != TrackCategory.TRACK_FRAGMENT, count[k]))
    for k in order[: max(0, len(valid) - config.max_tracks)]:
        keep[k] = False
    return keep


def _track_ids(rng, config: SimConfig, owner: np.ndarray, rows: int, ego: int) -> list[str]:
    """Dataset-style ids of the tracks of ``owner`` ``[P]`` (the ego's is the dataset's AV id). The
    k-th track of row i gets number ``i·K + k``'s draw (K: the most tracks a row can make), so the
    ids do not depend on how other rows were split."""
    per_row = config.num_steps // (config.min_track_steps + config.split_gap_steps) + 1
    numbers = int(rng.integers(*TRACK_ID_RANGE)) + rng.permutation(rows * per_row * TRACK_ID_SPREAD)
    piece = np.zeros(len(owner), dtype=np.intp)
    for k in range(1, len(owner)):  # owners come in row order
        piece[k] = piece[k - 1] + 1 if owner[k] == owner[k - 1] else 0
    numbers = numbers[owner * per_row + piece]
    if config.map_style == "av1":
        ids = [f"00000000-0000-0000-0000-{int(number):012d}" for number in numbers]
    else:
        ids = [str(int(number)) for number in numbers]
    ids[int(np.flatnonzero(owner == ego)[0])] = AV1_EGO_ID if config.map_style == "av1" else AV2_EGO_ID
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
                  speed, focal: int) -> tuple[Scene, str, dict[str, np.ndarray], dict[str, int]]:
    """The observed Scene (city frame), the ego's track id, each track's noise-free positions
    ``[T, 2]`` (city frame) and its row (moving agents first, then stationary objects), from the
    true local-frame ``pos`` ``[N, T, 2]``, ``heading`` ``[N, T]`` and ``speed`` ``[T, N]`` of the
    moving agents. Noise, visibility and names draw from their own streams (``substreams``), so the
    noise and the frame do not depend on how many tracks the visibility makes."""
    noise_rng, visibility_rng, naming_rng = substreams(rng, 3)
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
    sigma_pos = noise_rng.uniform(*config.pos_noise_m, rows)
    sigma_head = noise_rng.uniform(*config.heading_noise_rad, rows) * np.where(vulnerable, VRU_HEADING_NOISE_FACTOR,
                                                                                1.0)
    obs_pos = all_pos + ar1_noise(noise_rng, rows, steps, 2, config.noise_rho, sigma_pos)
    obs_heading = all_heading + ar1_noise(noise_rng, rows, steps, 1, config.noise_rho, sigma_head)[..., 0]
    velocity = measured_velocity(noise_rng, config, speed, all_heading, moving_count)
    keep_full = np.zeros(rows, dtype=bool)
    keep_full[[ego, focal]] = True
    standing = np.array([i >= moving_count or agents.plans[i].standing for i in range(rows)])
    distance = np.linalg.norm(all_pos - all_pos[ego][None], axis=-1)
    owner, valid = _split_tracks(config, _visibility(visibility_rng, config, distance, keep_full, standing), keep_full)
    categories = _categories(visibility_rng, config, valid, all_pos, owner, focal, ego, ~standing)
    keep = _track_budget(config, valid, categories)
    theta, rot, to_city = _city_frame(naming_rng, config)
    city = str(naming_rng.choice(list(config.cities)))
    lanes = _lanes(naming_rng, config, road_map, to_city)
    start_ns = float(naming_rng.integers(*START_TIME_S)) * 1e9
    if config.map_style == "av1":
        scenario_id, map_id = str(int(naming_rng.integers(*AV1_SCENARIO_IDS))), AV1_MAP_IDS.get(city)
    else:
        scenario_id = str(uuid.UUID(int=int.from_bytes(naming_rng.bytes(16), "big"), version=4))
        map_id = int(naming_rng.integers(*AV2_MAP_IDS))
    ids = _track_ids(naming_rng, config, owner, rows, ego)
    tracks, truth, rows_of = [], {}, {}
    for k in np.flatnonzero(keep):
        seen, i = valid[k], owner[k]
        tracks.append(Track(
            track_id=ids[k], object_type="vehicle" if config.map_style == "av1" else kinds[i], category=categories[k],
            positions=np.where(seen[:, None], to_city(obs_pos[i]), 0.0),
            headings=np.where(seen, np.mod(obs_heading[i] + theta + math.pi, 2 * math.pi) - math.pi, 0.0),
            velocities=np.where(seen[:, None], velocity[i] @ rot.T, 0.0),
            valid=seen,
        ))
        truth[ids[k]], rows_of[ids[k]] = to_city(all_pos[i]), int(i)
    ego_id, focal_id = ids[int(np.flatnonzero(owner == ego)[0])], ids[int(np.flatnonzero(owner == focal)[0])]
    tracks.sort(key=lambda track: (track.track_id != ego_id, track.track_id))
    first_id = int(lanes[-1].id) + 1
    scene = Scene(
        scenario_id=scenario_id, city=city, num_steps=steps, tracks=tuple(tracks), focal_track_id=focal_id,
        lanes=lanes,
        ped_crossings=tuple(PedestrianCrossing(id=first_id + c, edge1=to_city(crossing.edge1),
                                               edge2=to_city(crossing.edge2))
                            for c, crossing in enumerate(road_map.crossings)),
        drivable_areas=tuple(DrivableArea(id=first_id + len(road_map.crossings) + k, boundary=to_city(polygon))
                             for k, polygon in enumerate(road_map.drivable)),
        timestamps_ns=start_ns + np.arange(steps, dtype=np.float64) * config.step_s * 1e9,
        map_id=map_id, source=f"sim:{config.name}",
    )
    return scene, ego_id, truth, rows_of
