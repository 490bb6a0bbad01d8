"""Built-in procedural driving scenes: ``generate_scene(seed, config) -> Scene``.

lengthbench's default data. A scene is drawn from a random road layout, filled with agents that
have persistent styles, simulated with a warm-up so it is already in motion at step 0, observed
through a tracker-like noise and visibility model, and moved to a random place in city
coordinates. It depends only on ``(seed, config)``.

Why a longer history helps here (and not because of noise): drivers keep their style for the
whole scene (desired speed, headway, accelerations, curve speed, how much their speed swings),
and real driving has cues that show seconds before what they announce. Seven of them are
switches (``config.MECHANISMS``, all on; ``SimConfig.without(*names)`` turns some off, drawing
the same random numbers, so a scene and its twin differ only by the cue): turn preparation
(slowing and moving to the turn side 3-6 s before a turn), a slowly drifting preferred speed,
style-dependent speed swings, reaction lag in car following, preparation of needed lane changes
2-5 s ahead, queue dynamics (start-up waves, coasting toward red lights and queues), and
irregular slowdowns of some drivers. Lane changes take 3.5-6 s, signal phases 5-28 s, and
pedestrians pause and wait at curbs. Position noise is centimetres, as in AV2.

Layouts (``layouts``): straight and curved (arc or S) two-way roads of 170-280 m, four-way and
T intersections with 55-110 m arms (p = .15/.1/.45/.3: AV2 mines interactions, most at or near
intersections); 1-3 lanes per direction (p = .35/.5/.15), lane width 3.3-3.8 m, lane segments of
12-32 m, optional median, bike lanes (half the layouts), parking strips, crosswalks on most arms
and some mid-block ones. Intersections have LEFT/STRAIGHT/RIGHT connector lanes (cubic Béziers
shaped like circular arcs) and protected-phase signals (green 14-28 s for straight+right, 5-10 s
for left turns, 2-3 s all-red). Whole scene rotated uniformly and translated by 1-8 km in x and y.

Parameters (per agent, drawn once; z ~ Beta(2, 2) is a driver's aggressiveness; sources in
``config``, where every number below is a ``SimConfig`` field or a named constant):

==============================  =====================================  =========================
parameter                       value                                  why
==============================  =====================================  =========================
speed limit                     11.2 / 13.4 / 15.6 / 17.9 m/s,         25-40 mph urban roads
                                p = .3/.35/.25/.1
desired speed v0                limit × (0.85 + 0.3 z) × N(1, 0.03);   drivers ±15 % of limit;
                                8 % are slow leaders (× 0.55-0.75)     trucks, cautious drivers
IDM time headway T              1.9 - 0.9 z  (1.0-1.9 s)               Treiber: 1-2 s in cities
IDM max acceleration a          1.0 + 1.5 z  (1.0-2.5 m/s²)            cars 1-2.5 m/s²
IDM comfortable decel b         1.5 + 1.5 z  (1.5-3.0 m/s²)            also the curve-braking rate
IDM jam distance s0             2.5 - 1.0 z  (1.5-2.5 m)
curve lateral accel             1.8 + 1.4 z  (1.8-3.2 m/s²)            turn speed sqrt(a_lat·R):
                                                                       ~4-6 m/s for R ≈ 10 m
braking limit                   8 m/s² (IDM clipped)                   ~0.8 g, dry asphalt
run-the-light limit             4 m/s²                                 dilemma zone at yellow
vehicle length                  car 4.2-5.2 m, bus 11-13 m (5 %),
                                motorcycle 2-2.4 m (2 %)
lane change                     quintic blend over v0 × (3.5-6 s),     real LC 3-7 s, peak lateral
                                20-70 m; p = 0.7 when the turn needs   speed ≈ 1-1.6 m/s
                                another lane, else 0.25 discretionary
queues                          p = 0.6 per red approach lane, 1-4
                                cars already stopped at step -warm-up
lateral tracking offset         bias N(0, 0.08) m (|·| ≤ 0.2) +        drivers are not on the
                                0-0.12 m sine of 40-120 m wavelength   centreline
*turn_preparation*              from (6 - 3 z) s before the stop line  deceleration begins 3-6 s
                                a constant-rate slowdown (from the     before the stop line;
                                current speed) to the turning speed    turning speeds 4-6 m/s
                                4 + 2 z' m/s right, 5 + 3 z' left      right, 5-8 m/s left;
                                (z' = z + N(0, .15)), held through     drivers position in the
                                the turn; 0.2-0.45 m toward the turn   lane before turning
                                side, in place half-way there
*speed_drift*                   v0 + OU process, τ 10-30 s, std 2-5 %  a driver's preference
                                of the limit                           drifts over tens of s
*style_visible*                 v0 + (0.1 + 0.5 z) m/s × narrow-band   acceleration noise ~0.1-
                                swing of period 12 - 6 z s (a cos ωt   0.6 m/s², larger for
                                + b sin ωt, a, b slow unit OU)         aggressive drivers
*reaction_lag*                  car following on the leader's speed    perception-reaction in
                                and gap of 1.4 - 0.8 z (± 0.1) s ago,  car following 0.5-1.5 s
                                extrapolated at the speeds then; hard  (Treiber, Kesting &
                                braking (> 4 m/s² needed) at once      Helbing 2006)
*early_lane_change*             2-5 s before a needed change: drift    drivers adjust speed and
                                0.2-0.4 m toward the target lane, cap  position to find a gap
                                speed at 85-95 % of v0                 before moving across
*queue_dynamics*                a standing vehicle moves off 1.6 -     start-up response ~1 s per
                                0.8 z s after the car ahead moves or   queue position (a wave of
                                the green (no creeping); with a red    ~1-2 s per car); drivers
                                line or a standing queue (10 - 4 z) s  lift off the throttle
                                ahead, coast at 0.3-0.6 m/s²           before braking
*irregular_braking*             25 % of vehicles slow to 40-85 % of    looking for an address or
                                v0 for 1-4 s at Poisson times (mean    a parking space,
                                gap 6-20 s); off: no braking cue       distraction
cyclist                         v0 3.5-6.5 m/s, a 0.8-1.3 m/s²,
                                bike lane or curb lane, straight/right
pedestrian                      v0 1.0-1.6 m/s, a 1 m/s², 50 % pause   walk along sidewalks 2 m
                                1-5 s every ~12 s, 20 % standing,      off the curb; cross at
                                50 % cross (wait while a car is        crosswalks; cars yield to
                                < max(10 m, 4 s) away)                 occupied crosswalks
position noise                  AR(1), ρ = 0.8, σ 1-3 cm per agent     AV2: 0.7-1.6 cm residual
                                                                       after an 11-step smoother
heading noise                   AR(1), ρ = 0.8, σ 0.01-0.02 rad        (vehicles); 0.02-0.04 for
                                                                       pedestrians and cyclists
velocity                        the simulator's own velocity at step   AV2's velocity column is a
                                t (speed along the path tangent) +     tracker's smoothed state:
                                AR(1) noise, ρ = 0.9, σ 0.1-0.3 m/s    speed changes autocorrelate
                                per agent; never from positions, so    0.7-0.9 step to step, and
                                no step's value uses another step      deviate 3-15 cm/s from an
                                                                       11-step moving average
visibility                      seen within 80 m of the ego, in        a tracker's tracks: AV2
                                glimpses of 0.6-3.5 s up to 125 m;     has many short fragments
                                35 % (parked/static 70 %) occluded     (the sample: 88 %, median
                                1-3 × 0.8-4 s; 20 % with 1-2 dropouts  28.5 steps), objects far
                                of 1-4 steps; 35 % cut at a random     away and behind others
                                start or end; lost >= 0.5 s: a new
                                track id; < 8 steps: dropped
agents                          8-20 vehicles, 0-2 cyclists, 2-10
                                walkers, 3-12 parked cars, 1-8 static
                                objects (30 % parked bicycles); at
                                most 64 tracks
warm-up                         4 s before step 0
==============================  =====================================  =========================

Measured (``python benchmarks/bench_sim.py --count 200``, on a shared 2-core CPU; AV2 sample
values from ``specs/sim_calibration.md`` in brackets; generator version 2 in parentheses): tracks
per scene 34 (p10-p90 23-44) [58] (16); track fragments 84 % of tracks [88 %] (67 %), tracks
covering every step 16 % [12 %] (33 %); median track length 38 steps [28.5] (96); lane segments
66 per scene, median 60 (32-104) [71] (37); focal speed from the velocity column: mean 5.6 m/s,
median 4.5 [3.3, 1.4] (5.8, 4.8); focal max speed 8.3 m/s [10.3]; focal speed-change std 1.2
m/s² [1.0] (1.0; at 10 Hz centimetre noise dominates accelerations, in AV2 too); ego mean speed
5.2 m/s [5.2]; focal position residual after an 11-step quadratic smoother 0.6-1.2 cm (p10-p90)
[0.7-1.6 cm]; |acceleration| of the true motion <= 8 m/s²; no two vehicles closer than 2.8 m
(centres) in 2,000 scenes (all cues on, all off, each one off, AV1). Focal agents: 14 % turn at
the intersection in the scenario, 17 % change lanes, 26 % stop and go (fewer than version 2's
41 %: queues now discharge at 1-2 s per car, so cars far back do not reach 2 m/s in 11 s), 49 %
change speed by > 4 m/s, 50 % follow a leader. Time: 34 ms per AV2 scene (19 ms for version 2 in
the same session), 22 ms per AV1 scene (14 ms). What each cue does, with it on versus off on the
same seeds (``tests/test_sim_cues.py``): cars arriving at a turn at speed are 2-3 m/s slower 2-4 s
before it and 0.2-0.45 m toward the turn side; a follower starts braking 1.5 s after its leader
(0.9 s without the lag); queued cars move off 1.4-1.8 s after one another (1.0 s without); 35 m
before a red line a driver is at 0.43 of its desired speed (0.74 without coasting); on a free
road the correlation of aggressiveness and acceleration std is 0.6 (0.18 without the swings).

What is deliberately not modelled: conflicts inside intersections (protected phases remove them;
a car still in the intersection when the next phase starts is yielded to), gap acceptance for
lane changes (they are planned; followers in the target lane brake), turns on red, U-turns, and
traffic beyond the sensor's 125 m.

Focal track: a vehicle (not the ego) inside the sensor range for all steps, drawn with weight
``1 + 5·turn + 5·lane_change + 1.5·stop + 1·slow_down + 0.5·follows`` (× 0.05 if it never moves
faster than 1 m/s), so it is often, not always, doing something (AV2 mines interesting focal
tracks the same way). SCORED_TRACK: 1-4 fully observed moving agents nearest the focal agent
(within 40 m at the last observed step); UNSCORED_TRACK: the ego ``"AV"`` and other fully observed
tracks; TRACK_FRAGMENT: the rest. AV1 timing (``SIM_AV1``): 50 steps (20 + 30), cities PIT/MIA,
AV1-style map (centrelines only, turn directions, traffic control), every object ``"vehicle"``
and no SCORED_TRACK, as the AV1 reader returns them.

The pipeline, one module per stage (``simulate_scene``; each stage draws from its own random
stream): ``layouts`` draws the road map (``roads``: its geometry), ``spawn`` places the agents
(``styles``: who they are and their habits; ``routes``, ``paths`` and ``cues``: where they go and
how they prepare), ``stacking`` flattens them, ``dynamics`` simulates them, ``focal`` picks the
focal vehicle, ``observe`` adds noise, visibility, ids and the city frame. All settings are in
``config``.
"""
from __future__ import annotations

import warnings
import zlib
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Iterator, Literal, Optional

import numpy as np

from lengthbench.data.scene import Scene, Track, TrackCategory
from lengthbench.data.sim.config import (
    AV1_CITIES,
    AV1_SCENARIO_IDS,
    AV1_TILE_M,
    AV2_CITIES,
    DEFAULT_STEP_S,
    MAX_ATTEMPTS,
    SIM_AV1,
    SIM_AV2,
    SIM_CONFIGS,
    SIM_STEP_S,
    SimConfig,
    get_sim_config,
    substreams,
)
from lengthbench.data.sim.dynamics import SimTrace, simulate, true_states
from lengthbench.data.sim.focal import choose_focal
from lengthbench.data.sim.layouts import build_road_map
from lengthbench.data.sim.observe import observe_scene
from lengthbench.data.sim.roads import RoadMap, signal_red
from lengthbench.data.sim.spawn import spawn_agents, spawn_stationary
from lengthbench.data.sim.stacking import Agents, stack_agents

__all__ = [
    "AV2_CITIES",
    "AV1_CITIES",
    "SimConfig",
    "SIM_AV2",
    "SIM_AV1",
    "SIM_CONFIGS",
    "get_sim_config",
    "SimResult",
    "scene_seed",
    "simulate_scene",
    "generate_scene",
    "generate_scenes",
    "scene_summary",
    "translate_scene",
    "write_sim_dataset",
]


@dataclass(frozen=True)
class SimResult:
    """A generated scene and what the generator knows about it.

    ``focal_maneuvers`` ⊆ ``config.MANEUVERS``: what the focal agent does during the scenario, from
    its plan and its true trajectory: "left"/"right" an intersection turn with > 0.5 rad of it
    inside the scenario, "lane_change" a blend overlapping it, "stop" below 0.3 m/s and above 2 m/s,
    "slow_down" a speed range > 4 m/s, "follow" a leader within 30 m for > 30 % of the steps."""

    scene: Scene
    layout: str
    focal_maneuvers: frozenset[str]
    ego_track_id: str
    true_positions: dict[str, np.ndarray] = field(repr=False)  # track id -> [T, 2] noise-free, city frame
    track_rows: dict[str, int] = field(default_factory=dict, repr=False)  # track id -> agent row (moving
    #                                         agents 0..N-1 as in ``agents``, then stationary objects)
    agents: Optional[Agents] = field(default=None, repr=False)  # the moving agents: plans, styles, paths
    trace: Optional[SimTrace] = field(default=None, repr=False)  # their simulated states [S, N] ...
    sim_times: Optional[np.ndarray] = field(default=None, repr=False)  # ... at these times [S] (s; step 0 at 0)
    focal_row: int = -1  # the focal agent's row
    road_map: Optional[RoadMap] = field(default=None, repr=False)  # the map in the local frame, with its signals


# ---------------------------------------------------------------------------------------------
# Seeds


def _check_seed(seed: int, what: str = "seed") -> int:
    if int(seed) != seed or seed < 0:
        raise ValueError(f"sim: {what} must be a non-negative integer, got {seed!r}")
    return int(seed)


def scene_seed(seed: int, index: int) -> int:
    """The seed of scene ``index`` of the stream ``seed`` (``np.random.SeedSequence((seed, index))``)."""
    entropy = (_check_seed(seed), _check_seed(index, "index"))
    return int(np.random.SeedSequence(entropy).generate_state(1, np.uint64)[0])


def generate_scenes(count: int, seed: int, config: SimConfig = SIM_AV2) -> Iterator[Scene]:
    """Yield ``count`` scenes; scene i is ``generate_scene(scene_seed(seed, i), config)``."""
    for index in range(int(count)):
        yield generate_scene(scene_seed(seed, index), config)


def generate_scene(seed: int, config: SimConfig = SIM_AV2) -> Scene:
    """One scene, a pure function of ``(seed, config)``."""
    return simulate_scene(seed, config).scene


# ---------------------------------------------------------------------------------------------
# The pipeline


def simulate_scene(seed: int, config: SimConfig = SIM_AV2) -> SimResult:
    """Layout → agents → simulation → observation → city frame. Retries (deterministically) the rare
    draw in which no vehicle besides the ego stays in sensor range."""
    rng = np.random.default_rng(np.random.SeedSequence(_check_seed(seed)))
    for _ in range(MAX_ATTEMPTS):
        result = _attempt(rng, config)
        if result is not None:
            return result
    raise RuntimeError(f"sim: seed {seed} produced no usable focal vehicle in {MAX_ATTEMPTS} draws")  # pragma: no cover


def _attempt(rng: np.random.Generator, config: SimConfig) -> Optional[SimResult]:
    """One draw. Each stage has its own random stream, and no draw depends on a mechanism switch
    (``config.MECHANISMS``), so ``config.without(...)`` keeps the map, the agents, their habits,
    the noise and the frame of the same seed."""
    map_rng, agent_rng, stack_rng, focal_rng, observe_rng = substreams(rng, 5)
    road_map = build_road_map(map_rng, config)
    plans = spawn_agents(agent_rng, road_map, config)
    stationary = spawn_stationary(agent_rng, road_map, config)
    sim_times = config.sim_times()
    agents = stack_agents(stack_rng, road_map, plans, sim_times, config)
    trace = simulate(agents, signal_red(road_map, sim_times), np.full(len(sim_times), SIM_STEP_S))
    station, speed, gap = trace.sample(sim_times, config.times())  # [T, N] each
    pos, heading = true_states(agents, station)
    focal, maneuvers = choose_focal(focal_rng, agents, station.T, pos, speed.T, gap.T, config)
    if focal is None:
        return None
    scene, ego_track_id, truth, rows = observe_scene(observe_rng, config, road_map, agents, stationary, pos, heading,
                                                     speed, focal)
    return SimResult(scene=scene, layout=road_map.layout, focal_maneuvers=maneuvers, ego_track_id=ego_track_id,
                     true_positions=truth, track_rows=rows, agents=agents, trace=trace, sim_times=sim_times,
                     focal_row=focal, road_map=road_map)


# ---------------------------------------------------------------------------------------------
# Summaries and files


def scene_summary(scene: Scene) -> dict:
    """Counts and focal-track kinematics of one scene (speeds in m/s, accelerations in m/s²).

    Focal speeds come from the velocity column; ``focal_accel_std`` is the std of its speed
    changes per second (observation noise included, as in real data)."""
    focal = scene.focal_track
    dt = DEFAULT_STEP_S
    if scene.timestamps_ns is not None and len(scene.timestamps_ns) > 1:
        dt = float(np.diff(scene.timestamps_ns).mean()) / 1e9
    speed = np.linalg.norm(focal.velocities, axis=1)
    by_category = {category.name: sum(t.category == category for t in scene.tracks) for category in TrackCategory}
    by_type: dict[str, int] = {}
    for track in scene.tracks:
        by_type[track.object_type] = by_type.get(track.object_type, 0) + 1
    return {
        "scenario_id": scene.scenario_id,
        "city": scene.city,
        "num_tracks": len(scene.tracks),
        "tracks_by_category": by_category,
        "tracks_by_type": by_type,
        "median_track_length": float(np.median([t.valid.sum() for t in scene.tracks])),
        "num_lanes": len(scene.lanes),
        "num_vehicle_lanes": sum(lane.lane_type == "VEHICLE" for lane in scene.lanes),
        "num_bike_lanes": sum(lane.lane_type == "BIKE" for lane in scene.lanes),
        "num_intersection_lanes": sum(lane.is_intersection for lane in scene.lanes),
        "num_ped_crossings": len(scene.ped_crossings),
        "focal_mean_speed": float(speed.mean()),
        "focal_max_speed": float(speed.max()),
        "focal_accel_std": float(np.std(np.diff(speed) / dt)),  # from the velocity column, as AV2 files give it
    }


def translate_scene(scene: Scene, offset: np.ndarray) -> Scene:
    """The same scene moved by ``offset`` ``[2]`` metres (tracks at valid steps, map, everything)."""
    offset = np.asarray(offset, dtype=np.float64)

    def move_track(track: Track) -> Track:
        return replace(track, positions=np.where(track.valid[:, None], track.positions + offset, 0.0))

    def move(xy: Optional[np.ndarray]) -> Optional[np.ndarray]:
        return None if xy is None else xy + offset

    return replace(
        scene,
        tracks=tuple(move_track(track) for track in scene.tracks),
        lanes=tuple(replace(lane, centerline=move(lane.centerline), left_boundary=move(lane.left_boundary),
                            right_boundary=move(lane.right_boundary)) for lane in scene.lanes),
        ped_crossings=tuple(replace(c, edge1=move(c.edge1), edge2=move(c.edge2)) for c in scene.ped_crossings),
        drivable_areas=tuple(replace(area, boundary=move(area.boundary)) for area in scene.drivable_areas),
    )


_TILES_PER_ROW = 1000  # AV1 tiles: 1000 in a row (1000 km), rows stacked per split band
_OTHER_SPLIT_BANDS = 97  # bands for split names other than train / val / test (by CRC)


def _av1_tile(split: str, index: int) -> np.ndarray:
    """A 1 km tile per scene and a 1000 km band per split, so scenes never share AV1 map lanes."""
    band = {"train": 0, "val": 1, "test": 2}.get(split, 3 + zlib.crc32(split.encode()) % _OTHER_SPLIT_BANDS)
    return np.array([(index % _TILES_PER_ROW) * AV1_TILE_M,
                     (band * _TILES_PER_ROW + index // _TILES_PER_ROW) * AV1_TILE_M])


def _av1_unique_name(scene: Scene, names: set[str], seed: int, index: int) -> Scene:
    """``scene``, renamed when an earlier scene of the split has its name (which ``names`` holds;
    the new name is added). An AV1 file is named after its scene, so a repeat would overwrite the
    earlier scene's file; AV1 names are random 31-bit integers and repeat by chance (about 0.6 %
    of 5,000-scene splits). The new name is drawn from a stream of (seed, index), so it is the
    same on every write of the split."""
    name, attempt = scene.scenario_id, 0
    while name in names:
        attempt += 1
        rng = np.random.default_rng(np.random.SeedSequence((_check_seed(seed), index, attempt)))
        name = str(int(rng.integers(*AV1_SCENARIO_IDS)))
    if name != scene.scenario_id:
        warnings.warn(f"write_sim_dataset: scene {index} of stream {seed} repeats the AV1 name {scene.scenario_id} "
                      f"of an earlier scene; written as {name}.csv", stacklevel=3)
    names.add(name)
    return scene if name == scene.scenario_id else replace(scene, scenario_id=name)


def write_sim_dataset(out_dir, fmt: Literal["av2", "av1"], count: int, seed: int, split: str = "train",
                      config: Optional[SimConfig] = None) -> list[Path]:
    """Generate ``count`` scenes of the stream ``seed`` and write them in a dataset's on-disk format.

    - ``"av2"``: ``<out_dir>/<split>/<id>/scenario_<id>.parquet`` + map JSON
      (``lengthbench.data.av2.write_av2_scene``); scenes keep their own coordinates.
    - ``"av1"``: ``<out_dir>/<split>/data/<id>.csv`` and the shared city maps in
      ``<out_dir>/map_files`` (``lengthbench.data.av1.write_av1_scene``). Because AV1 scenes of a
      city share one map, scene i is first moved onto its own 1 km tile (``translate_scene``);
      the written scene is generate_scene's translated by that tile's offset. A scene whose name
      an earlier scene of the split has is written under a new one (``_av1_unique_name``), with a
      warning, so that no file overwrites another.

    ``config`` defaults to the format's preset (``SIM_AV2`` / ``SIM_AV1``). Returns the scenario
    folders (AV2) or CSV files (AV1), in generation order.
    """
    out_dir = Path(out_dir)
    if fmt == "av2":
        from lengthbench.data.av2 import write_av2_scene

        cfg = config or SIM_AV2
        return [Path(write_av2_scene(scene, out_dir / split, num_observed=cfg.num_observed))
                for scene in generate_scenes(count, seed, cfg)]
    if fmt == "av1":
        from lengthbench.data.av1 import write_av1_scene

        cfg = config or SIM_AV1
        csv_dir, map_dir = out_dir / split / "data", out_dir / "map_files"
        names: set[str] = set()
        written = []
        for i, scene in enumerate(generate_scenes(count, seed, cfg)):
            scene = _av1_unique_name(scene, names, seed, i)
            written.append(Path(write_av1_scene(translate_scene(scene, _av1_tile(split, i)), csv_dir, map_dir)))
        return written
    raise ValueError(f"write_sim_dataset: fmt must be 'av2' or 'av1', got {fmt!r}")
