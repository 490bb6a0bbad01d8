"""Dataset statistics, side by side with the real AV2 sample (to calibrate the generator).

``dataset_stats`` reads (or generates) scenes of a split and tabulates counts, speed and
acceleration percentiles (all vehicles, focal agents), track lengths, agents and lanes per scene
and object types. When the real AV2 sample is found (``reference_av2_sample``, else
``$LENGTHBENCH_AV2_SAMPLE``, else ``../shared/data/av2-sample`` beside the repository) its column
is printed next to the dataset's.
"""

from __future__ import annotations

import os
from collections import Counter
from pathlib import Path
from typing import Final, Iterable, Optional, Sequence

import numpy as np
from tabulate import tabulate

from lengthbench.data import datasets as _datasets
from lengthbench.data.datasets import get_dataset
from lengthbench.data.scene import OBJECT_TYPES, Scene, TrackCategory

__all__ = ["DEFAULT_STATS_SIZE", "SAMPLE_ENV", "scene_stats", "dataset_stats", "find_av2_sample", "read_av2_sample"]

DEFAULT_STATS_SIZE: Final = 200
SAMPLE_ENV: Final = "LENGTHBENCH_AV2_SAMPLE"
_PERCENTILES: Final = (5, 50, 95)
_HZ: Final = 10.0


def find_av2_sample(path: Optional[os.PathLike | str] = None) -> Optional[Path]:
    """The real AV2 sample folder: ``path``, ``$LENGTHBENCH_AV2_SAMPLE`` or ``../shared/data/av2-sample``."""
    if path not in (None, ""):
        return Path(path).expanduser()
    env = os.environ.get(SAMPLE_ENV, "")
    if env:
        return Path(env).expanduser()
    default = Path(__file__).resolve().parents[3] / "shared" / "data" / "av2-sample"
    return default if default.is_dir() else None


def read_av2_sample(root: Path) -> list[Scene]:
    """Every scenario under ``root/<split>/<id>/`` of the real sample."""
    from lengthbench.data.av2 import read_av2_scene, scenario_files

    dirs = sorted(p for p in root.glob("*/*") if p.is_dir() and scenario_files(p)[0].is_file())
    return [read_av2_scene(d) for d in dirs]


def _speeds_and_accels(scenes: Iterable[Scene], focal_only: bool, object_type: Optional[str]):
    """Speeds ``|v|`` at valid steps and speed changes per second between consecutive valid steps."""
    speeds, accels = [], []
    for scene in scenes:
        for track in scene.tracks:
            if focal_only and track.category != TrackCategory.FOCAL_TRACK:
                continue
            if object_type is not None and track.object_type != object_type:
                continue
            speed = np.linalg.norm(track.velocities, axis=1)
            speeds.append(speed[track.valid])
            both = track.valid[1:] & track.valid[:-1]
            accels.append((np.diff(speed) * _HZ)[both])
    cat = lambda parts: np.concatenate(parts) if parts else np.zeros(0)  # noqa: E731
    return cat(speeds), cat(accels)


def _pct(values: np.ndarray, digits: int = 1) -> str:
    if values.size == 0:
        return "–"
    points = np.percentile(values, _PERCENTILES)
    return " / ".join(f"{p:.{digits}f}" for p in points) + f" (max {values.max():.{digits}f})"


def _mean_range(values: Sequence[float]) -> str:
    if not len(values):
        return "–"
    array = np.asarray(values, dtype=float)
    return f"{array.mean():.1f} (min {array.min():.0f}, max {array.max():.0f})"


def scene_stats(scenes: Sequence[Scene]) -> dict[str, str]:
    """One column of the table: statistic name → formatted value."""
    tracks = [t for s in scenes for t in s.tracks]
    vehicle_speed, vehicle_accel = _speeds_and_accels(scenes, False, "vehicle")
    focal_speed, focal_accel = _speeds_and_accels(scenes, True, None)
    lengths = np.array([int(t.valid.sum()) for t in tracks]) if tracks else np.zeros(0)
    full = np.mean([t.valid.all() for t in tracks]) if tracks else 0.0
    types = Counter(t.object_type for t in tracks)
    categories = Counter(TrackCategory(t.category).name for t in tracks)
    p = "/".join(f"p{q}" for q in _PERCENTILES)
    row = {
        "scenes": str(len(scenes)),
        "steps per scene": ", ".join(sorted({str(s.num_steps) for s in scenes})) or "–",
        "tracks": str(len(tracks)),
        "tracks per scene": _mean_range([len(s.tracks) for s in scenes]),
        "lanes per scene": _mean_range([len(s.lanes) for s in scenes]),
        "crossings per scene": _mean_range([len(s.ped_crossings) for s in scenes]),
        f"vehicle speed m/s {p}": _pct(vehicle_speed),
        f"vehicle accel m/s² {p}": _pct(vehicle_accel),
        f"focal speed m/s {p}": _pct(focal_speed),
        f"focal accel m/s² {p}": _pct(focal_accel),
        "focal accel std m/s²": f"{focal_accel.std():.2f}" if focal_accel.size else "–",
        f"track length steps {p}": _pct(lengths, 0),
        "tracks covering every step": f"{100 * full:.0f}%",
    }
    total = max(1, len(tracks))
    for name in ("FOCAL_TRACK", "SCORED_TRACK", "UNSCORED_TRACK", "TRACK_FRAGMENT"):
        row[f"category {name.lower()}"] = f"{100 * categories.get(name, 0) / total:.0f}%"
    for name in OBJECT_TYPES:
        if types.get(name):
            row[f"type {name}"] = f"{100 * types[name] / total:.0f}%"
    return row


def _dataset_scenes(dataset: str, split: str, data_root, size: Optional[int]) -> list[Scene]:
    spec = get_dataset(dataset)
    sources = spec.sources(split, data_root, size)
    if size is None:
        sources = sources[:DEFAULT_STATS_SIZE]
    return [_datasets.load_source(source) for source in sources]


def dataset_stats(dataset: str, split: str = "val", data_root: Optional[os.PathLike | str] = None,
                  size: Optional[int] = None, reference_av2_sample: Optional[os.PathLike | str | bool] = None) -> str:
    """A table of a split's statistics, beside the real AV2 sample when it is found.

    Args:
        dataset: registered name (``sim-av2``, ``av2``, ...).
        split: split name.
        data_root: real datasets: the root.
        size: scenes to read (default: the first ``DEFAULT_STATS_SIZE``).
        reference_av2_sample: the sample folder; None looks it up (see ``find_av2_sample``);
            False leaves the reference column out.
    Returns:
        the table as text (``tabulate``'s "github" format).
    """
    columns = {f"{dataset}/{split}": scene_stats(_dataset_scenes(dataset, split, data_root, size))}
    if reference_av2_sample is not False:
        root = find_av2_sample(None if reference_av2_sample is True else reference_av2_sample)
        if root is not None and root.is_dir():
            columns[f"real AV2 sample ({root.name})"] = scene_stats(read_av2_sample(root))
    names = list(dict.fromkeys(k for column in columns.values() for k in column))
    rows = [[name] + [column.get(name, "–") for column in columns.values()] for name in names]
    return tabulate(rows, headers=["statistic", *columns], tablefmt="github")
