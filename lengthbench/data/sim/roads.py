"""Procedural road layouts for the built-in scenes (see ``lengthbench.data.sim.generate`` for the numbers).

Everything here is in a *local* frame (metres, the layout's centre near the origin); ``sim.py``
rotates and translates the finished scene into city coordinates.

Model. A ``Road`` is a reference line (its centre) sampled every metre; lanes are constant
lateral offsets from it. Right-hand traffic: *forward* lanes (direction +1) drive along increasing
station on the right of the reference line, *backward* lanes (-1) on its left. Lane index ``k``
counts from the curb (0 = rightmost vehicle lane); ``k = -1`` is the bike lane at the curb side.
Each road is cut at shared stations into segments, so parallel lanes have aligned segments and
neighbour links are exact. Intersections are a centre with 3 (T) or 4 straight *arms* (station 0
at the intersection edge, increasing outwards); incoming lanes are an arm's backward lanes.
Turn connectors are cubic Béziers between an incoming lane's end and an outgoing lane's start.
Signals use protected phases (straight+right of one road, then its left turns, ...), so no two
green movements cross or merge: the car-following model never has to resolve a conflict.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Final, Optional

import numpy as np

__all__ = [
    "LAYOUTS",
    "STOP_BACK_M",
    "Road",
    "Lane",
    "Crossing",
    "RoadMap",
    "build_road_map",
    "signal_red",
    "midpoint_line",
]

LAYOUTS: Final = ("straight", "curved", "four_way", "t_junction")
BOUNDARY_POINTS: Final = 10  # points per lane boundary (uniform in station)
CENTERLINE_POINTS: Final = 20  # what the AV2 reader rebuilds (compute_midpoint_line, 20 points)
CROSSING_WIDTH_M: Final = 3.0
ARM_CROSSING_STATION_M: Final = 2.0  # crosswalk centre on an arm, metres from the intersection edge
STOP_BACK_M: Final = 5.0  # stop line: metres from the intersection edge (before the crosswalk)
SIDEWALK_OFFSET_M: Final = 2.0  # sidewalk centre beyond the curb
SPEED_LIMITS_MPS: Final = (11.2, 13.4, 15.6, 17.9)  # 25, 30, 35, 40 mph: urban arterials
SPEED_LIMIT_P: Final = (0.3, 0.35, 0.25, 0.1)


@dataclass
class Road:
    """A road: reference line ``xy`` ``[R, 2]`` with stations ``st`` ``[R]`` and headings ``ang`` ``[R]``."""

    st: np.ndarray
    xy: np.ndarray
    ang: np.ndarray
    n_lanes: dict[int, int]
    lane_width: float
    median: float
    bike_width: float
    parking_width: float
    speed_limit: float
    breaks: np.ndarray = field(default_factory=lambda: np.zeros(0))
    seg_lanes: dict[tuple[int, int], np.ndarray] = field(default_factory=dict)  # (dir, k) -> lane idx per segment
    crossings: list[int] = field(default_factory=list)
    open_start: bool = True  # station 0 is a map boundary (not an intersection)

    @property
    def length(self) -> float:
        return float(self.st[-1])

    def frame(self, stations: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Reference points ``[n, 2]`` and headings ``[n]`` at ``stations`` ``[n]``."""
        return self.points(stations, 0.0)

    def points(self, stations: np.ndarray, offset) -> tuple[np.ndarray, np.ndarray]:
        """Points ``[n, 2]`` at lateral ``offset`` (scalar or ``[n]``, + = left of the reference) and headings."""
        stations = np.asarray(stations, dtype=np.float64)
        ang = np.interp(stations, self.st, self.ang)
        out = np.empty(stations.shape + (2,))
        out[..., 0] = np.interp(stations, self.st, self.xy[:, 0]) - np.sin(ang) * offset
        out[..., 1] = np.interp(stations, self.st, self.xy[:, 1]) + np.cos(ang) * offset
        return out, ang

    def lane_offset(self, direction: int, k: int) -> float:
        n = self.n_lanes[direction]
        if k >= 0:
            magnitude = self.median / 2 + (n - 1 - k + 0.5) * self.lane_width
        else:
            magnitude = self.median / 2 + n * self.lane_width + self.bike_width / 2
        return -direction * magnitude

    def curb_offset(self, direction: int) -> float:
        n = self.n_lanes[direction]
        return -direction * (self.median / 2 + n * self.lane_width + self.bike_width + self.parking_width)

    def parking_offset(self, direction: int) -> float:
        return self.curb_offset(direction) + direction * self.parking_width / 2

    def half_width(self) -> float:
        return max(abs(self.curb_offset(1)), abs(self.curb_offset(-1)))

    def segment_of(self, stations: np.ndarray) -> np.ndarray:
        """Segment index ``[n]`` (station order) of each station."""
        return np.clip(np.searchsorted(self.breaks, stations, side="right") - 1, 0, len(self.breaks) - 2)


@dataclass
class Lane:
    """A lane segment in the making (local frame). Road lanes know their road, direction, k, station span."""

    idx: int
    lane_type: str
    centerline: np.ndarray
    left: np.ndarray
    right: np.ndarray
    is_intersection: bool
    road: int = -1
    direction: int = 0
    k: int = 0
    a: float = 0.0
    b: float = 0.0
    dense: Optional[np.ndarray] = None  # connectors: [D, 2] dense centre path for the vehicles
    turn: str = "NONE"  # connectors: LEFT / RIGHT / STRAIGHT
    group: int = -1  # connectors: signal group
    entry_road: int = -1  # connectors: incoming arm road / exit arm road and lane k
    exit_road: int = -1
    exit_k: int = 0
    traffic_control: bool = False
    successors: list[int] = field(default_factory=list)
    predecessors: list[int] = field(default_factory=list)
    left_nb: Optional[int] = None
    right_nb: Optional[int] = None


@dataclass
class Crossing:
    """A crosswalk across ``road`` at ``station``: edges ``[2, 2]`` and the curb-to-curb centre line."""

    edge1: np.ndarray
    edge2: np.ndarray
    road: int
    station: float
    ends: np.ndarray  # [2, 2]: curb points (offset -hw, +hw)
    group: int = -1  # a mid-block signal group, or -1


@dataclass
class RoadMap:
    layout: str
    roads: list[Road]
    lanes: list[Lane]
    crossings: list[Crossing]
    drivable: list[np.ndarray]
    n_groups: int = 0
    phases: list[tuple[tuple[int, ...], float]] = field(default_factory=list)  # (green groups, seconds)
    clearance_s: float = 2.5
    cycle_offset_s: float = 0.0
    arms: list[int] = field(default_factory=list)  # road index of each arm, CCW
    connectors: dict[tuple[int, int, str], int] = field(default_factory=dict)  # (arm road, k, turn) -> lane
    has_bike: bool = False
    leg_cache: dict = field(default_factory=dict)  # agents' path pieces along whole lanes, shared


# ---------------------------------------------------------------------------------------------
# Geometry helpers


def _reference_line(start: np.ndarray, heading: float, pieces: list[tuple[float, float]]) -> tuple[np.ndarray, ...]:
    """Integrate a piecewise-constant curvature line: pieces ``(length, kappa)``; 1 m sampling."""
    kappa = np.concatenate([np.full(max(1, int(round(length))), k) for length, k in pieces])
    ang = heading + np.concatenate([[0.0], np.cumsum(kappa)])
    mid = (ang[:-1] + ang[1:]) / 2
    xy = np.concatenate([[start], start + np.cumsum(np.stack([np.cos(mid), np.sin(mid)], -1), 0)])
    return np.arange(len(ang), dtype=np.float64), xy, ang


def _bezier(p0: np.ndarray, h0: float, p3: np.ndarray, h3: float, n: int = 48) -> np.ndarray:
    """Cubic Bézier ``[n, 2]`` leaving ``p0`` along ``h0`` and entering ``p3`` along ``h3``.

    Control lengths follow a circular arc's (4/3·tan(θ/4)/tan(θ/2) of the tangent legs), so a
    90° turn is within a few centimetres of a circle and its curvature is nearly constant."""
    d0 = np.array([math.cos(h0), math.sin(h0)])
    d3 = np.array([math.cos(h3), math.sin(h3)])
    chord = float(np.linalg.norm(p3 - p0))
    theta = abs(math.remainder(h3 - h0, 2 * math.pi))
    l0 = l3 = chord / 3
    if 0.3 < theta < 2.8:
        det = d0[0] * (-d3[1]) - d0[1] * (-d3[0])
        if abs(det) > 1e-6:
            rhs = p3 - p0
            t0 = (rhs[0] * (-d3[1]) - rhs[1] * (-d3[0])) / det
            t3 = (d0[0] * rhs[1] - d0[1] * rhs[0]) / det
            if t0 > 0 and t3 > 0:
                factor = 4 / 3 * math.tan(theta / 4) / math.tan(theta / 2)
                l0, l3 = factor * t0, factor * t3
    c = np.linspace(0.0, 1.0, n)[:, None]
    p1, p2 = p0 + l0 * d0, p3 - l3 * d3
    return (1 - c) ** 3 * p0 + 3 * (1 - c) ** 2 * c * p1 + 3 * (1 - c) * c**2 * p2 + c**3 * p3


def _even_points(points: np.ndarray, n: int) -> np.ndarray:
    """Batched chord-length resampling: ``[L, B, 2]`` -> ``[L, n, 2]`` (av2's ``interp_arc``)."""
    chord = np.hypot(*np.moveaxis(np.diff(points, axis=1), -1, 0))  # [L, B-1]
    cum = np.concatenate([np.zeros((len(points), 1)), np.cumsum(chord, 1)], 1)
    cum /= cum[:, -1:]
    f = np.linspace(0.0, 1.0, n)
    bins = np.clip((cum[:, None, :] <= f[None, :, None]).sum(-1), 1, points.shape[1] - 1)  # [L, n]
    rows = np.arange(len(points))[:, None]
    lo, hi = cum[rows, bins - 1], cum[rows, bins]
    w = ((f[None, :] - lo) / np.maximum(hi - lo, 1e-12))[..., None]
    return points[rows, bins - 1] * (1 - w) + points[rows, bins] * w


def midpoint_line(left: np.ndarray, right: np.ndarray, n: int = CENTERLINE_POINTS) -> np.ndarray:
    """Batched av2 ``compute_midpoint_line``: ``left``/``right`` ``[L, B, 2]`` -> ``[L, n, 2]``.

    Each boundary is resampled to ``n`` points equally spaced in chord length and the two are
    averaged: exactly what the AV2 reader rebuilds, so written scenes read back unchanged."""
    return (_even_points(left, n) + _even_points(right, n)) / 2


# ---------------------------------------------------------------------------------------------
# Roads and their lanes


def _road_style(rng: np.random.Generator, n_fwd: int, n_bwd: int, bike: bool) -> dict:
    return dict(
        n_lanes={1: n_fwd, -1: n_bwd},
        lane_width=float(rng.uniform(3.3, 3.8)),
        median=float(rng.uniform(1.0, 3.0)) if rng.random() < 0.2 else 0.0,
        bike_width=float(rng.uniform(1.5, 1.9)) if bike else 0.0,
        parking_width=2.4 if rng.random() < 0.4 else 0.0,
        speed_limit=float(rng.choice(SPEED_LIMITS_MPS, p=SPEED_LIMIT_P)),
    )


def _cut_stations(rng: np.random.Generator, length: float) -> np.ndarray:
    """Segment breaks ``[nseg + 1]``: pieces of 30-60 m, the last one at least 10 m."""
    cuts = [0.0]
    while length - cuts[-1] > 60.0:
        cuts.append(cuts[-1] + float(rng.uniform(30.0, 60.0)))
    if length - cuts[-1] < 10.0 and len(cuts) > 1:
        cuts.pop()
    cuts.append(length)
    return np.asarray(cuts)


def _add_lane(lanes: list[Lane], centre: np.ndarray, left: np.ndarray, right: np.ndarray, **kw) -> int:
    lane = Lane(idx=len(lanes), centerline=centre, left=left, right=right, **kw)
    lanes.append(lane)
    return lane.idx


def _road_lanes(road_index: int, road: Road, lanes: list[Lane], bike: bool) -> None:
    """Create every lane segment of ``road`` and its in-road links (successors, neighbours)."""
    ks_all = {d: list(range(road.n_lanes[d])) + ([-1] if bike else []) for d in (1, -1)}
    frac = np.linspace(0.0, 1.0, BOUNDARY_POINTS)
    starts, ends = road.breaks[:-1], road.breaks[1:]
    grid = starts[:, None] + (ends - starts)[:, None] * frac[None, :]  # [nseg, B] station order
    for direction, ks in ks_all.items():
        stations = grid if direction == 1 else grid[:, ::-1]
        for k in ks:
            offset = road.lane_offset(direction, k)
            width = road.bike_width if k < 0 else road.lane_width
            offsets = np.repeat([offset, offset + direction * width / 2, offset - direction * width / 2], stations.size)
            pts = road.points(np.tile(stations.ravel(), 3), offsets)[0].reshape(3, len(starts), BOUNDARY_POINTS, 2)
            ids = []
            for j, (a, b) in enumerate(zip(starts, ends)):
                ids.append(_add_lane(lanes, pts[0, j], pts[1, j], pts[2, j], lane_type="BIKE" if k < 0 else "VEHICLE",
                                     is_intersection=False, road=road_index, direction=direction, k=k,
                                     a=float(a), b=float(b)))
            road.seg_lanes[(direction, k)] = np.asarray(ids)
            order = ids if direction == 1 else ids[::-1]  # travel order
            for first, second in zip(order[:-1], order[1:]):
                lanes[first].successors.append(second)
                lanes[second].predecessors.append(first)
    for direction in (1, -1):
        for k in range(road.n_lanes[direction] - 1):
            for right_id, left_id in zip(road.seg_lanes[(direction, k)], road.seg_lanes[(direction, k + 1)]):
                lanes[right_id].left_nb = int(left_id)
                lanes[left_id].right_nb = int(right_id)


def _make_road(rng, start, heading, pieces, style, open_start=True) -> Road:
    st, xy, ang = _reference_line(np.asarray(start, dtype=np.float64), heading, pieces)
    road = Road(st=st, xy=xy, ang=ang, open_start=open_start, **style)
    road.breaks = _cut_stations(rng, road.length)
    return road


def _crossing(roads: list[Road], road_index: int, station: float, group: int = -1) -> Crossing:
    road = roads[road_index]
    hw_r, hw_l = road.curb_offset(1), road.curb_offset(-1)
    offsets = np.array([hw_r, hw_l])
    e1, _ = road.points(np.full(2, station - CROSSING_WIDTH_M / 2), offsets)
    e2, _ = road.points(np.full(2, station + CROSSING_WIDTH_M / 2), offsets)
    ends, _ = road.points(np.full(2, station), offsets)
    return Crossing(edge1=e1, edge2=e2, road=road_index, station=station, ends=ends, group=group)


def _road_polygon(road: Road, stations: Optional[np.ndarray] = None) -> np.ndarray:
    """Drivable area of one road: right curb forward, left curb backward ``[P, 2]``."""
    if stations is None:
        stations = np.linspace(0.0, road.length, max(2, int(road.length // 10) + 1))
    right, _ = road.points(stations, road.curb_offset(1))
    left, _ = road.points(stations[::-1], road.curb_offset(-1))
    return np.concatenate([right, left])


# ---------------------------------------------------------------------------------------------
# Layouts


def _lane_counts(rng: np.random.Generator) -> int:
    return int(rng.choice([1, 2, 3], p=[0.35, 0.5, 0.15]))


def _build_corridor(rng: np.random.Generator, curved: bool) -> RoadMap:
    """A straight or curved two-way road, 170-280 m, optional mid-block crosswalk (maybe signalised)."""
    length = float(rng.uniform(170.0, 280.0))
    n = _lane_counts(rng)
    bike = rng.random() < 0.35
    style = _road_style(rng, n, n if rng.random() < 0.85 else max(1, n - 1), bike)
    if curved:
        radius = float(rng.uniform(60.0, 250.0))
        sign = float(rng.choice([-1.0, 1.0]))
        if rng.random() < 0.4:  # S-curve
            pieces = [(length * 0.2, 0.0), (length * 0.35, sign / radius), (length * 0.45, -sign / radius)]
        else:
            arc = min(length * 0.7, radius * math.radians(110))
            pieces = [((length - arc) / 2, 0.0), (arc, sign / radius), ((length - arc) / 2, 0.0)]
    else:
        pieces = [(length, 0.0)]
    road = _make_road(rng, (-length / 2, 0.0), 0.0, pieces, style)
    # centre the layout on the road's midpoint
    road.xy -= road.xy[len(road.xy) // 2]
    roads = [road]
    lanes: list[Lane] = []
    _road_lanes(0, road, lanes, bike)
    rm = RoadMap(layout="curved" if curved else "straight", roads=roads, lanes=lanes, crossings=[],
                 drivable=[_road_polygon(road)], has_bike=bike)
    if rng.random() < 0.6:
        station = float(rng.uniform(0.35, 0.65) * road.length)
        signalised = rng.random() < 0.5
        group = 0 if signalised else -1
        rm.crossings.append(_crossing(roads, 0, station, group))
        road.crossings.append(0)
        if signalised:
            rm.n_groups = 1
            rm.phases = [((0,), float(rng.uniform(15.0, 30.0))), ((), float(rng.uniform(8.0, 15.0)))]
            rm.cycle_offset_s = float(rng.uniform(0.0, 60.0))
            for lane in lanes:
                lane.traffic_control = lane.a <= station <= lane.b
    return rm


def _build_intersection(rng: np.random.Generator, n_arms: int) -> RoadMap:
    """A four-way or T intersection: straight arms 55-110 m long, connectors, signals, crosswalks."""
    bike = rng.random() < 0.3
    n_major, n_minor = _lane_counts(rng), _lane_counts(rng)
    major = _road_style(rng, n_major, n_major, bike)
    minor = _road_style(rng, n_minor, n_minor, bike)
    base = np.array([0.0, 0.5, 1.0, 1.5]) * math.pi
    if n_arms == 3:
        base = base[:3]  # arms 0 and 2 are the through road, arm 1 the stem
    angles = base + rng.uniform(-1.0, 1.0, len(base)) * math.radians(8)
    styles = [major, minor, major, minor][: len(angles)]

    def hw(style: dict) -> float:
        return style["median"] / 2 + max(style["n_lanes"].values()) * style["lane_width"] + style["bike_width"] + style["parking_width"]

    roads: list[Road] = []
    lanes: list[Lane] = []
    for a, angle in enumerate(angles):
        cross = styles[(a + 1) % 2] if n_arms == 4 else (minor if a != 1 else major)
        radius = hw(cross) + float(rng.uniform(3.0, 7.0))
        start = radius * np.array([math.cos(angle), math.sin(angle)])
        road = _make_road(rng, start, float(angle), [(float(rng.uniform(55.0, 110.0)), 0.0)], dict(styles[a]),
                          open_start=False)
        roads.append(road)
        _road_lanes(a, road, lanes, bike)
    rm = RoadMap(layout="four_way" if n_arms == 4 else "t_junction", roads=roads, lanes=lanes, crossings=[],
                 drivable=[_star_polygon(roads)], arms=list(range(n_arms)), has_bike=bike)
    _connect_arms(rm, n_arms)
    _signal_plan(rng, rm, n_arms)
    for a in range(n_arms):
        if rng.random() < 0.85:
            rm.crossings.append(_crossing(roads, a, ARM_CROSSING_STATION_M))
            roads[a].crossings.append(len(rm.crossings) - 1)
    return rm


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
    if abs(relative) < math.radians(40):
        return "STRAIGHT"
    return "LEFT" if relative > 0 else "RIGHT"


def _group_of(n_arms: int, arm: int, turn: str) -> int:
    if n_arms == 4:  # (pair, straight+right | left)
        return 2 * (arm % 2) + (1 if turn == "LEFT" else 0)
    if arm == 1:  # the T's stem
        return 2
    return 1 if turn == "LEFT" else 0


def _connect_arms(rm: RoadMap, n_arms: int) -> None:
    """Connector lanes: right from the curb lane, left from the inner lane, straight lane-by-lane."""
    roads = rm.roads
    specs = []
    for a in range(n_arms):
        for b in range(n_arms):
            if a == b:
                continue
            turn = _turn_of(roads[a].ang[0], roads[b].ang[0])
            n_in, n_out = roads[a].n_lanes[-1], roads[b].n_lanes[1]
            if turn == "RIGHT":
                pairs = [(0, 0)]
            elif turn == "LEFT":
                pairs = [(n_in - 1, n_out - 1)]
            else:
                pairs = [(k, k) for k in range(min(n_in, n_out))] + ([(-1, -1)] if rm.has_bike else [])
            specs.extend((a, k_in, b, k_out, turn, _group_of(n_arms, a, turn)) for k_in, k_out in pairs)
    dense = np.stack([_connector_curve(roads, a, k_in, b, k_out) for a, k_in, b, k_out, _, _ in specs])
    even = _even_points(dense, BOUNDARY_POINTS)  # [C, B, 2]
    tangent = np.gradient(even, axis=1)
    tangent /= np.hypot(tangent[..., 0], tangent[..., 1])[..., None]
    normal = np.stack([-tangent[..., 1], tangent[..., 0]], -1)
    for spec, curve, centre, n in zip(specs, dense, even, normal):
        _add_connector(rm, *spec, curve, centre, n)


def _connector_curve(roads: list[Road], a: int, k_in: int, b: int, k_out: int) -> np.ndarray:
    in_road, out_road = roads[a], roads[b]
    p0, _ = in_road.points(np.zeros(1), in_road.lane_offset(-1, k_in))
    p3, _ = out_road.points(np.zeros(1), out_road.lane_offset(1, k_out))
    return _bezier(p0[0], float(in_road.ang[0] + math.pi), p3[0], float(out_road.ang[0]))


def _add_connector(rm: RoadMap, a: int, k_in: int, b: int, k_out: int, turn: str, group: int,
                   dense: np.ndarray, even: np.ndarray, normal: np.ndarray) -> None:
    roads, lanes = rm.roads, rm.lanes
    in_lane = int(roads[a].seg_lanes[(-1, k_in)][0])
    out_lane = int(roads[b].seg_lanes[(1, k_out)][0])
    width = roads[a].bike_width if k_in < 0 else roads[a].lane_width
    idx = _add_lane(lanes, even, even + normal * width / 2, even - normal * width / 2,
                    lane_type="BIKE" if k_in < 0 else "VEHICLE", is_intersection=True, dense=dense, turn=turn,
                    group=group, entry_road=a, exit_road=b, exit_k=k_out, traffic_control=True)
    lanes[idx].predecessors.append(in_lane)
    lanes[idx].successors.append(out_lane)
    lanes[in_lane].successors.append(idx)
    lanes[in_lane].traffic_control = True
    lanes[out_lane].predecessors.append(idx)
    rm.connectors[(a, k_in, turn)] = idx


def _signal_plan(rng: np.random.Generator, rm: RoadMap, n_arms: int) -> None:
    """Protected phases: 4-way [major S+R, major L, minor S+R, minor L]; T [through S+R, left into stem, stem]."""
    if n_arms == 4:
        rm.n_groups = 4
        rm.phases = [((0,), rng.uniform(14, 28)), ((1,), rng.uniform(5, 10)),
                     ((2,), rng.uniform(10, 22)), ((3,), rng.uniform(5, 10))]
    else:
        rm.n_groups = 3
        rm.phases = [((0,), rng.uniform(14, 28)), ((1,), rng.uniform(5, 10)), ((2,), rng.uniform(8, 18))]
    rm.phases = [(groups, float(seconds)) for groups, seconds in rm.phases]
    rm.clearance_s = float(rng.uniform(2.0, 3.0))
    cycle = sum(seconds + rm.clearance_s for _, seconds in rm.phases)
    rm.cycle_offset_s = float(rng.uniform(0.0, cycle))


def signal_red(rm: RoadMap, times_s: np.ndarray) -> np.ndarray:
    """``[G, S]`` bool: signal group g shows red (or clearance) at each time (seconds)."""
    red = np.ones((rm.n_groups, len(times_s)), dtype=bool)
    if not rm.phases:
        return red
    cycle = sum(seconds + rm.clearance_s for _, seconds in rm.phases)
    phase_time = np.mod(np.asarray(times_s) + rm.cycle_offset_s, cycle)
    start = 0.0
    for groups, seconds in rm.phases:
        green = (phase_time >= start) & (phase_time < start + seconds)
        for g in groups:
            red[g] &= ~green
        start += seconds + rm.clearance_s
    return red


def build_road_map(rng: np.random.Generator, layout_weights: tuple[float, ...]) -> RoadMap:
    """Draw a layout (``LAYOUTS``, weighted) and build it."""
    p = np.asarray(layout_weights, dtype=np.float64)
    layout = LAYOUTS[int(rng.choice(len(LAYOUTS), p=p / p.sum()))]
    if layout in ("straight", "curved"):
        return _build_corridor(rng, curved=layout == "curved")
    return _build_intersection(rng, 4 if layout == "four_way" else 3)
