"""Argoverse 1 motion forecasting: CSV sequences + vector-map XML → ``Scene``, and back.

Standard library + numpy/pandas only (the ``argoverse`` package is not installable).

Layout (the dataset's own, as HiVT reads it)::

    <root>/<split>/data/<seq_id>.csv                 # train / val / test_obs
    <root>/map_files/pruned_argoverse_<CITY>_<ID>_vector_map.xml   # PIT 10314, MIA 10316

``default_av1_map_dir(root)`` gives the map folder; every reader takes ``map_dir`` explicitly so
it can live elsewhere.

Choices:

- **Frames.** A row's frame index is the rank of its TIMESTAMP among the sequence's distinct
  timestamps (AV1 timestamps are seconds with microsecond digits, used for ordering and Δt).
  Times are quantised to whole microseconds: ``timestamps_ns`` = µs × 1e3 (float64), and the
  writer prints exact decimal seconds from those µs, so read → write → read is lossless.
- **Tracks.** ``AGENT`` → FOCAL_TRACK; ``AV`` → UNSCORED_TRACK; ``OTHERS`` → UNSCORED_TRACK when
  observed at every frame, else TRACK_FRAGMENT. TRACK_IDs are kept as the CSV has them; in the
  official data the AV is always ``AV1_AV_TRACK_ID`` (the all-zero UUID), which is how
  ``av1_ego_track_id`` and the writer find it again (a Scene has no ego field). ``object_type``
  is ``"vehicle"`` for every track: AV1 has no object types. Tracks are sorted by id.
- **Kinematics** (``derive_kinematics``): AV1 stores positions only, so velocity and heading are
  derived, **causally**: velocity at step t is the backward difference (p_t − p_{t−1}) / Δt over
  the true Δt when step t − 1 is observed, and zero at a step without an observed predecessor
  (a track's first step, or after a gap); heading is the direction of that velocity (``atan2``,
  HiVT's AV1 convention: the last displacement; 0 where it is exactly zero). Nothing is carried
  over from older steps and nothing comes from later ones: the value at t depends on steps
  t − 1 and t only. A step without a *visible* predecessor (such an onset, or the oldest step of a
  truncated window) gets its values from ``lengthbench.core.protocol.truncate_batch``, which knows the
  window (Scenes read here have ``kinematics = DERIVED``). The cost: a stopped vehicle's heading
  follows its centimetre jitter, as in HiVT's AV1 pipeline.
- **Map.** Each ``<way>`` becomes a LaneSegment with its centerline (the ``nd`` nodes in order;
  node heights ignored), no boundaries, lane_type VEHICLE, and the AV1 tags. A parsed city map
  is cached per process, keyed on the file path *and* its mtime/size (so a rewritten map is never
  served stale); the writer puts what it wrote into that cache.
- **Lanes kept per scene**: those with any centerline point inside the focal track's bounding
  box (all 50 frames) grown by ``radius_m`` (default ``LANE_MARGIN_M`` = 150 m, the paper's map
  radius) on every side; the feature extractor crops further.
- **Writing.** ``write_av1_scene`` writes ``<csv_dir>/<scenario_id>.csv`` and merges the scene's
  lanes into its city's XML (``write_av1_map``): a lane already in the map (same centerline and
  tags, whatever its id) is shared, like real AV1 sequences sharing a city map; a new lane keeps
  its id when free, else gets a fresh id above every id in the map, and the batch's own
  successor/predecessor/neighbour references follow it. ``write_av1_map`` returns that mapping.
  Each merge rewrites the city XML; for many scenes write the CSVs with ``write_map=False`` and
  merge all their lanes at once with ``write_av1_lane_groups`` (one group per scene).
  Scenes written into one city map should be placed in disjoint areas (or share lanes): reading
  returns every map lane in the box, whoever wrote it; the writer warns when that happens.
  Unknown cities get the fake map id ``0``. All files are written atomically.
"""

from __future__ import annotations

import os
import re
import tempfile
import warnings
import xml.etree.ElementTree as ET
from collections import OrderedDict
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Final, Iterable, Mapping, Optional, Sequence

import numpy as np
import pandas as pd

from lengthbench.data.scene import Kinematics, LaneSegment, Scene, Track, TrackCategory
from lengthbench.core.errors import DataError, UserError

__all__ = [
    "AV1_NUM_STEPS",
    "AV1_COLUMNS",
    "AV1_CITY_MAP_IDS",
    "AV1_AV_TRACK_ID",
    "AV1_ROOT_ENV",
    "AV1_DOWNLOAD_URL",
    "LANE_MARGIN_M",
    "list_av1_sequences",
    "default_av1_map_dir",
    "av1_map_path",
    "read_av1_scene",
    "read_av1_map",
    "write_av1_scene",
    "write_av1_map",
    "write_av1_lane_groups",
    "Av1CityMap",
    "derive_kinematics",
    "av1_ego_track_id",
]


AV1_NUM_STEPS: Final = 50
AV1_COLUMNS: Final = ("TIMESTAMP", "TRACK_ID", "OBJECT_TYPE", "X", "Y", "CITY_NAME")
AV1_CITY_MAP_IDS: Final = {"PIT": 10314, "MIA": 10316}
AV1_AV_TRACK_ID: Final = "00000000-0000-0000-0000-000000000000"
AV1_ROOT_ENV: Final = "LENGTHBENCH_AV1_ROOT"
AV1_DOWNLOAD_URL: Final = "https://www.argoverse.org/av1.html"
LANE_MARGIN_M: Final = 150.0
DEFAULT_STEP_S: Final = 0.1  # used by the writer when a scene has no timestamps

_NUMERIC_COLUMNS: Final = ("TIMESTAMP", "X", "Y")
_MISSING_MARKERS: Final = frozenset({"", "nan", "NaN", "NAN", "NA", "N/A", "null", "None"})
_MAP_NAME: Final = re.compile(r"^pruned_argoverse_(?P<city>[A-Za-z]+)_(?P<id>\d+)_vector_map\.xml$")
_SINGLE_TAGS: Final = ("has_traffic_control", "turn_direction", "is_intersection", "l_neighbor_id", "r_neighbor_id")
_TURN_DIRECTIONS: Final = ("NONE", "LEFT", "RIGHT")


# ---------------------------------------------------------------------------------------------
# Paths (shared with lengthbench.data.av2, which imports them: av1 must import without av2)


def _resolve_root(root: Optional[os.PathLike | str], env: str, url: str, dataset: str) -> Path:
    """``root`` or ``$env``; UserError when neither names an existing folder."""
    if root is None or str(root) == "":
        root = os.environ.get(env, "")
        if not root:
            raise UserError(
                f"no {dataset} data root given: download {dataset} motion forecasting from {url} "
                f"and pass --data-root or set {env}"
            )
    path = Path(root).expanduser()
    if not path.is_dir():
        raise UserError(
            f"{dataset} data root {path} does not exist: download {dataset} motion forecasting "
            f"from {url} and pass --data-root or set {env}"
        )
    return path


def _split_dir(root: Path, split: str, is_split: Callable[[Path], bool]) -> Path:
    """``root/split``; UserError naming the split and the splits that exist when it is not one."""
    path = root / split
    if not split or not path.is_dir() or not is_split(path):
        existing = sorted(p.name for p in root.iterdir() if p.is_dir() and not p.name.startswith(".") and is_split(p))
        raise UserError(f"split {split!r} not found under {root} (splits there: {', '.join(existing) or 'none'})")
    return path


def _atomic_write(path: Path, write: Callable[[Path], object]) -> None:
    """Call ``write(tmp)`` on a temp file beside ``path``, then rename it over ``path``."""
    handle, tmp_name = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    os.close(handle)
    tmp = Path(tmp_name)
    try:
        write(tmp)
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()


def list_av1_sequences(root: Optional[os.PathLike | str], split: str) -> list[Path]:
    """The CSVs of one split, ``<root>/<split>/data/*.csv``, in numeric order of their names.

    Args:
        root: the AV1 forecasting root; ``None`` reads ``$LENGTHBENCH_AV1_ROOT``.
        split: ``train``, ``val``, ``test_obs`` or any folder holding ``data/``.

    Raises:
        UserError: the root or split does not exist, or the split holds no CSV.
    """
    base = _resolve_root(root, AV1_ROOT_ENV, AV1_DOWNLOAD_URL, "Argoverse 1")
    data_dir = _split_dir(base, split, lambda p: (p / "data").is_dir()) / "data"
    csvs = sorted(data_dir.glob("*.csv"), key=lambda p: (not p.stem.isdigit(), int(p.stem) if p.stem.isdigit() else 0, p.stem))
    if not csvs:
        raise UserError(f"split {split!r} at {data_dir} holds no .csv sequences")
    return csvs


def default_av1_map_dir(root: Optional[os.PathLike | str]) -> Path:
    """``<root>/map_files`` (where ``hd_maps.tar.gz`` unpacks); UserError if it is missing."""
    base = _resolve_root(root, AV1_ROOT_ENV, AV1_DOWNLOAD_URL, "Argoverse 1")
    map_dir = base / "map_files"
    if not map_dir.is_dir():
        raise UserError(
            f"AV1 map folder {map_dir} does not exist: unpack hd_maps.tar.gz from {AV1_DOWNLOAD_URL} "
            "there or pass the map folder explicitly"
        )
    return map_dir


def av1_map_path(map_dir: os.PathLike | str, city: str) -> Path:
    """The city's vector-map XML in ``map_dir`` (the one present, else the canonical name)."""
    map_dir = Path(map_dir)
    present = sorted(map_dir.glob(f"pruned_argoverse_{city}_*_vector_map.xml"))
    present = [p for p in present if (m := _MAP_NAME.match(p.name)) and m["city"] == city]
    if len(present) > 1:
        raise DataError(map_dir, f"several vector maps for city {city}: {[p.name for p in present]}; keep one")
    if present:
        return present[0]
    return map_dir / f"pruned_argoverse_{city}_{AV1_CITY_MAP_IDS.get(city, 0)}_vector_map.xml"


# ---------------------------------------------------------------------------------------------
# Reading the CSV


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
    lanes = read_av1_map(map_path).lanes_in_box(*_box(focal, margin))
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
        raise DataError(csv_path, f"not a readable CSV ({_first_line(error)})") from error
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
        raise DataError(csv_path, f"track {track_id}: OBJECT_TYPE must be one of AGENT, AV, OTHERS per track, found {kinds}")
    uniq, counts = np.unique(frames, return_counts=True)
    if (counts > 1).any():
        frame = int(uniq[counts > 1][0])
        raise DataError(csv_path, f"track {track_id}: duplicate TIMESTAMP (frame {frame} appears {int(counts.max())} times)")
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


def _box(focal: Track, margin: float) -> tuple[np.ndarray, np.ndarray]:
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


# ---------------------------------------------------------------------------------------------
# Reading the vector map


@dataclass(frozen=True, eq=False)
class Av1CityMap:
    """A parsed city map: its lanes plus per-lane boxes for fast box queries.

    Attributes:
        lanes: every lane, in file order (L lanes).
        low, high: ``[L, 2]`` each lane's centerline bounding box.
    """

    lanes: tuple[LaneSegment, ...]
    low: np.ndarray
    high: np.ndarray

    @classmethod
    def from_lanes(cls, lanes: Sequence[LaneSegment]) -> "Av1CityMap":
        lanes = tuple(lanes)
        low = np.array([lane.centerline.min(axis=0) for lane in lanes]).reshape(-1, 2)
        high = np.array([lane.centerline.max(axis=0) for lane in lanes]).reshape(-1, 2)
        return cls(lanes=lanes, low=low, high=high)

    def lanes_in_box(self, low: np.ndarray, high: np.ndarray) -> tuple[LaneSegment, ...]:
        """Lanes with any centerline point in ``low <= xy <= high`` (both ``[2]``), file order."""
        # Lanes whose box overlaps the query are candidates; only they are tested point by point.
        candidates = np.flatnonzero(((self.high >= low) & (self.low <= high)).all(axis=1))
        return tuple(
            self.lanes[i] for i in candidates
            if ((self.lanes[i].centerline >= low) & (self.lanes[i].centerline <= high)).all(axis=1).any()
        )


# Parsed city maps by resolved path, each with the (mtime_ns, size) it was parsed at: a rewritten
# file is parsed again, and ``write_av1_map`` stores what it wrote so it is never re-parsed. A
# dict rather than functools.lru_cache so that the writer can fill it.
_MAP_CACHE: "OrderedDict[str, tuple[tuple[int, int], Av1CityMap]]" = OrderedDict()
_MAP_CACHE_SIZE: Final = 4


def read_av1_map(map_path: os.PathLike | str) -> Av1CityMap:
    """Parse (or fetch from this process's cache) one ``pruned_argoverse_*_vector_map.xml``.

    Raises:
        DataError: the file is missing or malformed.
    """
    path = Path(map_path).resolve()
    key = _file_key(path)
    cached = _MAP_CACHE.get(str(path))
    if cached is not None and cached[0] == key:
        return cached[1]
    city_map = Av1CityMap.from_lanes(_parse_map(path))
    _remember(path, key, city_map)
    return city_map


def _file_key(path: Path) -> tuple[int, int]:
    try:
        stat = path.stat()
    except OSError as error:
        raise DataError(path, f"vector map not readable ({_first_line(error)})") from error
    return stat.st_mtime_ns, stat.st_size


def _remember(path: Path, key: tuple[int, int], city_map: Av1CityMap) -> None:
    _MAP_CACHE[str(path)] = (key, city_map)
    _MAP_CACHE.move_to_end(str(path))
    while len(_MAP_CACHE) > _MAP_CACHE_SIZE:
        _MAP_CACHE.popitem(last=False)


def _parse_map(path: Path) -> list[LaneSegment]:
    """Stream the XML (city maps are large): nodes into a dict, ways resolved at the end."""
    nodes: dict[int, tuple[float, float]] = {}
    ways: list[tuple[int, list[int], list[tuple[str, str]]]] = []
    try:
        for _, element in ET.iterparse(path, events=("end",)):
            if element.tag == "node":
                nodes[int(element.attrib["id"])] = (float(element.attrib["x"]), float(element.attrib["y"]))
                element.clear()
            elif element.tag == "way":
                refs = [int(nd.attrib["ref"]) for nd in element.iter("nd")]
                tags = [(tag.attrib["k"], tag.attrib["v"]) for tag in element.iter("tag")]
                ways.append((int(element.attrib["lane_id"]), refs, tags))
                element.clear()
    except ET.ParseError as error:
        raise DataError(path, f"malformed vector-map XML ({error}); re-download hd_maps.tar.gz") from error
    except KeyError as error:
        raise DataError(path, f"vector-map element lacks the attribute {error.args[0]!r}") from error
    except ValueError as error:
        raise DataError(path, f"vector-map element has a bad number ({_first_line(error)})") from error
    return [_lane_from_way(lane_id, refs, tags, nodes, path) for lane_id, refs, tags in ways]


def _lane_from_way(lane_id: int, refs: list[int], tags: list[tuple[str, str]],
                   nodes: Mapping[int, tuple[float, float]], path: Path) -> LaneSegment:
    single = {k: v for k, v in tags if k in _SINGLE_TAGS}
    missing = [k for k in _SINGLE_TAGS if k not in single]
    if missing:
        raise DataError(path, f"lane {lane_id}: missing tag(s) {', '.join(missing)}")
    unknown = [r for r in refs if r not in nodes]
    if unknown or len(refs) < 2:
        problem = f"refers to unknown node(s) {unknown[:5]}" if unknown else f"has {len(refs)} node(s), needs >= 2"
        raise DataError(path, f"lane {lane_id}: {problem}")
    turn = single["turn_direction"]
    if turn not in _TURN_DIRECTIONS:
        raise DataError(path, f"lane {lane_id}: turn_direction {turn!r} is not one of {_TURN_DIRECTIONS}")
    return LaneSegment(
        id=lane_id,
        centerline=np.array([nodes[r] for r in refs], dtype=np.float64),
        is_intersection=_flag(single["is_intersection"], "is_intersection", lane_id, path),
        successors=_ids(tags, "successor", lane_id, path),
        predecessors=_ids(tags, "predecessor", lane_id, path),
        left_neighbor=_optional_id(single["l_neighbor_id"], "l_neighbor_id", lane_id, path),
        right_neighbor=_optional_id(single["r_neighbor_id"], "r_neighbor_id", lane_id, path),
        turn_direction=turn,
        has_traffic_control=_flag(single["has_traffic_control"], "has_traffic_control", lane_id, path),
    )


def _flag(text: str, key: str, lane_id: int, path: Path) -> bool:
    if text not in ("True", "False"):
        raise DataError(path, f"lane {lane_id}: {key} must be True or False, got {text!r}")
    return text == "True"


def _optional_id(text: str, key: str, lane_id: int, path: Path) -> Optional[int]:
    if text == "None":
        return None
    try:
        return int(text)
    except ValueError as error:
        raise DataError(path, f"lane {lane_id}: {key} must be a lane id or None, got {text!r}") from error


def _ids(tags: Iterable[tuple[str, str]], key: str, lane_id: int, path: Path) -> tuple[int, ...]:
    values = [v for k, v in tags if k == key and v != "None"]
    return tuple(_optional_id(v, key, lane_id, path) for v in values)  # type: ignore[misc]


# ---------------------------------------------------------------------------------------------
# Writing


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
    _atomic_write(csv_path, lambda tmp: table.to_csv(tmp, index=False))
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
        kind = "AGENT" if track.track_id == scene.focal_track_id else "AV" if track.track_id == av_track_id else "OTHERS"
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


def write_av1_map(lanes: Sequence[LaneSegment], city: str, map_dir: os.PathLike | str) -> dict[int, int]:
    """Merge ``lanes`` (ids unique among them) into the city's vector-map XML, atomically.

    A lane already in the map (same centerline and tags) is shared; a new lane keeps its id when
    it is free, else gets a fresh id (above every id in the map, in the given order).
    References among ``lanes`` follow the mapping; references to other ids are kept as they are.
    Only centerlines and the AV1 tags are stored: lane_type reads back as VEHICLE.

    Returns:
        ``{given id: id in the map}`` for every lane.
    """
    return write_av1_lane_groups([lanes], city, map_dir)[0]


def write_av1_lane_groups(groups: Sequence[Sequence[LaneSegment]], city: str,
                          map_dir: os.PathLike | str) -> list[dict[int, int]]:
    """``write_av1_map`` for many groups (e.g. one per scene) with a single rewrite of the XML;
    each group is merged in turn, ids unique within a group. Returns one mapping per group."""
    map_dir = Path(map_dir)
    map_dir.mkdir(parents=True, exist_ok=True)
    path = av1_map_path(map_dir, city)
    existing = list(read_av1_map(path).lanes) if path.is_file() else []
    by_id = {lane.id: lane for lane in existing}
    held = {_lane_key(lane): lane.id for lane in existing}
    mappings, added = [], []
    for group in groups:
        ids = [int(lane.id) for lane in group]
        if len(set(ids)) != len(ids):
            raise ValueError(f"write_av1_map: duplicate lane ids among the {len(ids)} lanes of one group")
        mapping = _assign_ids(group, by_id, held)
        for lane in group:
            if mapping[lane.id] not in by_id:
                new = _renumbered(lane, mapping)
                by_id[new.id] = new
                held[_lane_key(new)] = new.id
                added.append(new)
        mappings.append(mapping)
    if added or not path.is_file():
        merged = existing + added
        text = _map_xml(merged)
        _atomic_write(path, lambda tmp: tmp.write_text(text, encoding="utf-8"))
        _remember(path.resolve(), _file_key(path), Av1CityMap.from_lanes(merged))
    return mappings


def _assign_ids(lanes: Sequence[LaneSegment], by_id: Mapping[int, LaneSegment],
                held: Mapping[tuple, int]) -> dict[int, int]:
    """Given id → map id: a lane already held (same centerline and tags) is shared, a free id is
    kept, a taken one is replaced by a fresh id above everything."""
    next_id = max([*by_id, *(lane.id for lane in lanes), -1]) + 1
    mapping: dict[int, int] = {}
    for lane in lanes:
        shared = held.get(_lane_key(lane))
        if shared is not None:
            mapping[lane.id] = shared
        elif lane.id not in by_id:
            mapping[lane.id] = lane.id
        else:
            mapping[lane.id] = next_id
            next_id += 1
    return mapping


def _lane_key(lane: LaneSegment) -> tuple:
    """What makes two lanes the same physical lane (references are not compared: they are ids)."""
    return (lane.centerline.tobytes(), lane.centerline.shape, bool(lane.is_intersection), lane.turn_direction,
            bool(lane.has_traffic_control))


def _renumbered(lane: LaneSegment, mapping: Mapping[int, int]) -> LaneSegment:
    def remap(ref: Optional[int]) -> Optional[int]:
        return None if ref is None else mapping.get(ref, ref)

    return LaneSegment(
        id=mapping[lane.id], centerline=lane.centerline, is_intersection=lane.is_intersection,
        lane_type=lane.lane_type, successors=tuple(mapping.get(s, s) for s in lane.successors),
        predecessors=tuple(mapping.get(p, p) for p in lane.predecessors),
        left_neighbor=remap(lane.left_neighbor), right_neighbor=remap(lane.right_neighbor),
        turn_direction=lane.turn_direction, has_traffic_control=lane.has_traffic_control,
    )


def _map_xml(lanes: Sequence[LaneSegment]) -> str:
    """The official layout: all ``<node>``s first, then one ``<way>`` per lane. Built as text
    (every value is a number or a fixed word, nothing to escape): ~10x faster than ElementTree."""
    nodes: list[str] = []
    ways: list[str] = []
    for lane in lanes:
        lines = [f'  <way lane_id="{int(lane.id)}">']
        lines += [f'    <tag k="{key}" v="{value}" />' for key, value in _single_tag_values(lane)]
        for x, y in lane.centerline:
            lines.append(f'    <nd ref="{len(nodes)}" />')
            nodes.append(f'  <node id="{len(nodes)}" x="{float(x)!r}" y="{float(y)!r}" />')
        lines += [f'    <tag k="predecessor" v="{int(ref)}" />' for ref in lane.predecessors]
        lines += [f'    <tag k="successor" v="{int(ref)}" />' for ref in lane.successors]
        lines.append("  </way>")
        ways.append("\n".join(lines))
    return "\n".join(['<?xml version="1.0" encoding="utf-8"?>', "<ArgoverseVectorMap>", *nodes, *ways,
                      "</ArgoverseVectorMap>", ""])


def _single_tag_values(lane: LaneSegment) -> list[tuple[str, str]]:
    if lane.turn_direction not in _TURN_DIRECTIONS:
        raise ValueError(f"lane {lane.id}: turn_direction {lane.turn_direction!r} is not one of {_TURN_DIRECTIONS}")
    return [
        ("has_traffic_control", str(bool(lane.has_traffic_control))),
        ("turn_direction", lane.turn_direction),
        ("is_intersection", str(bool(lane.is_intersection))),
        ("l_neighbor_id", str(lane.left_neighbor)),
        ("r_neighbor_id", str(lane.right_neighbor)),
    ]


def _warn_foreign_lanes(scene: Scene, map_dir: os.PathLike | str, own_ids: set[int]) -> None:
    """Warn when reading the scene back would also return lanes other scenes wrote."""
    if not scene.lanes:
        return
    city_map = read_av1_map(av1_map_path(map_dir, scene.city))
    nearby = city_map.lanes_in_box(*_box(scene.focal_track, LANE_MARGIN_M))
    foreign = [lane.id for lane in nearby if lane.id not in own_ids]
    if foreign:
        warnings.warn(
            f"scene {scene.scenario_id}: {len(foreign)} lanes of other scenes in the {scene.city} map lie within "
            f"{LANE_MARGIN_M:.0f} m of its focal track and will be read with it; place scenes further apart",
            stacklevel=3,
        )


def _first_line(error: BaseException) -> str:
    text = str(error).strip().splitlines()
    return text[0] if text else type(error).__name__
