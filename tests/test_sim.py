"""The built-in procedural scenes (``lengthbench.data.sim``): determinism, validity, physics, maneuvers."""

from __future__ import annotations

import dataclasses
import hashlib
import importlib.util
import math
import uuid

import numpy as np
import pytest

from lengthbench.core.protocol import AV1, AV2
from lengthbench.data.features import FeatureConfig, extract_sample
from lengthbench.data.scene import OBJECT_TYPES, Scene, TrackCategory
from lengthbench.data.sim import (
    AV1_CITIES,
    AV2_CITIES,
    GENERATOR_VERSION,
    SIM_AV1,
    SIM_AV2,
    SimResult,
    generate_scene,
    generate_scenes,
    get_sim_config,
    scene_seed,
    scene_summary,
    simulate_scene,
    write_sim_dataset,
)
from lengthbench.data.sim.dynamics import true_states

NUM_SCENES = 60
DT = 0.1


@pytest.fixture(scope="module")
def results() -> list[SimResult]:
    return [simulate_scene(scene_seed(2024, i), SIM_AV2) for i in range(NUM_SCENES)]


def _same_scene(a: Scene, b: Scene) -> bool:
    if (a.scenario_id, a.city, a.focal_track_id, a.map_id) != (b.scenario_id, b.city, b.focal_track_id, b.map_id):
        return False
    if [t.track_id for t in a.tracks] != [t.track_id for t in b.tracks] or len(a.lanes) != len(b.lanes):
        return False
    for ta, tb in zip(a.tracks, b.tracks, strict=True):
        for name in ("positions", "headings", "velocities", "valid"):
            if not np.array_equal(getattr(ta, name), getattr(tb, name)):
                return False
    return all(np.array_equal(la.centerline, lb.centerline) and la.successors == lb.successors
               for la, lb in zip(a.lanes, b.lanes, strict=True))


def _point_to_polylines(points: np.ndarray, lines: list[np.ndarray]) -> np.ndarray:
    """Distance ``[P]`` from each point ``[P, 2]`` to the nearest of the polylines."""
    a = np.concatenate([line[:-1] for line in lines])
    b = np.concatenate([line[1:] for line in lines])
    ab = b - a
    t = np.clip(((points[:, None] - a[None]) * ab[None]).sum(-1) / np.maximum((ab * ab).sum(-1), 1e-12), 0, 1)
    nearest = a[None] + t[..., None] * ab[None]
    return np.linalg.norm(points[:, None] - nearest, axis=-1).min(1)


# ---------------------------------------------------------------------------------------------
# Determinism and seeds


def test_same_seed_gives_identical_scene():
    assert _same_scene(generate_scene(11), generate_scene(11))


def test_different_seeds_differ():
    a, b = generate_scene(11), generate_scene(12)
    assert a.scenario_id != b.scenario_id
    assert not np.allclose(a.focal_track.positions, b.focal_track.positions)


# Digests of scenes 0-2 of the stream 2024 of each preset (and of their Samples). Floats are hashed
# at 1e-5 so that a numpy or libm update that moves last bits does not trip them; any change to what
# is drawn, in what order, or to the model moves them by far more. If one changes on purpose, say why
# in the commit. Version 3 (issue 16): the long-range cues, per-stage random streams, the new counts,
# lane segments and visibility model.
GOLDEN_VERSION = 3  # the GENERATOR_VERSION these digests are of
GOLDEN_DIGESTS = {
    "av2": [("610aa205872a2e87", "149dbfd6f62d2cc4"), ("90fe2464c126d1d6", "308d270699edc08f"),
            ("74153a9444d2a1b9", "7cc49cfbecaeb9f0")],
    "av1": [("13c79705d3f7261b", "e3aa8b6793307489"), ("41da0b3273b2445f", "08c511108141acac"),
            ("202e6f79a30c2b65", "d78e23bf042c5f99")],
}


def _update(hasher, value) -> None:
    if isinstance(value, np.ndarray) and value.dtype.kind == "f":
        value = np.round(value.astype(np.float64), 5) + 0.0  # + 0.0: -0.0 -> 0.0
    if isinstance(value, np.ndarray):
        hasher.update(f"{value.dtype}{value.shape}".encode() + np.ascontiguousarray(value).tobytes())
    else:
        hasher.update(repr(value).encode())


def _scene_digest(scene: Scene) -> str:
    hasher = hashlib.sha256()
    for value in (scene.scenario_id, scene.city, scene.map_id, scene.focal_track_id, scene.timestamps_ns):
        _update(hasher, value)
    for track in scene.tracks:
        for value in (track.track_id, track.object_type, int(track.category), track.valid, track.positions,
                      track.velocities, track.headings):
            _update(hasher, value)
    for lane in scene.lanes:
        for value in (lane.id, lane.centerline, lane.left_boundary, lane.right_boundary, lane.successors,
                      lane.predecessors, lane.left_neighbor, lane.right_neighbor, lane.is_intersection,
                      lane.lane_type, lane.turn_direction, lane.has_traffic_control):
            _update(hasher, value)
    for crossing in scene.ped_crossings:
        _update(hasher, crossing.edge1)
        _update(hasher, crossing.edge2)
    for area in scene.drivable_areas:
        _update(hasher, area.boundary)
    return hasher.hexdigest()[:16]


def _sample_digest(sample: dict) -> str:
    hasher = hashlib.sha256()
    for key in sorted(sample):
        _update(hasher, key)
        _update(hasher, sample[key].numpy() if hasattr(sample[key], "numpy") else sample[key])
    return hasher.hexdigest()[:16]


@pytest.mark.parametrize("preset", ["av2", "av1"])
def test_golden_scenes_and_samples(preset):
    """The generator and the Samples made from its scenes are those of the reference code."""
    config, protocol = (SIM_AV2, AV2) if preset == "av2" else (SIM_AV1, AV1)
    features = FeatureConfig(max_agents=32, max_lanes=96)  # the sim datasets' feature config
    got = []
    for index in range(3):
        scene = generate_scene(scene_seed(2024, index), config)
        got.append((_scene_digest(scene), _sample_digest(extract_sample(scene, protocol, features))))
    assert got == GOLDEN_DIGESTS[preset], (
        "the generator's output changed: if on purpose, bump GENERATOR_VERSION in lengthbench/data/sim/config.py "
        "(records and caches of the old scenes must not be reused) and update GOLDEN_DIGESTS")
    assert GENERATOR_VERSION == GOLDEN_VERSION, "GENERATOR_VERSION was bumped: update GOLDEN_DIGESTS and GOLDEN_VERSION"


def test_stream_uses_per_index_seeds():
    stream = list(generate_scenes(3, seed=5))
    for i, scene in enumerate(stream):
        assert _same_scene(scene, generate_scene(scene_seed(5, i)))
    assert len({s.scenario_id for s in stream}) == 3
    assert scene_seed(5, 0) != scene_seed(5, 1) != scene_seed(6, 1)


def test_scenario_id_is_a_uuid():
    scene = generate_scene(3)
    assert len(scene.scenario_id) == 36
    assert str(uuid.UUID(scene.scenario_id)) == scene.scenario_id


# ---------------------------------------------------------------------------------------------
# Scene validity


def test_focal_and_ego_tracks(results):
    for r in results:
        scene = r.scene
        focal = scene.focal_track
        assert focal.category == TrackCategory.FOCAL_TRACK and focal.object_type == "vehicle"
        assert focal.valid.all(), scene.scenario_id
        ego = scene.track("AV")
        assert ego.object_type == "vehicle" and ego.category == TrackCategory.UNSCORED_TRACK and ego.valid.all()
        assert focal.track_id != "AV"
        assert sum(t.category == TrackCategory.FOCAL_TRACK for t in scene.tracks) == 1


def test_track_fields(results):
    for r in results:
        scene = r.scene
        ids = [t.track_id for t in scene.tracks]
        assert len(set(ids)) == len(ids) and all(isinstance(i, str) for i in ids)
        assert scene.num_steps == 110 and scene.city in AV2_CITIES
        assert np.allclose(np.diff(scene.timestamps_ns), 1e8)
        for track in scene.tracks:
            assert track.object_type in OBJECT_TYPES
            assert track.valid.sum() >= SIM_AV2.min_track_steps
            assert not track.positions[~track.valid].any()
            if track.category in (TrackCategory.SCORED_TRACK, TrackCategory.UNSCORED_TRACK):
                assert track.valid.all()
            if track.category == TrackCategory.TRACK_FRAGMENT:
                assert not track.valid.all()
    tracks = [t for r in results for t in r.scene.tracks]
    fragments = sum(t.category == TrackCategory.TRACK_FRAGMENT for t in tracks)
    scored = sum(t.category == TrackCategory.SCORED_TRACK for t in tracks)
    assert fragments > NUM_SCENES and scored > NUM_SCENES // 2
    assert 0.7 < fragments / len(tracks) < 0.95  # AV2: most tracks are fragments (the sample: 88 %)
    assert 25 < len(tracks) / NUM_SCENES < 50  # the sample: 58 (AV2's tracker keeps more far-away objects)


def test_a_track_lost_for_half_a_second_comes_back_under_a_new_id(results):
    """Gaps inside a track are short (the tracker bridges them); longer ones split an agent into tracks."""
    split = 0
    for r in results:
        owners: dict[int, list] = {}
        for track in r.scene.tracks:
            steps = np.flatnonzero(track.valid)
            assert np.diff(steps).max(initial=1) <= SIM_AV2.split_gap_steps
            owners.setdefault(r.track_rows[track.track_id], []).append(steps)
        for pieces in owners.values():
            pieces.sort(key=lambda steps: steps[0])
            for before, after in zip(pieces[:-1], pieces[1:]):
                assert after[0] - before[-1] > SIM_AV2.split_gap_steps  # no overlap, a real gap between
                split += 1
    assert split > NUM_SCENES  # it happens often


def test_map_connectivity(results):
    for r in results:
        lanes = {lane.id: lane for lane in r.scene.lanes}
        assert len(lanes) == len(r.scene.lanes)
        for lane in lanes.values():
            for s in lane.successors:
                assert lane.id in lanes[s].predecessors
            for p in lane.predecessors:
                assert lane.id in lanes[p].successors
            if lane.left_neighbor is not None:
                assert lanes[lane.left_neighbor].right_neighbor == lane.id
            if lane.right_neighbor is not None:
                assert lanes[lane.right_neighbor].left_neighbor == lane.id
            assert len(lane.left_boundary) >= 2 and len(lane.right_boundary) >= 2
            assert lane.lane_type in ("VEHICLE", "BIKE")
        assert r.scene.drivable_areas


def test_layouts_and_counts(results):
    layouts = {r.layout for r in results}
    assert layouts == {"straight", "curved", "four_way", "t_junction"}
    for r in results:
        summary = scene_summary(r.scene)
        assert 5 <= summary["num_tracks"] <= SIM_AV2.max_tracks
        assert 6 <= summary["num_lanes"] <= 240
        has_junction = summary["num_intersection_lanes"] > 0
        assert has_junction == (r.layout in ("four_way", "t_junction"))
    assert any(scene_summary(r.scene)["num_bike_lanes"] for r in results)
    assert any(r.scene.ped_crossings for r in results)
    types = {t.object_type for r in results for t in r.scene.tracks}
    assert {"vehicle", "pedestrian", "static"} <= types


def test_city_frame_is_moved(results):
    centres = np.array([r.scene.focal_track.positions.mean(0) for r in results])
    assert (np.abs(centres).max(1) > 500).all()
    headings = np.array([r.scene.focal_track.headings[0] for r in results])
    assert np.ptp(headings) > math.pi  # the scene rotations cover all directions


# ---------------------------------------------------------------------------------------------
# Physics and observation


def test_speeds_and_accelerations_are_physical(results):
    for r in results:
        for track in r.scene.tracks:
            truth = r.true_positions[track.track_id]
            speed = np.linalg.norm(np.diff(truth, axis=0), axis=1) / DT
            limit = {"pedestrian": 3.0, "cyclist": 8.0}.get(track.object_type, 22.0)
            assert speed.max() <= limit, (r.scene.scenario_id, track.track_id, track.object_type, speed.max())
            if track.object_type in ("vehicle", "bus", "motorcyclist"):
                accel = np.diff(speed) / DT
                assert np.abs(accel).max() <= 8.0 + 0.05, (r.scene.scenario_id, track.track_id)  # braking limit


def test_vehicles_never_collide(results):
    """No two vehicles' centres come closer than 2 m (cars are ~1.8 m wide), at any simulated step."""
    for r in results:
        rows = [i for i, plan in enumerate(r.agents.plans) if plan.style.kind in (0, 1, 2)]  # cars, buses, motorbikes
        pos, _ = true_states(r.agents, r.trace.station)
        pos = pos[rows]
        distance = np.linalg.norm(pos[:, None] - pos[None], axis=-1)
        distance[np.arange(len(rows)), np.arange(len(rows))] = np.inf
        assert distance.min() > 2.0, (r.scene.scenario_id, np.unravel_index(distance.argmin(), distance.shape))


def test_focal_kinematics_look_like_urban_traffic(results):
    summaries = [scene_summary(r.scene) for r in results]
    mean_speed = np.mean([s["focal_mean_speed"] for s in summaries])
    accel_std = np.median([s["focal_accel_std"] for s in summaries])
    assert 3.0 <= mean_speed <= 10.0
    assert 0.5 <= accel_std <= 2.5


def test_no_teleports_and_centimetre_noise(results):
    residuals = []
    for r in results:
        for track in r.scene.tracks:
            steps = np.flatnonzero(track.valid)
            consecutive = np.diff(steps) == 1
            jumps = np.linalg.norm(np.diff(track.positions[steps], axis=0), axis=1)[consecutive]
            assert jumps.size == 0 or jumps.max() < 2.5, (r.scene.scenario_id, track.track_id)
            error = np.linalg.norm(track.positions[track.valid] - r.true_positions[track.track_id][track.valid], axis=1)
            assert error.max() < 0.15
        residuals.append(_smoother_residual(r.scene.focal_track.positions))
    assert 0.003 <= np.median(residuals) <= 0.03  # AV2: 0.007-0.016 m after an 11-step quadratic smoother


def _smoother_residual(xy: np.ndarray) -> float:
    t = np.arange(11) - 5.0
    design = np.stack([np.ones(11), t, t * t], 1)
    centre_row = (design @ np.linalg.pinv(design))[5]
    windows = np.lib.stride_tricks.sliding_window_view(xy, 11, axis=0)  # [T-10, 2, 11]
    return float(np.std(xy[5:-5] - windows @ centre_row, axis=0).mean())


def test_velocities_are_the_simulator_state_plus_smooth_noise(results):
    """The velocity column is the true motion plus tracker-like noise (AV2: smooth, σ ~0.1 m/s), not
    a difference of observed positions (a central difference would put step t + 1 into step t)."""
    errors, lag1 = [], []
    for r in results[:10]:
        for track in r.scene.tracks:
            truth = r.true_positions[track.track_id]
            run = track.valid[:-2] & track.valid[1:-1] & track.valid[2:]
            true_velocity = (truth[2:] - truth[:-2]) / (2 * DT)  # [T-2, 2]: noise-free motion
            residual = (track.velocities[1:-1] - true_velocity)[run]
            if len(residual) > 20:
                errors.append(np.median(np.abs(residual)))
                lag1.append(np.corrcoef(residual[1:, 0], residual[:-1, 0])[0, 1])
            observed = (track.positions[2:] - track.positions[:-2]) / (2 * DT)
            assert not np.allclose(track.velocities[1:-1][run], observed[run], atol=1e-6)
    assert 0.02 < np.median(errors) < 0.3
    assert np.median(lag1) > 0.5


def _inside(points: np.ndarray, polygon: np.ndarray) -> np.ndarray:
    """Even-odd point-in-polygon ``[P]`` for ``points`` ``[P, 2]`` and an open polygon ``[V, 2]``."""
    a, b = polygon, np.roll(polygon, -1, axis=0)
    x, y = points[:, :1], points[:, 1:]
    straddle = (a[None, :, 1] > y) != (b[None, :, 1] > y)
    with np.errstate(divide="ignore", invalid="ignore"):
        dx, dy = b[None, :, 0] - a[None, :, 0], b[None, :, 1] - a[None, :, 1]
        cross_x = a[None, :, 0] + (y - a[None, :, 1]) * dx / dy
    return (straddle & (x < cross_x)).sum(1) % 2 == 1


def test_vehicles_stay_near_lane_centerlines(results):
    """Fully observed cars keep within ~0.3 m of a lane centreline (tracking offset), except while
    changing lanes; checked where they are on the map, at least 1 m inside the drivable area."""
    far, total = 0, 0
    for r in results:
        scene = r.scene
        lines = [lane.centerline for lane in scene.lanes if lane.lane_type == "VEHICLE"]
        area = scene.drivable_areas[0].boundary
        for track in scene.tracks:
            if track.object_type != "vehicle" or not track.valid.all():
                continue
            xy = r.true_positions[track.track_id]
            if np.linalg.norm(np.diff(xy, axis=0), axis=1).max() < 0.01:
                continue  # parked, in the parking strip beside the lanes
            on_map = _inside(xy, area) & (_point_to_polylines(xy, [np.vstack([area, area[:1]])]) > 1.0)
            if not on_map.any():
                continue
            distance = _point_to_polylines(xy[on_map], lines)
            if track.track_id == scene.focal_track_id and "lane_change" not in r.focal_maneuvers:
                assert distance.max() < 0.6, (scene.scenario_id, distance.max())
            far += int((distance > 0.6).sum())
            total += len(distance)
    assert far / total < 0.05  # lane changes are the exception


# ---------------------------------------------------------------------------------------------
# Maneuvers


def test_focal_maneuvers_happen(results):
    seen = {m for r in results for m in r.focal_maneuvers}
    assert {"left", "right", "lane_change", "stop", "slow_down"} <= seen
    assert sum(not r.focal_maneuvers for r in results) > 0  # but not always


def test_turn_labels_match_geometry(results):
    for r in results:
        labels = r.focal_maneuvers & {"left", "right"}
        if not labels:
            continue
        xy = r.true_positions[r.scene.focal_track_id]
        step = np.diff(xy, axis=0)
        moving = np.linalg.norm(step, axis=1) > 0.05
        heading = np.unwrap(np.arctan2(step[moving, 1], step[moving, 0]))
        turn = heading[-1] - heading[0]
        assert ("left" in labels) == (turn > 0.4) and ("right" in labels) == (turn < -0.4), (r.scene.scenario_id, turn)


def test_slow_down_starts_before_a_turn():
    """Cars that arrive at an intersection turn faster than their turning speed (and do not stop)
    brake on the approach: they enter the turn clearly slower than they drove 3 s earlier, so the
    slowdown is visible in the history. (Cars that pull away from a queue just before the turn
    only speed up to their turning speed: junctions where everyone turns, without queues and
    walkers, have more of the others.)"""
    config = dataclasses.replace(SIM_AV2, layout_weights=(0, 0, 1, 1), turn_weights=(1, 0, 1), queue_prob=0.0,
                                 num_vehicles=(4, 8), num_pedestrians=(0, 0), arm_crossing_prob=0.0)
    drops = []
    for r in (simulate_scene(scene_seed(2024, i), config) for i in range(50)):
        for track in r.scene.tracks:
            row = r.track_rows[track.track_id]
            if track.object_type != "vehicle" or row >= len(r.agents.plans):
                continue
            step = np.diff(r.true_positions[track.track_id], axis=0)  # noise-free, every step
            speed = np.linalg.norm(step, axis=1) / DT
            rate = np.abs(np.diff(np.unwrap(np.arctan2(step[:, 1], step[:, 0]))))
            sustained = np.flatnonzero(np.convolve((rate > 0.03) & (speed[1:] > 1.0), np.ones(5), "valid") == 5)
            if len(sustained) == 0 or sustained[0] < 40 or speed[sustained[0] - 40:sustained[0]].min() < 2.0:
                continue  # no tight turn, too early to see the approach, or stopped on the way
            if speed[sustained[0] - 40] < r.agents.turn_speed[row] + 2.0:
                continue  # nothing to slow down for
            drops.append(speed[sustained[0] - 30] - speed[sustained[0]])
    assert len(drops) >= 3
    assert np.median(drops) > 1.5


# ---------------------------------------------------------------------------------------------
# Timing presets and config


def test_av1_timing():
    scene = generate_scene(7, SIM_AV1)
    assert scene.num_steps == 50 and scene.city in AV1_CITIES
    assert scene.focal_track.valid.all() and scene.focal_track.num_steps == 50
    assert all(t.object_type == "vehicle" for t in scene.tracks)
    assert all(t.category != TrackCategory.SCORED_TRACK for t in scene.tracks)
    assert all(lane.left_boundary is None for lane in scene.lanes)
    assert scene.scenario_id.isdigit()
    assert np.allclose(np.diff(scene.timestamps_ns), 1e8)
    assert get_sim_config("av1") is SIM_AV1 and get_sim_config("av2") is SIM_AV2


@pytest.mark.parametrize(
    "change",
    [dict(num_observed=120), dict(map_style="av3"), dict(num_vehicles=(5, 2)), dict(layout_weights=(1, 1))],
    ids=["observed-beyond-steps", "unknown-map-style", "inverted-range", "wrong-layout-weights"],
)
def test_bad_configs_are_refused(change):
    with pytest.raises(ValueError):
        dataclasses.replace(SIM_AV2, **change)


def test_unknown_preset():
    with pytest.raises(ValueError, match="unknown sim preset"):
        get_sim_config("av3")


# ---------------------------------------------------------------------------------------------
# Files


_HAS_AV2_IO = importlib.util.find_spec("lengthbench.data.av2") is not None


@pytest.mark.skipif(not _HAS_AV2_IO,
                    reason="lengthbench.data.av2 (write_av2_scene / read_av2_scene) is not available yet")
def test_av2_round_trip(tmp_path):
    from lengthbench.data.av2 import read_av2_scene

    paths = write_sim_dataset(tmp_path, "av2", 2, seed=9, split="val")
    for path, scene in zip(paths, generate_scenes(2, seed=9), strict=True):
        back = read_av2_scene(path)
        assert back.scenario_id == scene.scenario_id and back.focal_track_id == scene.focal_track_id
        assert back.city == scene.city
        ours = {t.track_id: t for t in scene.tracks}
        theirs = {t.track_id: t for t in back.tracks}
        assert ours.keys() == theirs.keys()
        for key, track in ours.items():
            other = theirs[key]
            assert (track.category, track.object_type) == (other.category, other.object_type)
            assert np.array_equal(track.valid, other.valid)
            assert np.allclose(track.positions, other.positions) and np.allclose(track.velocities, other.velocities)
        lanes = {lane.id: lane for lane in back.lanes}
        for lane in scene.lanes:
            assert np.allclose(lane.centerline, lanes[lane.id].centerline, atol=1e-6)
            assert lane.successors == lanes[lane.id].successors
            assert lane.is_intersection == lanes[lane.id].is_intersection
        assert len(back.ped_crossings) == len(scene.ped_crossings)


@pytest.mark.skipif(importlib.util.find_spec("lengthbench.data.av1") is None,
                    reason="lengthbench.data.av1 (write_av1_scene / read_av1_scene) is not available yet")
def test_av1_round_trip(tmp_path):
    from lengthbench.data.av1 import read_av1_scene

    paths = write_sim_dataset(tmp_path, "av1", 2, seed=9)
    for path, scene in zip(paths, generate_scenes(2, seed=9, config=SIM_AV1), strict=True):
        back = read_av1_scene(path, tmp_path / "map_files")
        ours = {t.track_id: t for t in scene.tracks}
        theirs = {t.track_id: t for t in back.tracks}
        assert ours.keys() == theirs.keys() and back.focal_track_id == scene.focal_track_id
        offset = theirs[scene.focal_track_id].positions[0] - ours[scene.focal_track_id].positions[0]
        for key, track in ours.items():  # written on its own map tile: a pure translation
            assert np.allclose(theirs[key].positions[track.valid], track.positions[track.valid] + offset)


def test_write_refuses_unknown_format(tmp_path):
    with pytest.raises(ValueError, match="fmt"):
        write_sim_dataset(tmp_path, "av3", 1, seed=0)


def test_av1_write_renames_a_scene_whose_name_an_earlier_scene_has(tmp_path, monkeypatch):
    """An AV1 file is named after its scene: a repeated name (random 31-bit ids) would overwrite
    the earlier scene's file. The repeat is renamed, the same way on every write, with a warning."""
    import lengthbench.data.sim.observe as observe

    monkeypatch.setattr(observe, "AV1_SCENARIO_IDS", (7, 8))  # every generated scene is named "7"
    with pytest.warns(UserWarning, match="repeats the AV1 name 7"):
        paths = write_sim_dataset(tmp_path / "a", "av1", 3, seed=9)
    assert paths[0].name == "7.csv" and len({p.name for p in paths}) == 3 and all(p.is_file() for p in paths)
    with pytest.warns(UserWarning):
        again = write_sim_dataset(tmp_path / "b", "av1", 3, seed=9)
    assert [p.name for p in again] == [p.name for p in paths]
