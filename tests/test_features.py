"""Scene → Sample extraction: rigid-transform invariance, hand-checked frames, ordering, padding."""

from __future__ import annotations

import math
import os
from pathlib import Path

import numpy as np
import pytest
import torch

from lengthbench.core.errors import DataError
from lengthbench.core.protocol import AV1, AV2
from lengthbench.data.features import (
    FEATURE_VERSION,
    FeatureConfig,
    extract_sample,
    extract_with_info,
    sample_windows,
    window_ends,
    wrap_angle,
)
from lengthbench.data.sample import TENSOR_KEYS, collate
from lengthbench.data.scene import LaneSegment, Scene, Track, TrackCategory

FRAME_KEYS = tuple(k for k in TENSOR_KEYS if k not in ("origin", "theta"))


# ------------------------------------------------------------------------------------------
# Scene builders (shared with test_cache / test_datasets)
# ------------------------------------------------------------------------------------------


def make_track(track_id: str, start, velocity, num_steps: int, *, valid=None, category=TrackCategory.TRACK_FRAGMENT,
               object_type: str = "vehicle", hz: float = 10.0) -> Track:
    """A constant-velocity track; ``valid`` defaults to every step."""
    t = np.arange(num_steps)[:, None] / hz
    velocity = np.asarray(velocity, dtype=float)
    positions = np.asarray(start, dtype=float) + t * velocity
    mask = np.ones(num_steps, bool) if valid is None else np.asarray(valid, bool)
    heading = math.atan2(velocity[1], velocity[0]) if np.any(velocity) else 0.0
    return Track(
        track_id=track_id, object_type=object_type, category=category,
        positions=np.where(mask[:, None], positions, 0.0),
        headings=np.where(mask, heading, 0.0),
        velocities=np.where(mask[:, None], np.broadcast_to(velocity, (num_steps, 2)), 0.0),
        valid=mask,
    )


def _lane(lane_id: int, centerline: np.ndarray, **kwargs) -> LaneSegment:
    """A lane with boundaries 1.75 m either side in y (enough for the AV2 map writer)."""
    offset = np.array([0.0, 1.75])
    return LaneSegment(id=lane_id, centerline=centerline, left_boundary=centerline + offset,
                       right_boundary=centerline - offset, **kwargs)


def make_scene(seed: int = 0, num_steps: int = 110, num_agents: int = 12, num_lanes: int = 8,
               scenario_id: str | None = None) -> Scene:
    """A random but valid Scene: a focal vehicle, random agents and fragments, curved lanes."""
    rng = np.random.default_rng(seed)
    base = rng.uniform(-3000, 3000, size=2)
    lanes = []
    for i in range(num_lanes):
        count = int(rng.integers(2, 15))
        start = base + rng.uniform(-120, 120, size=2)
        steps = rng.normal(0, 1, size=(count - 1, 2)) + rng.uniform(-8, 8, size=2)
        centerline = np.concatenate([[start], start + np.cumsum(steps, axis=0)])
        lane_type = ("VEHICLE", "BIKE", "BUS")[i % 3]
        lanes.append(_lane(100 + i, centerline, lane_type=lane_type, is_intersection=bool(i % 2)))
    # A lane through the focal's path keeps near-lane agents around.
    lanes.append(_lane(99, base + np.array([[-200.0, 0.0], [0.0, 1.0], [200.0, 3.0]])))
    tracks = [make_track("focal", base + [-40, 0.5], rng.uniform(3, 12, size=2) * [1, 0.05], num_steps,
                         category=TrackCategory.FOCAL_TRACK)]
    types = ("vehicle", "pedestrian", "cyclist", "bus", "static", "unknown")
    for i in range(num_agents):
        valid = np.ones(num_steps, bool)
        if i % 3 == 1:
            first, last = sorted(rng.integers(0, num_steps, size=2))
            valid[:] = False
            valid[first:last + 1] = True
        tracks.append(make_track(
            f"a{i:02d}", base + rng.uniform(-60, 60, size=2), rng.normal(0, 4, size=2), num_steps, valid=valid,
            category=TrackCategory(int(rng.integers(0, 3))), object_type=types[i % len(types)],
        ))
    return Scene(scenario_id=scenario_id or f"scene-{seed}", city="testville", num_steps=num_steps,
                 tracks=tuple(tracks), focal_track_id="focal", lanes=tuple(lanes))


def transform_scene(scene: Scene, angle: float, shift) -> Scene:
    """The same scene rotated by ``angle`` about the city origin, then shifted by ``shift``."""
    c, s = math.cos(angle), math.sin(angle)
    rot = np.array([[c, s], [-s, c]])  # row vectors: p @ rot rotates by +angle
    shift = np.asarray(shift, dtype=float)

    def point(p):
        return p @ rot + shift

    tracks = tuple(
        Track(t.track_id, t.object_type, t.category,
              np.where(t.valid[:, None], point(t.positions), 0.0),
              np.where(t.valid, wrap_angle(t.headings + angle), 0.0),
              t.velocities @ rot, t.valid)
        for t in scene.tracks
    )
    lanes = tuple(LaneSegment(id=lane.id, centerline=point(lane.centerline), lane_type=lane.lane_type,
                              is_intersection=lane.is_intersection) for lane in scene.lanes)
    return Scene(scene.scenario_id, scene.city, scene.num_steps, tracks, scene.focal_track_id, lanes)


def assert_same_frame(a: dict, b: dict, atol: float = 1e-4) -> None:
    for key in FRAME_KEYS:
        x, y = a[key], b[key]
        assert x.shape == y.shape and x.dtype == y.dtype, key
        if key == "agent_hist_heading":
            diff = wrap_angle((x - y).double().numpy())
            assert np.abs(diff).max() <= atol, key
        elif x.dtype.is_floating_point:
            torch.testing.assert_close(x, y, atol=atol, rtol=0, msg=key)
        else:
            assert torch.equal(x, y), key


CONFIG = FeatureConfig(max_agents=16, max_lanes=12)


# ------------------------------------------------------------------------------------------
# Invariance
# ------------------------------------------------------------------------------------------


@pytest.mark.parametrize("seed", [0, 1, 2, 3])
@pytest.mark.parametrize("angle, shift", [(0.0, (1234.5, -987.0)), (1.1, (0.0, 0.0)), (-2.9, (-5e3, 4e3))],
                         ids=["translate", "rotate", "both"])
def test_rigid_transform_does_not_change_sample(seed, angle, shift):
    scene = make_scene(seed)
    moved = transform_scene(scene, angle, shift)
    for end in (10, 30, 50):
        a = extract_sample(scene, AV2, CONFIG, end_step=end)
        b = extract_sample(moved, AV2, CONFIG, end_step=end)
        assert_same_frame(a, b)
        assert abs(wrap_angle(np.array(float(b["theta"]) - float(a["theta"]) - angle))) < 1e-9


def test_keys_shapes_and_dtypes():
    sample = extract_sample(make_scene(5), AV2, CONFIG)
    n, m, p = CONFIG.max_agents, CONFIG.max_lanes, CONFIG.lane_points
    expected = {
        "agent_hist_pos": ((n, 50, 2), torch.float32), "agent_hist_heading": ((n, 50), torch.float32),
        "agent_hist_vel": ((n, 50, 2), torch.float32), "agent_hist_valid": ((n, 50), torch.bool),
        "agent_fut_pos": ((n, 60, 2), torch.float32), "agent_fut_valid": ((n, 60), torch.bool),
        "agent_type": ((n,), torch.int64), "agent_category": ((n,), torch.int64), "agent_mask": ((n,), torch.bool),
        "lane_points": ((m, p, 2), torch.float32), "lane_valid": ((m, p), torch.bool),
        "lane_mask": ((m,), torch.bool), "lane_type": ((m,), torch.int64), "lane_intersection": ((m,), torch.bool),
        "origin": ((2,), torch.float64), "theta": ((), torch.float64), "kinematics_derived": ((), torch.bool),
    }
    assert set(sample) == set(TENSOR_KEYS) | {"scenario_id", "city"}
    for key, (shape, dtype) in expected.items():
        assert tuple(sample[key].shape) == shape and sample[key].dtype == dtype, key
    batch = collate([sample, sample], crop=False)
    assert batch["agent_hist_pos"].shape == (2, n, 50, 2) and batch["scenario_id"] == ["scene-5"] * 2
    assert FEATURE_VERSION >= 1


# ------------------------------------------------------------------------------------------
# Hand-checked cases
# ------------------------------------------------------------------------------------------


def _hand_scene(num_steps: int = 110) -> Scene:
    """Focal at (0,0) at step 49 moving along +x at 10 m/s; three agents at known distances."""
    t0 = 49 / 10.0
    lane = LaneSegment(id=1, centerline=np.array([[-100.0, 0.0], [100.0, 0.0]]))
    far_lane = LaneSegment(id=2, centerline=np.array([[400.0, 0.0], [500.0, 0.0]]), lane_type="BIKE")
    side = LaneSegment(id=3, centerline=np.array([[0.0, 50.0], [0.0, -50.0]]), is_intersection=True)
    tracks = (
        make_track("far", [30.0, 0.0], [0.0, 0.0], num_steps, object_type="pedestrian"),
        make_track("focal", [-10 * t0, 0.0], [10.0, 0.0], num_steps, category=TrackCategory.FOCAL_TRACK),
        make_track("near", [5.0, 1.0], [0.0, 0.0], num_steps, object_type="cyclist",
                   category=TrackCategory.SCORED_TRACK),
        make_track("off-map", [0.0, 40.0 + 30.0], [0.0, 0.0], num_steps),  # 30 m from the side lane's end
        make_track("gone", [10.0, 0.0], [0.0, 0.0], num_steps, valid=np.arange(num_steps) < 49),
        make_track("outside", [160.0, 0.0], [0.0, 0.0], num_steps),
    )
    return Scene("hand", "testville", num_steps, tracks, "focal", (lane, far_lane, side))


def test_focal_at_origin_heading_zero():
    sample = extract_sample(_hand_scene(), AV2, CONFIG)
    torch.testing.assert_close(sample["origin"], torch.tensor([0.0, 0.0], dtype=torch.float64), atol=1e-9, rtol=0)
    assert abs(float(sample["theta"])) < 1e-12
    assert sample["agent_category"][0] == TrackCategory.FOCAL_TRACK
    hist = sample["agent_hist_pos"][0]
    torch.testing.assert_close(hist[-1], torch.zeros(2), atol=1e-5, rtol=0)
    torch.testing.assert_close(hist[0], torch.tensor([-49.0, 0.0]), atol=1e-4, rtol=0)
    torch.testing.assert_close(sample["agent_fut_pos"][0, 0], torch.tensor([1.0, 0.0]), atol=1e-4, rtol=0)
    torch.testing.assert_close(sample["agent_hist_vel"][0, -1], torch.tensor([10.0, 0.0]), atol=1e-5, rtol=0)
    assert sample["agent_hist_valid"][0].all() and sample["agent_fut_valid"][0].all()


def test_agent_ordering_filtering_and_padding():
    sample = extract_sample(_hand_scene(), AV2, CONFIG)
    # kept: focal, near (5.1 m), far (30 m); dropped: off-map (>5 m from lanes), gone (invalid at 49),
    # outside (160 m > radius).
    assert sample["agent_mask"].tolist() == [True] * 3 + [False] * (CONFIG.max_agents - 3)
    torch.testing.assert_close(sample["agent_hist_pos"][1, -1], torch.tensor([5.0, 1.0]))
    torch.testing.assert_close(sample["agent_hist_pos"][2, -1], torch.tensor([30.0, 0.0]))
    assert sample["agent_type"][:3].tolist() == [0, 2, 1]
    assert sample["agent_category"][:3].tolist() == [3, 2, 0]
    for key in ("agent_hist_pos", "agent_hist_vel", "agent_fut_pos", "agent_hist_heading"):
        assert not sample[key][3:].any(), key
    assert not sample["agent_hist_valid"][3:].any() and not sample["agent_fut_valid"][3:].any()


def test_far_lane_filter_can_be_disabled():
    config = FeatureConfig(max_agents=16, max_lanes=12, drop_agents_far_from_lanes_m=None)
    sample = extract_sample(_hand_scene(), AV2, config)
    assert int(sample["agent_mask"].sum()) == 4  # off-map agent kept


def test_lanes_resampled_boxed_sorted_and_padded():
    sample = extract_sample(_hand_scene(), AV2, CONFIG)
    assert sample["lane_mask"].tolist()[:3] == [True, True, False]  # the lane at 400–500 m is dropped
    side, main = sample["lane_points"][0], sample["lane_points"][1]
    # Sorted by the nearest resampled point: 2.63 m (side lane, 5.26 m spacing) before 5.26 m.
    torch.testing.assert_close(main[:, 0], torch.linspace(-100, 100, 20))
    torch.testing.assert_close(side[:, 1], torch.linspace(50, -50, 20))
    assert sample["lane_valid"][:2].all()
    assert sample["lane_intersection"][:2].tolist() == [True, False]
    assert not sample["lane_points"][2:].any() and not sample["lane_valid"][2:].any()


def test_points_outside_box_are_invalid_and_zero():
    lane = LaneSegment(id=1, centerline=np.array([[-10.0, 0.0], [290.0, 0.0]]))  # 20 points, 15.79 m apart
    focal = make_track("focal", [-4.9, 0.0], [1.0, 0.0], 110, category=TrackCategory.FOCAL_TRACK)
    scene = Scene("box", "x", 110, (focal,), "focal", (lane,))
    sample = extract_sample(scene, AV2, CONFIG)
    x = np.linspace(-10, 290, 20)
    inside = np.abs(x) <= 150
    assert sample["lane_valid"][0].tolist() == inside.tolist()
    assert not sample["lane_points"][0][~torch.from_numpy(inside)].any()


def test_rotated_focal_frame():
    """Focal heading +90°: 5 m west of it is 5 m to its left (+y), 10 m north is 10 m ahead (+x)."""
    focal = make_track("focal", [100.0, 200.0 - 4.9], [0.0, 1.0], 110, category=TrackCategory.FOCAL_TRACK)
    ahead = make_track("ahead", [100.0, 210.0], [0.0, 0.0], 110)
    left = make_track("left", [95.0, 200.0], [0.0, 0.0], 110)
    scene = Scene("rot", "x", 110, (focal, ahead, left), "focal", ())
    sample = extract_sample(scene, AV2, CONFIG)
    assert abs(float(sample["theta"]) - math.pi / 2) < 1e-12
    torch.testing.assert_close(sample["agent_hist_pos"][1, -1], torch.tensor([0.0, 5.0]), atol=1e-5, rtol=0)
    torch.testing.assert_close(sample["agent_hist_pos"][2, -1], torch.tensor([10.0, 0.0]), atol=1e-5, rtol=0)
    torch.testing.assert_close(sample["agent_hist_vel"][0, -1], torch.tensor([1.0, 0.0]), atol=1e-6, rtol=0)
    assert abs(float(sample["agent_hist_heading"][0, -1])) < 1e-6


def test_max_agents_cut_keeps_nearest():
    config = FeatureConfig(max_agents=2, max_lanes=12)
    sample, info = extract_with_info(_hand_scene(), AV2, config)
    assert info.agents_in_range == 3 and sample["agent_mask"].tolist() == [True, True]
    torch.testing.assert_close(sample["agent_hist_pos"][1, -1], torch.tensor([5.0, 1.0]))


def test_window_end_shifts_frame_and_pads_history():
    scene = _hand_scene()
    sample = extract_sample(scene, AV2, CONFIG, end_step=10)
    torch.testing.assert_close(sample["origin"], torch.tensor([-40.0, 0.0], dtype=torch.float64))
    valid = sample["agent_hist_valid"][0]
    assert not valid[:40].any() and valid[40:].all()  # steps -40..-1 do not exist
    assert not sample["agent_hist_pos"][0, :40].any()
    torch.testing.assert_close(sample["agent_fut_pos"][0, -1], torch.tensor([60.0, 0.0]), atol=1e-4, rtol=0)
    assert sample["agent_fut_valid"][0].all()


def test_future_past_scene_end_is_invalid():
    scene = make_scene(0, num_steps=80)
    sample = extract_sample(scene, AV2, CONFIG)  # future 50..109, scene has 80 steps
    assert sample["agent_fut_valid"][0, :30].all() and not sample["agent_fut_valid"][:, 30:].any()


def test_heading_wrapped():
    focal = make_track("focal", [0.0, 0.0], [-1.0, 1e-9], 110, category=TrackCategory.FOCAL_TRACK)  # ~π
    other = make_track("other", [3.0, 0.0], [1.0, -1e-9], 110)  # ~−0: relative heading ~ −π → wraps
    sample = extract_sample(Scene("wrap", "x", 110, (focal, other), "focal", ()), AV2, CONFIG)
    head = sample["agent_hist_heading"][: 2]
    assert (head > -math.pi).all() and (head <= math.pi).all()


def test_focal_unobserved_at_window_end_is_data_error():
    scene = make_scene(0)
    tracks = list(scene.tracks)
    focal = tracks[0]
    valid = focal.valid.copy()
    valid[49] = False
    tracks[0] = Track(focal.track_id, focal.object_type, focal.category, focal.positions, focal.headings,
                      focal.velocities, valid)
    broken = Scene(scene.scenario_id, scene.city, scene.num_steps, tuple(tracks), "focal", scene.lanes)
    with pytest.raises(DataError, match="step 49"):
        extract_sample(broken, AV2, CONFIG)


def test_sample_windows():
    scene = make_scene(3)
    assert window_ends(AV2, "all-ends") == (10, 20, 30, 40, 50)
    assert window_ends(AV1, "all-ends") == (5, 10, 15, 20)
    samples = sample_windows(scene, AV2, CONFIG, "all-ends")
    assert len(samples) == 5
    for end, sample in zip((10, 20, 30, 40, 50), samples, strict=True):
        assert_same_frame(sample, extract_sample(scene, AV2, CONFIG, end_step=end), atol=0)
    assert len(sample_windows(scene, AV2, CONFIG, "end")) == 1
    with pytest.raises(ValueError, match="all-ends"):
        sample_windows(scene, AV2, CONFIG, "every")


def test_av1_timing():
    scene = make_scene(4, num_steps=50)
    sample = extract_sample(scene, AV1, CONFIG)
    assert sample["agent_hist_pos"].shape[1] == 20 and sample["agent_fut_pos"].shape[1] == 30
    assert sample["agent_fut_valid"][0].all()


@pytest.mark.parametrize("kwargs", [dict(max_agents=0), dict(lane_points=1), dict(radius_m=-1.0),
                                    dict(drop_agents_far_from_lanes_m=0.0)],
                         ids=["agents", "points", "radius", "far"])
def test_config_validates(kwargs):
    with pytest.raises(ValueError, match="FeatureConfig"):
        FeatureConfig(**kwargs)


# ------------------------------------------------------------------------------------------
# The real AV2 sample
# ------------------------------------------------------------------------------------------


def av2_sample_root() -> Path:
    env = os.environ.get("LENGTHBENCH_AV2_SAMPLE")
    return Path(env) if env else Path(__file__).resolve().parents[2] / "shared/data/av2-sample"


def _real_scene() -> Scene:
    root = av2_sample_root()
    dirs = sorted(p for p in root.glob("*/*") if p.is_dir()) if root.is_dir() else []
    if not dirs:
        pytest.skip(f"real AV2 sample not found at {root} (set LENGTHBENCH_AV2_SAMPLE)")
    av2_reader = pytest.importorskip("lengthbench.data.av2", reason="lengthbench.data.av2 not written yet")
    return av2_reader.read_av2_scene(dirs[0])


def test_real_av2_sample_invariant_and_focal_frame():
    scene = _real_scene()
    config = FeatureConfig(max_agents=64, max_lanes=128)
    sample = extract_sample(scene, AV2, config)
    torch.testing.assert_close(sample["agent_hist_pos"][0, -1], torch.zeros(2), atol=1e-5, rtol=0)
    assert abs(float(sample["agent_hist_heading"][0, -1])) < 1e-6
    vel = sample["agent_hist_vel"][0, -1]
    assert abs(float(vel[1])) <= 0.2 * max(1.0, abs(float(vel[0])))  # moving (roughly) along +x
    assert int(sample["agent_mask"].sum()) > 1 and int(sample["lane_mask"].sum()) > 10
    moved = transform_scene(scene, 0.7, (-2500.0, 1800.0))
    assert_same_frame(sample, extract_sample(moved, AV2, config))


def test_collate_crops_padding_without_changing_real_slots() -> None:
    import torch
    from fake_samples import random_sample

    from lengthbench.data.sample import collate

    generator = torch.Generator().manual_seed(0)
    first, second = random_sample(generator, agents=6, lanes=8), random_sample(generator, agents=6, lanes=8)
    first["agent_mask"][4:] = False
    second["agent_mask"][3:] = False
    first["lane_mask"][5:] = False
    second["lane_mask"][2:] = False
    batch = collate([first, second])
    assert batch["agent_hist_pos"].shape[1] == 4 and batch["lane_points"].shape[1] == 5
    assert torch.equal(batch["agent_hist_pos"][0], first["agent_hist_pos"][:4])
    full = collate([first, second], crop=False)
    assert full["agent_hist_pos"].shape[1] == 6
