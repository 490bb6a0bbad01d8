"""Persistent per-agent styles of the built-in scenes: what kind of agent it is and how it drives or walks.

A driver's parameters all follow one latent aggressiveness z ~ Beta(2, 2): desired speed,
headway, accelerations and curve speed move together, and stay fixed for the whole scene (so a
longer history tells more about them). So do a motor-vehicle driver's ``Habits``, the numbers of
the long-range cues (``cues``, ``dynamics``): turn preparation, speed swings, reaction lag,
start-up delay, coasting toward red lights. The laws and their sources are ``config``'s constants.
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import IntEnum
from typing import Final

import numpy as np

from lengthbench.data.sim.config import (
    AGGRESSION_BETA,
    BUS_ACCEL_MPS2,
    BUS_LENGTH_M,
    BUS_MAX_LAT_ACCEL_MPS2,
    BUS_SPEED_FACTOR,
    CAR_LENGTH_M,
    COAST_DECEL_MPS2,
    COAST_HORIZON_S,
    CURVE_LAT_ACCEL_MPS2,
    CYCLIST_ACCEL_MPS2,
    CYCLIST_DECEL_MPS2,
    CYCLIST_HEADWAY_S,
    CYCLIST_JAM_GAP_M,
    CYCLIST_LAT_ACCEL_MPS2,
    CYCLIST_LENGTH_M,
    CYCLIST_SPEED_MPS,
    DESIRED_SPEED_NOISE,
    DESIRED_SPEED_OF_LIMIT,
    IDM_ACCEL_MPS2,
    IDM_DECEL_MPS2,
    IDM_HEADWAY_S,
    IDM_JAM_GAP_M,
    LC_PREP_OFFSET_M,
    LC_PREP_S,
    LC_PREP_SLOWER,
    MOTORCYCLE_ACCEL_FACTOR,
    MOTORCYCLE_LENGTH_M,
    PED_ACCEL_MPS2,
    PED_DECEL_MPS2,
    PED_HEADWAY_S,
    PED_JAM_GAP_M,
    PED_LAT_ACCEL_MPS2,
    PED_LENGTH_M,
    PED_SPEED_MPS,
    REACTION_LAG_JITTER_S,
    REACTION_LAG_S,
    SPEED_DRIFT_OF_LIMIT,
    SPEED_DRIFT_TAU_S,
    STARTUP_DELAY_S,
    THROTTLE_PERIOD_S,
    THROTTLE_SWING_MPS,
    TURN_OFFSET_M,
    TURN_PREP_S,
    TURN_SPEED_JITTER,
    TURN_SPEED_LEFT_MPS,
    TURN_SPEED_RIGHT_MPS,
    SimConfig,
)

__all__ = ["AgentKind", "KIND_NAMES", "Habits", "NO_HABITS", "Style", "draw_habits", "vehicle_style", "cyclist_style",
           "pedestrian_style"]


class AgentKind(IntEnum):
    """What a moving agent is; ``KIND_NAMES[kind]`` is its AV2 object type."""

    VEHICLE = 0
    BUS = 1
    MOTORCYCLIST = 2
    CYCLIST = 3
    PEDESTRIAN = 4


KIND_NAMES: Final = ("vehicle", "bus", "motorcyclist", "cyclist", "pedestrian")


@dataclass(frozen=True)
class Habits:
    """A driver's numbers for the long-range cues (SI units); zeros switch a cue off for this agent."""

    turn_prep_s: float = 0.0
    turn_speed_left: float = 0.0
    turn_speed_right: float = 0.0
    turn_offset_m: float = 0.0
    lc_prep_s: float = 0.0
    lc_prep_offset_m: float = 0.0
    lc_prep_slower: float = 0.0
    drift_tau_s: float = 20.0
    drift_std_mps: float = 0.0
    swing_mps: float = 0.0
    swing_period_s: float = 10.0
    reaction_lag_s: float = 0.0
    startup_delay_s: float = 0.0
    coast_horizon_s: float = 0.0  # 0: no coasting toward red lights and standing queues
    coast_decel: float = 0.0


NO_HABITS = Habits()  # cyclists and pedestrians


@dataclass
class Style:
    """Persistent per-agent parameters (SI units)."""

    kind: int
    length: float
    v0: float  # desired speed
    a_max: float
    b_comf: float
    headway: float  # IDM time headway T
    s0: float  # IDM jam distance
    a_lat: float  # comfortable lateral acceleration (curve speed)
    aggressiveness: float = 0.5
    habits: Habits = NO_HABITS  # the long-range cues' numbers (motor vehicles)


def _law(law: tuple[float, float], aggression: float) -> float:
    """``value at z = 0 + slope · z`` of a ``config`` law."""
    return law[0] + law[1] * aggression


def draw_habits(rng: np.random.Generator, aggression: float, speed_limit: float) -> Habits:
    """A motor-vehicle driver's habits; aggressive drivers prepare later, turn faster, swing more,
    react and move off sooner and lift off the throttle later for red lights."""
    turn_z = float(np.clip(aggression + rng.normal(0.0, TURN_SPEED_JITTER), 0.0, 1.0))
    return Habits(
        turn_prep_s=_law(TURN_PREP_S, aggression), turn_speed_left=_law(TURN_SPEED_LEFT_MPS, turn_z),
        turn_speed_right=_law(TURN_SPEED_RIGHT_MPS, turn_z), turn_offset_m=float(rng.uniform(*TURN_OFFSET_M)),
        lc_prep_s=float(rng.uniform(*LC_PREP_S)), lc_prep_offset_m=float(rng.uniform(*LC_PREP_OFFSET_M)),
        lc_prep_slower=float(rng.uniform(*LC_PREP_SLOWER)), drift_tau_s=float(rng.uniform(*SPEED_DRIFT_TAU_S)),
        drift_std_mps=speed_limit * float(rng.uniform(*SPEED_DRIFT_OF_LIMIT)),
        swing_mps=_law(THROTTLE_SWING_MPS, aggression), swing_period_s=_law(THROTTLE_PERIOD_S, aggression),
        reaction_lag_s=_law(REACTION_LAG_S, aggression) + float(rng.uniform(-1, 1)) * REACTION_LAG_JITTER_S,
        startup_delay_s=_law(STARTUP_DELAY_S, aggression), coast_horizon_s=_law(COAST_HORIZON_S, aggression),
        coast_decel=float(rng.uniform(*COAST_DECEL_MPS2)),
    )


def vehicle_style(rng: np.random.Generator, speed_limit: float, config: SimConfig,
                  kind: int = AgentKind.VEHICLE) -> Style:
    """A driver: latent aggressiveness z ~ Beta(2, 2) couples speed, headway, accelerations."""
    aggression = float(rng.beta(*AGGRESSION_BETA))
    v0 = speed_limit * _law(DESIRED_SPEED_OF_LIMIT, aggression) * float(rng.normal(1.0, DESIRED_SPEED_NOISE))
    if rng.random() < config.slow_leader_prob:  # cautious / heavy vehicle: a slow leader others queue behind
        v0 *= float(rng.uniform(*config.slow_leader_factor))
    style = Style(kind=kind, length=float(rng.uniform(*CAR_LENGTH_M)), v0=v0, a_max=_law(IDM_ACCEL_MPS2, aggression),
                  b_comf=_law(IDM_DECEL_MPS2, aggression), headway=_law(IDM_HEADWAY_S, aggression),
                  s0=_law(IDM_JAM_GAP_M, aggression), a_lat=_law(CURVE_LAT_ACCEL_MPS2, aggression),
                  aggressiveness=aggression, habits=draw_habits(rng, aggression, speed_limit))
    if kind == AgentKind.BUS:
        style.length, style.v0 = float(rng.uniform(*BUS_LENGTH_M)), BUS_SPEED_FACTOR * style.v0
        style.a_max = _law(BUS_ACCEL_MPS2, aggression)
        style.a_lat = min(style.a_lat, BUS_MAX_LAT_ACCEL_MPS2)
    elif kind == AgentKind.MOTORCYCLIST:
        style.length, style.a_max = float(rng.uniform(*MOTORCYCLE_LENGTH_M)), MOTORCYCLE_ACCEL_FACTOR * style.a_max
    return style


def cyclist_style(rng: np.random.Generator) -> Style:
    aggression = float(rng.beta(*AGGRESSION_BETA))
    return Style(kind=AgentKind.CYCLIST, length=CYCLIST_LENGTH_M, v0=_law(CYCLIST_SPEED_MPS, aggression),
                 a_max=_law(CYCLIST_ACCEL_MPS2, aggression), b_comf=CYCLIST_DECEL_MPS2, headway=CYCLIST_HEADWAY_S,
                 s0=CYCLIST_JAM_GAP_M, a_lat=CYCLIST_LAT_ACCEL_MPS2, aggressiveness=aggression)


def pedestrian_style(rng: np.random.Generator) -> Style:
    aggression = float(rng.beta(*AGGRESSION_BETA))
    return Style(kind=AgentKind.PEDESTRIAN, length=PED_LENGTH_M, v0=_law(PED_SPEED_MPS, aggression),
                 a_max=PED_ACCEL_MPS2, b_comf=PED_DECEL_MPS2, headway=PED_HEADWAY_S, s0=PED_JAM_GAP_M,
                 a_lat=PED_LAT_ACCEL_MPS2, aggressiveness=aggression)
