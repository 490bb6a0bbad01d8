"""The generator's long-range cues (``SimConfig`` switches in ``MECHANISMS``): each does what it says.

Every check compares scenes of the same seeds with a mechanism on and off (``SimConfig.without``):
the switches draw the same random numbers, so the pairs share map, agents and habits, and only
the mechanism's effect differs. Small focused configs keep the checks fast and the effects
frequent (all vehicles turn, every approach is queued, ...)."""

from __future__ import annotations

import dataclasses
import functools

import numpy as np
import pytest

from lengthbench.data.scene import TrackCategory
from lengthbench.data.sim import MECHANISMS, SIM_AV1, SIM_AV2, SimConfig, SimResult, scene_seed, simulate_scene
from lengthbench.data.sim.cues import _slowdown_factor
from lengthbench.data.sim.dynamics import _Lag, true_states
from lengthbench.data.sim.roads import signal_red
from lengthbench.data.sim.stacking import PATH_KEY_STRIDE
from lengthbench.data.sim.styles import AgentKind

STEP_S = 0.2  # the simulation step (config.SIM_STEP_S): traces are at 5 Hz, from -warm-up
MOTOR = (AgentKind.VEHICLE, AgentKind.BUS, AgentKind.MOTORCYCLIST)

FREE_ROAD = dataclasses.replace(SIM_AV2, name="free-road", layout_weights=(1, 0, 0, 0), midblock_crossing_prob=0.0,
                                num_vehicles=(2, 4), num_cyclists=(0, 0), num_pedestrians=(0, 0),
                                slow_leader_prob=0.0, slowdown_prob=0.0, discretionary_lc_prob=0.0)
FOLLOWING = dataclasses.replace(FREE_ROAD, name="following", num_vehicles=(12, 16), slowdown_prob=1.0)
TURNING = dataclasses.replace(SIM_AV2, name="turning", layout_weights=(0, 0, 1, 1), turn_weights=(1, 0, 1))
LANE_CHANGES = dataclasses.replace(TURNING, name="lane-changes", lanes_per_direction_p=(0, 0.5, 0.5),
                                   mandatory_lc_prob=1.0)
QUEUES = dataclasses.replace(SIM_AV2, name="queues", layout_weights=(0, 0, 1, 1), queue_prob=1.0, queue_length=(3, 4))
EMPTY_JUNCTIONS = dataclasses.replace(SIM_AV2, name="empty-junctions", layout_weights=(0, 0, 1, 1), queue_prob=0.0,
                                      num_vehicles=(4, 8), num_cyclists=(0, 0), num_pedestrians=(0, 0),
                                      arm_crossing_prob=0.0, slowdown_prob=0.0)
FREE_JUNCTIONS = dataclasses.replace(EMPTY_JUNCTIONS, name="free-junctions", turn_weights=(1, 0, 1))


@functools.lru_cache(maxsize=None)
def _scenes(config: SimConfig, off: tuple[str, ...], count: int, stream: int) -> tuple[SimResult, ...]:
    cfg = config.without(*off)
    return tuple(simulate_scene(scene_seed(stream, index), cfg) for index in range(count))


def _pairs(config: SimConfig, name: str, count: int, stream: int) -> list[tuple[SimResult, SimResult]]:
    """(on, off) results of the same seeds; a seed whose twin had to be redrawn (no vehicle stayed in
    sensor range in one of them, ``simulate_scene``) is left out (they are few)."""
    pairs = zip(_scenes(config, (), count, stream), _scenes(config, (name,), count, stream), strict=True)
    aligned = [(on, off) for on, off in pairs if on.scene.scenario_id == off.scene.scenario_id]
    assert len(aligned) >= 0.8 * count
    return aligned


def _first_step(station: np.ndarray, at: float) -> int:
    """First simulation step at which ``station`` ``[S]`` reaches ``at`` (-1 = never)."""
    reached = np.flatnonzero(station >= at)
    return int(reached[0]) if len(reached) else -1


def _lateral(plan_a, plan_b, station: float) -> float:
    """Signed offset (+ = left) of path ``a`` from path ``b`` at ``station`` along them."""
    point_a = np.array([np.interp(station, plan_a.cum, plan_a.xy[:, axis]) for axis in (0, 1)])
    point_b = np.array([np.interp(station, plan_b.cum, plan_b.xy[:, axis]) for axis in (0, 1)])
    k = int(np.clip(np.searchsorted(plan_b.cum, station), 0, len(plan_b.cum) - 2))
    tangent = (plan_b.xy[k + 1] - plan_b.xy[k]) / np.linalg.norm(plan_b.xy[k + 1] - plan_b.xy[k])
    delta = point_a - point_b
    return float(tangent[0] * delta[1] - tangent[1] * delta[0])


def _min_vehicle_distance(result: SimResult) -> float:
    agents, trace = result.agents, result.trace
    rows = [i for i, plan in enumerate(agents.plans) if plan.style.kind in MOTOR]
    pos, _ = true_states(agents, trace.station)
    pos = pos[rows]
    distance = np.linalg.norm(pos[:, None] - pos[None], axis=-1)
    distance[np.arange(len(rows)), np.arange(len(rows))] = np.inf
    return float(distance.min())


# ---------------------------------------------------------------------------------------------
# The switches


def test_mechanisms_are_boolean_switches_on_by_default():
    assert MECHANISMS == ("turn_preparation", "speed_drift", "style_visible", "reaction_lag", "early_lane_change",
                          "queue_dynamics", "irregular_braking")
    names = {spec.name: spec for spec in dataclasses.fields(SimConfig)}
    for name in MECHANISMS:
        assert names[name].type in (bool, "bool")
        assert getattr(SIM_AV2, name) is True and getattr(SIM_AV1, name) is True


def test_without_switches_exactly_the_named_fields():
    for count in (1, 2, len(MECHANISMS)):
        chosen = MECHANISMS[:count]
        changed = SIM_AV2.without(*chosen)
        for spec in dataclasses.fields(SimConfig):
            expected = False if spec.name in chosen else getattr(SIM_AV2, spec.name)
            assert getattr(changed, spec.name) == expected, spec.name
    assert SIM_AV2.without() == SIM_AV2
    assert SIM_AV2.without("reaction_lag").without("reaction_lag") == SIM_AV2.without("reaction_lag")
    assert SIM_AV1.without("speed_drift").num_steps == SIM_AV1.num_steps  # any preset, everything else kept


def test_without_rejects_unknown_names():
    with pytest.raises(ValueError, match="periodic_braking") as caught:
        SIM_AV2.without("turn_preparation", "periodic_braking")
    assert all(name in str(caught.value) for name in MECHANISMS)
    with pytest.raises(ValueError, match="turn_preparation,speed_drift"):
        SIM_AV2.without("turn_preparation,speed_drift")  # one name per argument
    with pytest.raises(ValueError, match="switch"):
        dataclasses.replace(SIM_AV2, reaction_lag=1)


def test_the_periodic_braker_is_gone():
    assert not [spec.name for spec in dataclasses.fields(SimConfig) if "braker" in spec.name]


def test_switches_keep_the_random_stream():
    """A scene and its ``without`` twins share the map, the agents and their habits, the ids, the frame."""
    for seed in (1, 2, 3):
        on = simulate_scene(seed)
        for off_names in [MECHANISMS] + [(name,) for name in MECHANISMS]:
            off = simulate_scene(seed, SIM_AV2.without(*off_names))
            assert (on.scene.scenario_id, on.scene.city, on.scene.map_id) == (off.scene.scenario_id, off.scene.city,
                                                                              off.scene.map_id)
            assert len(on.scene.lanes) == len(off.scene.lanes)
            assert all(np.array_equal(a.centerline, b.centerline) for a, b in zip(on.scene.lanes, off.scene.lanes,
                                                                                  strict=True))
            assert [p.style for p in on.agents.plans] == [p.style for p in off.agents.plans], off_names
            for a, b in zip(on.agents.plans, off.agents.plans, strict=True):  # the same routes (moves in lanes aside)
                assert (a.turn, a.start_lane, a.s0) == (b.turn, b.start_lane, b.s0)
                assert [column for column, _ in a.obstacles] == [column for column, _ in b.obstacles]
                assert np.allclose([at for _, at in a.obstacles], [at for _, at in b.obstacles], atol=1.0)
            assert np.array_equal(on.scene.track("AV").valid, off.scene.track("AV").valid)
            shared = on.track_rows.keys() & off.track_rows.keys()  # a track id names the same agent in both
            assert len(shared) > 0.8 * len(on.track_rows) and all(on.track_rows[k] == off.track_rows[k] for k in shared)


def test_every_mechanism_off_still_gives_valid_scenes():
    configs = [SIM_AV2.without(*MECHANISMS)] * 4 + [SIM_AV2.without(name) for name in MECHANISMS]
    configs.append(SIM_AV1.without(*MECHANISMS))
    for index, config in enumerate(configs):
        result = simulate_scene(scene_seed(31, index), config)
        scene = result.scene
        focal = scene.focal_track
        assert focal.valid.all() and focal.object_type == "vehicle" and focal.category == TrackCategory.FOCAL_TRACK
        assert scene.track(result.ego_track_id).valid.all()
        assert _min_vehicle_distance(result) > 2.0
        vehicles = [i for i, plan in enumerate(result.agents.plans) if plan.style.kind in MOTOR]
        assert np.abs(result.trace.accel[:, vehicles]).max() <= 8.0 + 1e-9
        for track in scene.tracks:
            assert np.isfinite(track.velocities).all() and np.isfinite(track.positions).all()
            assert track.valid.sum() >= config.min_track_steps


# ---------------------------------------------------------------------------------------------
# turn_preparation


def test_turn_preparation_slows_early():
    """Cars that approach a turn faster than their turning speed (and do not stop on the way) are
    clearly slower 2-4 s before the turn than without the cue: the slowdown starts 3-6 s before."""
    slower = []
    for on, off in _pairs(FREE_JUNCTIONS, "turn_preparation", 30, stream=41):
        for i, plan in enumerate(on.agents.plans):
            if plan.style.kind != AgentKind.VEHICLE or plan.turn not in ("LEFT", "RIGHT") or plan.turn_edge is None:
                continue
            edges = [_first_step(r.trace.station[:, i], r.agents.plans[i].turn_edge) for r in (on, off)]
            if min(edges) < 30 or min(r.trace.speed[k - 30:k + 1, i].min() for r, k in zip((on, off), edges)) < 1.0:
                continue  # turns before 6 s of warm-up and scenario, or stops on the way (a red light)
            if off.trace.speed[edges[1] - 30, i] < on.agents.turn_speed[i] + 2.0:
                continue  # nothing to prepare: already slow 6 s before the turn
            slower.append([off.trace.speed[edges[1] - k, i] - on.trace.speed[edges[0] - k, i] for k in (10, 15, 20)])
    slower = np.asarray(slower)  # [n, 3]: 2, 3 and 4 s before the turn
    assert len(slower) >= 6
    assert np.median(slower[:, 1]) > 1.0 and np.mean(slower[:, 1] > 0) > 0.7
    assert np.median(slower[:, 0]) > 0.5 and np.median(slower[:, 2]) > 0.5


def test_turn_preparation_moves_to_the_turn_side():
    """Turning cars drive offset toward the turn side of their lane from well before the stop line."""
    at_line, early = [], []
    for on, off in _pairs(TURNING, "turn_preparation", 8, stream=41):
        for i, plan in enumerate(on.agents.plans):
            if plan.style.kind != AgentKind.VEHICLE or plan.turn not in ("LEFT", "RIGHT") or plan.turn_edge is None:
                continue
            side = 1.0 if plan.turn == "LEFT" else -1.0
            stop_line = plan.turn_edge - 5.0
            if stop_line - 3.0 * plan.style.v0 > plan.s0:
                at_line.append(side * _lateral(plan, off.agents.plans[i], stop_line))
                early.append(side * _lateral(plan, off.agents.plans[i], stop_line - 3.0 * plan.style.v0 / 2))
    assert len(at_line) >= 10
    assert np.median(at_line) > 0.15 and np.mean(np.asarray(at_line) > 0) > 0.75
    assert np.median(early) > 0.1  # in position half-way through a 3 s approach already


# ---------------------------------------------------------------------------------------------
# speed_drift, style_visible, irregular_braking: the desired-speed schedule


def test_speed_drift_is_slow_and_a_few_percent():
    """The drift is an OU process on the desired speed: a few % of the limit, changing over tens of seconds."""
    level, later, ratio = [], [], []
    for on, off in _pairs(SIM_AV2, "speed_drift", 6, stream=42):
        for i, plan in enumerate(on.agents.plans):
            habits = plan.style.habits
            if plan.style.kind not in MOTOR or plan.slows_down or plan.style.v0 < 5.0:
                continue
            drift = (on.agents.v0[i] - off.agents.v0[i]) / habits.drift_std_mps
            level.append(drift[0])
            later.append(drift[10])  # 2 s later
            ratio.append(habits.drift_std_mps / plan.style.v0)
    assert len(level) > 40
    assert 0.6 < np.std(level) < 1.4  # stationary, unit variance in units of the driver's drift std
    assert np.corrcoef(level, later)[0, 1] > 0.75  # exp(-2 s / 10-30 s) = 0.82-0.94: a slow drift
    assert 0.015 < np.median(ratio) < 0.06  # 2-5 % of the limit (drivers are within ±15 % of it)


def test_style_swings_reveal_aggressiveness():
    """On a free road, how much a driver's speed swings over seconds shows its aggressiveness z."""

    def correlation(results) -> float:
        z, swing = [], []
        for result in results:
            for i, plan in enumerate(result.agents.plans):
                gap, accel, speed = result.trace.gap[:, i], result.trace.accel[:, i], result.trace.speed[:, i]
                free = (gap > 50) & (speed > 3)
                free[:10] = False
                if free.sum() >= 40:
                    z.append(plan.style.aggressiveness)
                    swing.append(accel[free].std())
        assert len(z) >= 25
        return float(np.corrcoef(z, swing)[0, 1])

    pairs = _pairs(FREE_ROAD, "style_visible", 16, stream=43)
    on, off = correlation([a for a, _ in pairs]), correlation([b for _, b in pairs])
    assert on > 0.5 and off < 0.3


def test_irregular_braking_is_poisson_timed_and_off_means_no_braking_cue():
    intervals, hesitant = [], 0
    for on, off in _pairs(FOLLOWING, "irregular_braking", 4, stream=44):
        for i, plan in enumerate(on.agents.plans):
            factor = on.agents.v0[i] / np.maximum(off.agents.v0[i], 1e-9)
            if not plan.slows_down:
                assert np.allclose(on.agents.v0[i], off.agents.v0[i])
                continue
            hesitant += 1
            assert factor.max() <= 1.0 + 1e-9 and factor.min() >= 0.4 - 1e-9  # 40-85 % of the desired speed
            onsets = np.flatnonzero((factor[1:] < 1.0) & (factor[:-1] >= 1.0)) * STEP_S
            intervals.extend(np.diff(onsets))
    assert hesitant > 30 and len(intervals) > 8  # (how irregular they are: test_slowdowns_are_a_poisson_process)
    # with every desired-speed cue off, the desired speed is the driver's constant one: no braking cue at all
    plain = _scenes(SIM_AV2, ("irregular_braking", "speed_drift", "style_visible"), 3, 44)
    for result in plain:
        for i, plan in enumerate(result.agents.plans):
            if plan.style.kind in MOTOR:
                assert np.allclose(result.agents.v0[i], plan.style.v0)


def test_slowdowns_are_a_poisson_process():
    """Over a long drive, slowdown onsets are memoryless (exponential gaps), depth and length vary."""
    rng = np.random.default_rng(0)
    times = np.arange(0.0, 3600.0, STEP_S)
    factor = _slowdown_factor(rng, times, SIM_AV2)
    onsets = times[1:][(factor[1:] < 1.0) & (factor[:-1] >= 1.0)]
    gaps = np.diff(onsets)
    assert len(onsets) > 100
    assert 0.7 < np.std(gaps) / np.mean(gaps) < 1.2  # exponential gaps after a minimum of one slowdown
    depths = [factor[(times >= a) & (times < b)].min() for a, b in zip(onsets[:-1], onsets[1:], strict=True)]
    assert min(depths) >= SIM_AV2.slowdown_depth[0] - 1e-9 and max(depths) <= SIM_AV2.slowdown_depth[1] + 1e-9
    assert np.std(depths) > 0.08


# ---------------------------------------------------------------------------------------------
# reaction_lag


def test_lag_perceives_the_leader_as_it_was():
    steps = 40
    speed = np.zeros((steps, 2))
    speed[:, 1] = np.maximum(10.0 - np.maximum(np.arange(steps) - 20, 0), 0.0)  # the leader brakes from step 20
    speed[:, 0] = 10.0
    gaps = np.full((steps, 2), np.inf)
    gaps[:, 0] = 20.0
    leaders = np.tile(np.array([1, -1]), (steps, 1))
    leader = np.array([1, 0])
    lag = _Lag(np.array([1.0, 0.0]), STEP_S)  # 1 s: five steps
    gap_now = np.array([15.0, np.inf])
    seen_gap, seen_speed = lag.perceive(26, gap_now, leader, speed, gaps, leaders)
    assert seen_speed[0] == pytest.approx(speed[21, 1])  # the leader's speed 1 s ago
    assert seen_gap[0] == pytest.approx(20.0 + 1.0 * (speed[21, 1] - 10.0))  # extrapolated from then
    half = _Lag(np.array([0.7, 0.0]), STEP_S)  # 3.5 steps: between two rows
    _, seen_speed = half.perceive(26, gap_now, leader, speed, gaps, leaders)
    assert seen_speed[0] == pytest.approx((speed[22, 1] + speed[23, 1]) / 2)
    leaders[20:, 0] = 0  # another leader then: the one now is seen at once
    seen_gap, _ = lag.perceive(26, gap_now, leader, speed, gaps, leaders)
    assert seen_gap[0] == 15.0


def test_reaction_lag_delays_the_followers_braking():
    """When a leader starts braking, its follower starts braking 0.6-1.4 s later than without the lag."""

    def response_times(results) -> np.ndarray:
        out = []
        for result in results:
            accel, lead, gap = result.trace.accel, result.trace.leader, result.trace.gap
            for i in range(result.agents.road_count):
                for t in range(6, accel.shape[0] - 15):
                    j = lead[t, i]
                    if j < 0 or gap[t, i] > 40 or not (lead[t - 5:t + 15, i] == j).all():
                        continue
                    if accel[t - 1, j] > -0.3 and accel[t, j] < -0.8 and accel[t - 3:t + 1, i].min() >= -0.3:
                        later = np.flatnonzero(accel[t:t + 15, i] < -0.3)
                        if len(later):
                            out.append(later[0] * STEP_S)
        return np.asarray(out)

    pairs = _pairs(FOLLOWING, "reaction_lag", 12, stream=45)
    on, off = response_times([a for a, _ in pairs]), response_times([b for _, b in pairs])
    assert len(on) >= 8 and len(off) >= 8
    assert np.median(on) - np.median(off) >= 0.4
    assert 0.6 <= np.median(on) <= 2.2


# ---------------------------------------------------------------------------------------------
# early_lane_change


def test_early_lane_change_drifts_and_slows_before_the_move():
    """Before a needed lane change the car drifts toward the target lane and caps its speed."""
    drift, capped, not_capped = [], [], []
    for on, off in _pairs(LANE_CHANGES, "early_lane_change", 10, stream=46):
        for i, plan in enumerate(on.agents.plans):
            if not plan.lane_change_needed:
                continue
            habits, other = plan.style.habits, off.agents.plans[i]
            start, end = plan.lane_change
            k = int(np.searchsorted(other.cum, start))
            tangent = other.xy[k + 1] - other.xy[k]
            across = np.array([np.interp(end, other.cum, other.xy[:, a]) for a in (0, 1)]) - other.xy[k]
            toward = np.sign(tangent[0] * across[1] - tangent[1] * across[0])
            before = start - 1.0 * plan.style.v0  # 1 s of travel before the lateral move
            if before > plan.s0 + 1.0:
                drift.append(toward * _lateral(plan, other, before))
            at = [int(np.searchsorted(r.agents.key, r.agents.plans[i].lane_change[0] + i * PATH_KEY_STRIDE))
                  for r in (on, off)]  # the path point where the lateral move starts
            capped.append(on.agents.env[at[0]] / plan.style.v0)
            not_capped.append(off.agents.env[at[1]] / plan.style.v0)
            assert on.agents.env[at[0]] <= plan.style.v0 * (1 - habits.lc_prep_slower) + 0.3
    assert len(drift) >= 6
    assert np.median(drift) > 0.15 and np.mean(np.asarray(drift) > 0.05) > 0.8
    assert np.median(capped) < 0.95 < np.median(not_capped)


# ---------------------------------------------------------------------------------------------
# queue_dynamics


def test_queues_discharge_one_car_after_another():
    def start_gaps(results) -> np.ndarray:
        gaps = []
        for result in results:
            queues: dict[int, list[int]] = {}
            for i, plan in enumerate(result.agents.plans):
                if plan.queued:
                    queues.setdefault(plan.start_lane, []).append(i)
            for rows in queues.values():
                rows.sort(key=lambda i: -result.agents.plans[i].start_u)  # the first car stands nearest the line
                moves = [np.flatnonzero(result.trace.speed[:, i] > 0.5) for i in rows]
                starts = [result.sim_times[m[0]] if len(m) else np.nan for m in moves]
                gaps.extend(np.diff(starts))
        return np.asarray(gaps)[~np.isnan(gaps)]

    pairs = _pairs(QUEUES, "queue_dynamics", 14, stream=47)
    on, off = start_gaps([a for a, _ in pairs]), start_gaps([b for _, b in pairs])
    assert len(on) >= 6
    assert 1.0 <= np.median(on) <= 2.2 and np.percentile(on, 10) >= 0.8  # a start-up wave of ~1-2 s per car
    assert np.median(on) >= np.median(off) + 0.5


def test_drivers_coast_toward_red_lights():
    """35 m before a red stop line (no car ahead), drivers have been coasting: clearly slower than
    without the cue (when IDM alone has only begun to brake)."""

    def approach(result: SimResult) -> dict[int, float]:
        red = signal_red(result.road_map, result.sim_times)
        out = {}
        for i, plan in enumerate(result.agents.plans):
            signals = [(group, station) for group, station in plan.obstacles if group < result.road_map.n_groups]
            if plan.style.kind != AgentKind.VEHICLE or not signals:
                continue
            group, line = signals[0]
            to_line = line - (result.trace.station[:, i] + plan.style.length / 2)
            near = np.flatnonzero((to_line < 35.0) & (to_line > 0))
            if len(near) and near[0] >= 5 and red[group, near[0] - 5:near[0] + 1].all() and \
                    result.trace.gap[near[0], i] > 60:
                out[i] = result.trace.speed[near[0], i] / plan.style.v0
        return out

    ratios = []
    for on, off in _pairs(EMPTY_JUNCTIONS, "queue_dynamics", 16, stream=48):
        seen_on, seen_off = approach(on), approach(off)
        ratios.extend((seen_on[i], seen_off[i]) for i in seen_on.keys() & seen_off.keys())
    ratios = np.asarray(ratios)
    assert len(ratios) >= 10
    assert np.median(ratios[:, 0]) < np.median(ratios[:, 1]) - 0.1
    assert np.mean(ratios[:, 0] < ratios[:, 1]) > 0.8
