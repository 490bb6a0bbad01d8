"""Writing a ``Scene`` in the AV2 on-disk format: ``scenario_<id>.parquet`` and ``log_map_archive_<id>.json``."""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any, Final, Iterable

import numpy as np
from av2.datasets.motion_forecasting import scenario_serialization
from av2.datasets.motion_forecasting.data_schema import (
    ArgoverseScenario,
    ObjectState,
    ObjectType,
)
from av2.datasets.motion_forecasting.data_schema import Track as Av2Track
from av2.datasets.motion_forecasting.data_schema import TrackCategory as Av2TrackCategory

from lengthbench.core.io import atomic_write_text, atomic_write_with
from lengthbench.data.av2.reader import AV2_NUM_OBSERVED, AV2_STEP_NS, scenario_files
from lengthbench.data.scene import (
    LaneSegment,
    Scene,
    Track,
)

__all__ = ["write_av2_scene"]

_LANE_MARK_UNKNOWN: Final = "UNKNOWN"


def write_av2_scene(scene: Scene, split_dir: os.PathLike | str, num_observed: int = AV2_NUM_OBSERVED) -> Path:
    """Write ``scene`` in the AV2 on-disk format under ``split_dir``.

    Writes ``<split_dir>/<id>/scenario_<id>.parquet`` (via av2's serializer) and
    ``log_map_archive_<id>.json`` (by hand, the schema ``from_json`` reads), each atomically.

    Args:
        scene: the scene; every lane needs both boundaries (``>= 2`` points each), every track
            at least one valid step.
        split_dir: the split folder (created if needed).
        num_observed: steps flagged ``observed`` (``timestep < num_observed``); AV2 uses 50.

    Returns:
        the scenario folder.

    Raises:
        ValueError: the scene cannot be expressed in the AV2 format.
    """
    scenario_dir = Path(split_dir) / scene.scenario_id
    scenario_dir.mkdir(parents=True, exist_ok=True)
    parquet_path, map_path = scenario_files(scenario_dir)
    scenario = _to_av2_scenario(scene, num_observed)
    atomic_write_with(parquet_path,
                      lambda tmp: scenario_serialization.serialize_argoverse_scenario_parquet(tmp, scenario))
    text = json.dumps(_map_json(scene))
    atomic_write_text(map_path, text)
    return scenario_dir


def _to_av2_scenario(scene: Scene, num_observed: int) -> ArgoverseScenario:
    if scene.timestamps_ns is None:
        timestamps = np.arange(scene.num_steps, dtype=np.float64) * AV2_STEP_NS
    else:
        timestamps = np.asarray(scene.timestamps_ns, dtype=np.float64)
    return ArgoverseScenario(
        scenario_id=scene.scenario_id,
        timestamps_ns=timestamps,
        tracks=[_to_av2_track(track, num_observed) for track in scene.tracks],
        focal_track_id=scene.focal_track_id,
        city_name=scene.city,
        map_id=None if scene.map_id is None else np.uint64(scene.map_id),
        slice_id=None,
    )


def _to_av2_track(track: Track, num_observed: int) -> Av2Track:
    steps = np.flatnonzero(track.valid)
    if steps.size == 0:
        raise ValueError(f"track {track.track_id}: no valid step; AV2 files cannot hold an empty track")
    states = [
        ObjectState(
            observed=bool(step < num_observed),
            timestep=int(step),
            position=(float(track.positions[step, 0]), float(track.positions[step, 1])),
            heading=float(track.headings[step]),
            velocity=(float(track.velocities[step, 0]), float(track.velocities[step, 1])),
        )
        for step in steps
    ]
    return Av2Track(
        track_id=track.track_id,
        object_states=states,
        object_type=ObjectType(track.object_type),
        category=Av2TrackCategory(int(track.category)),
    )


def _points(xy: np.ndarray) -> list[dict[str, float]]:
    return [{"x": float(x), "y": float(y), "z": 0.0} for x, y in np.asarray(xy)]


def _lane_json(lane: LaneSegment) -> dict[str, Any]:
    for side in ("left_boundary", "right_boundary"):
        boundary = getattr(lane, side)
        if boundary is None or len(boundary) < 2:
            raise ValueError(f"lane {lane.id}: {side} needs >= 2 points for the AV2 map format")
    return {
        "id": int(lane.id),
        "is_intersection": bool(lane.is_intersection),
        "lane_type": lane.lane_type,
        "left_lane_boundary": _points(lane.left_boundary),
        "right_lane_boundary": _points(lane.right_boundary),
        "left_lane_mark_type": _LANE_MARK_UNKNOWN,
        "right_lane_mark_type": _LANE_MARK_UNKNOWN,
        "left_neighbor_id": lane.left_neighbor,
        "right_neighbor_id": lane.right_neighbor,
        "predecessors": list(lane.predecessors),
        "successors": list(lane.successors),
        "centerline": _points(lane.centerline),
    }


def _map_json(scene: Scene) -> dict[str, Any]:
    """The ``log_map_archive`` dict: three id-string-keyed tables (spec §4.6)."""
    _check_unique_ids("lane", (lane.id for lane in scene.lanes))
    _check_unique_ids("drivable area", (area.id for area in scene.drivable_areas))
    _check_unique_ids("pedestrian crossing", (pc.id for pc in scene.ped_crossings))
    return {
        "drivable_areas": {
            str(area.id): {"id": int(area.id), "area_boundary": _points(area.boundary)} for area in scene.drivable_areas
        },
        "lane_segments": {str(lane.id): _lane_json(lane) for lane in scene.lanes},
        "pedestrian_crossings": {
            str(pc.id): {"id": int(pc.id), "edge1": _points(pc.edge1), "edge2": _points(pc.edge2)}
            for pc in scene.ped_crossings
        },
    }


def _check_unique_ids(kind: str, ids: Iterable[int]) -> None:
    seen: set[int] = set()
    for item in ids:
        if item in seen:
            raise ValueError(f"duplicate {kind} id {item}: ids must be unique within a scene's map")
        seen.add(item)

