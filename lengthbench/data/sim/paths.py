"""Agent paths: the fixed polyline each moving agent follows, tagged with the lanes it lies on.

Every moving agent follows a fixed geometric *path* (its route through the lane graph, or a
sidewalk walk: a polyline with points every ``PATH_STEP_M`` m along roads, every
``EXTENSION_STEP_M`` m on the straight runs beyond the map) and is simulated in one dimension
along it. Path following is lateral tracking of the route centreline with a small, persistent,
arc-length-indexed offset (so a stopped car does not drift); lane changes are part of the path
(a quintic lateral blend between two parallel lanes), and so are deliberate moves inside a lane
(``LateralShift``: toward the turn side before a turn, toward the target lane before a needed
lane change, ``cues``). Each point knows its primary and secondary lane and its arc length along
them: that is how leaders are found (``dynamics``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Optional

import numpy as np

from lengthbench.data.sim.config import EXTENSION_STEP_M, PATH_STEP_M
from lengthbench.data.sim.roads import RoadMap
from lengthbench.data.sim.styles import Style

__all__ = ["AgentPlan", "LateralShift", "RawPath", "Leg", "add_road_leg", "add_extension"]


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
    s0: float  # start station on the path
    start_lane: int = -1  # where it was spawned (lane, arc length on it), for spacing checks
    start_u: float = 0.0
    obstacles: list[tuple[int, float]] = field(default_factory=list)  # (column, path station)
    ped_crossing: Optional[tuple[int, float, float]] = None  # (crossing, s_in, s_out)
    turn: str = "NONE"
    turn_edge: Optional[float] = None  # path station where the intersection connector starts
    first_stop_line: float = float("inf")  # the first signal's stop line along the unshifted route (spawn checks)
    lane_change: Optional[tuple[float, float]] = None  # path stations of the blend
    lane_change_needed: bool = False  # the blend is a mandatory change (the turn needs the lane)
    speed_caps: list = field(default_factory=list)  # cues.SpeedCap: turn and lane-change preparation
    queued: bool = False
    v_init: Optional[float] = None
    slows_down: bool = False  # irregular slowdowns (config.slowdown_prob)
    pauses: bool = False
    standing: bool = False
    is_ego: bool = False


@dataclass(frozen=True)
class LateralShift:
    """A deliberate lateral move inside the lane: ``offset_m`` (+ = left) reached at the raw path station
    of point ``index`` plus ``at_m``, eased in over the ``before_m`` metres before it, held for
    ``hold_m`` and eased out over the ``after_m`` after that (quintic). While it holds, it replaces
    the habitual tracking offset."""

    index: int
    at_m: float
    before_m: float
    after_m: float
    offset_m: float
    hold_m: float = 0.0

    def weight(self, cum: np.ndarray, anchor: float) -> np.ndarray:
        """``[P]`` 0 → 1 → 0 around ``anchor`` (the raw station of ``index``) at raw stations ``cum``."""
        centre = anchor + self.at_m
        rise = _smoothstep5((cum - (centre - self.before_m)) / self.before_m)
        fall = 1.0 - _smoothstep5((cum - centre - self.hold_m) / self.after_m)
        return np.where(cum <= centre, rise, fall)


class RawPath:
    """Accumulates path points with lane tags (no resampling: lookups search the arc length)."""

    def __init__(self) -> None:
        self.parts: list[tuple[np.ndarray, ...]] = []
        self.count = 0
        self.base_cum = np.zeros(0)  # after ``finish``: arc length before any offset (what the route alone gives)

    def add(self, xy, lane1, u1, lane2=-1, u2=0.0) -> int:
        """Append points (dropping a first point that repeats the last one); returns the raw index
        of ``xy[0]``."""
        size = len(xy)
        skip = 1 if self.parts and abs(self.parts[-1][0][-1] - xy[0]).sum() < 1e-9 else 0
        columns = [np.asarray(xy)]
        for value, dtype in ((lane1, np.int64), (u1, np.float64), (lane2, np.int64), (u2, np.float64)):
            value = np.asarray(value, dtype=dtype)
            columns.append(np.full(size, value) if value.ndim == 0 else value)
        self.parts.append(tuple(column[skip:] for column in columns))
        first = self.count - skip
        self.count += size - skip
        return first

    def last_point(self) -> tuple[np.ndarray, np.ndarray, int, float]:
        """Last point, the one before it, its lane and arc length on it."""
        xy = np.concatenate([part[0][-2:] for part in self.parts[-2:]])
        last = self.parts[-1]
        return xy[-1], xy[-2], int(last[1][-1]), float(last[2][-1])

    def finish(self, wobble: tuple[float, float, float, float],
               shifts: tuple[LateralShift, ...] = ()) -> tuple[np.ndarray, ...]:
        """``xy`` with a lateral tracking offset, ``cum``, ``lane1``, ``u1``, ``lane2``, ``u2``.

        ``wobble`` = (bias m, sine amplitude m, wavelength m, phase rad) of the offset; ``shifts``
        blend deliberate moves in: ``(1 - Σ wₖ)·habitual + Σ wₖ·offsetₖ`` (weights scaled to sum <= 1)."""
        xy, lane1, u1, lane2, u2 = (np.concatenate(column) for column in zip(*self.parts, strict=True))
        bias, amplitude, wavelength, phase = wobble
        cum = self.base_cum = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(xy, axis=0).T))])
        if bias or amplitude or shifts:
            tangent = np.gradient(xy, axis=0)
            tangent /= np.maximum(np.hypot(*tangent.T), 1e-9)[:, None]
            offset = bias + amplitude * np.sin(cum * (2 * math.pi / wavelength) + phase)
            if shifts:
                weights = np.stack([shift.weight(cum, cum[shift.index]) for shift in shifts])  # [K, P]
                weights /= np.maximum(weights.sum(0), 1.0)  # overlapping moves share the lane
                moves = np.array([shift.offset_m for shift in shifts])
                offset = offset * (1.0 - weights.sum(0)) + moves @ weights
            xy = xy + np.stack([-tangent[:, 1], tangent[:, 0]], -1) * offset[:, None]
            cum = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(xy, axis=0).T))])
        return xy, cum, lane1, u1, lane2, u2


def _smoothstep5(progress: np.ndarray) -> np.ndarray:
    """The quintic 0 → 1 blend with zero speed and acceleration at both ends."""
    progress = np.clip(progress, 0.0, 1.0)
    return progress**3 * (10 - 15 * progress + 6 * progress * progress)


@dataclass
class Leg:
    """Travel along one road in lane ``rank`` (switching to ``target_rank`` over ``blend``)."""

    road: int
    direction: int
    rank: int
    st_from: float
    st_to: float
    target_rank: Optional[int] = None
    blend: Optional[tuple[float, float]] = None  # lane-change start/end, metres of travel from st_from
    needed: bool = False  # the lane change is mandatory (the turn ahead needs the target lane)

    @property
    def length(self) -> float:
        return abs(self.st_to - self.st_from)


def add_road_leg(raw: RawPath, road_map: RoadMap, leg: Leg, lane_len: np.ndarray, crossings_out: list) -> int:
    """Points every ``PATH_STEP_M`` m along the leg (lateral quintic blend during a lane change);
    returns the first index. Legs without a lane change are shared by many agents: cached on the map."""
    key = (leg.road, leg.direction, leg.rank, leg.st_from, leg.st_to) if leg.blend is None else None
    if key is not None and key in road_map.leg_cache:
        columns, crossings = road_map.leg_cache[key]
    else:
        columns, crossings = _road_leg_points(road_map, leg, lane_len)
        if key is not None:
            road_map.leg_cache[key] = (columns, crossings)
    first = raw.add(*columns)
    crossings_out.extend((crossing, first + index) for crossing, index in crossings)
    return first


def _road_leg_points(road_map: RoadMap, leg: Leg, lane_len: np.ndarray) -> tuple[tuple[np.ndarray, ...], list]:
    road = road_map.roads[leg.road]
    count = max(2, int(math.ceil(leg.length / PATH_STEP_M)) + 1)
    dist = np.linspace(0.0, leg.length, count)
    stations = leg.st_from + leg.direction * dist
    offset_from = road.lane_offset(leg.direction, leg.rank)
    seg = road.segment_of(stations)
    if leg.blend is not None:
        offset_to = road.lane_offset(leg.direction, leg.target_rank)
        progress = (dist - leg.blend[0]) / max(leg.blend[1] - leg.blend[0], 1e-6)
        offset = offset_from + (offset_to - offset_from) * _smoothstep5(progress)
        lanes_from = road.seg_lanes[(leg.direction, leg.rank)][seg]
        lanes_to = road.seg_lanes[(leg.direction, leg.target_rank)][seg]
        first_half = progress < 0.5
        lane1 = np.where(first_half, lanes_from, lanes_to)
        lane2 = np.where((progress > 0) & (progress < 1), np.where(first_half, lanes_to, lanes_from), -1)
    else:
        offset = np.full(count, offset_from)
        lane1 = road.seg_lanes[(leg.direction, leg.rank)][seg]
        lane2 = np.full(count, -1)
    xy, _ = road.points(stations, offset)
    seg_start, seg_end = road.breaks[seg], road.breaks[seg + 1]
    along = (stations - seg_start) if leg.direction == 1 else (seg_end - stations)
    stretch1 = lane_len[lane1] / (seg_end - seg_start)
    stretch2 = lane_len[np.maximum(lane2, 0)] / (seg_end - seg_start)
    crossings = [(c, int(round(abs(road_map.crossings[c].station - leg.st_from) / leg.length * (count - 1))))
                 for c in road.crossings
                 if min(leg.st_from, leg.st_to) <= road_map.crossings[c].station <= max(leg.st_from, leg.st_to)]
    return (xy, lane1, along * stretch1, lane2, along * stretch2), crossings


def add_extension(raw: RawPath, point: np.ndarray, heading: float, length: float, lane: int, u_at_point: float,
                  backwards: bool) -> None:
    """A straight run beyond the map (points every ``EXTENSION_STEP_M`` m: straight lines need no more)."""
    points = max(2, int(length // EXTENSION_STEP_M) + 1)
    dist = np.linspace(length, 0.0, points)[:-1] if backwards else np.linspace(0.0, length, points)[1:]
    sign = -1.0 if backwards else 1.0
    xy = point + sign * dist[:, None] * np.array([math.cos(heading), math.sin(heading)])
    raw.add(xy, lane, u_at_point + sign * dist)
