"""Procedural road layouts (``LAYOUTS``): corridors, four-way and T intersections, built on ``roads``.

A corridor is one straight, arc or S-shaped two-way road, optionally with a mid-block crosswalk
(maybe signalised). An intersection is 3 or 4 straight arms around a centre, with turn
connectors (right from the curb lane, left from the inner lane, straight lane by lane),
protected-phase signals and crosswalks on most arms. The probabilities and ranges a user may
change are ``SimConfig`` fields; the physical sizes are ``config``'s named constants.
"""

from __future__ import annotations

import math
from typing import Optional

import numpy as np

from lengthbench.data.sim.config import (
    ALL_RED_S,
    ARM_ANGLE_JITTER_DEG,
    ARM_CROSSING_STATION_M,
    BIKE_LANE_WIDTH_M,
    BOUNDARY_POINTS,
    CORNER_CLEARANCE_M,
    CROSSING_WIDTH_M,
    DRIVABLE_STEP_M,
    LANE_SEGMENT_M,
    LANE_WIDTH_M,
    LAYOUTS,
    LEFT_GREEN_S,
    MAJOR_GREEN_S,
    MAX_ARC_DEG,
    MAX_ARC_SHARE,
    MEDIAN_WIDTH_M,
    MIDBLOCK_CROSSING_AT,
    MIDBLOCK_CYCLE_OFFSET_S,
    MIDBLOCK_GREEN_S,
    MIDBLOCK_RED_S,
    MIN_LAST_SEGMENT_M,
    MINOR_GREEN_S,
    PARKING_WIDTH_M,
    S_CURVE_PIECES,
    SPEED_LIMIT_P,
    SPEED_LIMITS_MPS,
    STEM_GREEN_S,
    STRAIGHT_TOLERANCE_DEG,
    SimConfig,
)
from lengthbench.data.sim.roads import Crossing, Lane, Road, RoadMap, bezier, even_points, reference_line

__all__ = ["build_road_map"]


def build_road_map(rng: np.random.Generator, config: SimConfig) -> RoadMap:
    """Draw a layout (``LAYOUTS``, weighted by ``config.layout_weights``) and build it."""
    weights = np.asarray(config.layout_weights, dtype=np.float64)
    layout = LAYOUTS[int(rng.choice(len(LAYOUTS), p=weights / weights.sum()))]
    if layout in ("straight", "curved"):
        return _build_corridor(rng, config, curved=layout == "curved")
    return _build_intersection(rng, config, 4 if layout == "four_way" else 3)


# ---------------------------------------------------------------------------------------------
# Roads and their lanes


def _road_style(rng: np.random.Generator, config: SimConfig, n_fwd: int, n_bwd: int, bike: bool) -> dict:
    return dict(
        n_lanes={1: n_fwd, -1: n_bwd},
        lane_width=float(rng.uniform(*LANE_WIDTH_M)),
        median=float(rng.uniform(*MEDIAN_WIDTH_M)) if rng.random() < config.median_prob else 0.0,
        bike_width=float(rng.uniform(*BIKE_LANE_WIDTH_M)) if bike else 0.0,
        parking_width=PARKING_WIDTH_M if rng.random() < config.parking_prob else 0.0,
        speed_limit=float(rng.choice(SPEED_LIMITS_MPS, p=SPEED_LIMIT_P)),
    )


def _cut_stations(rng: np.random.Generator, length: float) -> np.ndarray:
    """Segment breaks ``[nseg + 1]``: pieces of ``LANE_SEGMENT_M`` (12-32 m), the last one at least
    ``MIN_LAST_SEGMENT_M``."""
    cuts = [0.0]
    while length - cuts[-1] > LANE_SEGMENT_M[1]:
        cuts.append(cuts[-1] + float(rng.uniform(*LANE_SEGMENT_M)))
    if length - cuts[-1] < MIN_LAST_SEGMENT_M and len(cuts) > 1:
        cuts.pop()
    cuts.append(length)
    return np.asarray(cuts)


def _add_lane(lanes: list[Lane], centre: np.ndarray, left: np.ndarray, right: np.ndarray, **fields) -> int:
    lane = Lane(idx=len(lanes), centerline=centre, left=left, right=right, **fields)
    lanes.append(lane)
    return lane.idx


def _road_lanes(road_index: int, road: Road, lanes: list[Lane], bike: bool) -> None:
    """Create every lane segment of ``road`` and its in-road links (successors, neighbours)."""
    ranks_all = {d: list(range(road.n_lanes[d])) + ([-1] if bike else []) for d in (1, -1)}
    fraction = np.linspace(0.0, 1.0, BOUNDARY_POINTS)
    starts, ends = road.breaks[:-1], road.breaks[1:]
    grid = starts[:, None] + (ends - starts)[:, None] * fraction[None, :]  # [nseg, B] station order
    for direction, ranks in ranks_all.items():
        stations = grid if direction == 1 else grid[:, ::-1]
        for rank in ranks:
            offset = road.lane_offset(direction, rank)
            width = road.bike_width if rank < 0 else road.lane_width
            offsets = np.repeat([offset, offset + direction * width / 2, offset - direction * width / 2], stations.size)
            pts = road.points(np.tile(stations.ravel(), 3), offsets)[0].reshape(3, len(starts), BOUNDARY_POINTS, 2)
            ids = []
            for j, (start, end) in enumerate(zip(starts, ends, strict=True)):
                ids.append(_add_lane(lanes, pts[0, j], pts[1, j], pts[2, j],
                                     lane_type="BIKE" if rank < 0 else "VEHICLE", is_intersection=False,
                                     road=road_index, direction=direction, rank=rank, start=float(start),
                                     end=float(end)))
            road.seg_lanes[(direction, rank)] = np.asarray(ids)
            order = ids if direction == 1 else ids[::-1]  # travel order
            for first, second in zip(order[:-1], order[1:], strict=True):
                lanes[first].successors.append(second)
                lanes[second].predecessors.append(first)
    for direction in (1, -1):
        for rank in range(road.n_lanes[direction] - 1):
            pairs = zip(road.seg_lanes[(direction, rank)], road.seg_lanes[(direction, rank + 1)], strict=True)
            for right_id, left_id in pairs:
                lanes[right_id].left_nb = int(left_id)
                lanes[left_id].right_nb = int(right_id)


def _make_road(rng, start, heading, pieces, style, open_start=True) -> Road:
    stations, xy, headings = reference_line(np.asarray(start, dtype=np.float64), heading, pieces)
    road = Road(stations=stations, xy=xy, headings=headings, open_start=open_start, **style)
    road.breaks = _cut_stations(rng, road.length)
    return road


def _crossing(roads: list[Road], road_index: int, station: float, group: int = -1) -> Crossing:
    road = roads[road_index]
    offsets = np.array([road.curb_offset(1), road.curb_offset(-1)])
    edge1, _ = road.points(np.full(2, station - CROSSING_WIDTH_M / 2), offsets)
    edge2, _ = road.points(np.full(2, station + CROSSING_WIDTH_M / 2), offsets)
    ends, _ = road.points(np.full(2, station), offsets)
    return Crossing(edge1=edge1, edge2=edge2, road=road_index, station=station, ends=ends, group=group)


def _road_polygon(road: Road, stations: Optional[np.ndarray] = None) -> np.ndarray:
    """Drivable area of one road: right curb forward, left curb backward ``[P, 2]``."""
    if stations is None:
        stations = np.linspace(0.0, road.length, max(2, int(road.length // DRIVABLE_STEP_M) + 1))
    right, _ = road.points(stations, road.curb_offset(1))
    left, _ = road.points(stations[::-1], road.curb_offset(-1))
    return np.concatenate([right, left])


# ---------------------------------------------------------------------------------------------
# Corridors


def _lane_count(rng: np.random.Generator, config: SimConfig) -> int:
    return int(rng.choice([1, 2, 3], p=list(config.lanes_per_direction_p)))


def _build_corridor(rng: np.random.Generator, config: SimConfig, curved: bool) -> RoadMap:
    """A straight or curved two-way road, 170-280 m, optional mid-block crosswalk (maybe signalised)."""
    length = float(rng.uniform(*config.corridor_length_m))
    count = _lane_count(rng, config)
    bike = rng.random() < config.corridor_bike_prob
    other = count if rng.random() < config.symmetric_lanes_prob else max(1, count - 1)
    style = _road_style(rng, config, count, other, bike)
    if curved:
        radius = float(rng.uniform(*config.curve_radius_m))
        sign = float(rng.choice([-1.0, 1.0]))
        if rng.random() < config.s_curve_prob:
            straight, first, second = S_CURVE_PIECES
            pieces = [(length * straight, 0.0), (length * first, sign / radius), (length * second, -sign / radius)]
        else:
            arc = min(length * MAX_ARC_SHARE, radius * math.radians(MAX_ARC_DEG))
            pieces = [((length - arc) / 2, 0.0), (arc, sign / radius), ((length - arc) / 2, 0.0)]
    else:
        pieces = [(length, 0.0)]
    road = _make_road(rng, (-length / 2, 0.0), 0.0, pieces, style)
    road.xy -= road.xy[len(road.xy) // 2]  # centre the layout on the road's midpoint
    roads = [road]
    lanes: list[Lane] = []
    _road_lanes(0, road, lanes, bike)
    road_map = RoadMap(layout="curved" if curved else "straight", roads=roads, lanes=lanes, crossings=[],
                       drivable=[_road_polygon(road)], has_bike=bike)
    if rng.random() < config.midblock_crossing_prob:
        station = float(rng.uniform(*MIDBLOCK_CROSSING_AT) * road.length)
        signalised = rng.random() < config.midblock_signal_prob
        road_map.crossings.append(_crossing(roads, 0, station, 0 if signalised else -1))
        road.crossings.append(0)
        if signalised:
            road_map.n_groups = 1
            road_map.phases = [((0,), float(rng.uniform(*MIDBLOCK_GREEN_S))), ((), float(rng.uniform(*MIDBLOCK_RED_S)))]
            road_map.cycle_offset_s = float(rng.uniform(*MIDBLOCK_CYCLE_OFFSET_S))
            for lane in lanes:
                lane.traffic_control = lane.start <= station <= lane.end
    return road_map


# ---------------------------------------------------------------------------------------------
# Intersections


def _build_intersection(rng: np.random.Generator, config: SimConfig, n_arms: int) -> RoadMap:
    """A four-way or T intersection: straight arms 55-110 m long, connectors, signals, crosswalks."""
    bike = rng.random() < config.intersection_bike_prob
    n_major, n_minor = _lane_count(rng, config), _lane_count(rng, config)
    major = _road_style(rng, config, n_major, n_major, bike)
    minor = _road_style(rng, config, n_minor, n_minor, bike)
    base = np.array([0.0, 0.5, 1.0, 1.5]) * math.pi
    if n_arms == 3:
        base = base[:3]  # arms 0 and 2 are the through road, arm 1 the stem
    angles = base + rng.uniform(-1.0, 1.0, len(base)) * math.radians(ARM_ANGLE_JITTER_DEG)
    styles = [major, minor, major, minor][: len(angles)]

    def half_width(style: dict) -> float:
        return (style["median"] / 2 + max(style["n_lanes"].values()) * style["lane_width"] + style["bike_width"]
                + style["parking_width"])

    roads: list[Road] = []
    lanes: list[Lane] = []
    for arm, angle in enumerate(angles):
        cross = styles[(arm + 1) % 2] if n_arms == 4 else (minor if arm != 1 else major)
        radius = half_width(cross) + float(rng.uniform(*CORNER_CLEARANCE_M))
        start = radius * np.array([math.cos(angle), math.sin(angle)])
        road = _make_road(rng, start, float(angle), [(float(rng.uniform(*config.arm_length_m)), 0.0)],
                          dict(styles[arm]), open_start=False)
        roads.append(road)
        _road_lanes(arm, road, lanes, bike)
    road_map = RoadMap(layout="four_way" if n_arms == 4 else "t_junction", roads=roads, lanes=lanes, crossings=[],
                       drivable=[_star_polygon(roads)], arms=list(range(n_arms)), has_bike=bike)
    _connect_arms(road_map, n_arms)
    _signal_plan(rng, road_map, n_arms)
    for arm in range(n_arms):
        if rng.random() < config.arm_crossing_prob:
            road_map.crossings.append(_crossing(roads, arm, ARM_CROSSING_STATION_M))
            roads[arm].crossings.append(len(road_map.crossings) - 1)
    return road_map


def _star_polygon(roads: list[Road]) -> np.ndarray:
    """Drivable area of an intersection: each arm's right curb out, left curb back, CCW."""
    points = []
    for road in roads:
        ends = np.array([0.0, road.length])
        right, _ = road.points(ends, road.curb_offset(1))
        left, _ = road.points(ends[::-1], road.curb_offset(-1))
        points.extend([right, left])
    return np.concatenate(points)


def _turn_of(in_angle: float, out_angle: float) -> str:
    relative = math.remainder(out_angle - (in_angle + math.pi), 2 * math.pi)
    if abs(relative) < math.radians(STRAIGHT_TOLERANCE_DEG):
        return "STRAIGHT"
    return "LEFT" if relative > 0 else "RIGHT"


def _group_of(n_arms: int, arm: int, turn: str) -> int:
    if n_arms == 4:  # (pair, straight+right | left)
        return 2 * (arm % 2) + (1 if turn == "LEFT" else 0)
    if arm == 1:  # the T's stem
        return 2
    return 1 if turn == "LEFT" else 0


def _connect_arms(road_map: RoadMap, n_arms: int) -> None:
    """Connector lanes: right from the curb lane, left from the inner lane, straight lane-by-lane."""
    roads = road_map.roads
    specs = []
    for entry in range(n_arms):
        for exit_arm in range(n_arms):
            if entry == exit_arm:
                continue
            turn = _turn_of(roads[entry].headings[0], roads[exit_arm].headings[0])
            n_in, n_out = roads[entry].n_lanes[-1], roads[exit_arm].n_lanes[1]
            if turn == "RIGHT":
                pairs = [(0, 0)]
            elif turn == "LEFT":
                pairs = [(n_in - 1, n_out - 1)]
            else:
                pairs = [(rank, rank) for rank in range(min(n_in, n_out))] + ([(-1, -1)] if road_map.has_bike else [])
            specs.extend((entry, rank_in, exit_arm, rank_out, turn, _group_of(n_arms, entry, turn))
                         for rank_in, rank_out in pairs)
    dense = np.stack([_connector_curve(roads, *spec[:4]) for spec in specs])
    even = even_points(dense, BOUNDARY_POINTS)  # [C, B, 2]
    tangent = np.gradient(even, axis=1)
    tangent /= np.hypot(tangent[..., 0], tangent[..., 1])[..., None]
    normal = np.stack([-tangent[..., 1], tangent[..., 0]], -1)
    for spec, curve, centre, side in zip(specs, dense, even, normal, strict=True):
        _add_connector(road_map, *spec, curve, centre, side)


def _connector_curve(roads: list[Road], entry: int, rank_in: int, exit_arm: int, rank_out: int) -> np.ndarray:
    in_road, out_road = roads[entry], roads[exit_arm]
    p0, _ = in_road.points(np.zeros(1), in_road.lane_offset(-1, rank_in))
    p3, _ = out_road.points(np.zeros(1), out_road.lane_offset(1, rank_out))
    return bezier(p0[0], float(in_road.headings[0] + math.pi), p3[0], float(out_road.headings[0]))


def _add_connector(road_map: RoadMap, entry: int, rank_in: int, exit_arm: int, rank_out: int, turn: str, group: int,
                   dense: np.ndarray, even: np.ndarray, normal: np.ndarray) -> None:
    roads, lanes = road_map.roads, road_map.lanes
    in_lane = int(roads[entry].seg_lanes[(-1, rank_in)][0])
    out_lane = int(roads[exit_arm].seg_lanes[(1, rank_out)][0])
    width = roads[entry].bike_width if rank_in < 0 else roads[entry].lane_width
    idx = _add_lane(lanes, even, even + normal * width / 2, even - normal * width / 2,
                    lane_type="BIKE" if rank_in < 0 else "VEHICLE", is_intersection=True, dense=dense, turn=turn,
                    group=group, entry_road=entry, exit_road=exit_arm, exit_rank=rank_out, traffic_control=True)
    lanes[idx].predecessors.append(in_lane)
    lanes[idx].successors.append(out_lane)
    lanes[in_lane].successors.append(idx)
    lanes[in_lane].traffic_control = True
    lanes[out_lane].predecessors.append(idx)
    road_map.connectors[(entry, rank_in, turn)] = idx


def _signal_plan(rng: np.random.Generator, road_map: RoadMap, n_arms: int) -> None:
    """Protected phases: 4-way [major S+R, major L, minor S+R, minor L]; T [through S+R, left into stem, stem]."""
    if n_arms == 4:
        road_map.n_groups = 4
        phases = [((0,), rng.uniform(*MAJOR_GREEN_S)), ((1,), rng.uniform(*LEFT_GREEN_S)),
                  ((2,), rng.uniform(*MINOR_GREEN_S)), ((3,), rng.uniform(*LEFT_GREEN_S))]
    else:
        road_map.n_groups = 3
        phases = [((0,), rng.uniform(*MAJOR_GREEN_S)), ((1,), rng.uniform(*LEFT_GREEN_S)),
                  ((2,), rng.uniform(*STEM_GREEN_S))]
    road_map.phases = [(groups, float(seconds)) for groups, seconds in phases]
    road_map.clearance_s = float(rng.uniform(*ALL_RED_S))
    cycle = sum(seconds + road_map.clearance_s for _, seconds in road_map.phases)
    road_map.cycle_offset_s = float(rng.uniform(0.0, cycle))
