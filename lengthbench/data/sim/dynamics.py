"""The vectorised simulation of the built-in scenes: IDM along each agent's path, ballistic steps.

Each agent moves in one dimension along its path (``paths``): station ``s`` and speed ``v``.
Longitudinal control is IDM (Treiber et al. 2000) against: the nearest leader found through the
lane graph (``stacking``), stop lines of red signals, crosswalks occupied by pedestrians, and a
curvature speed envelope (each driver's comfortable lateral acceleration, reached by braking at
their comfortable deceleration). Pedestrians wait at a crosswalk while a car approaches.
Integration is the ballistic update at ``SIM_STEP_S`` = 0.2 s (exact for piecewise-constant
acceleration; the step doubles as a reaction time); the 10 Hz scenario is sampled from it
exactly (``SimTrace.sample``).

Long-range cues acting here (``config.MECHANISMS``; per-agent numbers from ``stacking``, 0 = off):
the slowdown of ``turn_preparation`` (from 3-6 s before the stop line, at the constant rate that
reaches the driver's turning speed at the turn, from whatever speed it has); ``reaction_lag``
(``_Lag``: car following on the leader's state of 0.6-1.4 s ago, with a safety net for
situations that need more than 4 m/s²); ``queue_dynamics`` (standing vehicles move off 0.8-1.6 s
after the car ahead moves or the light turns green, one after another; drivers lift off the
throttle and coast once a red stop line or a standing queue is 6-10 s ahead).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from lengthbench.data.sim.config import (
    B_MAX_MPS2,
    B_STOP_MPS2,
    CROSSWALK_CLEAR_M,
    EMERGENCY_DECEL_MPS2,
    ENVELOPE_LOOKAHEAD_S,
    FREE_DECEL_FACTOR,
    FREE_RELAX_S,
    IDM_MIN_GAP_M,
    MOVING_MPS,
    OBSTACLE_COMMIT_M,
    OBSTACLE_PAST_M,
    PED_STOP_DECEL_MPS2,
    PED_YIELD_GAP_M,
    PED_YIELD_GAP_S,
    STANDSTILL_MPS,
    STARTUP_CLEAR_M,
    STOP_BACK_M,
)
from lengthbench.data.sim.stacking import Agents

__all__ = ["SimTrace", "simulate", "true_states"]


@dataclass
class SimTrace:
    """State at each simulation time ``[S, N]``: station, speed, the acceleration applied until the
    next time, the gap to the leader (inf = none) and the leader's index (-1 = none)."""

    station: np.ndarray
    speed: np.ndarray
    accel: np.ndarray
    gap: np.ndarray
    leader: np.ndarray

    def sample(self, sim_times: np.ndarray, times: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Exact states at ``times`` ``[T]`` (within the simulated span) under the ballistic update:
        stations, speeds and gaps, ``[T, N]`` each."""
        step = np.minimum(np.searchsorted(sim_times, times + 1e-9, side="right") - 1, len(sim_times) - 1)
        tau = (times - sim_times[step])[:, None]
        return _ballistic(self.station[step], self.speed[step], self.accel[step], tau) + (self.gap[step],)


def _ballistic(station, speed, accel, dt):
    """Constant acceleration over ``dt``, stopping (not reversing) when the speed reaches zero."""
    speed_new = speed + accel * dt
    stops = speed_new < 0.0
    station_new = np.where(stops, station - speed * speed / (2.0 * np.minimum(accel, -1e-9)),
                           station + (speed + 0.5 * accel * dt) * dt)
    return station_new, np.maximum(speed_new, 0.0)


def _leaders(agents: Agents, station: np.ndarray, idx: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Leader station on each agent's own path ``[N]`` (inf = none) and the leader's index ``[N]``.

    Among the R road users (pedestrians have none), the occupants of the ``[K, R]`` search are
    every agent on its primary lane, agents on their secondary lane (a lane change in progress
    occupies both) and agents whose rear is on another lane than their centre (a car whose front
    has entered a turn connector still blocks the lane it is leaving); column i is the follower.
    Stations are the occupant's centre, mapped onto i's path."""
    count = agents.road_count
    road, here, half = agents.rows[:count], station[:count], agents.half_length[:count]
    rear = here - half
    rear_idx = np.minimum(np.searchsorted(agents.key, rear + agents.offset[:count], side="right") - 1,
                          agents.last[:count] - 1)
    primary, secondary = agents.lanes12[idx[:count]].T
    rear_lane = agents.lanes12[rear_idx, 0]
    changing = np.flatnonzero(secondary != agents.none_lane)
    leaving = np.flatnonzero((rear_lane != primary) & (rear_lane != secondary))
    occupant = np.concatenate((road, changing, leaving))  # [K]
    lanes = np.concatenate((primary, secondary[changing], rear_lane[leaving]))
    point = np.concatenate((here, here[changing], rear[leaving]))  # the occupant's point tested on that lane
    table = agents.lane_table[lanes]  # [K, 3, R]
    along = point - table[np.arange(len(occupant)), 0, occupant]  # ... as an arc length along the lane
    centre = np.concatenate((np.zeros(count + len(changing)), half[leaving]))  # rear rows: back to the centre
    mapped = table[:, 0, :] + (along + centre)[:, None]
    ok = ((np.abs(along[:, None] - table[:, 1, :]) <= table[:, 2, :]) & (mapped > here)
          & (occupant[:, None] != road[None, :]))
    mapped = np.where(ok, mapped, np.inf)
    row = np.argmin(mapped, axis=0)
    lead_station, leader = np.full(len(station), np.inf), np.zeros(len(station), dtype=np.intp)
    lead_station[:count], leader[:count] = mapped[row, road], occupant[row]
    return lead_station, leader


def simulate(agents: Agents, red: np.ndarray, dts: np.ndarray) -> SimTrace:
    """Integrate all agents over ``S = len(dts)`` steps (ballistic update, IDM); ``red`` ``[G, S]``.

    Each step perceives leaders, signals and crosswalks once: the step (0.2 s) acts as a reaction
    time. On top, per agent (0 = off, ``stacking``): ``turn_prep`` s before the stop line of a turn
    the driver slows at the constant rate that reaches ``turn_speed`` at the turn, car following
    reacts to the leader's state of ``reaction_lag`` s ago, a standing vehicle moves off
    ``startup_delay`` s after the way clears, and a driver coasts at ``coast_decel`` once a red
    stop line or a standing queue is within ``coast_horizon`` s (IDM then brakes as before)."""
    count, steps = len(agents.s_init), len(dts)
    n_groups, n_cross = red.shape[0], agents.cross_station.shape[1]
    crossers = bool(agents.ped_onehot.any())
    red_t = np.ascontiguousarray(red.T)
    v0_t = np.ascontiguousarray(agents.v0.T)
    station = agents.s_init.copy()
    out_station, out_speed, out_accel, out_gap = (np.empty((steps, count)) for _ in range(4))
    out_leader = np.empty((steps, count), dtype=np.intp)
    active = np.zeros(agents.obstacles.shape[1], dtype=bool)
    half = agents.half_length
    near_lo = -(half + CROSSWALK_CLEAR_M)[:, None]
    inv_2b_stop = 1.0 / (2.0 * np.where(agents.is_ped, PED_STOP_DECEL_MPS2, B_STOP_MPS2))
    inv_sqrt_ab = 1.0 / (2.0 * np.sqrt(agents.a_max * agents.b_comf))
    free_floor = -FREE_DECEL_FACTOR * agents.b_comf
    a_max, headway, s0_jam, env = agents.a_max, agents.headway, agents.s0_jam, agents.env
    key, offset = agents.key, agents.offset
    last = agents.last - 1
    lag = _Lag(agents.reaction_lag, dts[0]) if (agents.reaction_lag > 0).any() else None
    coasting = agents.coast_horizon > 0
    any_coasting = bool(coasting.any())
    preparing = agents.turn_prep > 0
    any_preparing = bool(preparing.any())
    turn_speed_sq = np.where(preparing, agents.turn_speed, 0.0) ** 2
    delayed = agents.startup_delay > 0
    any_delayed = bool(delayed.any())
    waited = np.zeros(count)
    speed = _initial_speeds(agents, station, red[:, 0])
    for t in range(steps):
        idx = np.minimum(np.searchsorted(key, station + offset, side="right") - 1, last)
        lead_station, leader = _leaders(agents, station, idx)
        gap = lead_station - station - half - half[leader]
        out_station[t], out_speed[t], out_gap[t] = station, speed, gap
        out_leader[t] = np.where(np.isfinite(gap), leader, -1)
        # what the driver acts on: the leader now, or as seen reaction_lag ago (extrapolated)
        seen_gap, seen_lead_speed = (gap, speed[leader]) if lag is None else lag.perceive(
            t, gap, leader, out_speed, out_gap, out_leader)
        # obstacles: red signals, occupied crosswalks (vehicles), approaching traffic (pedestrians)
        active[:n_groups] = red_t[t]
        if crossers:
            on = (station >= agents.ped_in) & (station <= agents.ped_out)
            active[n_groups:n_groups + n_cross] = agents.ped_onehot[on].any(0)
            ahead = agents.cross_station - station[:, None]
            near = ((ahead > near_lo) & (ahead < np.maximum(PED_YIELD_GAP_M, PED_YIELD_GAP_S * speed)[:, None])
                    & (speed > MOVING_MPS)[:, None])
            active[n_groups + n_cross:] = near.any(0)
        to_obstacle = agents.obstacles - (station + half)[:, None]
        # past it, or too close to stop: ignore
        threshold = np.maximum(speed * speed * inv_2b_stop - OBSTACLE_COMMIT_M, -OBSTACLE_PAST_M)
        obstacle_gap = np.where(active & (to_obstacle > threshold[:, None]), to_obstacle, np.inf).min(1, initial=np.inf)
        # free-road term, with the curve envelope looked up slightly ahead
        look = np.minimum(np.searchsorted(key, station + ENVELOPE_LOOKAHEAD_S * speed + offset, side="right") - 1, last)
        desired = np.minimum(v0_t[t], env[look])
        ratio = speed / np.maximum(desired, 1e-3)
        ratio *= ratio
        free = np.where(speed < desired, a_max * (1.0 - ratio * ratio),
                        np.maximum(free_floor, (desired - speed) * (1.0 / FREE_RELAX_S)))
        if any_preparing:
            free = _prepare_turns(agents, preparing, turn_speed_sq, station, speed, free)
        if any_coasting:
            free = _coast(agents, coasting, speed, free, obstacle_gap, seen_gap, seen_lead_speed)
        # IDM interaction with the leader and with the nearest obstacle (a standing leader)
        vt, vk = speed * headway, speed * inv_sqrt_ab
        obstacle_term = (vt + vk * speed + s0_jam) / np.maximum(obstacle_gap, IDM_MIN_GAP_M)
        accel = _idm(free, speed, gap, speed[leader], vt, vk, s0_jam, obstacle_term, a_max)
        if lag is not None:  # acts on what it saw, unless the situation now needs hard braking (safety net)
            accel_seen = _idm(free, speed, seen_gap, seen_lead_speed, vt, vk, s0_jam, obstacle_term, a_max)
            accel = np.where(accel < -EMERGENCY_DECEL_MPS2, np.minimum(accel, accel_seen), accel_seen)
        if any_delayed:
            accel, waited = _hold_standing(agents, delayed, waited, speed, accel, gap, speed[leader], dts[t])
        dt = dts[t]
        speed_new = speed + accel * dt
        station_new = station + (speed + 0.5 * dt * accel) * dt
        stops = speed_new < 0.0
        if stops.any():  # ballistic update: stop, do not reverse
            station_new[stops] = station[stops] - speed[stops] ** 2 / (2.0 * accel[stops])
            speed_new[stops] = 0.0
        at_end = station_new >= agents.path_end
        if at_end.any():  # pedestrians at the end of their walk stand still
            accel[at_end], station_new[at_end], speed_new[at_end] = 0.0, station[at_end], 0.0
        out_accel[t] = accel
        station, speed = station_new, speed_new
    return SimTrace(out_station, out_speed, out_accel, out_gap, out_leader)


def _prepare_turns(agents: Agents, preparing, turn_speed_sq, station, speed, free) -> np.ndarray:
    """The free-road term ``[N]`` of drivers ``turn_prep`` s (at their speed) before a turn's stop
    line: at most the constant rate that reaches the turning speed at the turn (a slow car speeds
    up to it at most)."""
    to_turn = agents.turn_edge - station
    with np.errstate(invalid="ignore"):  # NaN: no turn ahead
        soon = (to_turn > 0) & (to_turn - STOP_BACK_M < agents.turn_prep * speed)
    rate = (turn_speed_sq - speed * speed) / (2.0 * np.maximum(to_turn, 1.0))
    return np.where(preparing & soon, np.minimum(free, rate), free)


def _coast(agents: Agents, coasting, speed, free, obstacle_gap, seen_gap, seen_lead_speed) -> np.ndarray:
    """The free-road term ``[N]`` of drivers with a red stop line or a standing queue within
    ``coast_horizon`` s: off the throttle, coasting at ``coast_decel`` (or braking harder)."""
    standing_gap = np.where(seen_lead_speed < MOVING_MPS, seen_gap, np.inf)
    soon = np.minimum(obstacle_gap, standing_gap) < agents.coast_horizon * speed
    return np.where(coasting & soon & (speed > MOVING_MPS), np.minimum(free, -agents.coast_decel), free)


def _hold_standing(agents: Agents, delayed, waited, speed, accel, gap, lead_speed, dt) -> tuple[np.ndarray, ...]:
    """Start-up delays: a standing vehicle (no creeping) moves off once the way has been clear
    (the car ahead moving, or ``STARTUP_CLEAR_M`` beyond the jam distance) for ``startup_delay``
    s. Returns the acceleration ``[N]`` and the time each has waited so far ``[N]``."""
    standing = delayed & (speed < STANDSTILL_MPS)
    if not standing.any():
        return accel, np.zeros_like(waited)
    clear = (lead_speed > MOVING_MPS) | (gap > agents.s0_jam + STARTUP_CLEAR_M)
    waited = np.where(standing & clear & (accel > 0), waited + dt, 0.0)
    return np.where(standing & (waited < agents.startup_delay), np.minimum(accel, 0.0), accel), waited


def _idm(free, speed, lead_gap, lead_speed, vt, vk, s0_jam, obstacle_term, a_max) -> np.ndarray:
    """IDM acceleration ``[N]``: the free-road term minus the interaction with the leader (at
    ``lead_gap``, ``lead_speed``) or the obstacle (its term precomputed), clipped to [-8 m/s², a_max]."""
    s_star = np.maximum(0.0, vt + vk * (speed - lead_speed)) + s0_jam
    inter = np.maximum(s_star / np.maximum(lead_gap, IDM_MIN_GAP_M), obstacle_term)
    return np.minimum(np.maximum(free - a_max * inter * inter, -B_MAX_MPS2), a_max)


class _Lag:
    """Car following with a reaction lag (Treiber, Kesting & Helbing 2006): the driver sees the
    leader's speed and the gap as they were ``lag`` s ago (linear between simulation steps) and
    extrapolates the gap at the speeds then: ``ŝ = s(t-τ) + τ·(v_lead(t-τ) - v(t-τ))``. A leader
    that was not the leader then (a cut-in, a turn) is seen at once."""

    def __init__(self, lag: np.ndarray, step_s: float) -> None:
        count = len(lag)
        steps = lag / step_s
        newer = np.floor(steps).astype(np.intp)
        self.lag, self.weight = lag, steps - newer  # weight: share of the older history row
        self.first_step = np.where(lag > 0, newer + 1, np.iinfo(np.intp).max)  # from here on, history exists
        self.rows = np.arange(count)
        self.back = newer * count  # flat offset of the newer row from row t
        self.count = count

    def perceive(self, t: int, gap, leader, speed, gaps, leaders) -> tuple[np.ndarray, np.ndarray]:
        """Seen gap and leader speed ``[N]`` at step ``t`` from the histories ``[S, N]`` (rows <= t filled)."""
        ok = t >= self.first_step
        newer = np.where(ok, t * self.count - self.back, self.count)  # flat offsets of row t - lag (rounded down)
        older = newer - self.count
        speed_flat, gap_flat, leader_flat = speed.ravel(), gaps.ravel(), leaders.ravel()
        w = self.weight
        lead_speed = np.where(ok, (1.0 - w) * speed_flat[newer + leader] + w * speed_flat[older + leader],
                              speed[t, leader])
        own_newer, own_older = newer + self.rows, older + self.rows
        same = ok & (leader_flat[own_newer] == leader) & (leader_flat[own_older] == leader)
        with np.errstate(invalid="ignore"):  # inf gaps of rows that are not used
            extrapolated = ((1.0 - w) * gap_flat[own_newer] + w * gap_flat[own_older]
                            + self.lag * (lead_speed - (1.0 - w) * speed_flat[own_newer] - w * speed_flat[own_older]))
        return np.where(same & np.isfinite(gap), extrapolated, gap), lead_speed


def _initial_speeds(agents: Agents, station: np.ndarray, red0: np.ndarray) -> np.ndarray:
    """Start at 70-100 % of the curve-limited desired speed, capped so every agent can still keep
    its headway to the leader and stop for a red light (the warm-up settles the rest)."""
    idx, _ = agents.locate(station)
    base = np.minimum(agents.v0[:, 0], agents.env[idx]) * agents.v_frac
    lead_station, leader = _leaders(agents, station, idx)
    gap = lead_station - station - agents.half_length - agents.half_length[leader]
    base = np.minimum(base, np.maximum(gap - agents.s0_jam, 0.0) / agents.headway)
    signal = agents.obstacles[:, : len(red0)]
    to_stop = np.where(red0[None, :], signal - station[:, None] - agents.half_length[:, None], np.inf)
    to_stop = np.where(to_stop > 0, to_stop, np.inf).min(1, initial=np.inf)
    base = np.minimum(base, np.sqrt(2.0 * agents.b_comf * np.maximum(to_stop - agents.s0_jam, 0.0)))
    return np.where(agents.v_init >= 0, agents.v_init, np.where(agents.is_ped, agents.v0[:, 0], base))


def true_states(agents: Agents, station: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Noise-free positions ``[N, T, 2]`` and headings ``[N, T]`` (local frame) at stations ``[T, N]``."""
    index, weight = agents.locate(station.T)
    weight = weight[..., None]
    pos = agents.xy[index] * (1 - weight) + agents.xy[index + 1] * weight
    tangent = agents.tangent[index] * (1 - weight) + agents.tangent[index + 1] * weight
    return pos, np.arctan2(tangent[..., 1], tangent[..., 0])
