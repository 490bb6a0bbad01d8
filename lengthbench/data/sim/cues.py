"""Long-range cues of real driving (issue 16): drivers' habits and what they do to paths and desired speeds.

Each cue is a ``SimConfig`` switch (``config.MECHANISMS``); the numbers and their real-world
facts are ``config``'s constants. A driver's habits are drawn once, with their style, whether a
switch is on or off (``styles.draw_habits``; so a scene and its ``SimConfig.without`` twin
differ only by the cue):

- ``turn_preparation`` (``turn_approach``, ``dynamics``): from 3-6 s before the stop line of an
  intersection turn the driver slows at a constant, gentle rate to the turning speed (4-6 m/s
  right, 5-8 m/s left, faster for aggressive drivers), holds it through the turn, and moves
  0.2-0.45 m toward the turn side of the lane.
- ``early_lane_change`` (``lane_change_preparation``): 2-5 s before a needed (mandatory) lane
  change the driver drifts 0.2-0.4 m toward the target lane and slows by 5-15 % to find a gap.
- ``speed_drift``, ``style_visible``, ``irregular_braking`` (``desired_speeds``): the desired
  speed drifts (OU, 10-30 s, 2-5 % of the limit), swings with the driver's style (0.1-0.6 m/s
  every 6-12 s, larger and faster for aggressive drivers), and some drivers slow down at Poisson
  times (to 40-85 % for 1-4 s).
- ``reaction_lag`` and ``queue_dynamics`` act inside the simulation loop (``dynamics``); their
  per-driver numbers (lag 0.6-1.4 s, start-up delay 0.8-1.6 s, coasting 6-10 s before a red
  light or a standing queue at 0.3-0.6 m/s²) are ``styles.Habits``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Optional

import numpy as np

from lengthbench.data.sim.config import STOP_BACK_M, THROTTLE_COHERENCE_PERIODS, SimConfig
from lengthbench.data.sim.paths import AgentPlan, LateralShift
from lengthbench.data.sim.styles import Habits

__all__ = ["SpeedCap", "turn_speed", "turn_approach", "lane_change_preparation", "speed_caps", "desired_speeds"]

_SLOWDOWN_IN_S = 1.0  # an irregular slowdown eases in over 1 s ...
_SLOWDOWN_OUT_S = 1.5  # ... and out over 1.5 s


@dataclass(frozen=True)
class SpeedCap:
    """A desired-speed cap along a path: ``speed`` from station ``full`` to ``end``, reached at
    ``decel`` from ``start`` (where the cap equals the driver's desired speed); none outside."""

    start: float
    full: float
    end: float
    speed: float
    decel: float


# ---------------------------------------------------------------------------------------------
# Station-indexed cues: preparing a turn or a needed lane change


def turn_speed(habits: Habits, turn: str) -> float:
    """The driver's turning speed (m/s) for ``turn`` ("LEFT" / "RIGHT"); inf for anything else."""
    return {"LEFT": habits.turn_speed_left, "RIGHT": habits.turn_speed_right}.get(turn, math.inf)


def turn_approach(habits: Habits, v0: float, turn: str, edge_index: int, connector_m: float,
                  config: SimConfig) -> Optional[LateralShift]:
    """The lane position of turn preparation before the intersection edge (path point
    ``edge_index``, where the turn starts): a shift toward the turn side (+ = left), in place half-way
    through the approach (``turn_prep_s`` before the stop line at the speeds of a constant-rate
    slowdown from ``v0``), held to the turn, eased out in it; None when off or not a turn. The
    slowdown itself happens in the simulation loop (``dynamics``), from whatever speed the driver has."""
    if not config.turn_preparation or turn not in ("LEFT", "RIGHT") or habits.turn_prep_s <= 0:
        return None
    side = 1.0 if turn == "LEFT" else -1.0
    ramp_m = max(v0 + turn_speed(habits, turn), 0.0) / 2 * habits.turn_prep_s + STOP_BACK_M
    return LateralShift(index=edge_index, at_m=-ramp_m / 2, before_m=max(ramp_m / 2, 1.0), hold_m=ramp_m / 2,
                        after_m=max(connector_m / 2, 1.0), offset_m=side * habits.turn_offset_m)


def lane_change_preparation(habits: Habits, v0: float, first_index: int, blend: tuple[float, float],
                            toward: float, config: SimConfig) -> Optional[tuple[LateralShift, float]]:
    """Preparation of a needed lane change whose blend runs ``blend`` metres after path point
    ``first_index``, toward ``toward`` (+1 = left): the drift toward the target lane (in place
    halfway through the ``lc_prep_s`` of travel before the move, eased out over the blend) and the
    preparation distance; None when off."""
    if not config.early_lane_change or habits.lc_prep_s <= 0:
        return None
    prep_m = max(v0 * habits.lc_prep_s, 1.0)
    # drifted over the first half of the preparation, held until the move, eased out during it
    shift = LateralShift(index=first_index, at_m=blend[0] - prep_m / 2, before_m=prep_m / 2, hold_m=prep_m / 2,
                         after_m=max(blend[1] - blend[0], 1.0), offset_m=toward * habits.lc_prep_offset_m)
    return shift, prep_m


def speed_caps(cum: np.ndarray, caps: list[SpeedCap]) -> np.ndarray:
    """Desired-speed caps ``[P]`` (m/s, inf = none) at path stations ``cum`` ``[P]``."""
    out = np.full(len(cum), np.inf)
    for cap in caps:
        inside = (cum >= cap.start) & (cum <= cap.end)
        ramp = np.sqrt(cap.speed**2 + 2.0 * cap.decel * np.maximum(cap.full - cum, 0.0))
        out = np.where(inside, np.minimum(out, ramp), out)
    return out


# ---------------------------------------------------------------------------------------------
# Time-indexed cues: the desired-speed schedule


def _unit_ou(rng: np.random.Generator, tau: np.ndarray, times: np.ndarray, count: int) -> np.ndarray:
    """``count`` stationary unit-variance Ornstein-Uhlenbeck processes per row of ``tau`` ``[N]``
    at evenly spaced ``times`` ``[S]`` (the exact AR(1) update, summed in closed form): ``[count, N, S]``."""
    eps = rng.standard_normal((count, len(tau), len(times)))
    step = times[1] - times[0] if len(times) > 1 else 1.0
    keep = np.exp(-step / tau)[None, :, None]  # AR(1) coefficient per row
    k = np.arange(len(times))[None, None, :]
    # x_k = keep^k x_0 + sqrt(1 - keep²) Σ_{1<=j<=k} keep^(k-j) ε_j, with x_0 = ε_0; keep^-k stays small
    # for the 10-30 s time constants (keep^-S < 20), and habit-less rows have zero amplitude anyway
    innovations = np.concatenate([eps[..., :1], np.sqrt(1.0 - keep * keep) * eps[..., 1:]], axis=-1)
    return keep**k * np.cumsum(innovations * keep ** (-k), axis=-1)


def _slowdown_factor(rng: np.random.Generator, times: np.ndarray, config: SimConfig) -> np.ndarray:
    """``[S]`` factor on the desired speed: Poisson-timed slowdowns with random depth and duration,
    eased in and out (trapezoids; overlapping ones take the deeper)."""
    factor = np.ones(len(times))
    every = float(rng.uniform(*config.slowdown_every_s))
    start = times[0] - _SLOWDOWN_IN_S + rng.exponential(every)
    while start < times[-1]:
        depth = float(rng.uniform(*config.slowdown_depth))
        duration = float(rng.uniform(*config.slowdown_duration_s))
        rise = np.clip((times - start) / _SLOWDOWN_IN_S, 0.0, 1.0)
        fall = np.clip((start + _SLOWDOWN_IN_S + duration + _SLOWDOWN_OUT_S - times) / _SLOWDOWN_OUT_S, 0.0, 1.0)
        factor = np.minimum(factor, 1.0 - (1.0 - depth) * np.minimum(rise, fall))
        start += _SLOWDOWN_IN_S + duration + _SLOWDOWN_OUT_S + rng.exponential(every)
    return factor


def desired_speeds(rng: np.random.Generator, plans: list[AgentPlan], times: np.ndarray,
                   config: SimConfig) -> np.ndarray:
    """``[N, S]`` desired speeds at the simulation ``times`` ``[S]``: each agent's base speed, its
    drift and style swings (drivers), irregular slowdowns, pedestrians' pauses."""
    habits = [plan.style.habits for plan in plans]
    v0 = np.repeat(np.array([plan.style.v0 for plan in plans])[:, None], len(times), 1)
    drift = _unit_ou(rng, np.array([h.drift_tau_s for h in habits]), times, 1)[0]
    period = np.array([h.swing_period_s for h in habits])
    swing_ab = _unit_ou(rng, THROTTLE_COHERENCE_PERIODS * period, times, 2)
    phase = 2 * math.pi * times[None, :] / period[:, None]
    if config.speed_drift:  # the preferred speed drifts over tens of seconds
        v0 += np.array([h.drift_std_mps for h in habits])[:, None] * drift
    if config.style_visible:  # speed keeping swings with the driver's style (acceleration noise)
        v0 += np.array([h.swing_mps for h in habits])[:, None] * (swing_ab[0] * np.cos(phase)
                                                                  + swing_ab[1] * np.sin(phase))
    v0 = np.maximum(v0, 0.0)
    for i, plan in enumerate(plans):
        if plan.slows_down:  # looking for an address or a parking space, distracted: drawn either way
            factor = _slowdown_factor(rng, times, config)
            if config.irregular_braking:
                v0[i] *= factor
        if plan.standing:
            v0[i] = 0.0
        elif plan.pauses:  # pauses at random, on average every ped_pause_every_s
            start = times[0] + rng.exponential(config.ped_pause_every_s)
            while start < times[-1]:
                duration = rng.uniform(*config.ped_pause_s)
                v0[i, (times >= start) & (times < start + duration)] = 0.0
                start += duration + rng.exponential(config.ped_pause_every_s)
    return v0
