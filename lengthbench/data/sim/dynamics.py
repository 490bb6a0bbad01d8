"""The vectorised simulation of the built-in scenes: IDM along each agent's path, ballistic steps.

Each agent moves in one dimension along its path (``paths``): station ``s`` and speed ``v``.
Longitudinal control is IDM (Treiber et al. 2000) against: the nearest leader found through the
lane graph (``stacking``), stop lines of red signals, crosswalks occupied by pedestrians, and a
curvature speed envelope (each driver's comfortable lateral acceleration, reached by braking at
their comfortable deceleration). Pedestrians wait at a crosswalk while a car approaches.
Integration is the ballistic update at ``SIM_STEP_S`` = 0.2 s (exact for piecewise-constant
acceleration; the step doubles as a reaction time); the 10 Hz scenario is sampled from it
exactly (``SimTrace.sample``).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from lengthbench.data.sim.config import (
    B_MAX_MPS2,
    B_STOP_MPS2,
    CROSSWALK_CLEAR_M,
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
)
from lengthbench.data.sim.stacking import Agents

__all__ = ["SimTrace", "simulate", "true_states"]


@dataclass
class SimTrace:
    """State at each simulation time ``[S, N]``: station, speed, the acceleration applied until the
    next time, and the gap to the leader (inf = none)."""

    station: np.ndarray
    speed: np.ndarray
    accel: np.ndarray
    gap: np.ndarray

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

    Row c < N of the ``[2N, N]`` search is agent c on its primary lane, c >= N agent c - N on its
    secondary lane (a lane change in progress occupies both); column i is the follower."""
    lanes = agents.lanes12[idx].T.ravel()  # [2N]
    table = agents.lane_table[lanes]  # [2N, 3, N]
    # each occupant's arc length along its lane
    along = np.concatenate((station, station)) - table[agents.rows2_range, 0, agents.rows2]
    mapped = table[:, 0, :] + along[:, None]
    ok = (np.abs(along[:, None] - table[:, 1, :]) <= table[:, 2, :]) & (mapped > station)
    mapped = np.where(ok, mapped, np.inf)
    row = np.argmin(mapped, axis=0)
    return mapped[row, agents.rows], row % len(station)


def simulate(agents: Agents, red: np.ndarray, dts: np.ndarray) -> SimTrace:
    """Integrate all agents over ``S = len(dts)`` steps (ballistic update, IDM); ``red`` ``[G, S]``.

    Each step perceives leaders, signals and crosswalks once: the step (0.2 s) acts as a reaction time."""
    count, steps = len(agents.s_init), len(dts)
    n_groups, n_cross = red.shape[0], agents.cross_station.shape[1]
    crossers = bool(agents.ped_onehot.any())
    red_t = np.ascontiguousarray(red.T)
    v0_t = np.ascontiguousarray(agents.v0.T)
    station = agents.s_init.copy()
    out_station, out_speed, out_accel, out_gap = (np.empty((steps, count)) for _ in range(4))
    active = np.zeros(agents.obstacles.shape[1], dtype=bool)
    half = agents.half_length
    near_lo = -(half + CROSSWALK_CLEAR_M)[:, None]
    inv_2b_stop = 1.0 / (2.0 * np.where(agents.is_ped, PED_STOP_DECEL_MPS2, B_STOP_MPS2))
    inv_sqrt_ab = 1.0 / (2.0 * np.sqrt(agents.a_max * agents.b_comf))
    free_floor = -FREE_DECEL_FACTOR * agents.b_comf
    a_max, headway, s0_jam, env = agents.a_max, agents.headway, agents.s0_jam, agents.env
    key, offset = agents.key, agents.offset
    last = agents.last - 1
    speed = _initial_speeds(agents, station, red[:, 0])
    for t in range(steps):
        idx = np.minimum(np.searchsorted(key, station + offset, side="right") - 1, last)
        lead_station, leader = _leaders(agents, station, idx)
        gap = lead_station - station - half - half[leader]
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
        # IDM interaction with the leader and with the nearest obstacle (a standing leader)
        vt, vk = speed * headway, speed * inv_sqrt_ab
        s_star_leader = np.maximum(0.0, vt + vk * (speed - speed[leader])) + s0_jam
        s_star_obstacle = vt + vk * speed + s0_jam
        inter = np.maximum(s_star_leader / np.maximum(gap, IDM_MIN_GAP_M),
                           s_star_obstacle / np.maximum(obstacle_gap, IDM_MIN_GAP_M))
        accel = np.minimum(np.maximum(free - a_max * inter * inter, -B_MAX_MPS2), a_max)
        out_station[t], out_speed[t], out_gap[t] = station, speed, gap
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
    return SimTrace(out_station, out_speed, out_accel, out_gap)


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
