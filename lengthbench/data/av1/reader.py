"""Reading one AV1 sequence: the CSV's rows → tracks with causally derived kinematics, plus its lanes."""

from __future__ import annotations

import os
from pathlib import Path
from typing import Final, Optional, Sequence

import numpy as np
import pandas as pd

from lengthbench.core.errors import DataError
from lengthbench.data.av1.files import (
    AV1_AV_TRACK_ID,
    AV1_COLUMNS,
    AV1_DOWNLOAD_URL,
    AV1_NUM_STEPS,
    LANE_MARGIN_M,
    av1_map_path,
)
from lengthbench.data.av1.vector_map import read_av1_map
from lengthbench.data.roots import first_line
from lengthbench.data.scene import Kinematics, Scene, Track, TrackCategory

__all__ = ["read_av1_scene", "derive_kinematics", "av1_ego_track_id", "focal_box"]

_NUMERIC_COLUMNS: Final = ("TIMESTAMP", "X", "Y")
_MISSING_MARKERS: Final = frozenset({"", "nan", "NaN", "NAN", "NA", "N/A", "null", "None"})


def read_av1_scene(csv_path: os.PathLike | str, map_dir: os.PathLike | str, radius_m: Optional[float] = None,
                   expected_steps: Optional[int] = AV1_NUM_STEPS) -> Scene:
    """Read one AV1 sequence and the nearby lanes of its city map into a ``Scene``.

    Args:
        csv_path: the sequence CSV.
        map_dir: folder with ``pruned_argoverse_<CITY>_<ID>_vector_map.xml``.
        radius_m: margin around the focal track's bounding box for keeping lanes (default 150 m;
            ``math.inf`` keeps the whole city).
        expected_steps: distinct timestamps the sequence must have (50); ``None`` accepts any
            (the test split holds 20).

    Returns:
        a Scene with T = the number of distinct timestamps; tracks ``[T, ...]``, sorted by id.

    Raises:
        DataError: a missing or malformed CSV or map file.
    """
    csv_path = Path(csv_path)
    table = _read_table(csv_path)
    times_s = np.unique(table["TIMESTAMP"].to_numpy())
    times_us = np.round(times_s * 1e6)  # exact integers in float64 (< 2**53)
    if expected_steps is not None and len(times_s) != expected_steps:
        raise DataError(csv_path, f"has {len(times_s)} distinct timestamps, expected {expected_steps} "
                                  "(test_obs files hold 20; read them with expected_steps=None)")
    city = _single_city(table, csv_path)
    frames = np.searchsorted(times_s, table["TIMESTAMP"].to_numpy())
    # Δt from integer microseconds relative to the first frame: precise, and a written-back file
    # (which stores those microseconds) derives bit-identical kinematics.
    relative_s = (times_us - times_us[0]) / 1e6
    tracks = [_track_from_rows(track_id, rows, frames[rows.index], relative_s, csv_path)
              for track_id, rows in table.groupby("TRACK_ID", sort=True)]
    focal = _focal_track(tracks, len(times_s), csv_path)
    margin = LANE_MARGIN_M if radius_m is None else float(radius_m)
    map_path = av1_map_path(map_dir, city)
    if not map_path.is_file():
        raise DataError(map_path, f"missing vector map for city {city} (needed by {csv_path.name}); unpack "
                                  f"hd_maps.tar.gz from {AV1_DOWNLOAD_URL} into {Path(map_dir)}")
    lanes = read_av1_map(map_path).lanes_in_box(*focal_box(focal, margin))
    return Scene(
        scenario_id=csv_path.stem,
        city=city,
        num_steps=len(times_s),
        tracks=tuple(tracks),
        focal_track_id=focal.track_id,
        lanes=lanes,
        timestamps_ns=times_us * 1e3,
        kinematics=Kinematics.DERIVED,
        source=str(csv_path),
    )


def _read_table(csv_path: Path) -> pd.DataFrame:
    """The CSV with numeric TIMESTAMP/X/Y checked; strings everywhere else."""
    if not csv_path.is_file():
        raise DataError(csv_path, "sequence file does not exist")
    try:
        table = pd.read_csv(csv_path, dtype=str, keep_default_na=False)
    except (pd.errors.ParserError, pd.errors.EmptyDataError, UnicodeDecodeError, OSError) as error:
        raise DataError(csv_path, f"not a readable CSV ({first_line(error)})") from error
    missing = [c for c in AV1_COLUMNS if c not in table.columns]
    if missing:
        raise DataError(csv_path, f"missing column(s) {', '.join(missing)}; expected {','.join(AV1_COLUMNS)}")
    if table.empty:
        raise DataError(csv_path, "has a header but no rows")
    for column in _NUMERIC_COLUMNS:
        table[column] = _numeric_column(table[column], column, csv_path)
    return table


def _numeric_column(text: pd.Series, column: str, csv_path: Path) -> pd.Series:
    stripped = text.str.strip()
    values = pd.to_numeric(stripped, errors="coerce").astype(np.float64)
    marked_missing = stripped.isin(_MISSING_MARKERS)
    garbage = values.isna() & ~marked_missing
    if garbage.any():
        row = int(np.flatnonzero(garbage.to_numpy())[0])
        raise DataError(csv_path, f"non-numeric {column} {text.iloc[row]!r} on line {row + 2}")
    bad = ~np.isfinite(values.to_numpy())
    if bad.any():
        row = int(np.flatnonzero(bad)[0])
        what = f"empty {column}" if stripped.iloc[row] == "" else f"NaN/inf {column} {text.iloc[row]!r}"
        raise DataError(csv_path, f"{what} on line {row + 2} ({int(bad.sum())} bad row(s) in all)")
    return values


def _single_city(table: pd.DataFrame, csv_path: Path) -> str:
    cities = sorted(table["CITY_NAME"].str.strip().unique())
    if len(cities) != 1 or not cities[0]:
        raise DataError(csv_path, f"CITY_NAME must name one city, found {cities}")
    return cities[0]


def _track_from_rows(track_id: str, rows: pd.DataFrame, frames: np.ndarray, times_s: np.ndarray,
                     csv_path: Path) -> Track:
    kinds = sorted(rows["OBJECT_TYPE"].str.strip().unique())
    if len(kinds) != 1 or kinds[0] not in ("AGENT", "AV", "OTHERS"):
        raise DataError(csv_path, f"track {track_id}: OBJECT_TYPE must be one of AGENT, AV, OTHERS per track, "
                                  f"found {kinds}")
    uniq, counts = np.unique(frames, return_counts=True)
    if (counts > 1).any():
        frame = int(uniq[counts > 1][0])
        raise DataError(csv_path, f"track {track_id}: duplicate TIMESTAMP (frame {frame} appears "
                                  f"{int(counts.max())} times)")
    steps = len(times_s)
    positions = np.zeros((steps, 2))
    valid = np.zeros(steps, dtype=bool)
    positions[frames] = rows[["X", "Y"]].to_numpy(dtype=np.float64)
    valid[frames] = True
    headings, velocities = derive_kinematics(positions, valid, times_s)
    return Track(
        track_id=str(track_id),
        object_type="vehicle",
        category=_category(kinds[0], valid),
        positions=positions,
        headings=headings,
        velocities=velocities,
        valid=valid,
    )


def _category(kind: str, valid: np.ndarray) -> TrackCategory:
    if kind == "AGENT":
        return TrackCategory.FOCAL_TRACK
    if kind == "AV" or valid.all():
        return TrackCategory.UNSCORED_TRACK
    return TrackCategory.TRACK_FRAGMENT


def _focal_track(tracks: Sequence[Track], steps: int, csv_path: Path) -> Track:
    agents = [t for t in tracks if t.category == TrackCategory.FOCAL_TRACK]
    if not agents:
        raise DataError(csv_path, "no AGENT rows: every AV1 sequence needs exactly one OBJECT_TYPE AGENT track")
    if len(agents) > 1:
        raise DataError(csv_path, f"several AGENT tracks {[t.track_id for t in agents]}; expected one")
    focal = agents[0]
    if not focal.valid.all():
        raise DataError(csv_path, f"AGENT track {focal.track_id} has {int(focal.valid.sum())} of {steps} frames")
    return focal


def focal_box(focal: Track, margin: float) -> tuple[np.ndarray, np.ndarray]:
    xy = focal.positions[focal.valid]
    return xy.min(axis=0) - margin, xy.max(axis=0) + margin


def derive_kinematics(positions: np.ndarray, valid: np.ndarray, times_s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Headings ``[T]`` and velocities ``[T, 2]`` from positions ``[T, 2]``, valid ``[T]`` and
    times ``[T]`` (seconds, increasing) by backward differences; zero at steps that are not valid
    or have no valid predecessor. See the module docstring."""
    positions = np.asarray(positions, dtype=np.float64)
    valid = np.asarray(valid, dtype=bool)
    times_s = np.asarray(times_s, dtype=np.float64)
    velocities = np.zeros_like(positions)
    after = np.flatnonzero(valid[1:] & valid[:-1]) + 1  # steps whose predecessor is observed
    velocities[after] = (positions[after] - positions[after - 1]) / (times_s[after] - times_s[after - 1])[:, None]
    moved = np.zeros(len(valid), dtype=bool)
    moved[after] = True
    headings = np.where(moved, np.arctan2(velocities[:, 1], velocities[:, 0]), 0.0)
    return headings, velocities


def av1_ego_track_id(scene: Scene) -> Optional[str]:
    """The ego's track id: ``AV1_AV_TRACK_ID`` or ``"AV"`` when the scene has one, else None."""
    ids = {t.track_id for t in scene.tracks}
    return next((candidate for candidate in (AV1_AV_TRACK_ID, "AV") if candidate in ids), None)
