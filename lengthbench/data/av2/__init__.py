"""Argoverse 2 motion forecasting (a package): read scenario folders into ``Scene`` and write them back.

Layout (the dataset's own)::

    <root>/<split>/<scenario_id>/scenario_<scenario_id>.parquet
    <root>/<split>/<scenario_id>/log_map_archive_<scenario_id>.json

Choices:

- Reading goes through the av2 API (``load_argoverse_scenario_parquet``,
  ``ArgoverseStaticMap.from_json``), so we read exactly what every AV2 pipeline reads.
- **Lane centerlines** are ``compute_midpoint_line(left_xy, right_xy, 20)``: the midpoint of the
  two boundaries resampled to ``AV2_CENTERLINE_POINTS`` = 20 points, in xy. This is what DeMo and
  Forecast-MAE feed their lane encoders (the map's own ``get_lane_segment_centerline`` is the same
  midpoint with 10 points in 3-D). The JSON's ``centerline`` field is ignored on reading (av2
  drops it too) but written by ``write_av2_scene`` because QCNet reads it. A written scene reads
  back identically only if its centerlines are that midpoint: build them with ``av2_centerline``.
- Drivable areas come back unclosed (av2's ``from_dict`` appends the first vertex; we drop it).
- ``timestamps_ns`` is av2's float64 ``linspace(start, end, num)``, so written timestamps must be
  evenly spaced to read back unchanged.
- The writer has no source of z, lane mark types or slice ids: it writes z = 0, mark type
  ``"UNKNOWN"`` and no ``slice_id`` column.
- Every problem with a file becomes ``DataError(path, reason)``; paths and split names the user
  gave become ``UserError``. Only specific exceptions are caught.

Modules: ``reader`` (listing, reading, ``av2_centerline``), ``writer`` (``write_av2_scene``).
"""

from lengthbench.data.av2.reader import (
    AV2_CENTERLINE_POINTS,
    AV2_DOWNLOAD_URL,
    AV2_NUM_OBSERVED,
    AV2_NUM_STEPS,
    AV2_ROOT_ENV,
    AV2_STEP_NS,
    av2_centerline,
    list_av2_scenarios,
    read_av2_scene,
    scenario_files,
)
from lengthbench.data.av2.writer import write_av2_scene

__all__ = [
    "AV2_NUM_STEPS",
    "AV2_NUM_OBSERVED",
    "AV2_STEP_NS",
    "AV2_CENTERLINE_POINTS",
    "AV2_ROOT_ENV",
    "AV2_DOWNLOAD_URL",
    "scenario_files",
    "list_av2_scenarios",
    "read_av2_scene",
    "write_av2_scene",
    "av2_centerline",
]
