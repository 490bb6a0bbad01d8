"""AV1 reader/writer on small fixtures in the official CSV and vector-map XML formats."""

from __future__ import annotations

import math
import warnings
from pathlib import Path
from typing import Callable

import numpy as np
import pytest

from lengthbench.core.errors import DataError, UserError
from lengthbench.data.av1 import (
    AV1_AV_TRACK_ID,
    AV1_DOWNLOAD_URL,
    AV1_ROOT_ENV,
    av1_ego_track_id,
    av1_map_path,
    default_av1_map_dir,
    derive_kinematics,
    list_av1_sequences,
    read_av1_map,
    read_av1_scene,
    write_av1_lane_groups,
    write_av1_map,
    write_av1_scene,
)
from lengthbench.data.scene import Kinematics, LaneSegment, Scene, Track, TrackCategory

T0 = 315969629.019741  # AV1 timestamps are seconds
AGENT_ID = "00000000-0000-0000-0000-000000008206"
OTHER_ID = "00000000-0000-0000-0000-000000007735"
FRAGMENT_ID = "00000000-0000-0000-0000-000000001234"
PIT_MAP = "pruned_argoverse_PIT_10314_vector_map.xml"

# Official layout: nodes (some with heights), then ways with single tags, nd refs and repeated
# predecessor/successor tags. Lane 9 lies 10 km away and must be filtered out.
MAP_XML = """<?xml version="1.0" encoding="utf-8"?>
<ArgoverseVectorMap>
  <node id="0" x="0.0" y="0.0" height="1.5" />
  <node id="1" x="25.0" y="0.0" height="1.5" />
  <node id="2" x="50.0" y="0.0" />
  <node id="3" x="50.0" y="0.0" />
  <node id="4" x="60.0" y="10.0" />
  <node id="5" x="10000.0" y="0.0" />
  <node id="6" x="10010.0" y="0.0" />
  <way lane_id="7">
    <tag k="has_traffic_control" v="True" />
    <tag k="turn_direction" v="NONE" />
    <tag k="is_intersection" v="False" />
    <tag k="l_neighbor_id" v="None" />
    <tag k="r_neighbor_id" v="12" />
    <nd ref="0" />
    <nd ref="1" />
    <nd ref="2" />
    <tag k="predecessor" v="3" />
    <tag k="predecessor" v="4" />
    <tag k="successor" v="8" />
  </way>
  <way lane_id="8">
    <tag k="has_traffic_control" v="False" />
    <tag k="turn_direction" v="LEFT" />
    <tag k="is_intersection" v="True" />
    <tag k="l_neighbor_id" v="None" />
    <tag k="r_neighbor_id" v="None" />
    <nd ref="3" />
    <nd ref="4" />
    <tag k="predecessor" v="7" />
  </way>
  <way lane_id="9">
    <tag k="has_traffic_control" v="False" />
    <tag k="turn_direction" v="NONE" />
    <tag k="is_intersection" v="False" />
    <tag k="l_neighbor_id" v="None" />
    <tag k="r_neighbor_id" v="None" />
    <nd ref="5" />
    <nd ref="6" />
  </way>
</ArgoverseVectorMap>
"""


def csv_rows(agent_frames: range = range(50)) -> list[str]:
    """AGENT drives +x at 10 m/s; AV stands still for 10 frames then drives +y; OTHERS full; a fragment."""
    rows = []
    for k in range(50):
        t = f"{T0 + 0.1 * k!r}"
        if k in agent_frames:
            rows.append(f"{t},{AGENT_ID},AGENT,{1.0 * k},0.5,PIT")
        rows.append(f"{t},{AV1_AV_TRACK_ID},AV,-5.0,{max(0, k - 10) * 0.5},PIT")
        rows.append(f"{t},{OTHER_ID},OTHERS,{20.0 - 0.3 * k},3.0,PIT")
        if 5 <= k < 15:
            rows.append(f"{t},{FRAGMENT_ID},OTHERS,{30.0 + 0.2 * k},-2.0,PIT")
    return rows


def write_fixture(root: Path, rows: list[str] | None = None,
                  header: str = "TIMESTAMP,TRACK_ID,OBJECT_TYPE,X,Y,CITY_NAME",
                  name: str = "7", map_xml: str | None = MAP_XML) -> Path:
    data = root / "val" / "data"
    data.mkdir(parents=True, exist_ok=True)
    rows = csv_rows() if rows is None else rows
    # Official files are not guaranteed to be grouped by track: shuffle deterministically.
    rows = [rows[i] for i in np.random.default_rng(0).permutation(len(rows))]
    path = data / f"{name}.csv"
    path.write_text("\n".join([header, *rows]) + "\n")
    maps = root / "map_files"
    maps.mkdir(exist_ok=True)
    if map_xml is not None:
        (maps / PIT_MAP).write_text(map_xml)
    return path


@pytest.fixture()
def fixture_csv(tmp_path: Path) -> Path:
    return write_fixture(tmp_path)


# ---------------------------------------------------------------------------------------------
# Reading the official formats


def test_reads_tracks_frames_and_categories(fixture_csv: Path) -> None:
    scene = read_av1_scene(fixture_csv, fixture_csv.parents[2] / "map_files")
    assert (scene.scenario_id, scene.city, scene.num_steps, scene.focal_track_id) == ("7", "PIT", 50, AGENT_ID)
    assert [t.track_id for t in scene.tracks] == sorted([AGENT_ID, AV1_AV_TRACK_ID, OTHER_ID, FRAGMENT_ID])
    categories = {t.track_id: t.category for t in scene.tracks}
    assert categories == {AGENT_ID: TrackCategory.FOCAL_TRACK, AV1_AV_TRACK_ID: TrackCategory.UNSCORED_TRACK,
                          OTHER_ID: TrackCategory.UNSCORED_TRACK, FRAGMENT_ID: TrackCategory.TRACK_FRAGMENT}
    assert {t.object_type for t in scene.tracks} == {"vehicle"}
    np.testing.assert_allclose(scene.timestamps_ns, (T0 + 0.1 * np.arange(50)) * 1e9, rtol=0, atol=1e3)
    focal = scene.focal_track
    np.testing.assert_array_equal(focal.positions[:, 0], np.arange(50.0))  # frame = timestamp rank
    np.testing.assert_allclose(focal.velocities[1:], np.tile([10.0, 0.0], (49, 1)), atol=1e-4)
    np.testing.assert_array_equal(focal.velocities[0], [0.0, 0.0])  # no predecessor: set on truncation
    np.testing.assert_allclose(focal.headings, 0.0, atol=1e-6)
    fragment = scene.track(FRAGMENT_ID)
    assert fragment.valid.sum() == 10 and fragment.valid[5] and not fragment.valid[4]
    assert av1_ego_track_id(scene) == AV1_AV_TRACK_ID


def test_av_heading_is_causal_while_standing(fixture_csv: Path) -> None:
    """Standing still first: no displacement, heading 0 (nothing is carried back from later steps)."""
    scene = read_av1_scene(fixture_csv, fixture_csv.parents[2] / "map_files")
    av = scene.track(AV1_AV_TRACK_ID)
    assert scene.kinematics == Kinematics.DERIVED
    np.testing.assert_allclose(av.velocities[:10], 0.0, atol=1e-6)
    np.testing.assert_allclose(av.headings[:10], 0.0, atol=1e-6)
    moving = np.linalg.norm(av.velocities, axis=1) > 0.5
    np.testing.assert_allclose(av.headings[moving], math.pi / 2, atol=1e-6)


def test_reads_lanes_near_the_focal_track(fixture_csv: Path) -> None:
    scene = read_av1_scene(fixture_csv, fixture_csv.parents[2] / "map_files")
    assert [lane.id for lane in scene.lanes] == [7, 8]  # lane 9 is 10 km away
    lane7, lane8 = scene.lanes
    np.testing.assert_array_equal(lane7.centerline, [[0, 0], [25, 0], [50, 0]])
    assert lane7.left_boundary is None and lane7.right_boundary is None
    assert (lane7.has_traffic_control, lane7.turn_direction, lane7.is_intersection) == (True, "NONE", False)
    assert (lane7.predecessors, lane7.successors, lane7.left_neighbor, lane7.right_neighbor) == ((3, 4), (8,), None, 12)
    tags = (lane8.turn_direction, lane8.is_intersection, lane8.successors, lane8.lane_type)
    assert tags == ("LEFT", True, (), "VEHICLE")


def test_radius_controls_the_lane_box(fixture_csv: Path) -> None:
    maps = fixture_csv.parents[2] / "map_files"
    # The focal box is x 0..49 at y = 0.5: lane 7 starts 0.5 m below it, lane 8 starts 1 m right of it.
    assert [lane.id for lane in read_av1_scene(fixture_csv, maps, radius_m=0.4).lanes] == []
    assert [lane.id for lane in read_av1_scene(fixture_csv, maps, radius_m=1.0).lanes] == [7, 8]
    assert [lane.id for lane in read_av1_scene(fixture_csv, maps, radius_m=math.inf).lanes] == [7, 8, 9]


def test_map_is_cached_and_refreshed_when_rewritten(fixture_csv: Path) -> None:
    path = fixture_csv.parents[2] / "map_files" / PIT_MAP
    assert read_av1_map(path) is read_av1_map(path)
    path.write_text(MAP_XML.replace('lane_id="9"', 'lane_id="99"') + "\n")
    assert [lane.id for lane in read_av1_map(path).lanes] == [7, 8, 99]


def test_partial_sequences_need_expected_steps_none(tmp_path: Path) -> None:
    rows = [r for r in csv_rows() if float(r.split(",")[0]) < T0 + 1.95]  # 20 frames, like test_obs
    path = write_fixture(tmp_path, rows)
    with pytest.raises(DataError, match="20 distinct timestamps, expected 50"):
        read_av1_scene(path, tmp_path / "map_files")
    assert read_av1_scene(path, tmp_path / "map_files", expected_steps=None).num_steps == 20


# ---------------------------------------------------------------------------------------------
# Kinematics


def test_kinematics_backward_onset_and_isolated() -> None:
    positions = np.array([[0.0, 0], [1, 0], [3, 0], [0, 0], [7, 7], [8, 8]])
    valid = np.array([True, True, True, False, True, False])
    times = np.array([0.0, 1.0, 2.0, 3.0, 4.0, 5.0])
    headings, velocities = derive_kinematics(positions, valid, times)
    # steps 1, 2: backward differences; 0 (first observed) and 4 (after a gap): no predecessor
    np.testing.assert_allclose(velocities, [[0, 0], [1, 0], [2, 0], [0, 0], [0, 0], [0, 0]])
    np.testing.assert_allclose(headings, [0, 0, 0, 0, 0, 0])


def test_kinematics_never_use_a_later_step() -> None:
    rng = np.random.default_rng(0)
    positions = np.cumsum(rng.normal(size=(12, 2)), axis=0)
    valid = np.ones(12, bool)
    times = np.arange(12) * 0.1
    headings, velocities = derive_kinematics(positions, valid, times)
    changed = positions.copy()
    changed[8:] += 5.0  # move every step from 8 on
    headings2, velocities2 = derive_kinematics(changed, valid, times)
    np.testing.assert_array_equal(velocities[:8], velocities2[:8])
    np.testing.assert_array_equal(headings[:8], headings2[:8])


def test_kinematics_heading_is_the_last_displacement() -> None:
    positions = np.array([[0.0, 0], [0, 1], [0, 1], [0, 1], [-1, 1]])
    headings, _ = derive_kinematics(positions, np.ones(5, bool), np.arange(5.0))
    np.testing.assert_allclose(headings, [0.0, math.pi / 2, 0.0, 0.0, math.pi])


# ---------------------------------------------------------------------------------------------
# Writing and round trips


def _synthetic_scene(scenario_id: str, x0: float, lane_ids: tuple[int, int] = (1, 2)) -> Scene:
    times = 1000.0 + 0.1 * np.arange(50)
    tracks = []
    for track_id, valid in (("agent", np.ones(50, bool)), (AV1_AV_TRACK_ID, np.ones(50, bool)),
                            ("other", np.arange(50) >= 30)):
        positions = np.where(valid[:, None], np.stack([x0 + np.arange(50) * 0.7, np.sin(np.arange(50) / 7)], 1), 0.0)
        headings, velocities = derive_kinematics(positions, valid, times)
        category = (TrackCategory.FOCAL_TRACK if track_id == "agent" else
                    TrackCategory.UNSCORED_TRACK if valid.all() else TrackCategory.TRACK_FRAGMENT)
        tracks.append(Track(track_id, "vehicle", category, positions, headings, velocities, valid))
    a, b = lane_ids
    lanes = (
        LaneSegment(a, np.array([[x0, 0.0], [x0 + 20, 0.5], [x0 + 40, 0.0]]), successors=(b,), right_neighbor=b,
                    has_traffic_control=True),
        LaneSegment(b, np.array([[x0 + 40, 0.0], [x0 + 60, 5.0]]), predecessors=(a, 555), turn_direction="RIGHT",
                    is_intersection=True),
    )
    return Scene(scenario_id, "PIT", 50, tuple(sorted(tracks, key=lambda t: t.track_id)), "agent", lanes,
                 timestamps_ns=times * 1e9)


def assert_scenes_equal(actual: Scene, expected: Scene) -> None:
    assert (actual.scenario_id, actual.city, actual.num_steps, actual.focal_track_id) == (
        expected.scenario_id, expected.city, expected.num_steps, expected.focal_track_id)
    np.testing.assert_allclose(actual.timestamps_ns, expected.timestamps_ns, rtol=0, atol=1e3)
    by_id = sorted(expected.tracks, key=lambda t: t.track_id)
    assert [t.track_id for t in actual.tracks] == [t.track_id for t in by_id]
    for a in actual.tracks:
        b = expected.track(a.track_id)
        assert (a.object_type, a.category) == (b.object_type, b.category), a.track_id
        np.testing.assert_array_equal(a.valid, b.valid)
        np.testing.assert_array_equal(a.positions, b.positions)
        np.testing.assert_allclose(a.velocities, b.velocities, atol=1e-9)
        np.testing.assert_allclose(a.headings, b.headings, atol=1e-9)
    assert len(actual.lanes) == len(expected.lanes)
    for a, b in zip(actual.lanes, expected.lanes, strict=True):
        for name in ("id", "is_intersection", "lane_type", "successors", "predecessors", "left_neighbor",
                     "right_neighbor", "turn_direction", "has_traffic_control", "left_boundary", "right_boundary"):
            assert getattr(a, name) == getattr(b, name), f"lane {b.id}.{name}"
        np.testing.assert_array_equal(a.centerline, b.centerline)


def test_round_trip_field_by_field(tmp_path: Path) -> None:
    scene = _synthetic_scene("1", 0.0)
    csv_path = write_av1_scene(scene, tmp_path / "val" / "data", tmp_path / "map_files")
    assert csv_path == tmp_path / "val" / "data" / "1.csv"
    assert (tmp_path / "map_files" / PIT_MAP).is_file()
    assert_scenes_equal(read_av1_scene(csv_path, tmp_path / "map_files"), scene)
    header, first = csv_path.read_text().splitlines()[:2]
    assert header == "TIMESTAMP,TRACK_ID,OBJECT_TYPE,X,Y,CITY_NAME"
    kinds = {line.split(",")[2] for line in csv_path.read_text().splitlines()[1:]}
    assert kinds == {"AGENT", "AV", "OTHERS"}
    assert not [p for p in tmp_path.rglob(".*")], "temp files left behind"


def test_reading_an_official_file_and_writing_it_back(fixture_csv: Path, tmp_path: Path) -> None:
    maps = fixture_csv.parents[2] / "map_files"
    scene = read_av1_scene(fixture_csv, maps)
    out = tmp_path / "out"
    again = read_av1_scene(write_av1_scene(scene, out / "data", out / "maps"), out / "maps")
    assert_scenes_equal(again, scene)


def test_scenes_share_one_city_map_with_unique_ids(tmp_path: Path) -> None:
    maps = tmp_path / "map_files"
    first, second = _synthetic_scene("1", 0.0), _synthetic_scene("2", 5000.0)  # same lane ids 1, 2
    write_av1_scene(first, tmp_path / "data", maps)
    mapping = write_av1_map(second.lanes, "PIT", maps)
    assert mapping == {1: 3, 2: 4}
    assert write_av1_map(first.lanes, "PIT", maps) == {1: 1, 2: 2}  # identical lanes are shared
    lanes = {lane.id: lane for lane in read_av1_map(maps / PIT_MAP).lanes}
    assert sorted(lanes) == [1, 2, 3, 4]
    assert (lanes[3].successors, lanes[3].right_neighbor, lanes[4].predecessors) == ((4,), 4, (3, 555))
    write_av1_scene(second, tmp_path / "data", maps)  # already merged: nothing new
    read_back = read_av1_scene(tmp_path / "data" / "2.csv", maps)
    assert [lane.id for lane in read_back.lanes] == [3, 4]
    assert [lane.id for lane in read_av1_scene(tmp_path / "data" / "1.csv", maps).lanes] == [1, 2]


def test_many_scenes_one_map_write(tmp_path: Path) -> None:
    maps = tmp_path / "map_files"
    scenes = [_synthetic_scene(str(i), 1000.0 * i) for i in range(3)]
    for scene in scenes:
        write_av1_scene(scene, tmp_path / "data", maps, write_map=False)
    assert not maps.exists()
    mappings = write_av1_lane_groups([s.lanes for s in scenes], "PIT", maps)
    assert mappings == [{1: 1, 2: 2}, {1: 3, 2: 4}, {1: 5, 2: 6}]
    for scene, mapping in zip(scenes, mappings, strict=True):
        lanes = read_av1_scene(tmp_path / "data" / f"{scene.scenario_id}.csv", maps).lanes
        assert [lane.id for lane in lanes] == list(mapping.values())
        assert lanes[1].predecessors == (mapping[1], 555)


def test_writer_warns_when_scenes_overlap(tmp_path: Path) -> None:
    maps = tmp_path / "map_files"
    write_av1_scene(_synthetic_scene("1", 0.0), tmp_path / "data", maps)
    with pytest.warns(UserWarning, match="lanes of other scenes"):
        write_av1_scene(_synthetic_scene("2", 10.0), tmp_path / "data", maps)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        write_av1_scene(_synthetic_scene("3", 9000.0), tmp_path / "data", maps)


def test_map_path_for_known_and_new_cities(tmp_path: Path) -> None:
    assert av1_map_path(tmp_path, "MIA").name == "pruned_argoverse_MIA_10316_vector_map.xml"
    assert av1_map_path(tmp_path, "SIM").name == "pruned_argoverse_SIM_0_vector_map.xml"


# ---------------------------------------------------------------------------------------------
# Listing


def test_list_sequences_in_numeric_order(tmp_path: Path) -> None:
    for name in ("10", "9", "100"):
        write_fixture(tmp_path, name=name)
    assert [p.stem for p in list_av1_sequences(tmp_path, "val")] == ["9", "10", "100"]
    assert default_av1_map_dir(tmp_path) == tmp_path / "map_files"


def test_missing_root_says_where_to_download(tmp_path: Path) -> None:
    with pytest.raises(UserError) as info:
        list_av1_sequences(tmp_path / "nowhere", "val")
    message = str(info.value)
    assert str(tmp_path / "nowhere") in message and "does not exist" in message
    assert AV1_DOWNLOAD_URL in message and "--data-root" in message and AV1_ROOT_ENV in message


def test_root_from_environment(fixture_csv: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv(AV1_ROOT_ENV, str(fixture_csv.parents[2]))
    assert list_av1_sequences(None, "val") == [fixture_csv]


def test_unknown_split_lists_the_existing_ones(fixture_csv: Path) -> None:
    with pytest.raises(UserError, match=r"split 'train' not found .*\(splits there: val\)"):
        list_av1_sequences(fixture_csv.parents[2], "train")


def test_empty_split(tmp_path: Path) -> None:
    (tmp_path / "val" / "data").mkdir(parents=True)
    with pytest.raises(UserError, match="holds no .csv"):
        list_av1_sequences(tmp_path, "val")


# ---------------------------------------------------------------------------------------------
# Every DataError: (fixture, whether the message names the map instead of the CSV, the problem)


def _replace_in_rows(old: str, new: str, count: int = 1) -> list[str]:
    rows, done = [], 0
    for row in csv_rows():
        if old in row and done < count:
            row, done = row.replace(old, new), done + 1
        rows.append(row)
    return rows


def _agent_row(k: int) -> str:
    return f"{T0 + 0.1 * k!r},{AGENT_ID},AGENT,{1.0 * k},0.5,PIT"


CASES = [
    pytest.param(lambda root: write_fixture(root, header="TIMESTAMP,TRACK_ID,OBJECT_TYPE,X,Z,CITY_NAME"), False,
                 "missing column(s) Y", id="missing-column"),
    pytest.param(lambda root: write_fixture(root, _replace_in_rows(",AGENT,10.0,", ",AGENT,ten,")), False,
                 "non-numeric X 'ten'", id="non-numeric-x"),
    pytest.param(lambda root: write_fixture(root, _replace_in_rows(",0.5,PIT", ",nan,PIT")), False,
                 "NaN/inf Y", id="nan-y"),
    pytest.param(lambda root: write_fixture(root, _replace_in_rows(",3.0,PIT", ",inf,PIT")), False,
                 "NaN/inf Y", id="inf-y"),
    pytest.param(lambda root: write_fixture(root, _replace_in_rows(",0.5,PIT", ",,PIT")), False,
                 "empty Y on line", id="empty-y"),
    pytest.param(lambda root: write_fixture(root, [r for r in csv_rows() if ",AGENT," not in r]), False,
                 "no AGENT rows", id="no-agent"),
    pytest.param(lambda root: write_fixture(root, csv_rows(agent_frames=range(45))), False,
                 f"AGENT track {AGENT_ID} has 45 of 50 frames", id="agent-short"),
    pytest.param(lambda root: write_fixture(root, csv_rows() + [_agent_row(3)]), False,
                 f"track {AGENT_ID}: duplicate TIMESTAMP", id="duplicate-timestamp"),
    pytest.param(lambda root: write_fixture(root, [r.replace(",AV,", ",CAR,") for r in csv_rows()]), False,
                 "OBJECT_TYPE must be one of AGENT, AV, OTHERS", id="unknown-object-type"),
    pytest.param(lambda root: write_fixture(root, csv_rows()[:-1] + [csv_rows()[-1].replace("PIT", "MIA")]), False,
                 "CITY_NAME must name one city", id="two-cities"),
    pytest.param(lambda root: write_fixture(root, map_xml=None), True,
                 "missing vector map for city PIT (needed by 7.csv)", id="missing-map"),
    pytest.param(lambda root: write_fixture(root, map_xml=MAP_XML[: len(MAP_XML) // 2]), True,
                 "malformed vector-map XML", id="truncated-map"),
    pytest.param(lambda root: write_fixture(root, map_xml=MAP_XML.replace('<nd ref="4" />', '<nd ref="40" />')), True,
                 "lane 8: refers to unknown node(s) [40]", id="map-unknown-node"),
    pytest.param(lambda root: write_fixture(root, map_xml=MAP_XML.replace('v="LEFT"', 'v="UP"')), True,
                 "turn_direction 'UP'", id="map-bad-turn"),
    pytest.param(lambda root: write_fixture(root, map_xml=MAP_XML.replace('x="25.0"', 'x="east"')), True,
                 "bad number", id="map-bad-coordinate"),
    pytest.param(lambda root: write_fixture(root, map_xml=MAP_XML.replace('v="True"', 'v="yes"')), True,
                 "has_traffic_control must be True or False", id="map-bad-flag"),
]


@pytest.mark.parametrize(("make", "names_map", "problem"), CASES)
def test_data_errors_name_the_file_and_the_problem(tmp_path: Path, make: Callable[[Path], Path], names_map: bool,
                                                    problem: str) -> None:
    csv_path = make(tmp_path)
    with pytest.raises(DataError) as info:
        read_av1_scene(csv_path, tmp_path / "map_files")
    expected = tmp_path / "map_files" / PIT_MAP if names_map else csv_path
    assert Path(info.value.path).resolve() == expected.resolve()
    assert info.value.path in str(info.value)
    assert problem in str(info.value)


def test_missing_csv(tmp_path: Path) -> None:
    with pytest.raises(DataError, match="does not exist"):
        read_av1_scene(tmp_path / "404.csv", tmp_path)
