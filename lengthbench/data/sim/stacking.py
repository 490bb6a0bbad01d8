"""All moving agents of a scene as flat arrays (``Agents``), ready for the vectorised simulation.

Leaders through the lane graph, without per-agent objects: each agent's path records, for every
lane it touches, the path station where that lane's own arc length is zero and the lane
arc-length range it covers (``Agents.lane_pack``). Agent j at arc length u of lane L is at
station ``start[i, L] + u`` of agent i's path if u is in i's range, so one ``[2N, N]`` gather per
step finds every leader (``dynamics``). All paths live in one flat array; one ``searchsorted``
locates all agents. Stacking also draws each agent's desired-speed schedule (``cues``: drift,
style swings, irregular slowdowns, pedestrians' pauses), builds its speed envelope (curvature and
the turn / lane-change preparation caps) and sets the per-agent numbers of the cues that act
inside the simulation loop (turn preparation, reaction lag, start-up delay, coasting horizon;
0 = off).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from lengthbench.data.sim.config import CROSSWALK_STOP_M, CURVATURE_FLOOR, SimConfig
from lengthbench.data.sim.cues import desired_speeds, speed_caps, turn_speed
from lengthbench.data.sim.paths import AgentPlan
from lengthbench.data.sim.roads import RoadMap
from lengthbench.data.sim.styles import AgentKind

__all__ = ["PATH_KEY_STRIDE", "Agents", "stack_agents"]

PATH_KEY_STRIDE = 1.0e5  # longer than any path (metres)
_ENVELOPE_STRIDE = 1.0e7  # larger than any speed budget (m²/s²): keeps the reverse cummin per agent
_SPEED_BUDGET_CAP = 1e6  # m²/s²: a straight stretch's speed budget (~1 km/s, never binding)
_PATH_END_MARGIN_M = 0.5  # agents stop this short of their path's last point
# a path covers a lane's arc lengths between its first and last point on it, plus this slack: an
# agent between one lane's last point and the next lane's first (points are up to ~0.6 m apart on
# connectors) is still seen on the lane it is tagged with
_LANE_RANGE_SLACK_M = 1.0
_SPLIT_VIEW_M = 10.0  # connectors leaving the same lane are a car width apart only ~10 m after the split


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
    reaction_lag: np.ndarray  # [N] s, car following (0 = reacts within the step)
    startup_delay: np.ndarray  # [N] s, moving off from a standstill (0 = at once)
    turn_edge: np.ndarray  # [N] path station where the intersection turn starts (NaN = none)
    turn_speed: np.ndarray  # [N] the driver's turning speed there (m/s)
    turn_prep: np.ndarray  # [N] s before the stop line the slowdown to it starts (0 = no preparation)
    coast_horizon: np.ndarray  # [N] s, coasting toward red lights and standing queues this far ahead (0 = none)
    coast_decel: np.ndarray  # [N] m/s², ... at this rate
    rows: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.intp))
    offset: np.ndarray = field(default_factory=lambda: np.zeros(0))
    lane_table: np.ndarray = field(default_factory=lambda: np.zeros(0))
    road_count: int = 0  # agents 0..R-1 use lanes; the rest are pedestrians (never leaders or followers)
    none_lane: int = 0  # L: the "no lane" index of lanes12

    def __post_init__(self) -> None:
        count = len(self.s_init)
        self.rows = np.arange(count)
        trailing_peds = count - (np.flatnonzero(~self.is_ped)[-1] + 1) if (~self.is_ped).any() else count
        self.road_count = count - trailing_peds  # spawn adds pedestrians last
        self.none_lane = self.lane_pack.shape[2] - 1
        self.offset = self.rows * PATH_KEY_STRIDE
        # [L+1, 3, R]: fast row gathers of the road users' lane tables
        self.lane_table = np.ascontiguousarray(self.lane_pack[:, : self.road_count].transpose(2, 0, 1))

    @property
    def ego(self) -> int:
        """Index of the ego vehicle."""
        return next(i for i, plan in enumerate(self.plans) if plan.is_ego)

    def locate(self, stations: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Flat index of the path point at or before each station (``[N]`` or ``[N, T]``) and the
        fraction towards the next point."""
        extra = (slice(None),) + (None,) * (stations.ndim - 1)
        shifted = stations + self.offset[extra]
        index = np.searchsorted(self.key, shifted, side="right") - 1
        index = np.minimum(np.maximum(index, self.first[extra]), self.last[extra] - 1)
        key0, key1 = self.key[index], self.key[index + 1]
        return index, np.minimum(np.maximum((shifted - key0) / np.maximum(key1 - key0, 1e-9), 0.0), 1.0)


def _owner(first: np.ndarray, last: np.ndarray) -> np.ndarray:
    """Agent index of every flat path point ``[F]``."""
    return np.repeat(np.arange(len(first)), last - first + 1)


def _flat_tangents(xy: np.ndarray, first: np.ndarray, last: np.ndarray) -> np.ndarray:
    """Unit tangents ``[F, 2]``: central differences inside each path, one-sided at its ends."""
    size = len(xy)
    agent = _owner(first, last)
    nxt = np.minimum(np.arange(size) + 1, last[agent])
    prv = np.maximum(np.arange(size) - 1, first[agent])
    tangent = xy[nxt] - xy[prv]
    norm = np.hypot(*tangent.T)
    return np.where(norm[:, None] > 1e-9, tangent / np.maximum(norm, 1e-9)[:, None], np.array([1.0, 0.0]))


def _flat_envelope(cum, tangent, first, last, a_lat, b_comf, caps) -> np.ndarray:
    """Speed envelope ``[F]``: min over points ahead of sqrt(v_limit² + 2·b·distance) (braking at b),
    where v_limit is the lower of the curve speed and the preparation ``caps`` ``[F]``."""
    size = len(cum)
    agent = _owner(first, last)
    angle = np.arctan2(tangent[:, 1], tangent[:, 0])
    nxt = np.minimum(np.arange(size) + 2, last[agent])
    prv = np.maximum(np.arange(size) - 2, first[agent])
    turn = np.abs(np.mod(angle[nxt] - angle[prv] + np.pi, 2 * np.pi) - np.pi)
    curvature = turn / np.maximum(cum[nxt] - cum[prv], 1e-6)
    budget = np.minimum(a_lat[agent] / np.maximum(curvature, CURVATURE_FLOOR), caps * caps) + 2 * b_comf[agent] * cum
    budget = np.minimum(budget, _SPEED_BUDGET_CAP) + agent * _ENVELOPE_STRIDE
    ahead = np.minimum.accumulate(budget[::-1])[::-1] - agent * _ENVELOPE_STRIDE
    return np.sqrt(np.maximum(ahead - 2 * b_comf[agent] * cum, 0.0))


def _lane_pack(plans: list[AgentPlan], road_map: RoadMap, agent: np.ndarray, cum, lane1, u1, lane2, u2) -> np.ndarray:
    """``[3, N, L+1]`` lane tables (see ``Agents.lane_pack``), from the first/last point on each lane.

    Connectors near the path but not on it are mapped too, as drivers see those cars: one that
    merges into a lane of the path (another movement into the same exit lane) by its distance to
    the merge point, so a car still inside the intersection there (held up by walkers on the exit's
    crosswalk, say) is a leader for the next phase's traffic; one that leaves the same lane as the
    path's connector, over its first ``_SPLIT_VIEW_M``, so a car waiting just past the split (a
    right-turner yielding to walkers) blocks the cars behind it."""
    n_lanes = len(road_map.lanes)
    width = n_lanes + 1
    start = np.full(len(plans) * width, np.nan)
    lo, hi = np.full_like(start, np.inf), np.full_like(start, -np.inf)
    for lanes, along in ((lane2, u2), (lane1, u1)):  # primary last: its lane_start wins
        keys = agent * width + lanes
        ids, first_point = np.unique(keys, return_index=True)
        _, reversed_last = np.unique(keys[::-1], return_index=True)
        last_point = len(keys) - 1 - reversed_last
        start[ids] = cum[first_point] - along[first_point]
        lo[ids] = np.minimum(lo[ids], cum[first_point])
        hi[ids] = np.maximum(hi[ids], cum[last_point])
    start = start.reshape(len(plans), width)
    lo, hi = lo.reshape(start.shape), hi.reshape(start.shape)
    for lane in road_map.lanes:
        if len(lane.predecessors) < 2:
            continue
        on_path = ~np.isnan(start[:, lane.idx])
        for other in lane.predecessors:
            merging = on_path & np.isnan(start[:, other])
            if road_map.lanes[other].dense is None or not merging.any():
                continue
            length = float(np.hypot(*np.diff(road_map.lanes[other].dense, axis=0).T).sum())
            start[merging, other] = start[merging, lane.idx] - length
            lo[merging, other], hi[merging, other] = start[merging, other], start[merging, lane.idx]
    for lane in road_map.lanes:
        for mine in lane.successors if len(lane.successors) > 1 else ():
            for other in lane.successors:
                splitting = ~np.isnan(start[:, mine]) & np.isnan(start[:, other])
                if other == mine or not splitting.any():
                    continue
                start[splitting, other] = lo[splitting, other] = start[splitting, mine]
                hi[splitting, other] = start[splitting, mine] + _SPLIT_VIEW_M
    start[:, n_lanes] = np.nan
    with np.errstate(invalid="ignore"):  # lanes off the path: inf - inf, NaN on purpose
        return np.stack([start, (lo + hi) / 2 - start, (hi - lo) / 2 + _LANE_RANGE_SLACK_M])


def stack_agents(rng: np.random.Generator, road_map: RoadMap, plans: list[AgentPlan], times: np.ndarray,
                 config: SimConfig) -> Agents:
    """Flatten the plans into ``Agents``; ``times`` ``[S]`` are the simulation times."""
    n_lanes, n_cross = len(road_map.lanes), len(road_map.crossings)
    n_cols = road_map.n_groups + 2 * n_cross
    sizes = np.array([len(plan.cum) for plan in plans])
    last = np.cumsum(sizes) - 1
    first = last - sizes + 1
    agent = np.repeat(np.arange(len(plans)), sizes)
    cum = np.concatenate([plan.cum for plan in plans])
    xy = np.concatenate([plan.xy for plan in plans])
    lane1 = np.concatenate([plan.lane1 for plan in plans])
    lane2 = np.concatenate([plan.lane2 for plan in plans])
    lane1, lane2 = np.where(lane1 < 0, n_lanes, lane1), np.where(lane2 < 0, n_lanes, lane2)
    u1 = np.concatenate([plan.u1 for plan in plans])
    u2 = np.concatenate([plan.u2 for plan in plans])
    tangent = _flat_tangents(xy, first, last)
    a_lat = np.array([plan.style.a_lat for plan in plans])
    b_comf = np.array([plan.style.b_comf for plan in plans])
    obstacles = np.full((len(plans), n_cols), np.nan)
    cross_station = np.full((len(plans), n_cross), np.nan)
    ped_in, ped_out = np.full(len(plans), np.nan), np.full(len(plans), np.nan)
    onehot = np.zeros((len(plans), n_cross), dtype=bool)
    for i, plan in enumerate(plans):
        for column, station in plan.obstacles:
            current = obstacles[i, column]
            obstacles[i, column] = station if np.isnan(current) else min(current, station)
            if road_map.n_groups <= column < road_map.n_groups + n_cross:
                cross_station[i, column - road_map.n_groups] = station + CROSSWALK_STOP_M
        if plan.ped_crossing is not None:
            crossing, ped_in[i], ped_out[i] = plan.ped_crossing
            onehot[i, crossing] = True
    caps = np.concatenate([speed_caps(plan.cum, plan.speed_caps) for plan in plans])
    habits = [plan.style.habits for plan in plans]
    return Agents(
        plans=plans, key=cum + agent * PATH_KEY_STRIDE, xy=xy, tangent=tangent,
        env=_flat_envelope(cum, tangent, first, last, a_lat, b_comf, caps), lanes12=np.stack([lane1, lane2], -1),
        first=first, last=last, lane_pack=_lane_pack(plans, road_map, agent, cum, lane1, u1, lane2, u2),
        obstacles=obstacles, path_end=cum[last] - _PATH_END_MARGIN_M,
        half_length=np.array([plan.style.length / 2 for plan in plans]),
        v0=desired_speeds(rng, plans, times, config), a_max=np.array([plan.style.a_max for plan in plans]),
        b_comf=b_comf, headway=np.array([plan.style.headway for plan in plans]),
        s0_jam=np.array([plan.style.s0 for plan in plans]),
        s_init=np.array([plan.s0 for plan in plans]),
        v_init=np.array([plan.v_init if plan.v_init is not None else -1.0 for plan in plans]),
        v_frac=rng.uniform(*config.initial_speed_frac, len(plans)),
        is_ped=np.array([plan.style.kind == AgentKind.PEDESTRIAN for plan in plans]), ped_in=ped_in,
        ped_out=ped_out, ped_onehot=onehot, cross_station=cross_station,
        reaction_lag=np.array([h.reaction_lag_s if config.reaction_lag else 0.0 for h in habits]),
        startup_delay=np.array([h.startup_delay_s if config.queue_dynamics else 0.0 for h in habits]),
        turn_edge=np.array([np.nan if plan.turn_edge is None else plan.turn_edge for plan in plans]),
        turn_speed=np.array([turn_speed(plan.style.habits, plan.turn) for plan in plans]),
        turn_prep=np.array([plan.style.habits.turn_prep_s if config.turn_preparation and plan.turn in ("LEFT", "RIGHT")
                            else 0.0 for plan in plans]),
        coast_horizon=np.array([h.coast_horizon_s if config.queue_dynamics else 0.0 for h in habits]),
        coast_decel=np.array([h.coast_decel for h in habits]),
    )
