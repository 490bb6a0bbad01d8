"""What a generated scene depends on besides its seed: ``SimConfig``, the presets, and the numbers.

A number a user might want to change (a probability, a count, a range of the scene's make-up) is
a ``SimConfig`` field; a number that stands for a fact about roads, vehicles or people is a named
constant here, with the fact beside it. ``SIM_AV2`` / ``SIM_AV1`` are the defaults every sim
dataset uses: changing a default changes every sim cache (their keys digest these files).

Per-agent parameters are drawn once; z ~ Beta(2, 2) is a driver's aggressiveness. Sources: IDM
values from Treiber, Hennecke & Helbing (2000) and Treiber & Kesting, *Traffic Flow Dynamics*
(2013) (T 1-2 s, a 1-2.5 m/s², b 1.5-3 m/s², s0 2 m for city traffic); urban speed limits
25-40 mph; comfortable lateral acceleration in curves 1.8-3.2 m/s² (drivers in the field stay
below ~3-4 m/s²); walking speeds 1.0-1.6 m/s (mean ~1.3 m/s); urban cycling 3.5-6.5 m/s.
The whole table of values, with why, is in ``generate``'s docstring.

Long-range cues (issue 16). Seven behaviours that make a longer history informative are each
behind a boolean ``SimConfig`` switch, named in ``MECHANISMS`` (all on by default);
``SimConfig.without(*names)`` switches some off. Every random number a mechanism needs is drawn
whether it is on or off, so a scene and its ``without`` twin share the layout, the agents, their
styles, the noise and the city frame: only the mechanism's effect (and what follows from it)
differs. Ranges (sources in brackets; orders of magnitude from ``specs/sim_calibration.md``):
turn approach 3-6 s, turning speeds 4-6 m/s right and 5-8 m/s left [naturalistic turning
studies]; preferred speed drifting over 10-30 s by a few % of the limit [free-flow speed spread
~10 %]; speed-keeping swings of 0.1-0.6 m/s every 6-12 s, an acceleration noise of ~0.1-0.6 m/s²
[Herman et al. 1959; Jones & Potts 1962]; car-following reaction lag 0.5-1.5 s [Treiber, Kesting
& Helbing 2006; perception-reaction studies]; preparation 2-5 s before a needed lane change
[lane-change studies: 3-8 s manoeuvres, drivers adjust speed to a gap first]; queue start-up
0.8-1.6 s per car [Bonneson 1992: ~1 s start-up response per queue position]; lifting off the
throttle 6-10 s before a red light or a standing queue, coasting at 0.3-0.6 m/s² (engine braking
and rolling resistance) before braking; irregular slowdowns of drivers looking for an address or
a parking space.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields, replace
from typing import Final, Literal

import numpy as np

__all__ = ["GENERATOR_VERSION", "AV2_CITIES", "AV1_CITIES", "LAYOUTS", "MANEUVERS", "MECHANISMS", "SIM_STEP_S",
           "SimConfig", "SIM_AV2", "SIM_AV1", "SIM_CONFIGS", "get_sim_config", "draw_count", "substreams"]

# The version of what the generator draws. Bump it whenever a scene of a given seed and SimConfig
# changes (tests/test_sim.py's golden digests fail until it is bumped and they are updated): run
# identities and caches hold it, so old records and caches are never reused for new scenes, while
# refactors that keep every scene bit-identical keep every record valid.
# 1: the first generator; 2: velocities are the simulator's state plus AR(1) noise (issue 13);
# 3: long-range cues behind switches (MECHANISMS: turn preparation, speed drift, visible style,
#    reaction lag, early lane-change preparation, queue dynamics, irregular braking instead of
#    periodic brakers), per-stage random streams, shorter lane segments and more bike lanes, more
#    agents and stationary objects, and a tracker-like visibility model (occlusions, far glimpses,
#    a track lost for 0.5 s comes back under a new id) for AV2-like fragment counts (issue 16).
GENERATOR_VERSION: Final = 3

AV2_CITIES: Final = ("austin", "dearborn", "miami", "palo-alto", "pittsburgh", "washington-dc")
AV1_CITIES: Final = ("PIT", "MIA")
LAYOUTS: Final = ("straight", "curved", "four_way", "t_junction")
TURNS: Final = ("LEFT", "STRAIGHT", "RIGHT")  # order of SimConfig.turn_weights
MANEUVERS: Final = ("left", "right", "lane_change", "stop", "slow_down", "follow")
# the long-range cues, each a boolean SimConfig field (see the module docstring and generate's table)
MECHANISMS: Final[tuple[str, ...]] = ("turn_preparation", "speed_drift", "style_visible", "reaction_lag",
                                      "early_lane_change", "queue_dynamics", "irregular_braking")
SIM_STEP_S: Final = 0.2  # integration step; 10 Hz output is sampled exactly from the ballistic update

# --- the datasets' conventions (ids, timestamps, maps) -----------------------------------------
AV1_MAP_IDS: Final = {"PIT": 10314, "MIA": 10316}  # the official city vector maps
AV1_EGO_ID: Final = "00000000-0000-0000-0000-000000000000"  # AV1's track id of the AV
AV2_EGO_ID: Final = "AV"  # AV2's track id of the ego vehicle
AV1_TILE_M: Final = 1000.0  # AV1 files share one city map: each written scene gets its own tile
# AV1 sequence ids are positive integers. Drawn at random, they repeat by chance (≈ N² / 2³² of
# N-scene splits: sim-av1's 5,000 val scenes hold one pair); runs are paired through the cache's
# unique sample ids and write_sim_dataset renames a repeat. A wider range (or ids from the scene's
# index) would end the repeats but changes every sim-av1 scene: queued for GENERATOR_VERSION 4.
AV1_SCENARIO_IDS: Final = (1, 2**31 - 1)
AV2_MAP_IDS: Final = (10_000, 100_000)  # AV2 log map ids are 5-digit integers
START_TIME_S: Final = (315_000_000, 320_000_000)  # first timestamp, seconds: the datasets' ~3.16e8 s epoch
TRACK_ID_RANGE: Final = (1_000, 200_000)  # AV2 track ids are integers in the thousands to 100,000s
TRACK_ID_SPREAD: Final = 3  # ids are drawn without repeats from 3x as many numbers as tracks
LANE_ID_RANGE: Final = (10_000_000, 900_000_000)  # AV2 lane segment ids are 8-9 digit integers
CENTERLINE_POINTS: Final = 20  # what the AV2 reader rebuilds (compute_midpoint_line, 20 points)
BOUNDARY_POINTS: Final = 10  # points per lane boundary (uniform in station), like AV2 map files
DEFAULT_STEP_S: Final = 0.1  # 10 Hz, both datasets (scene_summary when a scene has no timestamps)

# --- roads (metres, seconds) ---------------------------------------------------------------------
SPEED_LIMITS_MPS: Final = (11.2, 13.4, 15.6, 17.9)  # 25, 30, 35, 40 mph: urban arterials
SPEED_LIMIT_P: Final = (0.3, 0.35, 0.25, 0.1)
LANE_WIDTH_M: Final = (3.3, 3.8)  # US urban travel lanes 10-12.5 ft
MEDIAN_WIDTH_M: Final = (1.0, 3.0)  # painted or raised urban medians
BIKE_LANE_WIDTH_M: Final = (1.5, 1.9)  # 5-6 ft bike lanes
PARKING_WIDTH_M: Final = 2.4  # an 8 ft parallel-parking strip
LANE_SEGMENT_M: Final = (12.0, 32.0)  # AV2 lane segments: median ~20 m (the sample: 19 m, p90 31 m)
MIN_LAST_SEGMENT_M: Final = 6.0  # no stub segment at a road's end
DRIVABLE_STEP_M: Final = 10.0  # drivable-area polygon points along a road
S_CURVE_PIECES: Final = (0.2, 0.35, 0.45)  # an S-curve: straight, one arc, the opposite arc (of the length)
MAX_ARC_SHARE: Final = 0.7  # a single curve takes at most 70 % of the road ...
MAX_ARC_DEG: Final = 110.0  # ... and turns it by at most 110°
MIDBLOCK_CROSSING_AT: Final = (0.35, 0.65)  # a mid-block crosswalk lies near the middle of the road
MIDBLOCK_GREEN_S: Final = (15.0, 30.0)  # pedestrian-signal phases: cars green, then red
MIDBLOCK_RED_S: Final = (8.0, 15.0)
MIDBLOCK_CYCLE_OFFSET_S: Final = (0.0, 60.0)
ARM_ANGLE_JITTER_DEG: Final = 8.0  # intersection arms are within 8° of square
CORNER_CLEARANCE_M: Final = (3.0, 7.0)  # arms start this far beyond the crossing road's curb
STRAIGHT_TOLERANCE_DEG: Final = 40.0  # a movement within 40° of straight on is STRAIGHT
MAJOR_GREEN_S: Final = (14.0, 28.0)  # protected phases: major road straight + right
LEFT_GREEN_S: Final = (5.0, 10.0)  # protected left turns
MINOR_GREEN_S: Final = (10.0, 22.0)  # minor road straight + right
STEM_GREEN_S: Final = (8.0, 18.0)  # the stem of a T
ALL_RED_S: Final = (2.0, 3.0)  # all-red clearance between phases
CROSSING_WIDTH_M: Final = 3.0  # a zebra crosswalk is ~3 m wide
ARM_CROSSING_STATION_M: Final = 2.0  # crosswalk centre on an arm, metres from the intersection edge
STOP_BACK_M: Final = 5.0  # stop line: metres from the intersection edge (before the crosswalk)
SIDEWALK_OFFSET_M: Final = 2.0  # sidewalk centre beyond the curb

# --- vehicles and drivers (IDM), as (value at z = 0, slope in z) where they vary with z ----------
AGGRESSION_BETA: Final = (2.0, 2.0)  # z ~ Beta(2, 2): most drivers near the middle
DESIRED_SPEED_OF_LIMIT: Final = (0.85, 0.3)  # v0 = limit × (0.85 + 0.3 z): drivers ±15 % of the limit
DESIRED_SPEED_NOISE: Final = 0.03  # × N(1, 0.03) on top
IDM_HEADWAY_S: Final = (1.9, -0.9)  # T 1.0-1.9 s (Treiber: 1-2 s in cities)
IDM_ACCEL_MPS2: Final = (1.0, 1.5)  # a 1.0-2.5 m/s² (cars)
IDM_DECEL_MPS2: Final = (1.5, 1.5)  # b 1.5-3.0 m/s², also the curve-braking rate
IDM_JAM_GAP_M: Final = (2.5, -1.0)  # s0 1.5-2.5 m
CURVE_LAT_ACCEL_MPS2: Final = (1.8, 1.4)  # 1.8-3.2 m/s²: turn speed sqrt(a_lat·R), ~4-6 m/s for R ≈ 10 m
CAR_LENGTH_M: Final = (4.2, 5.2)
BUS_LENGTH_M: Final = (11.0, 13.0)  # a 40 ft city bus
BUS_SPEED_FACTOR: Final = 0.85  # buses keep below the traffic's speed
BUS_ACCEL_MPS2: Final = (0.8, 0.4)
BUS_MAX_LAT_ACCEL_MPS2: Final = 2.0  # standing passengers
MOTORCYCLE_LENGTH_M: Final = (2.0, 2.4)
MOTORCYCLE_ACCEL_FACTOR: Final = 1.3  # motorcycles pull away faster
B_STOP_MPS2: Final = 4.0  # beyond this deceleration a driver runs a just-turned-red light (dilemma zone)
B_MAX_MPS2: Final = 8.0  # physical braking limit (dry asphalt, ~0.8 g)
FREE_RELAX_S: Final = 0.5  # relaxation time towards a lower desired speed (envelope tracking)
FREE_DECEL_FACTOR: Final = 1.2  # ... braking at most 1.2 × b to do so
ENVELOPE_LOOKAHEAD_S: Final = 0.5  # drivers read the curve speed half a second ahead
CURVATURE_FLOOR: Final = 1e-4  # 1/m: straighter than a 10 km radius counts as straight
OBSTACLE_COMMIT_M: Final = 1.0  # a stop line closer than braking distance - 1 m is driven through
OBSTACLE_PAST_M: Final = 0.5  # a stop line 0.5 m behind the front bumper is passed
IDM_MIN_GAP_M: Final = 0.1  # gaps below 10 cm count as 10 cm (IDM's interaction term stays finite)
MOVING_MPS: Final = 0.5  # faster than this, an agent is moving
STANDSTILL_MPS: Final = 0.1  # slower than this, a vehicle stands (and waits its start-up delay to move off)

# --- long-range cues (MECHANISMS), laws (value at z = 0, slope in z) where they vary with style -----------
# turn_preparation: drivers slow down and position in the lane before turning
TURN_PREP_S: Final = (6.0, -3.0)  # slowing starts 3-6 s before the stop line (cautious drivers earlier) ...
TURN_SPEED_RIGHT_MPS: Final = (4.0, 2.0)  # ... at a constant rate to turning speeds of 4-6 m/s right ...
TURN_SPEED_LEFT_MPS: Final = (5.0, 3.0)  # ... 5-8 m/s left
TURN_SPEED_JITTER: Final = 0.15  # z + N(0, 0.15), clipped to [0, 1], sets the turning speed
TURN_OFFSET_M: Final = (0.2, 0.45)  # ... and move 0.2-0.45 m toward the turn side of their lane
# speed_drift: a driver's preferred speed drifts over tens of seconds (Ornstein-Uhlenbeck on v0)
SPEED_DRIFT_TAU_S: Final = (10.0, 30.0)  # time constant 10-30 s ...
SPEED_DRIFT_OF_LIMIT: Final = (0.02, 0.05)  # ... stationary std 2-5 % of the speed limit
# style_visible: speed keeping swings with the driver's style (acceleration noise), a narrow-band
# process: a cos(ωt) + b sin(ωt) with a, b slow unit OU processes (coherence 1.5 periods)
THROTTLE_SWING_MPS: Final = (0.1, 0.5)  # std 0.1-0.6 m/s ...
THROTTLE_PERIOD_S: Final = (12.0, -6.0)  # ... every 6-12 s: acceleration noise ~0.05-0.6 m/s²
THROTTLE_COHERENCE_PERIODS: Final = 1.5
# reaction_lag: followers react to the leader's state of 0.5-1.5 s ago (extrapolated at constant speeds)
REACTION_LAG_S: Final = (1.4, -0.8)  # 0.6-1.4 s (+ jitter): perception-reaction 0.5-1.5 s
REACTION_LAG_JITTER_S: Final = 0.1
EMERGENCY_DECEL_MPS2: Final = 4.0  # a situation that needs more than this is braked for at once (safety net)
# early_lane_change: before a needed lane change, drivers drift toward the target lane and slow to find a gap
LC_PREP_S: Final = (2.0, 5.0)  # 2-5 s before the lateral move ...
LC_PREP_OFFSET_M: Final = (0.2, 0.4)  # ... 0.2-0.4 m toward the target lane ...
LC_PREP_SLOWER: Final = (0.05, 0.15)  # ... and 5-15 % below their desired speed ...
LC_PREP_DECEL_MPS2: Final = 0.6  # ... reached gently
# queue_dynamics: queues discharge one car after another; drivers coast toward red lights and standing queues
STARTUP_DELAY_S: Final = (1.6, -0.8)  # a stopped driver moves off 0.8-1.6 s after the car ahead or the green
STARTUP_CLEAR_M: Final = 4.0  # ... once the car ahead moves or is 4 m beyond the jam distance (no creeping)
COAST_HORIZON_S: Final = (10.0, -4.0)  # with a red light or a standing queue 6-10 s ahead, drivers lift
COAST_DECEL_MPS2: Final = (0.3, 0.6)  # ... off the throttle and coast (0.3-0.6 m/s²) before they brake

# --- routes and lane changes ---------------------------------------------------------------------
PATH_STEP_M: Final = 0.5  # spacing of path points along roads and sidewalks
EXTENSION_STEP_M: Final = 5.0  # straight runs beyond the map need fewer points
PATH_BACK_M: Final = 5.0  # a path starts 5 m behind its agent
ROUTE_BEYOND_MAP_M: Final = 300.0  # vehicles drive on beyond the map (never reach a path end)
CYCLIST_BEYOND_MAP_M: Final = 120.0
CYCLIST_UPSTREAM_M: Final = 20.0  # cyclists may start this far before an entry lane
LC_DURATION_S: Final = (3.5, 6.0)  # lane changes take 3-7 s (peak lateral speed ≈ 1-1.6 m/s) ...
LC_LENGTH_M: Final = (20.0, 70.0)  # ... and 20-70 m of road
LC_END_MARGIN_M: Final = 5.0  # a lane change ends 5 m before the stop line or the road's end
LC_MIN_ROOM_SHARE: Final = 0.7  # a needed lane change goes ahead with room for 70 % of its blend
LC_UNDERWAY_SHARE: Final = 0.3  # ... and may be up to 30 % done at spawn
LC_EARLY_S: Final = 1.0  # a discretionary change starts up to 1 s before ...
LC_LATE_S: Final = 10.0  # ... or 10 s of travel after the earliest point
AFTER_TURN_LC_M: Final = 10.0  # a change after a turn starts 10 m into the exit road at the earliest
LATERAL_BIAS_M: Final = 0.08  # drivers are not on the centreline: bias N(0, 0.08) m ...
LATERAL_BIAS_MAX_M: Final = 0.2  # ... |bias| <= 0.2 m ...
LATERAL_SWAY_M: Final = (0.0, 0.12)  # ... plus a sine of 0-0.12 m ...
SWAY_WAVELENGTH_M: Final = (40.0, 120.0)  # ... with a 40-120 m wavelength
CROSSWALK_STOP_M: Final = 3.0  # vehicles stop 3 m before a crosswalk's centre (1.5 m before its edge)
MIDBLOCK_STOP_M: Final = 3.5  # the stop line of a mid-block signal
CROSSWALK_CLEAR_M: Final = 2.0  # a car within 2 m past a crosswalk still blocks it for walkers
PED_YIELD_GAP_M: Final = 10.0  # walkers wait while a car is < max(10 m, 4 s) away
PED_YIELD_GAP_S: Final = 4.0

# --- cyclists and pedestrians ----------------------------------------------------------------------
CYCLIST_LENGTH_M: Final = 1.8
CYCLIST_SPEED_MPS: Final = (3.5, 3.0)  # urban cycling 3.5-6.5 m/s
CYCLIST_ACCEL_MPS2: Final = (0.8, 0.5)  # 0.8-1.3 m/s²
CYCLIST_DECEL_MPS2: Final = 1.5
CYCLIST_HEADWAY_S: Final = 1.0
CYCLIST_JAM_GAP_M: Final = 1.5
CYCLIST_LAT_ACCEL_MPS2: Final = 2.0
PED_LENGTH_M: Final = 0.6  # body depth plus stride
PED_SPEED_MPS: Final = (1.0, 0.6)  # walking 1.0-1.6 m/s (mean ~1.3 m/s)
PED_ACCEL_MPS2: Final = 1.0
PED_DECEL_MPS2: Final = 1.5
PED_HEADWAY_S: Final = 0.5
PED_JAM_GAP_M: Final = 0.4
PED_LAT_ACCEL_MPS2: Final = 5.0  # walkers turn on the spot
PED_STOP_DECEL_MPS2: Final = 10.0  # walkers stop within a step: they never "run" a red
PED_APPROACH_M: Final = (6.0, 30.0)  # a crossing walk starts 6-30 m before the crosswalk ...
PED_EXIT_M: Final = (20.0, 40.0)  # ... and goes on 20-40 m on the other side
PED_WALK_M: Final = (30.0, 60.0)  # a sidewalk walk
PED_TAIL_M: Final = 40.0  # walks are extended so they never end inside the scenario
PED_SWAY_M: Final = (0.0, 0.1)  # walkers sway up to 10 cm ...
PED_SWAY_WAVELENGTH_M: Final = (8.0, 20.0)  # ... every 8-20 m
PED_CURB_WAIT_M: Final = 0.3  # walkers wait 0.3 m before the curb
PED_START_M: Final = 10.0  # a sidewalk walker starts within the first 10 m of its walk
CORNER_WINDOW: Final = 5  # walkers round corners: a 2 m moving average at PATH_STEP_M spacing

# --- spawning and stationary objects ---------------------------------------------------------------
SPAWN_GAP_M: Final = 6.0  # new agents start at least 6 m (plus half a length) from the others
SPAWN_TRIES_PER_VEHICLE: Final = 4
EGO_ATTEMPTS: Final = 20
QUEUE_STOP_GAP_M: Final = 0.5  # the first queued car stops 0.5 m behind the stop line
QUEUE_SPACING_M: Final = 1.0  # queued cars need 1 m (plus half a length) of free lane
QUEUE_EXTRA_GAP_M: Final = (0.3, 1.5)  # queued cars stand s0 + 0.3-1.5 m apart
PARKED_FROM_M: Final = (12.0, 5.0)  # parked cars keep 12 m from a road's start and 5 m from its end ...
PARKED_CROSSING_GAP_M: Final = 6.0  # ... 6 m from a crosswalk ...
PARKED_CURB_M: Final = 6.5  # ... and need 6.5 m of curb each
PARKED_HEADING_NOISE_RAD: Final = 0.03
STATIC_CURB_M: Final = (0.5, 3.0)  # static objects stand 0.5-3 m beyond the curb

# --- observation and focal selection ---------------------------------------------------------------
VRU_HEADING_NOISE_FACTOR: Final = 2.0  # pedestrians' and cyclists' headings are twice as noisy
CUT_AT_START_P: Final = 0.5  # a cut track starts late or ends early, equally often
MAX_ATTEMPTS: Final = 20  # draws before a seed is declared unusable (never reached in practice)
TURN_MIN_RAD: Final = 0.5  # "left"/"right": > 0.5 rad of the turn inside the scenario
STOP_BELOW_MPS: Final = 0.3  # "stop": below 0.3 m/s ...
STOP_FROM_MPS: Final = 2.0  # ... and above 2 m/s
SLOW_DOWN_MPS: Final = 4.0  # "slow_down": a speed range > 4 m/s
FOLLOW_GAP_M: Final = 30.0  # "follow": a leader within 30 m ...
FOLLOW_SHARE: Final = 0.3  # ... for > 30 % of the steps

_REAL_RANGE_SUFFIXES: Final = ("_m", "_s", "_mps", "_rad", "_frac", "_factor", "_depth")
_INT_RANGES: Final = ("num_vehicles", "num_cyclists", "num_pedestrians", "num_parked", "num_static", "num_scored",
                      "queue_length", "dropouts_per_track", "dropout_steps", "occlusions_per_track", "occlusion_steps",
                      "far_glimpse_steps")


@dataclass(frozen=True)
class SimConfig:
    """Everything a generated scene depends on besides its seed (see ``generate``'s docstring).

    Ranges ``(lo, hi)`` are inclusive for counts and uniform for reals; ``*_prob`` fields are
    probabilities per road, agent or track. The boolean fields named in ``MECHANISMS`` switch the
    long-range cues; ``without(*names)`` is a copy with some of them off."""

    name: str = "av2"
    num_steps: int = 110
    num_observed: int = 50
    step_s: float = 0.1
    cities: tuple[str, ...] = AV2_CITIES
    map_style: Literal["av2", "av1"] = "av2"
    warmup_s: float = 4.0
    layout_weights: tuple[float, float, float, float] = (0.15, 0.1, 0.45, 0.3)  # LAYOUTS order: AV2 mines
    #                                                     interactions, most at or near intersections
    num_vehicles: tuple[int, int] = (8, 20)
    num_cyclists: tuple[int, int] = (0, 2)
    num_pedestrians: tuple[int, int] = (2, 10)
    num_parked: tuple[int, int] = (3, 12)
    num_static: tuple[int, int] = (1, 8)
    num_scored: tuple[int, int] = (1, 4)
    max_tracks: int = 64
    sensor_range_m: float = 80.0
    upstream_m: float = 80.0  # vehicles may start this far before an entry lane (they drive in)
    mandatory_lc_prob: float = 0.7
    discretionary_lc_prob: float = 0.25
    queue_prob: float = 0.6
    ped_cross_prob: float = 0.5
    ped_standing_prob: float = 0.2
    pos_noise_m: tuple[float, float] = (0.01, 0.03)
    heading_noise_rad: tuple[float, float] = (0.01, 0.02)
    noise_rho: float = 0.8
    vel_noise_mps: tuple[float, float] = (0.1, 0.3)
    vel_noise_rho: float = 0.9
    dropout_prob: float = 0.2  # short misses the tracker bridges (holes in a track) ...
    partial_prob: float = 0.35  # a track starts late or ends early (entering / leaving the sensor's view)
    occlusion_prob: float = 0.35  # a moving agent is hidden behind others for a while ...
    stationary_occlusion_prob: float = 0.7  # ... a parked car or static object more often ...
    far_range_m: float = 125.0  # beyond sensor_range_m and up to this, agents are seen only in glimpses
    far_glimpse_gap_s: float = 2.0  # mean time between far glimpses (exponential)
    split_gap_steps: int = 5  # a track lost for 5 steps (0.5 s) or more comes back under a new id
    min_track_steps: int = 8  # the tracker confirms a track after 8 detections (shorter glimpses are dropped)
    city_offset_m: tuple[float, float] = (1000.0, 8000.0)
    # road layouts
    lanes_per_direction_p: tuple[float, float, float] = (0.35, 0.5, 0.15)  # 1, 2, 3 lanes
    symmetric_lanes_prob: float = 0.85  # a corridor has as many lanes each way (else one fewer back)
    median_prob: float = 0.2
    parking_prob: float = 0.4  # a road with parking strips
    corridor_length_m: tuple[float, float] = (170.0, 280.0)
    corridor_bike_prob: float = 0.5
    curve_radius_m: tuple[float, float] = (60.0, 250.0)
    s_curve_prob: float = 0.4  # a curved corridor is an S (else one arc)
    midblock_crossing_prob: float = 0.6
    midblock_signal_prob: float = 0.5
    intersection_bike_prob: float = 0.5
    arm_length_m: tuple[float, float] = (55.0, 110.0)
    arm_crossing_prob: float = 0.85
    # traffic
    bus_prob: float = 0.05
    motorcycle_prob: float = 0.02
    slow_leader_prob: float = 0.08  # cautious / heavy vehicles others queue behind ...
    slow_leader_factor: tuple[float, float] = (0.55, 0.75)  # ... at this share of their desired speed
    turn_weights: tuple[float, float, float] = (0.25, 0.5, 0.25)  # TURNS order, over the turns a lane allows
    approach_lc_prob: float = 0.6  # a discretionary change is planned before the turn (else after it)
    ego_approach_m: tuple[float, float] = (15.0, 80.0)  # the ego starts this far before the intersection
    ego_corridor_m: tuple[float, float] = (30.0, 110.0)  # ... or before a corridor's middle
    queue_length: tuple[int, int] = (1, 4)  # cars already stopped per queued approach lane
    slowdown_prob: float = 0.25  # drivers who slow down irregularly (looking for an address or parking, distracted) ...
    slowdown_every_s: tuple[float, float] = (6.0, 20.0)  # ... at Poisson times, on average every 6-20 s ...
    slowdown_depth: tuple[float, float] = (0.4, 0.85)  # ... to 40-85 % of their desired speed ...
    slowdown_duration_s: tuple[float, float] = (1.0, 4.0)  # ... for 1-4 s (plus 1 s in, 1.5 s out)
    ped_pause_prob: float = 0.5
    ped_pause_s: tuple[float, float] = (1.0, 5.0)
    ped_pause_every_s: float = 12.0  # mean time between pauses (exponential)
    initial_speed_frac: tuple[float, float] = (0.7, 1.0)  # of the curve-limited desired speed at warm-up
    riderless_bicycle_prob: float = 0.3  # a static object is a parked bicycle
    # observation and focal selection
    dropouts_per_track: tuple[int, int] = (1, 2)
    dropout_steps: tuple[int, int] = (1, 4)
    occlusions_per_track: tuple[int, int] = (1, 3)
    occlusion_steps: tuple[int, int] = (8, 40)
    far_glimpse_steps: tuple[int, int] = (6, 35)
    scored_radius_m: float = 40.0
    focal_weights: tuple[tuple[str, float], ...] = (("left", 5.0), ("right", 5.0), ("lane_change", 5.0),
                                                    ("stop", 1.5), ("slow_down", 1.0), ("follow", 0.5))
    focal_idle_speed_mps: float = 1.0  # a candidate never faster than this ...
    focal_idle_weight: float = 0.05  # ... has its weight multiplied by this
    # long-range cues (MECHANISMS): each switch turns one real-world behaviour on (see generate's table)
    turn_preparation: bool = True  # slow down and move toward the turn side 3-6 s before a turn
    speed_drift: bool = True  # preferred speed drifts (OU, 10-30 s, 2-5 % of the limit)
    style_visible: bool = True  # speed-keeping swings that grow with aggressiveness (acceleration noise)
    reaction_lag: bool = True  # car following reacts to the leader's state 0.6-1.4 s ago
    early_lane_change: bool = True  # drift and slow 2-5 s before a needed lane change
    queue_dynamics: bool = True  # start-up delays in queues; coasting toward red lights and standing queues
    irregular_braking: bool = True  # Poisson-timed slowdowns of some drivers (no braking cue when off)

    def __post_init__(self) -> None:
        where = f"SimConfig {self.name!r}"
        if not 0 < self.num_observed < self.num_steps:
            raise ValueError(f"{where}: need 0 < num_observed < num_steps, got "
                             f"{self.num_observed} and {self.num_steps}")
        if self.map_style not in ("av2", "av1"):
            raise ValueError(f"{where}: map_style must be 'av2' or 'av1', got {self.map_style!r}")
        _check_weights(where, "layout_weights", self.layout_weights, LAYOUTS)
        _check_weights(where, "lanes_per_direction_p", self.lanes_per_direction_p, (1, 2, 3))
        _check_weights(where, "turn_weights", self.turn_weights, TURNS)
        for key in _INT_RANGES:
            lo, hi = getattr(self, key)
            if not 0 <= lo <= hi:
                raise ValueError(f"{where}: {key} must be (lo, hi) with 0 <= lo <= hi, got {(lo, hi)}")
        for spec in fields(self):
            value = getattr(self, spec.name)
            if spec.name.endswith("_prob") and not 0.0 <= value <= 1.0:
                raise ValueError(f"{where}: {spec.name} is a probability, got {value!r}")
            is_range = spec.name.endswith(_REAL_RANGE_SUFFIXES) and isinstance(value, tuple)
            if is_range and not value[0] <= value[1]:
                raise ValueError(f"{where}: {spec.name} must be (lo, hi) with lo <= hi, got {value}")
        if self.num_vehicles[0] < 2:
            raise ValueError(f"{where}: num_vehicles must allow a focal vehicle besides the ego (lo >= 2)")
        if self.bus_prob + self.motorcycle_prob > 1.0:
            raise ValueError(f"{where}: bus_prob + motorcycle_prob must be at most 1")
        unknown = sorted({label for label, _ in self.focal_weights} - set(MANEUVERS))
        if unknown:
            raise ValueError(f"{where}: focal_weights name unknown maneuvers {unknown}; choose from {MANEUVERS}")
        if not self.cities:
            raise ValueError(f"{where}: cities must not be empty")
        if self.far_range_m < self.sensor_range_m:
            raise ValueError(f"{where}: far_range_m must be at least sensor_range_m")
        if self.split_gap_steps < 1 or self.min_track_steps < 2:
            raise ValueError(f"{where}: need split_gap_steps >= 1 and min_track_steps >= 2")
        for name in MECHANISMS:
            if not isinstance(getattr(self, name), bool):
                raise ValueError(f"{where}: {name} is a switch (True / False), got {getattr(self, name)!r}")

    def without(self, *names: str) -> SimConfig:
        """A copy with the mechanisms ``names`` (from ``MECHANISMS``) switched off, everything else kept
        (the name too: the scene stream of a seed stays aligned, see the module docstring)."""
        unknown = [name for name in names if name not in MECHANISMS]
        if unknown:
            raise ValueError(f"SimConfig.without: unknown mechanism {unknown[0]!r}; "
                             f"choose from {', '.join(MECHANISMS)}")
        return replace(self, **dict.fromkeys(names, False))

    def sim_times(self) -> np.ndarray:
        """Simulation times (s): every ``SIM_STEP_S`` from ``-warmup_s`` until the last scenario step."""
        end = (self.num_steps - 1) * self.step_s
        count = int(math.ceil((end + self.warmup_s) / SIM_STEP_S - 1e-9)) + 1
        return -self.warmup_s + np.arange(count) * SIM_STEP_S

    def times(self) -> np.ndarray:
        """Scenario times ``[T]`` (s), step 0 at 0."""
        return np.arange(self.num_steps) * self.step_s


def substreams(rng: np.random.Generator, count: int) -> list[np.random.Generator]:
    """``count`` independent generators seeded from ``rng``'s next draw (one draw, whatever each
    stream then consumes: a stage's draws do not shift the next stage's)."""
    return [np.random.default_rng(np.random.SeedSequence(seed)) for seed in rng.integers(0, 2**63, count).tolist()]


def draw_count(rng: np.random.Generator, bounds: tuple[int, int]) -> int:
    """A count drawn uniformly from a ``SimConfig`` count range ``(lo, hi)``, both ends included."""
    return int(rng.integers(bounds[0], bounds[1] + 1))


def _check_weights(where: str, key: str, weights: tuple, names: tuple) -> None:
    if len(weights) != len(names) or min(weights) < 0 or sum(weights) <= 0:
        raise ValueError(f"{where}: {key} needs {len(names)} non-negative weights for {names}, got {weights}")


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
