"""``Scene``: one scenario in the city frame, as plain numpy arrays.

Every reader (AV2 parquet + map JSON, AV1 CSV + vector-map XML) and the procedural generator
produce a ``Scene``; the feature extractor turns a ``Scene`` into an agent-centric ``Sample``.
A Scene knows nothing about observation lengths: it always holds the whole scenario
(AV2: 110 steps, AV1: 50 steps).

Track categories and object types use the av2 names (``TrackCategory``, ``ObjectType``), so a
Scene read from AV2 files and one generated in memory compare field by field.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from enum import Enum, IntEnum, unique
from typing import Optional

import numpy as np

__all__ = [
    "TrackCategory",
    "Kinematics",
    "OBJECT_TYPES",
    "Track",
    "LaneSegment",
    "PedestrianCrossing",
    "DrivableArea",
    "Scene",
]


@unique
class TrackCategory(IntEnum):
    """AV2's track categories (same integer codes as ``av2...data_schema.TrackCategory``)."""

    TRACK_FRAGMENT = 0
    UNSCORED_TRACK = 1
    SCORED_TRACK = 2
    FOCAL_TRACK = 3


@unique
class Kinematics(str, Enum):
    """Where a Scene's per-step velocities and headings come from.

    ``MEASURED``: the source states them per step (AV2's tracker columns, the generator's own
    state plus observation noise); each value belongs to its step alone. ``DERIVED``: the source
    has positions only (AV1) and the reader derived them by backward differences, so the value at
    step t also depends on step t − 1: ``protocol.truncate_batch`` then treats the oldest visible
    step specially so that no value depends on a hidden step.
    """

    MEASURED = "measured"
    DERIVED = "derived"


# av2 ObjectType values, in av2's order; AV1 tracks are all "vehicle" (AV1 has no types).
OBJECT_TYPES: tuple[str, ...] = (
    "vehicle", "pedestrian", "motorcyclist", "cyclist", "bus",
    "static", "background", "construction", "riderless_bicycle", "unknown",
)


def _as_array(value: np.ndarray, shape_tail: tuple[int, ...], dtype, name: str) -> np.ndarray:
    array = np.asarray(value, dtype=dtype)
    if array.ndim != 1 + len(shape_tail) or tuple(array.shape[1:]) != shape_tail:
        raise ValueError(f"{name}: expected shape [*, {', '.join(map(str, shape_tail))}], got {array.shape}")
    return array


@dataclass(frozen=True, eq=False)
class Track:
    """One agent over the whole scenario.

    Attributes:
        track_id: the dataset's id (AV2: string id, ``"AV"`` for the ego; AV1: TRACK_ID).
        object_type: one of ``OBJECT_TYPES``.
        category: a ``TrackCategory``.
        positions: ``[T, 2]`` float64, metres, city frame (zeros where not valid).
        headings: ``[T]`` float64, radians (zeros where not valid).
        velocities: ``[T, 2]`` float64, m/s (zeros where not valid).
        valid: ``[T]`` bool, whether the agent was observed at that step.
    """

    track_id: str
    object_type: str
    category: TrackCategory
    positions: np.ndarray
    headings: np.ndarray
    velocities: np.ndarray
    valid: np.ndarray

    def __post_init__(self) -> None:
        if self.object_type not in OBJECT_TYPES:
            raise ValueError(f"track {self.track_id}: unknown object type {self.object_type!r}")
        object.__setattr__(self, "category", TrackCategory(int(self.category)))
        positions = _as_array(self.positions, (2,), np.float64, f"track {self.track_id} positions")
        steps = positions.shape[0]
        headings = np.asarray(self.headings, dtype=np.float64).reshape(steps)
        velocities = _as_array(self.velocities, (2,), np.float64, f"track {self.track_id} velocities")
        valid = np.asarray(self.valid, dtype=bool).reshape(steps)
        if velocities.shape[0] != steps:
            raise ValueError(f"track {self.track_id}: {steps} positions but {velocities.shape[0]} velocities")
        for name, array in (("positions", positions), ("headings", headings), ("velocities", velocities)):
            if not np.isfinite(array[valid]).all():
                raise ValueError(f"track {self.track_id}: non-finite {name} at valid steps")
        object.__setattr__(self, "positions", positions)
        object.__setattr__(self, "headings", headings)
        object.__setattr__(self, "velocities", velocities)
        object.__setattr__(self, "valid", valid)

    @property
    def num_steps(self) -> int:
        return int(self.positions.shape[0])


@dataclass(frozen=True, eq=False)
class LaneSegment:
    """A lane segment of the vector map (AV2 naming).

    Attributes:
        id: integer lane id.
        centerline: ``[P, 2]`` float64 (AV1 maps have only this).
        left_boundary, right_boundary: ``[Pl, 2]`` / ``[Pr, 2]`` float64, or ``None`` when the
            map has no boundaries (AV1).
        is_intersection: whether the lane lies inside an intersection.
        lane_type: ``"VEHICLE"``, ``"BIKE"`` or ``"BUS"``.
        successors, predecessors: connected lane ids.
        left_neighbor, right_neighbor: adjacent lane ids or ``None``.
        turn_direction: AV1's ``"NONE" | "LEFT" | "RIGHT"`` (AV2 maps: ``"NONE"``).
        has_traffic_control: AV1's flag (AV2 maps: False).
    """

    id: int
    centerline: np.ndarray
    left_boundary: Optional[np.ndarray] = None
    right_boundary: Optional[np.ndarray] = None
    is_intersection: bool = False
    lane_type: str = "VEHICLE"
    successors: tuple[int, ...] = ()
    predecessors: tuple[int, ...] = ()
    left_neighbor: Optional[int] = None
    right_neighbor: Optional[int] = None
    turn_direction: str = "NONE"
    has_traffic_control: bool = False

    def __post_init__(self) -> None:
        centerline = _as_array(self.centerline, (2,), np.float64, f"lane {self.id} centerline")
        object.__setattr__(self, "centerline", centerline)
        for name in ("left_boundary", "right_boundary"):
            value = getattr(self, name)
            if value is not None:
                object.__setattr__(self, name, _as_array(value, (2,), np.float64, f"lane {self.id} {name}"))
        if self.lane_type not in ("VEHICLE", "BIKE", "BUS"):
            raise ValueError(f"lane {self.id}: unknown lane type {self.lane_type!r}")
        object.__setattr__(self, "successors", tuple(int(s) for s in self.successors))
        object.__setattr__(self, "predecessors", tuple(int(p) for p in self.predecessors))


@dataclass(frozen=True, eq=False)
class PedestrianCrossing:
    """A crosswalk: two roughly parallel edges, each ``[2, 2]``."""

    id: int
    edge1: np.ndarray
    edge2: np.ndarray

    def __post_init__(self) -> None:
        object.__setattr__(self, "edge1", _as_array(self.edge1, (2,), np.float64, f"crossing {self.id} edge1"))
        object.__setattr__(self, "edge2", _as_array(self.edge2, (2,), np.float64, f"crossing {self.id} edge2"))


@dataclass(frozen=True, eq=False)
class DrivableArea:
    """A drivable-area polygon ``[P, 2]`` (not closed)."""

    id: int
    boundary: np.ndarray

    def __post_init__(self) -> None:
        object.__setattr__(self, "boundary", _as_array(self.boundary, (2,), np.float64, f"drivable area {self.id}"))


@dataclass(frozen=True, eq=False)
class Scene:
    """One scenario, city frame.

    Attributes:
        scenario_id: the dataset's id (AV2 UUID string; AV1 sequence number as a string).
        city: city name as the dataset spells it (AV2: ``"austin"``; AV1: ``"PIT"``/``"MIA"``).
        num_steps: T, steps in the scenario (AV2 110, AV1 50); every track has T steps.
        tracks: all tracks; exactly one has category FOCAL_TRACK.
        focal_track_id: id of the focal track.
        lanes, ped_crossings, drivable_areas: the map.
        timestamps_ns: ``[T]`` float64 timestamps (AV2 stores float64).
        map_id: AV2's map id, when known.
        kinematics: whether velocities and headings are measured per step or derived from
            positions (``Kinematics``).
    """

    scenario_id: str
    city: str
    num_steps: int
    tracks: tuple[Track, ...]
    focal_track_id: str
    lanes: tuple[LaneSegment, ...] = ()
    ped_crossings: tuple[PedestrianCrossing, ...] = ()
    drivable_areas: tuple[DrivableArea, ...] = ()
    timestamps_ns: Optional[np.ndarray] = None
    map_id: Optional[int] = None
    kinematics: Kinematics = Kinematics.MEASURED
    source: str = field(default="", compare=False)

    def __post_init__(self) -> None:
        object.__setattr__(self, "tracks", tuple(self.tracks))
        object.__setattr__(self, "lanes", tuple(self.lanes))
        object.__setattr__(self, "ped_crossings", tuple(self.ped_crossings))
        object.__setattr__(self, "drivable_areas", tuple(self.drivable_areas))
        object.__setattr__(self, "kinematics", Kinematics(self.kinematics))
        where = f"scenario {self.scenario_id}" + (f" ({self.source})" if self.source else "")
        for track in self.tracks:
            if track.num_steps != self.num_steps:
                raise ValueError(f"{where}: track {track.track_id} has {track.num_steps} steps, "
                                 f"expected {self.num_steps}")
        focal = [t for t in self.tracks if t.category == TrackCategory.FOCAL_TRACK]
        if len(focal) != 1 or focal[0].track_id != self.focal_track_id:
            raise ValueError(
                f"{where}: needs exactly one focal track with id {self.focal_track_id!r}, found "
                f"{[t.track_id for t in focal]}"
            )

    @property
    def focal_track(self) -> Track:
        return next(t for t in self.tracks if t.track_id == self.focal_track_id)

    def track(self, track_id: str) -> Track:
        for candidate in self.tracks:
            if candidate.track_id == track_id:
                return candidate
        raise KeyError(f"scenario {self.scenario_id}: no track {track_id!r}")
