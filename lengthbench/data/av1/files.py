"""The AV1 files: dataset constants, the folder layout, listing sequences, finding city maps.

Layout (the dataset's own, as HiVT reads it)::

    <root>/<split>/data/<seq_id>.csv                 # train / val / test_obs
    <root>/map_files/pruned_argoverse_<CITY>_<ID>_vector_map.xml   # PIT 10314, MIA 10316
"""

from __future__ import annotations

import os
import re
from pathlib import Path
from typing import Final, Optional

from lengthbench.core.errors import DataError, UserError
from lengthbench.data.roots import resolve_root, split_folder

__all__ = ["AV1_NUM_STEPS", "AV1_COLUMNS", "AV1_CITY_MAP_IDS", "AV1_AV_TRACK_ID", "AV1_ROOT_ENV", "AV1_DOWNLOAD_URL",
           "LANE_MARGIN_M", "DEFAULT_STEP_S", "MAP_NAME", "list_av1_sequences", "default_av1_map_dir", "av1_map_path"]


AV1_NUM_STEPS: Final = 50
AV1_COLUMNS: Final = ("TIMESTAMP", "TRACK_ID", "OBJECT_TYPE", "X", "Y", "CITY_NAME")
AV1_CITY_MAP_IDS: Final = {"PIT": 10314, "MIA": 10316}
AV1_AV_TRACK_ID: Final = "00000000-0000-0000-0000-000000000000"
AV1_ROOT_ENV: Final = "LENGTHBENCH_AV1_ROOT"
AV1_DOWNLOAD_URL: Final = "https://www.argoverse.org/av1.html"
LANE_MARGIN_M: Final = 150.0
DEFAULT_STEP_S: Final = 0.1  # used by the writer when a scene has no timestamps
MAP_NAME: Final = re.compile(r"^pruned_argoverse_(?P<city>[A-Za-z]+)_(?P<id>\d+)_vector_map\.xml$")


def list_av1_sequences(root: Optional[os.PathLike | str], split: str) -> list[Path]:
    """The CSVs of one split, ``<root>/<split>/data/*.csv``, in numeric order of their names.

    Args:
        root: the AV1 forecasting root; ``None`` reads ``$LENGTHBENCH_AV1_ROOT``.
        split: ``train``, ``val``, ``test_obs`` or any folder holding ``data/``.

    Raises:
        UserError: the root or split does not exist, or the split holds no CSV.
    """
    base = resolve_root(root, AV1_ROOT_ENV, AV1_DOWNLOAD_URL, "Argoverse 1")
    data_dir = split_folder(base, split, lambda p: (p / "data").is_dir()) / "data"
    def numeric_first(path: Path) -> tuple:
        return (not path.stem.isdigit(), int(path.stem) if path.stem.isdigit() else 0, path.stem)

    csvs = sorted(data_dir.glob("*.csv"), key=numeric_first)
    if not csvs:
        raise UserError(f"split {split!r} at {data_dir} holds no .csv sequences")
    return csvs


def default_av1_map_dir(root: Optional[os.PathLike | str]) -> Path:
    """``<root>/map_files`` (where ``hd_maps.tar.gz`` unpacks); UserError if it is missing."""
    base = resolve_root(root, AV1_ROOT_ENV, AV1_DOWNLOAD_URL, "Argoverse 1")
    map_dir = base / "map_files"
    if not map_dir.is_dir():
        raise UserError(
            f"AV1 map folder {map_dir} does not exist: unpack hd_maps.tar.gz from {AV1_DOWNLOAD_URL} "
            "there or pass the map folder explicitly"
        )
    return map_dir


def av1_map_path(map_dir: os.PathLike | str, city: str) -> Path:
    """The city's vector-map XML in ``map_dir`` (the one present, else the canonical name)."""
    map_dir = Path(map_dir)
    present = sorted(map_dir.glob(f"pruned_argoverse_{city}_*_vector_map.xml"))
    present = [p for p in present if (m := MAP_NAME.match(p.name)) and m["city"] == city]
    if len(present) > 1:
        raise DataError(map_dir, f"several vector maps for city {city}: {[p.name for p in present]}; keep one")
    if present:
        return present[0]
    return map_dir / f"pruned_argoverse_{city}_{AV1_CITY_MAP_IDS.get(city, 0)}_vector_map.xml"

