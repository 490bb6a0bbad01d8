"""Argoverse 2 motion forecasting: read scenario folders into ``Scene`` and write them back.

Layout (the dataset's own)::

    <root>/<split>/<scenario_id>/scenario_<scenario_id>.parquet
    <root>/<split>/<scenario_id>/log_map_archive_<scenario_id>.json

Choices:

- Reading goes through the av2 API (``load_argoverse_scenario_parquet``,
  ``ArgoverseStaticMap.from_json``), so we read exactly what every AV2 pipeline reads.
- **Lane centerlines** are ``compute_midpoint_line(left_xy, right_xy, 20)``: the midpoint of the
  two boundaries resampled to ``AV2_CENTERLINE_POINTS`` = 20 points, in xy. This is what DeMo and
  Forecast-MAE feed their lane encoders (the map's own ``get_lane_segment_centerline`` is the same
  midpoint with 10 points in 3-D). The JSON's ``centerline`` field is ignored on reading (av2
  drops it too) but written by ``write_av2_scene`` because QCNet reads it. A written scene reads
  back identically only if its centerlines are that midpoint: build them with ``av2_centerline``.
- Drivable areas come back unclosed (av2's ``from_dict`` appends the first vertex; we drop it).
- ``timestamps_ns`` is av2's float64 ``linspace(start, end, num)``, so written timestamps must be
  evenly spaced to read back unchanged.
- The writer has no source of z, lane mark types or slice ids: it writes z = 0, mark type
  ``"UNKNOWN"`` and no ``slice_id`` column.
- Every problem with a file becomes ``DataError(path, reason)``; paths and split names the user
  gave become ``UserError``. Only specific exceptions are caught.
"""

from __future__ import annotations

import json
import logging
import os
from pathlib import Path
from typing import Any, Final, Iterable, Optional, Sequence

import numpy as np
import pyarrow
from av2.datasets.motion_forecasting import scenario_serialization
from av2.datasets.motion_forecasting.data_schema import (
    ArgoverseScenario,
    ObjectState,
    ObjectType,
)
from av2.datasets.motion_forecasting.data_schema import Track as Av2Track
from av2.datasets.motion_forecasting.data_schema import TrackCategory as Av2TrackCategory
from av2.geometry.interpolate import compute_midpoint_line
from av2.map.map_api import ArgoverseStaticMap

# Path and write helpers live in av1 (which must import without the av2 package).
from lengthbench.data.av1 import _atomic_write, _first_line, _resolve_root, _split_dir
from lengthbench.data.scene import (
    DrivableArea,
    LaneSegment,
    PedestrianCrossing,
    Scene,
    Track,
    TrackCategory,
)
from lengthbench.core.errors import DataError, UserError

__all__ = [
    "AV2_NUM_STEPS",
    "AV2_NUM_OBSERVED",
    "AV2_STEP_NS",
    "AV2_CENTERLINE_POINTS",
    "AV2_ROOT_ENV",
    "AV2_DOWNLOAD_URL",
    "scenario_files",
    "list_av2_scenarios",
    "read_av2_scene",
    "write_av2_scene",
    "av2_centerline",
]

logger = logging.getLogger(__name__)

AV2_NUM_STEPS: Final = 110
AV2_NUM_OBSERVED: Final = 50
AV2_STEP_NS: Final = 100_000_000  # 10 Hz
AV2_CENTERLINE_POINTS: Final = 20
AV2_ROOT_ENV: Final = "LENGTHBENCH_AV2_ROOT"
AV2_DOWNLOAD_URL: Final = "https://www.argoverse.org/av2.html"

_LANE_MARK_UNKNOWN: Final = "UNKNOWN"


# ---------------------------------------------------------------------------------------------
# Listing


def scenario_files(scenario_dir: os.PathLike | str) -> tuple[Path, Path]:
    """The parquet and map JSON paths of a scenario folder (named after the folder)."""
    scenario_dir = Path(scenario_dir)
    scenario_id = scenario_dir.name
    return (
        scenario_dir / f"scenario_{scenario_id}.parquet",
        scenario_dir / f"log_map_archive_{scenario_id}.json",
    )


def list_av2_scenarios(root: Optional[os.PathLike | str], split: str) -> list[Path]:
    """Scenario folders of one split, sorted by name.

    Args:
        root: the AV2 motion-forecasting root (holding ``train/``, ``val/``, ``test/``); ``None``
            reads ``$LENGTHBENCH_AV2_ROOT``.
        split: the split folder name.

    Returns:
        every ``<root>/<split>/<id>`` folder that holds ``scenario_<id>.parquet``. Folders
        without one are skipped with a log warning (a half-copied dataset should not stop a run;
        ``read_av2_scene`` on such a folder raises ``DataError``).

    Raises:
        UserError: the root does not exist, the split does not exist, or the split is empty.
    """
    base = _resolve_root(root, AV2_ROOT_ENV, AV2_DOWNLOAD_URL, "Argoverse 2")
    split_dir = _split_dir(base, split, lambda p: p.name != "map_files")
    folders = sorted(p for p in split_dir.iterdir() if p.is_dir() and not p.name.startswith("."))
    scenarios = [p for p in folders if scenario_files(p)[0].is_file()]
    if len(scenarios) < len(folders):
        logger.warning("%s: %d folders without a scenario parquet skipped", split_dir, len(folders) - len(scenarios))
    if not scenarios:
        raise UserError(
            f"split {split!r} at {split_dir} holds no scenarios (expected <id>/scenario_<id>.parquet folders)"
        )
    return scenarios


# ---------------------------------------------------------------------------------------------
# Reading


def read_av2_scene(scenario_dir: os.PathLike | str, expected_steps: Optional[int] = AV2_NUM_STEPS) -> Scene:
    """Read one AV2 scenario folder into a ``Scene`` (city frame).

    Args:
        scenario_dir: ``<split>/<id>`` folder with the parquet and the map JSON.
        expected_steps: the number of timestamps the scenario must have (110 for train/val);
            ``None`` accepts any (the test split holds 50).

    Returns:
        a Scene with T = the scenario's timestamp count; tracks sorted by id, every track
        ``[T, ...]`` with zeros where not valid.

    Raises:
        DataError: a missing, corrupt or inconsistent parquet or map file.
    """
    scenario_dir = Path(scenario_dir)
    parquet_path, map_path = scenario_files(scenario_dir)
    scenario = _load_scenario(parquet_path)
    num_steps = len(scenario.timestamps_ns)
    if expected_steps is not None and num_steps != expected_steps:
        raise DataError(
            parquet_path,
            f"has {num_steps} timestamps, expected {expected_steps} (test-split files hold only the "
            "observed steps; read them with expected_steps=None)",
        )
    tracks = tuple(_convert_track(track, num_steps, parquet_path) for track in scenario.tracks)
    _check_focal(tracks, str(scenario.focal_track_id), num_steps, parquet_path)
    lanes, crossings, areas = _load_map(map_path)
    return Scene(
        scenario_id=str(scenario.scenario_id),
        city=str(scenario.city_name),
        num_steps=num_steps,
        tracks=tuple(sorted(tracks, key=lambda t: t.track_id)),
        focal_track_id=str(scenario.focal_track_id),
        lanes=lanes,
        ped_crossings=crossings,
        drivable_areas=areas,
        timestamps_ns=np.asarray(scenario.timestamps_ns, dtype=np.float64),
        map_id=None if scenario.map_id is None else int(scenario.map_id),
        source=str(scenario_dir),
    )


def _load_scenario(parquet_path: Path) -> ArgoverseScenario:
    if not parquet_path.is_file():
        raise DataError(
            parquet_path,
            "missing scenario file (each scenario folder <id>/ holds scenario_<id>.parquet)",
        )
    try:
        return scenario_serialization.load_argoverse_scenario_parquet(parquet_path)
    except (pyarrow.ArrowException, OSError) as error:
        # pyarrow's message repeats the path ("... input source '<path>': why"); keep the why.
        detail = _first_line(error).rsplit("': ", 1)[-1]
        raise DataError(parquet_path, f"not a readable parquet file ({detail}); re-download or re-extract it") from error
    except KeyError as error:
        raise DataError(parquet_path, f"missing column {error.args[0]!r}; not an AV2 scenario parquet") from error
    except (ValueError, TypeError, IndexError) as error:
        # Bad enum values (object_type, object_category) and empty files end up here.
        raise DataError(parquet_path, f"malformed scenario table: {_first_line(error)}") from error


def _convert_track(track: Av2Track, num_steps: int, path: Path) -> Track:
    """av2 ``Track`` (states where observed) → ``Track`` with dense ``[T, ...]`` arrays."""
    track_id = str(track.track_id)
    positions = np.zeros((num_steps, 2))
    headings = np.zeros(num_steps)
    velocities = np.zeros((num_steps, 2))
    valid = np.zeros(num_steps, dtype=bool)
    for state in track.object_states:
        step = int(state.timestep)
        if not 0 <= step < num_steps:
            raise DataError(path, f"track {track_id}: timestep {step} outside 0..{num_steps - 1}")
        if valid[step]:
            raise DataError(path, f"track {track_id}: duplicate timestep {step}")
        valid[step] = True
        positions[step] = state.position
        headings[step] = state.heading
        velocities[step] = state.velocity
    _check_finite(track_id, positions, headings, velocities, valid, path)
    return Track(
        track_id=track_id,
        object_type=ObjectType(track.object_type).value,
        category=TrackCategory(Av2TrackCategory(track.category).value),
        positions=positions,
        headings=headings,
        velocities=velocities,
        valid=valid,
    )


def _check_finite(track_id: str, positions: np.ndarray, headings: np.ndarray, velocities: np.ndarray,
                  valid: np.ndarray, path: Path) -> None:
    fields = (("position", positions.reshape(len(valid), -1)), ("heading", headings.reshape(len(valid), -1)),
              ("velocity", velocities.reshape(len(valid), -1)))
    for name, values in fields:
        bad = valid & ~np.isfinite(values).all(axis=1)
        if bad.any():
            steps = np.flatnonzero(bad)
            raise DataError(path, f"track {track_id}: NaN/inf {name} at timestep(s) {_few(steps)}")


def _check_focal(tracks: Sequence[Track], focal_id: str, num_steps: int, path: Path) -> None:
    focal = [t for t in tracks if t.track_id == focal_id]
    if not focal:
        raise DataError(path, f"no focal track: focal_track_id {focal_id!r} is not among the {len(tracks)} tracks")
    flagged = [t.track_id for t in tracks if t.category == TrackCategory.FOCAL_TRACK]
    if flagged != [focal_id]:
        raise DataError(path, f"focal track {focal_id!r} must be the only FOCAL_TRACK; FOCAL_TRACK tracks: {flagged}")
    missing = np.flatnonzero(~focal[0].valid)
    if missing.size:
        raise DataError(
            path,
            f"focal track {focal_id!r} has {num_steps - missing.size} of {num_steps} steps "
            f"(missing timestep(s) {_few(missing)})",
        )


def _load_map(map_path: Path) -> tuple[tuple[LaneSegment, ...], tuple[PedestrianCrossing, ...], tuple[DrivableArea, ...]]:
    if not map_path.is_file():
        raise DataError(map_path, "missing map file (each scenario folder <id>/ holds log_map_archive_<id>.json beside its parquet)")
    try:
        static_map = ArgoverseStaticMap.from_json(map_path)
        lanes = tuple(_convert_lane(lane) for lane in static_map.get_scenario_lane_segments())
        crossings = tuple(
            PedestrianCrossing(id=int(pc.id), edge1=pc.edge1.xyz[:, :2], edge2=pc.edge2.xyz[:, :2])
            for pc in static_map.get_scenario_ped_crossings()
        )
        # from_dict closes the polygon by appending the first vertex; Scene stores it open.
        areas = tuple(
            DrivableArea(id=int(da.id), boundary=da.xyz[:-1, :2])
            for da in static_map.get_scenario_vector_drivable_areas()
        )
    except json.JSONDecodeError as error:
        raise DataError(map_path, f"malformed or truncated map JSON ({error.msg}, line {error.lineno} column {error.colno}); re-download it") from error
    except UnicodeDecodeError as error:
        raise DataError(map_path, "map file is not UTF-8 JSON; re-download it") from error
    except KeyError as error:
        raise DataError(map_path, f"map JSON lacks the key {error.args[0]!r}") from error
    except (ValueError, TypeError, AttributeError, IndexError) as error:
        raise DataError(map_path, f"malformed map JSON: {_first_line(error)}") from error
    return lanes, crossings, areas


def _convert_lane(lane: Any) -> LaneSegment:
    """av2 ``LaneSegment`` → ``LaneSegment`` (xy only; centerline = 20-point midpoint)."""
    left = lane.left_lane_boundary.xyz[:, :2]
    right = lane.right_lane_boundary.xyz[:, :2]
    return LaneSegment(
        id=int(lane.id),
        centerline=av2_centerline(left, right),
        left_boundary=left,
        right_boundary=right,
        is_intersection=bool(lane.is_intersection),
        lane_type=str(lane.lane_type.value),
        successors=tuple(int(s) for s in lane.successors),
        predecessors=tuple(int(p) for p in lane.predecessors),
        left_neighbor=None if lane.left_neighbor_id is None else int(lane.left_neighbor_id),
        right_neighbor=None if lane.right_neighbor_id is None else int(lane.right_neighbor_id),
    )


def av2_centerline(left: np.ndarray, right: np.ndarray) -> np.ndarray:
    """The centerline this reader gives a lane: ``[20, 2]`` midpoint of ``left`` ``[Pl, 2]`` and
    ``right`` ``[Pr, 2]`` (give boundaries >= 2 points; a 1-point boundary takes av2's arc path)."""
    centerline, _ = compute_midpoint_line(np.asarray(left, dtype=np.float64), np.asarray(right, dtype=np.float64),
                                          num_interp_pts=AV2_CENTERLINE_POINTS)
    return centerline


# ---------------------------------------------------------------------------------------------
# Writing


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
    _atomic_write(parquet_path, lambda tmp: scenario_serialization.serialize_argoverse_scenario_parquet(tmp, scenario))
    text = json.dumps(_map_json(scene))
    _atomic_write(map_path, lambda tmp: tmp.write_text(text, encoding="utf-8"))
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


# ---------------------------------------------------------------------------------------------
# Small helpers


def _few(values: np.ndarray, limit: int = 5) -> str:
    items = [str(int(v)) for v in values[:limit]]
    return ", ".join(items) + (f", … ({len(values)} in all)" if len(values) > limit else "")
