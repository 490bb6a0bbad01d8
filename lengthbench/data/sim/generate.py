"""Built-in procedural driving scenes: ``generate_scene(seed, config) -> Scene``.

lengthbench's default data. A scene is drawn from a random road layout, filled with agents that
have persistent styles, simulated with a warm-up so it is already in motion at step 0, observed
through a tracker-like noise and visibility model, and moved to a random place in city
coordinates. It depends only on ``(seed, config)``.

Why a longer history helps here (and not because of noise): drivers keep their style for the
whole scene (desired speed, headway, accelerations, curve speed), slow down for turns 3-6 s
before the turn (a braking envelope at their comfortable deceleration), change lanes over
3.5-6 s, brake periodically, queue and restart at signals whose phases last 5-28 s, and
pedestrians pause and wait at curbs. Position noise is centimetres, as in AV2.

Layouts (``sim_roads``): straight and curved (arc or S) two-way roads of 170-280 m, four-way and
T intersections with 55-110 m arms; 1-3 lanes per direction (p = .35/.5/.15), lane width
3.3-3.8 m, optional median, bike lanes (30-35 % of layouts), parking strips, crosswalks on most
arms and some mid-block ones. Intersections have LEFT/STRAIGHT/RIGHT connector lanes (cubic
Béziers shaped like circular arcs) and protected-phase signals (green 14-28 s for straight+right,
5-10 s for left turns, 2-3 s all-red). Whole scene rotated uniformly and translated by
1-8 km in x and y.

Parameters (per agent, drawn once; z ~ Beta(2, 2) is a driver's aggressiveness). Sources:
IDM values from Treiber, Hennecke & Helbing (2000) and Treiber & Kesting, *Traffic Flow
Dynamics* (2013) (T 1-2 s, a 1-2.5 m/s², b 1.5-3 m/s², s0 2 m for city traffic); urban speed
limits 25-40 mph; comfortable lateral acceleration in curves 1.8-3.2 m/s² (drivers in the field
stay below ~3-4 m/s²); walking speeds 1.0-1.6 m/s (mean ~1.3 m/s); urban cycling 3.5-6.5 m/s.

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
periodic braker                 10 % of vehicles: v0 × 0.3-0.7 for     stop-and-go source
                                1.5-3 s every 4-8 s
queues                          p = 0.6 per red approach lane, 1-4
                                cars already stopped at step -warm-up
lateral tracking offset         bias N(0, 0.08) m (|·| ≤ 0.2) +        drivers are not on the
                                0-0.12 m sine of 40-120 m wavelength   centreline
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
visibility                      within 80 m of the ego; 40 % of tracks
                                get 1-3 dropouts of 1-8 steps; 30 %
                                are cut at a random start or end
warm-up                         4 s before step 0
==============================  =====================================  =========================

Measured (``python benchmarks/bench_sim.py --count 200``; AV2 sample values from
``specs/sim_calibration.md`` in brackets): tracks per scene 16 (p10-p90 12-22) [58, mostly
fragments]; lane segments 37 (16-58) [71]; focal mean speed 5.8 m/s, median 4.2 [3.3]; focal
max speed 8.4 m/s [10.3]; focal speed-change std from the velocity column 1.0 m/s² [1.0] (of
the noise-free motion 0.45 m/s²; from raw position differences 1.8 m/s²: at 10 Hz centimetre
noise dominates accelerations, in AV2 too); ego mean speed 5.3 m/s [5.2]; focal position
residual after an 11-step quadratic smoother 0.5-1.2 cm (p10-p90) [0.7-1.6 cm]; |acceleration|
of the true motion <= 8 m/s²; no two vehicles closer than 2 m (centres) in 200 scenes. Focal
agents: 16 % turn at the intersection in the scenario, 12 % change lanes, 41 % stop and go,
51 % change speed by > 4 m/s, 50 % follow a leader; a few percent never move. Median track length
is ~95 steps [28.5]: the sample's many short pedestrian/static fragments are not reproduced.

What is deliberately not modelled: conflicts inside intersections (protected phases remove them),
gap acceptance for lane changes (they are planned; followers in the target lane brake), turns on
red, U-turns, and traffic beyond the ego's 80 m sensor range.

Focal track: a vehicle (not the ego) inside the sensor range for all steps, drawn with weight
``1 + 5·turn + 5·lane_change + 1.5·stop + 1·slow_down + 0.5·follows`` (× 0.05 if it never moves
faster than 1 m/s), so it is often, not always, doing something (AV2 mines interesting focal
tracks the same way). SCORED_TRACK: 1-4 fully observed moving agents nearest the focal agent
(within 40 m at the last observed step); UNSCORED_TRACK: the ego ``"AV"`` and other fully observed
tracks; TRACK_FRAGMENT: the rest. AV1 timing (``SIM_AV1``): 50 steps (20 + 30), cities PIT/MIA,
AV1-style map (centrelines only, turn directions, traffic control), every object ``"vehicle"``
and no SCORED_TRACK, as the AV1 reader returns them.
"""

from __future__ import annotations

import math
import uuid
import zlib
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Final, Iterator, Literal, Optional

import numpy as np

from lengthbench.data.scene import DrivableArea, LaneSegment, PedestrianCrossing, Scene, Track, TrackCategory
from lengthbench.data.sim.agents import (
    KIND_NAMES,
    SIM_STEP_S,
    Agents,
    Stationary,
    simulate,
    spawn_agents,
    spawn_stationary,
    stack_agents,
)
from lengthbench.data.sim.roads import LAYOUTS, RoadMap, build_road_map, midpoint_line, signal_red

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

AV2_CITIES: Final = ("austin", "dearborn", "miami", "palo-alto", "pittsburgh", "washington-dc")
AV1_CITIES: Final = ("PIT", "MIA")
AV1_MAP_IDS: Final = {"PIT": 10314, "MIA": 10316}
AV1_EGO_ID: Final = "00000000-0000-0000-0000-000000000000"
AV2_EGO_ID: Final = "AV"
AV1_TILE_M: Final = 1000.0  # AV1 files share one city map: each written scene gets its own tile


@dataclass(frozen=True)
class SimConfig:
    """Everything a generated scene depends on besides its seed (see the module docstring).

    Ranges ``(lo, hi)`` are inclusive for counts and uniform for reals."""

    name: str = "av2"
    num_steps: int = 110
    num_observed: int = 50
    step_s: float = 0.1
    cities: tuple[str, ...] = AV2_CITIES
    map_style: Literal["av2", "av1"] = "av2"
    warmup_s: float = 4.0
    layout_weights: tuple[float, float, float, float] = (0.2, 0.15, 0.4, 0.25)  # LAYOUTS order
    num_vehicles: tuple[int, int] = (6, 18)
    num_cyclists: tuple[int, int] = (0, 2)
    num_pedestrians: tuple[int, int] = (0, 8)
    num_parked: tuple[int, int] = (0, 5)
    num_static: tuple[int, int] = (0, 4)
    num_scored: tuple[int, int] = (1, 4)
    max_tracks: int = 40
    sensor_range_m: float = 80.0
    upstream_m: float = 80.0  # vehicles may start this far before an entry lane (they drive in)
    mandatory_lc_prob: float = 0.7
    discretionary_lc_prob: float = 0.25
    periodic_braker_prob: float = 0.1
    queue_prob: float = 0.6
    ped_cross_prob: float = 0.5
    ped_standing_prob: float = 0.2
    pos_noise_m: tuple[float, float] = (0.01, 0.03)
    heading_noise_rad: tuple[float, float] = (0.01, 0.02)
    noise_rho: float = 0.8
    vel_noise_mps: tuple[float, float] = (0.1, 0.3)
    vel_noise_rho: float = 0.9
    dropout_prob: float = 0.4
    partial_prob: float = 0.3
    city_offset_m: tuple[float, float] = (1000.0, 8000.0)

    def __post_init__(self) -> None:
        if not 0 < self.num_observed < self.num_steps:
            raise ValueError(f"SimConfig {self.name!r}: need 0 < num_observed < num_steps, got "
                             f"{self.num_observed} and {self.num_steps}")
        if self.map_style not in ("av2", "av1"):
            raise ValueError(f"SimConfig {self.name!r}: map_style must be 'av2' or 'av1', got {self.map_style!r}")
        if len(self.layout_weights) != len(LAYOUTS) or min(self.layout_weights) < 0 or sum(self.layout_weights) <= 0:
            raise ValueError(f"SimConfig {self.name!r}: layout_weights needs {len(LAYOUTS)} non-negative weights "
                             f"for {LAYOUTS}, got {self.layout_weights}")
        for key in ("num_vehicles", "num_cyclists", "num_pedestrians", "num_parked", "num_static", "num_scored"):
            lo, hi = getattr(self, key)
            if not 0 <= lo <= hi:
                raise ValueError(f"SimConfig {self.name!r}: {key} must be (lo, hi) with 0 <= lo <= hi, got {(lo, hi)}")
        if self.num_vehicles[0] < 2:
            raise ValueError(f"SimConfig {self.name!r}: num_vehicles must allow a focal vehicle besides the ego (lo >= 2)")
        if not self.cities:
            raise ValueError(f"SimConfig {self.name!r}: cities must not be empty")

    def sim_times(self) -> np.ndarray:
        """Simulation times (s): every ``SIM_STEP_S`` from ``-warmup_s`` until the last scenario step."""
        end = (self.num_steps - 1) * self.step_s
        count = int(math.ceil((end + self.warmup_s) / SIM_STEP_S - 1e-9)) + 1
        return -self.warmup_s + np.arange(count) * SIM_STEP_S

    def times(self) -> np.ndarray:
        """Scenario times ``[T]`` (s), step 0 at 0."""
        return np.arange(self.num_steps) * self.step_s


SIM_AV2: Final = SimConfig()
SIM_AV1: Final = SimConfig(name="av1", num_steps=50, num_observed=20, cities=AV1_CITIES, map_style="av1",
                           num_scored=(0, 0))
SIM_CONFIGS: Final = {"av2": SIM_AV2, "av1": SIM_AV1}


def get_sim_config(name: str) -> SimConfig:
    """The preset ``"av2"`` (110 steps, 50 + 60) or ``"av1"`` (50 steps, 20 + 30)."""
    try:
        return SIM_CONFIGS[name]
    except KeyError:
        raise ValueError(f"unknown sim preset {name!r}; choose one of {sorted(SIM_CONFIGS)}") from None


@dataclass(frozen=True)
class SimResult:
    """A generated scene and what the generator knows about it.

    ``focal_maneuvers`` ⊆ {"left", "right", "lane_change", "stop", "slow_down", "follow"}: what the
    focal agent does during the scenario, from its plan and its true trajectory: "left"/"right" an
    intersection turn with > 0.5 rad of it inside the scenario, "lane_change" a blend overlapping it,
    "stop" below 0.3 m/s and above 2 m/s, "slow_down" a speed range > 4 m/s, "follow" a leader
    within 30 m for > 30 % of the steps."""

    scene: Scene
    layout: str
    focal_maneuvers: frozenset[str]
    ego_track_id: str
    true_positions: dict[str, np.ndarray] = field(repr=False)  # track id -> [T, 2] noise-free, city frame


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
    for _ in range(20):
        result = _attempt(rng, config)
        if result is not None:
            return result
    raise RuntimeError(f"sim: seed {seed} produced no usable focal vehicle in 20 draws")  # pragma: no cover


def _attempt(rng: np.random.Generator, cfg: SimConfig) -> Optional[SimResult]:
    rm = build_road_map(rng, cfg.layout_weights)
    plans = spawn_agents(rng, rm, cfg)
    stationary = spawn_stationary(rng, rm, cfg)
    sim_times = cfg.sim_times()
    agents = stack_agents(rng, rm, plans, sim_times)
    trace = simulate(agents, signal_red(rm, sim_times), np.full(len(sim_times), SIM_STEP_S))
    s, speed, gap = trace.sample(sim_times, cfg.times())
    pos, heading = _true_states(agents, s)
    focal, maneuvers = _choose_focal(rng, agents, s.T, pos, speed.T, gap.T, cfg)
    if focal is None:
        return None
    return _observe(rng, cfg, rm, agents, stationary, pos, heading, speed, focal, maneuvers)


def _true_states(ag: Agents, s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Noise-free positions ``[N, T, 2]`` and headings ``[N, T]`` (local frame) at stations ``s`` ``[T, N]``."""
    i, w = ag.locate(s.T)
    w = w[..., None]
    pos = ag.xy[i] * (1 - w) + ag.xy[i + 1] * w
    tangent = ag.tangent[i] * (1 - w) + ag.tangent[i + 1] * w
    return pos, np.arctan2(tangent[..., 1], tangent[..., 0])


def _in_range(pos: np.ndarray, ego: np.ndarray, radius: float) -> np.ndarray:
    return np.linalg.norm(pos - ego[None], axis=-1) <= radius


def _maneuvers(plan, s: np.ndarray, heading: np.ndarray, speed: np.ndarray, gap: np.ndarray) -> set[str]:
    out: set[str] = set()
    turn = float(heading[-1] - heading[0])  # unwrapped
    if plan.turn in ("LEFT", "RIGHT") and (turn > 0.5 if plan.turn == "LEFT" else turn < -0.5):
        out.add(plan.turn.lower())  # an intersection turn seen in the scenario (not a curved road)
    if plan.lane_change is not None and plan.lane_change[0] < s[-1] and plan.lane_change[1] > s[0]:
        out.add("lane_change")
    if speed.min() < 0.3 and speed.max() > 2.0:
        out.add("stop")
    if speed.max() - speed.min() > 4.0:
        out.add("slow_down")
    if np.mean(gap < 30.0) > 0.3:
        out.add("follow")
    return out


_MANEUVER_WEIGHT: Final = {"left": 5.0, "right": 5.0, "lane_change": 5.0, "stop": 1.5, "slow_down": 1.0, "follow": 0.5}


def _choose_focal(rng, ag: Agents, s: np.ndarray, pos, speed, gap, cfg: SimConfig):
    """Focal vehicle, weighted by what it does (module docstring); ``s``, ``speed``, ``gap`` ``[N, T]``."""
    ego = next(i for i, p in enumerate(ag.plans) if p.is_ego)
    in_range = _in_range(pos, pos[ego], cfg.sensor_range_m)
    step = np.diff(pos, axis=1)
    heading = np.unwrap(np.arctan2(step[..., 1], step[..., 0]), axis=1)
    candidates, weights, labels = [], [], []
    for i, plan in enumerate(ag.plans):
        if i == ego or plan.style.kind != 0 or not in_range[i].all():  # cars only (kind 0)
            continue
        moving = speed[i, 1:] > 0.5
        h = heading[i][moving] if moving.sum() > 1 else np.zeros(2)
        found = _maneuvers(plan, s[i], h, speed[i], gap[i])
        weight = 1.0 + sum(_MANEUVER_WEIGHT[m] for m in found)
        if speed[i].max() < 1.0:
            weight *= 0.05
        candidates.append(i)
        weights.append(weight)
        labels.append(found)
    if not candidates:
        return None, frozenset()
    w = np.asarray(weights)
    pick = int(rng.choice(len(candidates), p=w / w.sum()))
    return candidates[pick], frozenset(labels[pick])


def _ar1(rng: np.random.Generator, n: int, steps: int, dims: int, rho: float, sigma: np.ndarray) -> np.ndarray:
    """Stationary AR(1) noise ``[n, steps, dims]`` with per-row std ``sigma`` ``[n]``."""
    eps = rng.standard_normal((steps, n, dims))
    out = np.empty_like(eps)
    out[0] = eps[0]
    scale = math.sqrt(1.0 - rho * rho)
    for t in range(1, steps):
        out[t] = rho * out[t - 1] + scale * eps[t]
    return np.moveaxis(out, 0, 1) * sigma[:, None, None]


def _visibility(rng, cfg: SimConfig, in_range: np.ndarray, keep_full: np.ndarray) -> np.ndarray:
    """``[M, T]`` valid: in range, minus dropouts and late starts / early ends (not for ``keep_full``)."""
    valid = in_range.copy()
    m, steps = valid.shape
    for i in range(m):
        if keep_full[i]:
            valid[i] = True
            continue
        if rng.random() < cfg.dropout_prob:
            for _ in range(int(rng.integers(1, 4))):
                start, length = int(rng.integers(0, steps)), int(rng.integers(1, 9))
                valid[i, start:start + length] = False
        if rng.random() < cfg.partial_prob:
            cut = int(rng.integers(1, steps))
            if rng.random() < 0.5:
                valid[i, :cut] = False
            else:
                valid[i, cut:] = False
    return valid


def _observe(rng, cfg: SimConfig, rm: RoadMap, ag: Agents, st: Stationary, pos, heading, speed, focal: int,
             maneuvers: frozenset[str]) -> SimResult:
    steps = cfg.num_steps
    n, m_static = len(ag.plans), len(st.object_type)
    ego = next(i for i, p in enumerate(ag.plans) if p.is_ego)
    # stationary objects join the moving ones as [M, T] arrays
    all_pos = np.concatenate([pos, np.repeat(st.xy[:, None], steps, 1)]) if m_static else pos
    all_heading = np.concatenate([heading, np.repeat(st.heading[:, None], steps, 1)]) if m_static else heading
    kinds = [KIND_NAMES[p.style.kind] for p in ag.plans] + list(st.object_type)
    m = len(kinds)
    is_ped_or_cyc = np.array([k in ("pedestrian", "cyclist") for k in kinds])
    sigma_pos = rng.uniform(*cfg.pos_noise_m, m)
    sigma_head = rng.uniform(*cfg.heading_noise_rad, m) * np.where(is_ped_or_cyc, 2.0, 1.0)
    obs_pos = all_pos + _ar1(rng, m, steps, 2, cfg.noise_rho, sigma_pos)
    obs_heading = all_heading + _ar1(rng, m, steps, 1, cfg.noise_rho, sigma_head)[..., 0]
    keep_full = np.zeros(m, dtype=bool)
    keep_full[[ego, focal]] = True
    valid = _visibility(rng, cfg, _in_range(all_pos, all_pos[ego], cfg.sensor_range_m), keep_full)
    moving_kind = np.array([i < n and not ag.plans[i].standing for i in range(m)])
    categories = _categories(rng, cfg, valid, all_pos, focal, ego, moving_kind)
    keep = _track_budget(cfg, valid, categories)
    # city frame
    theta = float(rng.uniform(-math.pi, math.pi))
    offset = rng.uniform(*cfg.city_offset_m, 2) * rng.choice([-1.0, 1.0], 2)
    rot = np.array([[math.cos(theta), -math.sin(theta)], [math.sin(theta), math.cos(theta)]])

    def to_city(xy: np.ndarray) -> np.ndarray:
        return xy @ rot.T + offset

    ids = _track_ids(rng, cfg, m, ego)
    city = str(rng.choice(list(cfg.cities)))
    lanes = _lanes(rng, cfg, rm, to_city)
    start_ns = float(rng.integers(315_000_000, 320_000_000)) * 1e9
    if cfg.map_style == "av1":
        scenario_id, map_id = str(int(rng.integers(1, 2**31 - 1))), AV1_MAP_IDS.get(city)
    else:
        scenario_id, map_id = str(uuid.UUID(int=int.from_bytes(rng.bytes(16), "big"), version=4)), int(rng.integers(10_000, 100_000))
    velocity = _measured_velocity(rng, cfg, speed, all_heading, n)  # drawn last: positions keep their stream
    tracks, truth = [], {}
    for i in np.flatnonzero(keep):
        v = valid[i]
        object_type = "vehicle" if cfg.map_style == "av1" else kinds[i]
        tracks.append(Track(
            track_id=ids[i], object_type=object_type, category=categories[i],
            positions=np.where(v[:, None], to_city(obs_pos[i]), 0.0),
            headings=np.where(v, np.mod(obs_heading[i] + theta + math.pi, 2 * math.pi) - math.pi, 0.0),
            velocities=np.where(v[:, None], velocity[i] @ rot.T, 0.0),
            valid=v,
        ))
        truth[ids[i]] = to_city(all_pos[i])
    tracks.sort(key=lambda t: (t.track_id != ids[ego], t.track_id))
    scene = Scene(
        scenario_id=scenario_id, city=city, num_steps=steps, tracks=tuple(tracks), focal_track_id=ids[focal],
        lanes=lanes,
        ped_crossings=tuple(PedestrianCrossing(id=int(lanes[-1].id) + 1 + c, edge1=to_city(x.edge1), edge2=to_city(x.edge2))
                            for c, x in enumerate(rm.crossings)),
        drivable_areas=tuple(DrivableArea(id=int(lanes[-1].id) + 1 + len(rm.crossings) + k, boundary=to_city(poly))
                             for k, poly in enumerate(rm.drivable)),
        timestamps_ns=start_ns + np.arange(steps, dtype=np.float64) * cfg.step_s * 1e9,
        map_id=map_id, source=f"sim:{cfg.name}",
    )
    return SimResult(scene=scene, layout=rm.layout, focal_maneuvers=maneuvers, ego_track_id=ids[ego], true_positions=truth)


def _measured_velocity(rng, cfg: SimConfig, speed: np.ndarray, heading: np.ndarray, moving: int) -> np.ndarray:
    """What a tracker reports per step: the true velocity (speed ``[T, N]`` of the ``moving`` agents
    along their path heading ``[M, T]``; stationary objects 0) plus AR(1) noise; ``[M, T, 2]``.

    Each step's value comes from the simulator's state at that step only, never from positions of
    other steps (a central difference of positions would leak the next step into the last
    observed one)."""
    m, steps = heading.shape
    true_speed = np.zeros((m, steps))
    true_speed[:moving] = speed.T
    true_velocity = true_speed[..., None] * np.stack([np.cos(heading), np.sin(heading)], axis=-1)
    sigma = rng.uniform(*cfg.vel_noise_mps, m)
    return true_velocity + _ar1(rng, m, steps, 2, cfg.vel_noise_rho, sigma)


def _categories(rng, cfg: SimConfig, valid, pos, focal: int, ego: int, moving_kind) -> list[TrackCategory]:
    full = valid.all(1)
    cats = [TrackCategory.UNSCORED_TRACK if f else TrackCategory.TRACK_FRAGMENT for f in full]
    cats[focal] = TrackCategory.FOCAL_TRACK
    last_obs = cfg.num_observed - 1
    dist = np.linalg.norm(pos[:, last_obs] - pos[focal, last_obs], axis=-1)
    eligible = [i for i in np.argsort(dist) if full[i] and moving_kind[i] and i not in (focal, ego) and dist[i] < 40.0]
    count = int(rng.integers(cfg.num_scored[0], cfg.num_scored[1] + 1))
    for i in eligible[:count]:
        cats[i] = TrackCategory.SCORED_TRACK
    return cats


def _track_budget(cfg: SimConfig, valid: np.ndarray, categories: list[TrackCategory]) -> np.ndarray:
    """Tracks kept: at least 2 valid steps; beyond ``max_tracks``, the shortest fragments go first."""
    count = valid.sum(1)
    keep = count >= 2
    order = sorted(np.flatnonzero(keep), key=lambda i: (categories[i] != TrackCategory.TRACK_FRAGMENT, count[i]))
    for i in order[: max(0, int(keep.sum()) - cfg.max_tracks)]:
        keep[i] = False
    return keep


def _track_ids(rng, cfg: SimConfig, m: int, ego: int) -> list[str]:
    numbers = int(rng.integers(1_000, 200_000)) + rng.permutation(m * 3)[:m]
    if cfg.map_style == "av1":
        ids = [f"00000000-0000-0000-0000-{int(k):012d}" for k in numbers]
        ids[ego] = AV1_EGO_ID
    else:
        ids = [str(int(k)) for k in numbers]
        ids[ego] = AV2_EGO_ID
    return ids


def _lanes(rng, cfg: SimConfig, rm: RoadMap, to_city) -> tuple[LaneSegment, ...]:
    """Map lanes in the city frame; centrelines are the 20-point midpoint the AV2 reader rebuilds."""
    base = int(rng.integers(10_000_000, 900_000_000))
    left = to_city(np.stack([l.left for l in rm.lanes]))
    right = to_city(np.stack([l.right for l in rm.lanes]))
    centre = midpoint_line(left, right)
    av1 = cfg.map_style == "av1"
    out = []
    for i, lane in enumerate(rm.lanes):
        out.append(LaneSegment(
            id=base + i, centerline=centre[i],
            left_boundary=None if av1 else left[i], right_boundary=None if av1 else right[i],
            is_intersection=lane.is_intersection, lane_type=lane.lane_type,
            successors=tuple(base + s for s in lane.successors), predecessors=tuple(base + p for p in lane.predecessors),
            left_neighbor=None if lane.left_nb is None else base + lane.left_nb,
            right_neighbor=None if lane.right_nb is None else base + lane.right_nb,
            turn_direction=(lane.turn if lane.turn in ("LEFT", "RIGHT") else "NONE") if av1 else "NONE",
            has_traffic_control=bool(lane.traffic_control) if av1 else False,
        ))
    return tuple(out)


# ---------------------------------------------------------------------------------------------
# Summaries and files


def scene_summary(scene: Scene) -> dict:
    """Counts and focal-track kinematics of one scene (speeds in m/s, accelerations in m/s²).

    Focal speeds come from the velocity column; ``focal_accel_std`` is the std of its speed
    changes per second (observation noise included, as in real data)."""
    focal = scene.focal_track
    dt = 0.1
    if scene.timestamps_ns is not None and len(scene.timestamps_ns) > 1:
        dt = float(np.diff(scene.timestamps_ns).mean()) / 1e9
    speed = np.linalg.norm(focal.velocities, axis=1)
    by_category = {c.name: sum(t.category == c for t in scene.tracks) for c in TrackCategory}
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
        "num_vehicle_lanes": sum(l.lane_type == "VEHICLE" for l in scene.lanes),
        "num_bike_lanes": sum(l.lane_type == "BIKE" for l in scene.lanes),
        "num_intersection_lanes": sum(l.is_intersection for l in scene.lanes),
        "num_ped_crossings": len(scene.ped_crossings),
        "focal_mean_speed": float(speed.mean()),
        "focal_max_speed": float(speed.max()),
        "focal_accel_std": float(np.std(np.diff(speed) / dt)),  # from the velocity column, as AV2 files give it
    }


def translate_scene(scene: Scene, offset: np.ndarray) -> Scene:
    """The same scene moved by ``offset`` ``[2]`` metres (tracks at valid steps, map, everything)."""
    offset = np.asarray(offset, dtype=np.float64)

    def move_track(t: Track) -> Track:
        return replace(t, positions=np.where(t.valid[:, None], t.positions + offset, 0.0))

    def move(xy: Optional[np.ndarray]) -> Optional[np.ndarray]:
        return None if xy is None else xy + offset

    return replace(
        scene,
        tracks=tuple(move_track(t) for t in scene.tracks),
        lanes=tuple(replace(l, centerline=move(l.centerline), left_boundary=move(l.left_boundary),
                            right_boundary=move(l.right_boundary)) for l in scene.lanes),
        ped_crossings=tuple(replace(c, edge1=move(c.edge1), edge2=move(c.edge2)) for c in scene.ped_crossings),
        drivable_areas=tuple(replace(d, boundary=move(d.boundary)) for d in scene.drivable_areas),
    )


def _av1_tile(split: str, index: int) -> np.ndarray:
    """A 1 km tile per scene and a 1000 km band per split, so scenes never share AV1 map lanes."""
    band = {"train": 0, "val": 1, "test": 2}.get(split, 3 + zlib.crc32(split.encode()) % 97)
    return np.array([(index % 1000) * AV1_TILE_M, (band * 1000 + index // 1000) * AV1_TILE_M])


def write_sim_dataset(out_dir, fmt: Literal["av2", "av1"], count: int, seed: int, split: str = "train",
                      config: Optional[SimConfig] = None) -> list[Path]:
    """Generate ``count`` scenes of the stream ``seed`` and write them in a dataset's on-disk format.

    - ``"av2"``: ``<out_dir>/<split>/<id>/scenario_<id>.parquet`` + map JSON
      (``lengthbench.data.av2.write_av2_scene``); scenes keep their own coordinates.
    - ``"av1"``: ``<out_dir>/<split>/data/<id>.csv`` and the shared city maps in
      ``<out_dir>/map_files`` (``lengthbench.data.av1.write_av1_scene``). Because AV1 scenes of a
      city share one map, scene i is first moved onto its own 1 km tile (``translate_scene``);
      the written scene is generate_scene's translated by that tile's offset.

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
        return [Path(write_av1_scene(translate_scene(scene, _av1_tile(split, i)), csv_dir, map_dir))
                for i, scene in enumerate(generate_scenes(count, seed, cfg))]
    raise ValueError(f"write_sim_dataset: fmt must be 'av2' or 'av1', got {fmt!r}")
