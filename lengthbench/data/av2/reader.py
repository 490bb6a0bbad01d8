"""Reading AV2 scenario folders (parquet + map JSON) into ``Scene``s, through the av2 API."""

from __future__ import annotations

import json
import logging
import os
from pathlib import Path
from typing import Any, Final, Optional, Sequence

import numpy as np
import pyarrow
from av2.datasets.motion_forecasting import scenario_serialization
from av2.datasets.motion_forecasting.data_schema import (
    ArgoverseScenario,
    ObjectType,
)
from av2.datasets.motion_forecasting.data_schema import Track as Av2Track
from av2.datasets.motion_forecasting.data_schema import TrackCategory as Av2TrackCategory
from av2.geometry.interpolate import compute_midpoint_line
from av2.map.map_api import ArgoverseStaticMap

from lengthbench.core.errors import DataError, UserError
from lengthbench.data.roots import first_line, resolve_root, split_folder
from lengthbench.data.scene import (
    DrivableArea,
    LaneSegment,
    PedestrianCrossing,
    Scene,
    Track,
    TrackCategory,
)

__all__ = ["AV2_NUM_STEPS", "AV2_NUM_OBSERVED", "AV2_STEP_NS", "AV2_CENTERLINE_POINTS", "AV2_ROOT_ENV",
           "AV2_DOWNLOAD_URL", "scenario_files", "list_av2_scenarios", "read_av2_scene", "av2_centerline"]

logger = logging.getLogger("lengthbench.data.av2")  # the package's name: one logger for the reader

AV2_NUM_STEPS: Final = 110
AV2_NUM_OBSERVED: Final = 50
AV2_STEP_NS: Final = 100_000_000  # 10 Hz
AV2_CENTERLINE_POINTS: Final = 20
AV2_ROOT_ENV: Final = "LENGTHBENCH_AV2_ROOT"
AV2_DOWNLOAD_URL: Final = "https://www.argoverse.org/av2.html"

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
    base = resolve_root(root, AV2_ROOT_ENV, AV2_DOWNLOAD_URL, "Argoverse 2")
    split_dir = split_folder(base, split, lambda p: p.name != "map_files")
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
        detail = first_line(error).rsplit("': ", 1)[-1]
        raise DataError(parquet_path,
                        f"not a readable parquet file ({detail}); re-download or re-extract it") from error
    except KeyError as error:
        raise DataError(parquet_path, f"missing column {error.args[0]!r}; not an AV2 scenario parquet") from error
    except (ValueError, TypeError, IndexError) as error:
        # Bad enum values (object_type, object_category) and empty files end up here.
        raise DataError(parquet_path, f"malformed scenario table: {first_line(error)}") from error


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


def _load_map(
    map_path: Path,
) -> tuple[tuple[LaneSegment, ...], tuple[PedestrianCrossing, ...], tuple[DrivableArea, ...]]:
    if not map_path.is_file():
        raise DataError(map_path, "missing map file (each scenario folder <id>/ holds log_map_archive_<id>.json "
                                  "beside its parquet)")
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
        where = f"line {error.lineno} column {error.colno}"
        raise DataError(map_path, f"malformed or truncated map JSON ({error.msg}, {where}); re-download it") from error
    except UnicodeDecodeError as error:
        raise DataError(map_path, "map file is not UTF-8 JSON; re-download it") from error
    except KeyError as error:
        raise DataError(map_path, f"map JSON lacks the key {error.args[0]!r}") from error
    except (ValueError, TypeError, AttributeError, IndexError) as error:
        raise DataError(map_path, f"malformed map JSON: {first_line(error)}") from error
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



def _few(values: np.ndarray, limit: int = 5) -> str:
    items = [str(int(v)) for v in values[:limit]]
    return ", ".join(items) + (f", … ({len(values)} in all)" if len(values) > limit else "")
