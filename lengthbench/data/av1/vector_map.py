"""AV1 city vector maps: parsing ``pruned_argoverse_*_vector_map.xml`` (cached) and merging lanes into one.

Each ``<way>`` is a LaneSegment with its centerline (the ``nd`` nodes in order; node heights
ignored), no boundaries, lane_type VEHICLE, and the AV1 tags. A parsed city map is cached per
process, keyed on the file path *and* its mtime/size (so a rewritten map is never served
stale); the writer puts what it wrote into that cache.
"""

from __future__ import annotations

import os
import xml.etree.ElementTree as ET
from collections import OrderedDict
from dataclasses import dataclass
from pathlib import Path
from typing import Final, Iterable, Mapping, Optional, Sequence

import numpy as np

from lengthbench.core.errors import DataError
from lengthbench.core.io import atomic_write_text
from lengthbench.data.av1.files import av1_map_path
from lengthbench.data.roots import first_line
from lengthbench.data.scene import LaneSegment

__all__ = ["Av1CityMap", "read_av1_map", "write_av1_map", "write_av1_lane_groups"]

_SINGLE_TAGS: Final = ("has_traffic_control", "turn_direction", "is_intersection", "l_neighbor_id", "r_neighbor_id")
_TURN_DIRECTIONS: Final = ("NONE", "LEFT", "RIGHT")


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
    key = file_key(path)
    cached = _MAP_CACHE.get(str(path))
    if cached is not None and cached[0] == key:
        return cached[1]
    city_map = Av1CityMap.from_lanes(_parse_map(path))
    remember_map(path, key, city_map)
    return city_map


def file_key(path: Path) -> tuple[int, int]:
    try:
        stat = path.stat()
    except OSError as error:
        raise DataError(path, f"vector map not readable ({first_line(error)})") from error
    return stat.st_mtime_ns, stat.st_size


def remember_map(path: Path, key: tuple[int, int], city_map: Av1CityMap) -> None:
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
        raise DataError(path, f"vector-map element has a bad number ({first_line(error)})") from error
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
        atomic_write_text(path, text)
        remember_map(path.resolve(), file_key(path), Av1CityMap.from_lanes(merged))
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
