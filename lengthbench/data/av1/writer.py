"""Writing AV1 sequences: a Scene → ``<csv_dir>/<scenario_id>.csv``, its lanes merged into the city map."""

from __future__ import annotations

import os
import warnings
from pathlib import Path
from typing import Optional

import numpy as np
import pandas as pd

from lengthbench.core.io import atomic_write_with
from lengthbench.data.av1.files import DEFAULT_STEP_S, LANE_MARGIN_M, av1_map_path
from lengthbench.data.av1.reader import av1_ego_track_id, focal_box
from lengthbench.data.av1.vector_map import read_av1_map, write_av1_map
from lengthbench.data.scene import Scene

__all__ = ["write_av1_scene"]


def write_av1_scene(scene: Scene, csv_dir: os.PathLike | str, map_dir: os.PathLike | str,
                    av_track_id: Optional[str] = None, write_map: bool = True) -> Path:
    """Write ``<csv_dir>/<scenario_id>.csv`` and merge the scene's lanes into its city map.

    Args:
        scene: the scene (its city names the map file; lanes need only centerlines).
        csv_dir: folder for the CSV (e.g. ``<root>/<split>/data``); created if needed.
        map_dir: folder of the city maps (e.g. ``<root>/map_files``); created if needed.
        av_track_id: the track written as ``AV``; default ``av1_ego_track_id(scene)``.
        write_map: merge the lanes now. Each merge rewrites the whole city XML, so when writing
            many scenes pass False and hand all their lanes to ``write_av1_lane_groups`` once.

    Returns:
        the CSV path. Lane ids may change on a clash; see ``write_av1_map``.
    """
    csv_dir = Path(csv_dir)
    csv_dir.mkdir(parents=True, exist_ok=True)
    csv_path = csv_dir / f"{scene.scenario_id}.csv"
    table = _scene_table(scene, av_track_id if av_track_id is not None else av1_ego_track_id(scene))
    atomic_write_with(csv_path, lambda tmp: table.to_csv(tmp, index=False))
    if write_map:
        mapping = write_av1_map(scene.lanes, scene.city, map_dir)
        _warn_foreign_lanes(scene, map_dir, set(mapping.values()))
    return csv_path


def _scene_table(scene: Scene, av_track_id: Optional[str]) -> pd.DataFrame:
    """One row per valid (track, frame), sorted by time like the official files."""
    if scene.timestamps_ns is None:
        times_us = np.arange(scene.num_steps, dtype=np.int64) * round(DEFAULT_STEP_S * 1e6)
    else:
        times_us = np.round(np.asarray(scene.timestamps_ns, dtype=np.float64) / 1e3).astype(np.int64)
    times_s = np.array([_seconds_text(int(us)) for us in times_us])
    frames: list[pd.DataFrame] = []
    for track in scene.tracks:
        steps = np.flatnonzero(track.valid)
        kind = ("AGENT" if track.track_id == scene.focal_track_id
                else "AV" if track.track_id == av_track_id else "OTHERS")
        frames.append(pd.DataFrame({
            "TIMESTAMP": times_s[steps], "TRACK_ID": track.track_id, "OBJECT_TYPE": kind,
            "X": track.positions[steps, 0], "Y": track.positions[steps, 1], "CITY_NAME": scene.city,
        }))
    table = pd.concat(frames, ignore_index=True)
    return table.sort_values("TIMESTAMP", kind="stable").reset_index(drop=True)


def _seconds_text(microseconds: int) -> str:
    """Exact decimal seconds, e.g. ``315969629019741`` → ``"315969629.019741"``."""
    sign = "-" if microseconds < 0 else ""
    whole, fraction = divmod(abs(microseconds), 1_000_000)
    return f"{sign}{whole}.{fraction:06d}"



def _warn_foreign_lanes(scene: Scene, map_dir: os.PathLike | str, own_ids: set[int]) -> None:
    """Warn when reading the scene back would also return lanes other scenes wrote."""
    if not scene.lanes:
        return
    city_map = read_av1_map(av1_map_path(map_dir, scene.city))
    nearby = city_map.lanes_in_box(*focal_box(scene.focal_track, LANE_MARGIN_M))
    foreign = [lane.id for lane in nearby if lane.id not in own_ids]
    if foreign:
        warnings.warn(
            f"scene {scene.scenario_id}: {len(foreign)} lanes of other scenes in the {scene.city} map lie within "
            f"{LANE_MARGIN_M:.0f} m of its focal track and will be read with it; place scenes further apart",
            stacklevel=3,
        )

