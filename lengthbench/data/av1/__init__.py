"""Argoverse 1 motion forecasting (a package): CSV sequences + vector-map XML → ``Scene``, and back.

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
  Unknown cities get the fake map id ``0``. All files are written atomically (``lengthbench.core.io``).

Modules: ``files`` (constants, layout, listing), ``reader`` (CSV → Scene, ``derive_kinematics``),
``vector_map`` (parse, cache and merge city maps), ``writer`` (Scene → CSV).
"""

from lengthbench.data.av1.files import (
    AV1_AV_TRACK_ID,
    AV1_CITY_MAP_IDS,
    AV1_COLUMNS,
    AV1_DOWNLOAD_URL,
    AV1_NUM_STEPS,
    AV1_ROOT_ENV,
    LANE_MARGIN_M,
    av1_map_path,
    default_av1_map_dir,
    list_av1_sequences,
)
from lengthbench.data.av1.reader import av1_ego_track_id, derive_kinematics, read_av1_scene
from lengthbench.data.av1.vector_map import Av1CityMap, read_av1_map, write_av1_lane_groups, write_av1_map
from lengthbench.data.av1.writer import write_av1_scene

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
