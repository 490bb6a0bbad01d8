"""Persistent per-agent styles of the built-in scenes: what kind of agent it is and how it drives or walks.

A driver's parameters all follow one latent aggressiveness z ~ Beta(2, 2): desired speed,
headway, accelerations and curve speed move together, and stay fixed for the whole scene (so a
longer history tells more about them). The laws and their sources are ``config``'s constants.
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
    MOTORCYCLE_ACCEL_FACTOR,
    MOTORCYCLE_LENGTH_M,
    PED_ACCEL_MPS2,
    PED_DECEL_MPS2,
    PED_HEADWAY_S,
    PED_JAM_GAP_M,
    PED_LAT_ACCEL_MPS2,
    PED_LENGTH_M,
    PED_SPEED_MPS,
    SimConfig,
)

__all__ = ["AgentKind", "KIND_NAMES", "Style", "vehicle_style", "cyclist_style", "pedestrian_style"]


class AgentKind(IntEnum):
    """What a moving agent is; ``KIND_NAMES[kind]`` is its AV2 object type."""

    VEHICLE = 0
    BUS = 1
    MOTORCYCLIST = 2
    CYCLIST = 3
    PEDESTRIAN = 4


KIND_NAMES: Final = ("vehicle", "bus", "motorcyclist", "cyclist", "pedestrian")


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


def _law(law: tuple[float, float], aggression: float) -> float:
    """``value at z = 0 + slope · z`` of a ``config`` law."""
    return law[0] + law[1] * aggression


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
                  aggressiveness=aggression)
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
