"""Road and lane geometry of the built-in scenes: the map model, curves, signals (layouts: ``layouts``).

Everything here is in a *local* frame (metres, the layout's centre near the origin); the
observation model (``observe``) rotates and translates the finished scene into city coordinates.

Model. A ``Road`` is a reference line (its centre) sampled every metre; lanes are constant
lateral offsets from it. Right-hand traffic: *forward* lanes (direction +1) drive along increasing
station on the right of the reference line, *backward* lanes (-1) on its left. A lane's ``rank``
counts from the curb (0 = rightmost vehicle lane); ``rank = -1`` is the bike lane at the curb side.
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
from typing import Optional

import numpy as np

from lengthbench.data.sim.config import CENTERLINE_POINTS, LAYOUTS, STOP_BACK_M

__all__ = [
    "LAYOUTS",
    "STOP_BACK_M",
    "Road",
    "Lane",
    "Crossing",
    "RoadMap",
    "reference_line",
    "bezier",
    "even_points",
    "midpoint_line",
    "signal_red",
]


@dataclass
class Road:
    """A road: reference line ``xy`` ``[R, 2]`` with ``stations`` ``[R]`` and ``headings`` ``[R]``."""

    stations: np.ndarray
    xy: np.ndarray
    headings: np.ndarray
    n_lanes: dict[int, int]
    lane_width: float
    median: float
    bike_width: float
    parking_width: float
    speed_limit: float
    breaks: np.ndarray = field(default_factory=lambda: np.zeros(0))
    seg_lanes: dict[tuple[int, int], np.ndarray] = field(default_factory=dict)  # (dir, rank) -> lane idx per segment
    crossings: list[int] = field(default_factory=list)
    open_start: bool = True  # station 0 is a map boundary (not an intersection)

    @property
    def length(self) -> float:
        return float(self.stations[-1])

    def points(self, stations: np.ndarray, offset) -> tuple[np.ndarray, np.ndarray]:
        """Points ``[n, 2]`` at lateral ``offset`` (scalar or ``[n]``, + = left of the reference) and headings."""
        stations = np.asarray(stations, dtype=np.float64)
        heading = np.interp(stations, self.stations, self.headings)
        out = np.empty(stations.shape + (2,))
        out[..., 0] = np.interp(stations, self.stations, self.xy[:, 0]) - np.sin(heading) * offset
        out[..., 1] = np.interp(stations, self.stations, self.xy[:, 1]) + np.cos(heading) * offset
        return out, heading

    def lane_offset(self, direction: int, rank: int) -> float:
        count = self.n_lanes[direction]
        if rank >= 0:
            magnitude = self.median / 2 + (count - 1 - rank + 0.5) * self.lane_width
        else:
            magnitude = self.median / 2 + count * self.lane_width + self.bike_width / 2
        return -direction * magnitude

    def curb_offset(self, direction: int) -> float:
        count = self.n_lanes[direction]
        return -direction * (self.median / 2 + count * self.lane_width + self.bike_width + self.parking_width)

    def parking_offset(self, direction: int) -> float:
        return self.curb_offset(direction) + direction * self.parking_width / 2

    def segment_of(self, stations: np.ndarray) -> np.ndarray:
        """Segment index ``[n]`` (station order) of each station."""
        return np.clip(np.searchsorted(self.breaks, stations, side="right") - 1, 0, len(self.breaks) - 2)


@dataclass
class Lane:
    """A lane segment in the making (local frame). Road lanes know their road, direction, rank and
    station span ``start..end``."""

    idx: int
    lane_type: str
    centerline: np.ndarray
    left: np.ndarray
    right: np.ndarray
    is_intersection: bool
    road: int = -1
    direction: int = 0
    rank: int = 0
    start: float = 0.0
    end: float = 0.0
    dense: Optional[np.ndarray] = None  # connectors: [D, 2] dense centre path for the vehicles
    turn: str = "NONE"  # connectors: LEFT / RIGHT / STRAIGHT
    group: int = -1  # connectors: signal group
    entry_road: int = -1  # connectors: incoming arm road / exit arm road and lane rank
    exit_road: int = -1
    exit_rank: int = 0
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
    connectors: dict[tuple[int, int, str], int] = field(default_factory=dict)  # (arm road, rank, turn) -> lane
    has_bike: bool = False
    leg_cache: dict = field(default_factory=dict)  # agents' path pieces along whole lanes, shared


# ---------------------------------------------------------------------------------------------
# Curves


def reference_line(start: np.ndarray, heading: float, pieces: list[tuple[float, float]]) -> tuple[np.ndarray, ...]:
    """Integrate a piecewise-constant curvature line: pieces ``(length, curvature)``; 1 m sampling.

    Returns stations ``[R]``, points ``[R, 2]`` and headings ``[R]``."""
    curvature = np.concatenate([np.full(max(1, int(round(length))), kappa) for length, kappa in pieces])
    headings = heading + np.concatenate([[0.0], np.cumsum(curvature)])
    mid = (headings[:-1] + headings[1:]) / 2
    xy = np.concatenate([[start], start + np.cumsum(np.stack([np.cos(mid), np.sin(mid)], -1), 0)])
    return np.arange(len(headings), dtype=np.float64), xy, headings


def bezier(p0: np.ndarray, h0: float, p3: np.ndarray, h3: float, num_points: int = 48) -> np.ndarray:
    """Cubic Bézier ``[num_points, 2]`` leaving ``p0`` along ``h0`` and entering ``p3`` along ``h3``.

    Control lengths follow a circular arc's (4/3·tan(θ/4)/tan(θ/2) of the tangent legs), so a
    90° turn is within a few centimetres of a circle and its curvature is nearly constant."""
    d0 = np.array([math.cos(h0), math.sin(h0)])
    d3 = np.array([math.cos(h3), math.sin(h3)])
    chord = float(np.linalg.norm(p3 - p0))
    theta = abs(math.remainder(h3 - h0, 2 * math.pi))
    l0 = l3 = chord / 3
    if 0.3 < theta < 2.8:  # between a near-straight and a near-U-turn: intersect the tangent legs
        det = d0[0] * (-d3[1]) - d0[1] * (-d3[0])
        if abs(det) > 1e-6:
            rhs = p3 - p0
            t0 = (rhs[0] * (-d3[1]) - rhs[1] * (-d3[0])) / det
            t3 = (d0[0] * rhs[1] - d0[1] * rhs[0]) / det
            if t0 > 0 and t3 > 0:
                factor = 4 / 3 * math.tan(theta / 4) / math.tan(theta / 2)
                l0, l3 = factor * t0, factor * t3
    param = np.linspace(0.0, 1.0, num_points)[:, None]
    p1, p2 = p0 + l0 * d0, p3 - l3 * d3
    return (1 - param) ** 3 * p0 + 3 * (1 - param) ** 2 * param * p1 + 3 * (1 - param) * param**2 * p2 + param**3 * p3


def even_points(points: np.ndarray, num_points: int) -> np.ndarray:
    """Batched chord-length resampling: ``[L, B, 2]`` -> ``[L, num_points, 2]`` (av2's ``interp_arc``)."""
    chord = np.hypot(*np.moveaxis(np.diff(points, axis=1), -1, 0))  # [L, B-1]
    cum = np.concatenate([np.zeros((len(points), 1)), np.cumsum(chord, 1)], 1)
    cum /= cum[:, -1:]
    fraction = np.linspace(0.0, 1.0, num_points)
    bins = np.clip((cum[:, None, :] <= fraction[None, :, None]).sum(-1), 1, points.shape[1] - 1)  # [L, num_points]
    rows = np.arange(len(points))[:, None]
    lo, hi = cum[rows, bins - 1], cum[rows, bins]
    weight = ((fraction[None, :] - lo) / np.maximum(hi - lo, 1e-12))[..., None]
    return points[rows, bins - 1] * (1 - weight) + points[rows, bins] * weight


def midpoint_line(left: np.ndarray, right: np.ndarray, num_points: int = CENTERLINE_POINTS) -> np.ndarray:
    """Batched av2 ``compute_midpoint_line``: ``left``/``right`` ``[L, B, 2]`` -> ``[L, num_points, 2]``.

    Each boundary is resampled to ``num_points`` points equally spaced in chord length and the two are
    averaged: exactly what the AV2 reader rebuilds, so written scenes read back unchanged."""
    return (even_points(left, num_points) + even_points(right, num_points)) / 2


# ---------------------------------------------------------------------------------------------
# Signals


def signal_red(road_map: RoadMap, times_s: np.ndarray) -> np.ndarray:
    """``[G, S]`` bool: signal group g shows red (or clearance) at each time (seconds)."""
    red = np.ones((road_map.n_groups, len(times_s)), dtype=bool)
    if not road_map.phases:
        return red
    cycle = sum(seconds + road_map.clearance_s for _, seconds in road_map.phases)
    phase_time = np.mod(np.asarray(times_s) + road_map.cycle_offset_s, cycle)
    start = 0.0
    for groups, seconds in road_map.phases:
        green = (phase_time >= start) & (phase_time < start + seconds)
        for group in groups:
            red[group] &= ~green
        start += seconds + road_map.clearance_s
    return red
