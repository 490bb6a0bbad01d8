"""Which vehicle a built-in scene is about: the focal track, and the maneuvers it performs.

A candidate is a vehicle (not the ego) inside the sensor range for all steps. It is drawn with
weight ``1 + Σ config.focal_weights[m]`` over the maneuvers m it performs in the scenario (×
``focal_idle_weight`` if it never moves faster than ``focal_idle_speed_mps``), so the focal agent
is often, not always, doing something (AV2 mines interesting focal tracks the same way).
"""

from __future__ import annotations

from typing import Optional

import numpy as np

from lengthbench.data.sim.config import (
    FOLLOW_GAP_M,
    FOLLOW_SHARE,
    MOVING_MPS,
    SLOW_DOWN_MPS,
    STOP_BELOW_MPS,
    STOP_FROM_MPS,
    TURN_MIN_RAD,
    SimConfig,
)
from lengthbench.data.sim.paths import AgentPlan
from lengthbench.data.sim.stacking import Agents
from lengthbench.data.sim.styles import AgentKind

__all__ = ["in_range", "maneuvers", "choose_focal"]


def in_range(pos: np.ndarray, ego: np.ndarray, radius: float) -> np.ndarray:
    """``[M, T]`` bool: positions ``[M, T, 2]`` within ``radius`` of the ego's ``[T, 2]``."""
    return np.linalg.norm(pos - ego[None], axis=-1) <= radius


def maneuvers(plan: AgentPlan, station: np.ndarray, heading: np.ndarray, speed: np.ndarray,
              gap: np.ndarray) -> set[str]:
    """What an agent does in the scenario (``SimResult.focal_maneuvers``), from its plan and its
    true stations, unwrapped headings (moving steps), speeds and leader gaps ``[T]``."""
    out: set[str] = set()
    turn = float(heading[-1] - heading[0])  # unwrapped
    if plan.turn in ("LEFT", "RIGHT") and (turn > TURN_MIN_RAD if plan.turn == "LEFT" else turn < -TURN_MIN_RAD):
        out.add(plan.turn.lower())  # an intersection turn seen in the scenario (not a curved road)
    if plan.lane_change is not None and plan.lane_change[0] < station[-1] and plan.lane_change[1] > station[0]:
        out.add("lane_change")
    if speed.min() < STOP_BELOW_MPS and speed.max() > STOP_FROM_MPS:
        out.add("stop")
    if speed.max() - speed.min() > SLOW_DOWN_MPS:
        out.add("slow_down")
    if np.mean(gap < FOLLOW_GAP_M) > FOLLOW_SHARE:
        out.add("follow")
    return out


def choose_focal(rng: np.random.Generator, agents: Agents, station: np.ndarray, pos: np.ndarray, speed: np.ndarray,
                 gap: np.ndarray, config: SimConfig) -> tuple[Optional[int], frozenset[str]]:
    """The focal agent's index (None: no candidate) and its maneuvers; ``station``, ``speed``,
    ``gap`` ``[N, T]``, ``pos`` ``[N, T, 2]``."""
    ego = agents.ego
    visible = in_range(pos, pos[ego], config.sensor_range_m)
    step = np.diff(pos, axis=1)
    heading = np.unwrap(np.arctan2(step[..., 1], step[..., 0]), axis=1)
    weight_of = dict(config.focal_weights)
    candidates, weights, labels = [], [], []
    for i, plan in enumerate(agents.plans):
        if i == ego or plan.style.kind != AgentKind.VEHICLE or not visible[i].all():  # cars only
            continue
        moving = speed[i, 1:] > MOVING_MPS
        moving_heading = heading[i][moving] if moving.sum() > 1 else np.zeros(2)
        found = maneuvers(plan, station[i], moving_heading, speed[i], gap[i])
        weight = 1.0 + sum(weight_of.get(label, 0.0) for label in found)
        if speed[i].max() < config.focal_idle_speed_mps:
            weight *= config.focal_idle_weight
        candidates.append(i)
        weights.append(weight)
        labels.append(found)
    if not candidates:
        return None, frozenset()
    chances = np.asarray(weights)
    pick = int(rng.choice(len(candidates), p=chances / chances.sum()))
    return candidates[pick], frozenset(labels[pick])
