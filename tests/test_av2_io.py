"""AV2 reader/writer: against the av2 API on the real sample, round trips, and every DataError."""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Callable

import numpy as np
import pandas as pd
import pytest
from av2.datasets.motion_forecasting.scenario_serialization import load_argoverse_scenario_parquet
from av2.geometry.interpolate import compute_midpoint_line
from av2.map.map_api import ArgoverseStaticMap

from lengthbench.core.errors import DataError, UserError
from lengthbench.data.av2 import (
    AV2_DOWNLOAD_URL,
    AV2_ROOT_ENV,
    av2_centerline,
    list_av2_scenarios,
    read_av2_scene,
    scenario_files,
    write_av2_scene,
)
from lengthbench.data.scene import DrivableArea, LaneSegment, PedestrianCrossing, Scene, Track, TrackCategory

SAMPLE_ID = "0a1e6f0a-1817-4a98-b02e-db8c9327d151"
SCENARIO_ID = "11111111-2222-3333-4444-555555555555"  # 36 characters, like real ids
T = 110


def _sample_root() -> Path:
    default = Path(__file__).resolve().parents[2] / "shared/data/av2-sample"
    return Path(os.environ.get("LENGTHBENCH_AV2_SAMPLE", default))


@pytest.fixture(scope="module")
def sample_dir() -> Path:
    path = _sample_root() / "val" / SAMPLE_ID
    if not scenario_files(path)[0].is_file():
        pytest.skip(f"AV2 sample scenario not found at {path} (set LENGTHBENCH_AV2_SAMPLE to its root)")
    return path


# ---------------------------------------------------------------------------------------------
# A small synthetic scene


def _track(track_id: str, object_type: str, category: TrackCategory, steps: np.ndarray, seed: int) -> Track:
    rng = np.random.default_rng(seed)
    valid = np.zeros(T, dtype=bool)
    valid[steps] = True
    positions = np.where(valid[:, None], rng.normal(size=(T, 2)) * 10.0, 0.0)
    headings = np.where(valid, rng.uniform(-np.pi, np.pi, T), 0.0)
    velocities = np.where(valid[:, None], rng.normal(size=(T, 2)), 0.0)
    return Track(track_id, object_type, category, positions, headings, velocities, valid)


def _lane(lane_id: int, x: float, **kwargs) -> LaneSegment:
    left = np.array([[x, 0.0], [x, 10.0], [x + 0.5, 20.0]])
    right = np.array([[x + 3.5, 0.0], [x + 3.5, 20.0]])
    return LaneSegment(id=lane_id, centerline=av2_centerline(left, right), left_boundary=left,
                       right_boundary=right, **kwargs)


def synthetic_scene() -> Scene:
    tracks = (
        _track("AV", "vehicle", TrackCategory.UNSCORED_TRACK, np.arange(T), 0),
        _track("focal", "vehicle", TrackCategory.FOCAL_TRACK, np.arange(T), 1),
        _track("17", "bus", TrackCategory.SCORED_TRACK, np.arange(10, T), 2),
        _track("9", "pedestrian", TrackCategory.TRACK_FRAGMENT, np.array([3, 4, 5, 48, 49, 50, 51]), 3),
    )
    lanes = (
        _lane(100, 0.0, successors=(101,), right_neighbor=102, is_intersection=True),
        _lane(101, 0.0, predecessors=(100,), lane_type="BIKE"),
        _lane(102, 3.5, left_neighbor=100, predecessors=(7, 8), lane_type="BUS"),
    )
    crossings = (PedestrianCrossing(5, np.array([[0.0, 1.0], [7.0, 1.0]]), np.array([[0.0, 3.0], [7.0, 3.0]])),)
    areas = (DrivableArea(9, np.array([[-1.0, -1.0], [8.0, -1.0], [8.0, 25.0], [-1.0, 25.0]])),)
    timestamps = np.linspace(3.1e17, 3.1e17 + (T - 1) * 1e8, T)
    return Scene(SCENARIO_ID, "austin", T, tracks, "focal", lanes, crossings, areas, timestamps, map_id=74806)


def assert_scenes_equal(actual: Scene, expected: Scene) -> None:
    for name in ("scenario_id", "city", "num_steps", "focal_track_id", "map_id"):
        assert getattr(actual, name) == getattr(expected, name), name
    np.testing.assert_array_equal(actual.timestamps_ns, expected.timestamps_ns)
    got = sorted(actual.tracks, key=lambda t: t.track_id)
    want = sorted(expected.tracks, key=lambda t: t.track_id)
    assert [t.track_id for t in got] == [t.track_id for t in want]
    for a, b in zip(got, want, strict=True):
        assert (a.object_type, a.category) == (b.object_type, b.category), a.track_id
        for name in ("positions", "headings", "velocities", "valid"):
            np.testing.assert_array_equal(getattr(a, name), getattr(b, name), err_msg=f"{a.track_id}.{name}")
    assert len(actual.lanes) == len(expected.lanes)
    for a, b in zip(actual.lanes, expected.lanes, strict=True):
        for name in ("id", "is_intersection", "lane_type", "successors", "predecessors", "left_neighbor",
                     "right_neighbor", "turn_direction", "has_traffic_control"):
            assert getattr(a, name) == getattr(b, name), f"lane {b.id}.{name}"
        for name in ("centerline", "left_boundary", "right_boundary"):
            np.testing.assert_array_equal(getattr(a, name), getattr(b, name), err_msg=f"lane {b.id}.{name}")
    assert [(c.id) for c in actual.ped_crossings] == [c.id for c in expected.ped_crossings]
    for a, b in zip(actual.ped_crossings, expected.ped_crossings, strict=True):
        np.testing.assert_array_equal(a.edge1, b.edge1)
        np.testing.assert_array_equal(a.edge2, b.edge2)
    assert [d.id for d in actual.drivable_areas] == [d.id for d in expected.drivable_areas]
    for a, b in zip(actual.drivable_areas, expected.drivable_areas, strict=True):
        np.testing.assert_array_equal(a.boundary, b.boundary)


@pytest.fixture()
def written(tmp_path: Path) -> Path:
    return write_av2_scene(synthetic_scene(), tmp_path / "val")


# ---------------------------------------------------------------------------------------------
# The real sample against the av2 API


def test_sample_matches_av2_api(sample_dir: Path) -> None:
    parquet_path, map_path = scenario_files(sample_dir)
    scenario = load_argoverse_scenario_parquet(parquet_path)
    static_map = ArgoverseStaticMap.from_json(map_path)
    scene = read_av2_scene(sample_dir)

    assert (len(scene.tracks), len(scene.lanes), len(scene.ped_crossings), len(scene.drivable_areas)) == (58, 71, 6, 2)
    assert len(scene.tracks) == len(scenario.tracks)
    assert scene.city == scenario.city_name == "austin"
    assert scene.map_id == int(scenario.map_id)
    assert scene.focal_track_id == scenario.focal_track_id
    np.testing.assert_array_equal(scene.timestamps_ns, scenario.timestamps_ns)

    focal = next(t for t in scenario.tracks if t.track_id == scenario.focal_track_id)
    expected = np.array([s.position for s in sorted(focal.object_states, key=lambda s: s.timestep)])
    assert scene.focal_track.valid.all()
    np.testing.assert_array_equal(scene.focal_track.positions, expected)

    av2_lanes = {lane.id: lane for lane in static_map.get_scenario_lane_segments()}
    assert {lane.id for lane in scene.lanes} == set(av2_lanes)
    for lane in scene.lanes:
        source = av2_lanes[lane.id]
        np.testing.assert_array_equal(lane.left_boundary, source.left_lane_boundary.xyz[:, :2])
        left, right = source.left_lane_boundary.xyz[:, :2], source.right_lane_boundary.xyz[:, :2]
        midpoint, _ = compute_midpoint_line(left, right, 20)
        np.testing.assert_array_equal(lane.centerline, midpoint)
        assert lane.successors == tuple(source.successors)
        assert lane.left_neighbor == source.left_neighbor_id
    assert sum(lane.lane_type == "BIKE" for lane in scene.lanes) == 37


def test_sample_track_counts_by_category(sample_dir: Path) -> None:
    scene = read_av2_scene(sample_dir)
    counts = {c: sum(t.category == c for t in scene.tracks) for c in TrackCategory}
    assert counts == {TrackCategory.TRACK_FRAGMENT: 51, TrackCategory.UNSCORED_TRACK: 5,
                      TrackCategory.SCORED_TRACK: 1, TrackCategory.FOCAL_TRACK: 1}
    assert scene.track("AV").valid.all()


def test_list_sample(sample_dir: Path) -> None:
    assert list_av2_scenarios(sample_dir.parents[1], "val") == [sample_dir]


def test_sample_round_trip(sample_dir: Path, tmp_path: Path) -> None:
    scene = read_av2_scene(sample_dir)
    again = read_av2_scene(write_av2_scene(scene, tmp_path))
    assert_scenes_equal(again, scene)


# ---------------------------------------------------------------------------------------------
# Synthetic round trip


def test_round_trip_field_by_field(written: Path) -> None:
    assert_scenes_equal(read_av2_scene(written), synthetic_scene())


def test_written_map_loads_with_av2(written: Path) -> None:
    static_map = ArgoverseStaticMap.from_json(scenario_files(written)[1])
    assert sorted(static_map.get_scenario_lane_segment_ids()) == [100, 101, 102]
    assert len(static_map.get_scenario_ped_crossings()) == 1
    assert static_map.get_lane_segment_centerline(100).shape == (10, 3)
    assert [lane.id for lane in static_map.get_nearby_lane_segments(np.array([1.0, 5.0]), 3.0)]
    raw = json.loads(scenario_files(written)[1].read_text())
    assert set(raw) == {"drivable_areas", "lane_segments", "pedestrian_crossings"}
    assert len(raw["lane_segments"]["100"]["centerline"]) == 20  # QCNet reads it


def test_written_parquet_has_the_real_schema(written: Path) -> None:
    table = pd.read_parquet(scenario_files(written)[0])
    assert list(table.columns) == [
        "observed", "track_id", "object_type", "object_category", "timestep", "position_x", "position_y",
        "heading", "velocity_x", "velocity_y", "scenario_id", "start_timestamp", "end_timestamp",
        "num_timestamps", "focal_track_id", "city", "map_id",
    ]
    assert table["map_id"].dtype == np.uint64 and table["start_timestamp"].dtype == np.float64
    assert (table["observed"] == (table["timestep"] < 50)).all()
    assert not [p for p in written.iterdir() if p.name.startswith(".")], "temp files left behind"


def test_num_observed_is_a_parameter(tmp_path: Path) -> None:
    path = write_av2_scene(synthetic_scene(), tmp_path, num_observed=20)
    table = pd.read_parquet(scenario_files(path)[0])
    assert (table["observed"] == (table["timestep"] < 20)).all()


def test_writer_refuses_lanes_without_boundaries(tmp_path: Path) -> None:
    scene = synthetic_scene()
    bare = Scene(scene.scenario_id, scene.city, T, scene.tracks, "focal",
                 lanes=(LaneSegment(1, np.zeros((3, 2))),))
    with pytest.raises(ValueError, match="lane 1: left_boundary"):
        write_av2_scene(bare, tmp_path)


def test_test_split_length_needs_expected_steps_none(tmp_path: Path) -> None:
    scene = synthetic_scene()
    short = Scene(scene.scenario_id, "austin", 50,
                  tuple(Track(t.track_id, t.object_type, t.category, t.positions[:50], t.headings[:50],
                              t.velocities[:50], t.valid[:50]) for t in scene.tracks),
                  "focal", scene.lanes, timestamps_ns=scene.timestamps_ns[:50])
    path = write_av2_scene(short, tmp_path)
    with pytest.raises(DataError, match="50 timestamps, expected 110"):
        read_av2_scene(path)
    assert read_av2_scene(path, expected_steps=None).num_steps == 50


# ---------------------------------------------------------------------------------------------
# Listing errors


def test_missing_root_says_where_to_download(tmp_path: Path) -> None:
    with pytest.raises(UserError) as info:
        list_av2_scenarios(tmp_path / "nowhere", "val")
    message = str(info.value)
    assert str(tmp_path / "nowhere") in message and "does not exist" in message
    assert AV2_DOWNLOAD_URL in message and "--data-root" in message and AV2_ROOT_ENV in message


def test_root_from_environment(written: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv(AV2_ROOT_ENV, str(written.parents[1]))
    assert list_av2_scenarios(None, "val") == [written]
    monkeypatch.delenv(AV2_ROOT_ENV)
    with pytest.raises(UserError, match=AV2_ROOT_ENV):
        list_av2_scenarios(None, "val")


def test_unknown_split_lists_the_existing_ones(written: Path) -> None:
    (written.parents[1] / "train").mkdir()
    with pytest.raises(UserError, match=r"split 'tset' not found .*\(splits there: train, val\)"):
        list_av2_scenarios(written.parents[1], "tset")


def test_empty_split(tmp_path: Path) -> None:
    (tmp_path / "val" / "not-a-scenario").mkdir(parents=True)
    with pytest.raises(UserError, match="split 'val' .* holds no scenarios"):
        list_av2_scenarios(tmp_path, "val")


# ---------------------------------------------------------------------------------------------
# Every DataError: (break the written scenario, which file the message names, what it says)


def _edit_table(edit: Callable[[pd.DataFrame], pd.DataFrame]) -> Callable[[Path], None]:
    def apply(scenario_dir: Path) -> None:
        path = scenario_files(scenario_dir)[0]
        edit(pd.read_parquet(path)).reset_index(drop=True).to_parquet(path)
    return apply


def _set(column: str, value, where: Callable[[pd.DataFrame], pd.Series]) -> Callable[[pd.DataFrame], pd.DataFrame]:
    def edit(table: pd.DataFrame) -> pd.DataFrame:
        table.loc[where(table), column] = value
        return table
    return edit


def _write_bytes(which: int, data: bytes) -> Callable[[Path], None]:
    return lambda scenario_dir: scenario_files(scenario_dir)[which].write_bytes(data)


def _truncate_map(scenario_dir: Path) -> None:
    path = scenario_files(scenario_dir)[1]
    text = path.read_text()
    path.write_text(text[: len(text) // 2])


def _drop_map_key(key: str) -> Callable[[Path], None]:
    def apply(scenario_dir: Path) -> None:
        path = scenario_files(scenario_dir)[1]
        data = json.loads(path.read_text())
        del data[key]
        path.write_text(json.dumps(data))
    return apply


def _bad_lane_type(scenario_dir: Path) -> None:
    path = scenario_files(scenario_dir)[1]
    data = json.loads(path.read_text())
    data["lane_segments"]["100"]["lane_type"] = "HOVERCRAFT"
    path.write_text(json.dumps(data))


def _is_focal(table: pd.DataFrame) -> pd.Series:
    return table["track_id"] == "focal"


BROKEN = [
    pytest.param(lambda d: scenario_files(d)[0].unlink(), 0, "missing scenario file", id="missing-parquet"),
    pytest.param(_write_bytes(0, b"PAR1 this is not parquet"), 0, "not a readable parquet", id="corrupt-parquet"),
    pytest.param(_edit_table(lambda t: t.drop(columns=["heading"])), 0, "missing column 'heading'",
                 id="missing-column"),
    pytest.param(lambda d: scenario_files(d)[1].unlink(), 1, "missing map file", id="missing-map"),
    pytest.param(_truncate_map, 1, "malformed or truncated map JSON", id="truncated-map"),
    pytest.param(_write_bytes(1, b"\xff\xfe\x00garbage"), 1, "map", id="binary-map"),
    pytest.param(_drop_map_key("lane_segments"), 1, "lacks the key 'lane_segments'", id="map-without-lanes"),
    pytest.param(_bad_lane_type, 1, "malformed map JSON", id="map-bad-lane-type"),
    pytest.param(_edit_table(_set("position_x", np.nan, lambda t: _is_focal(t) & (t["timestep"] == 7))), 0,
                 "track focal: NaN/inf position at timestep(s) 7", id="nan-position-observed"),
    pytest.param(_edit_table(_set("position_y", np.inf, lambda t: (t["track_id"] == "17") & (t["timestep"] == 30))), 0,
                 "track 17: NaN/inf position at timestep(s) 30", id="inf-position"),
    pytest.param(_edit_table(_set("velocity_x", np.nan, lambda t: _is_focal(t) & (t["timestep"] == 3))), 0,
                 "NaN/inf velocity", id="nan-velocity"),
    pytest.param(_edit_table(_set("focal_track_id", "ghost", lambda t: t.index >= 0)), 0,
                 "no focal track: focal_track_id 'ghost'", id="no-focal-track"),
    pytest.param(_edit_table(lambda t: t[~(_is_focal(t) & (t["timestep"] >= 100))]), 0,
                 "focal track 'focal' has 100 of 110 steps", id="focal-track-short"),
    pytest.param(_edit_table(lambda t: pd.concat([t, t[_is_focal(t) & (t["timestep"] == 12)]])
                             .sort_values(["track_id", "timestep"])), 0,
                 "track focal: duplicate timestep 12", id="duplicate-timestep"),
    pytest.param(_edit_table(_set("timestep", 200, lambda t: (t["track_id"] == "9") & (t["timestep"] == 51))), 0,
                 "timestep 200 outside 0..109", id="timestep-out-of-range"),
    pytest.param(_edit_table(_set("object_category", 3, lambda t: t["track_id"] == "17")), 0,
                 "must be the only FOCAL_TRACK", id="two-focal-categories"),
    pytest.param(_edit_table(_set("object_type", "spaceship", lambda t: t["track_id"] == "17")), 0,
                 "malformed scenario table", id="unknown-object-type"),
]


@pytest.mark.parametrize(("breakage", "which", "problem"), BROKEN)
def test_data_errors_name_the_file_and_the_problem(written: Path, breakage: Callable[[Path], None],
                                                    which: int, problem: str) -> None:
    breakage(written)
    with pytest.raises(DataError) as info:
        read_av2_scene(written)
    path = scenario_files(written)[which]
    assert info.value.path == str(path)
    assert str(path) in str(info.value)
    assert problem in str(info.value)
