"""The built-in datasets: ``av2``, ``av1`` (real files) and ``sim-av2``, ``sim-av1`` (procedural).

Each is a frozen ``DatasetSpec`` registered under its name in ``lengthbench.core.registry.DATASETS``.
A spec turns ``(split, data_root, size)`` into a list of picklable ``Source`` descriptors, and the
top-level ``load_source(source) -> Scene`` reads (real) or generates (sim) one of them, so a
process pool can run it without the spec or the registry.

Choices:

- Real roots come from ``--data-root`` or the spec's environment variable
  (``LENGTHBENCH_AV2_ROOT``, ``LENGTHBENCH_AV1_ROOT``); a missing or empty root is one
  ``UserError`` saying where to download the data and how to point at it.
- AV1 split ``test`` reads the dataset's ``test_obs`` folder (20 observed steps, no future).
  AV1 maps are read from ``<root>/map_files``; lanes are kept up to ``radius·√2 + 20 m`` from the
  focal track's bounding box, so every lane that can reach the ±radius feature box is read.
- Sim splits use fixed seeds; scene ``i`` of a split is ``sim.generate_scene(sim.scene_seed(seed, i))``
  (the i-th scene of ``sim.generate_scenes``), so a smaller ``size`` is a prefix of the default
  one and any scene can be made on its own. Sim cache keys include a digest of the generator's
  source files, so a changed generator never reuses old scenes.
- ``size`` keeps the first ``size`` sources (real: in the reader's sorted order).
"""

from __future__ import annotations

import hashlib
import math
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Final, Literal, Optional

from lengthbench.core.errors import UserError
from lengthbench.core.protocol import AV1, AV2, MIN_DERIVED_OBS_LEN, TruncationProtocol
from lengthbench.core.registry import register_dataset
from lengthbench.data.features import FeatureConfig
from lengthbench.data.scene import Scene

__all__ = [
    "DatasetSpec",
    "Source",
    "load_source",
    "scene_seed",
    "get_dataset",
    "AV2_SPEC",
    "AV1_SPEC",
    "SIM_AV2_SPEC",
    "SIM_AV1_SPEC",
]

DatasetKind = Literal["real", "sim"]
SPLITS: Final = ("train", "val", "test")
_AV1_SPLIT_FOLDERS: Final = {"test": "test_obs"}
_AV1_LANE_EXTRA_M: Final = 20.0


@dataclass(frozen=True)
class Source:
    """One scene to read or generate; picklable and self-contained (no registry needed).

    Attributes:
        reader: ``"av2"`` | ``"av1"`` | ``"sim-av2"`` | ``"sim-av1"`` — how ``load_source`` makes it.
        name: stable name for manifests and messages (real: path relative to the root; sim:
            ``"<dataset>/<split>/<index>"``).
        path: real: the scenario folder (AV2) or CSV (AV1).
        map_dir: AV1: the folder holding the city vector maps.
        lane_margin_m: AV1: lanes are read within this margin of the focal track's bounding box.
        expected_steps: steps the focal track must have (None: any, for test splits without futures).
        seed, index: sim: the split seed and the scene's index in the split.
    """

    reader: str
    name: str
    path: str = ""
    map_dir: str = ""
    lane_margin_m: float = 0.0
    expected_steps: Optional[int] = None
    seed: int = 0
    index: int = 0


def scene_seed(split_seed: int, index: int) -> int:
    """The generator seed of scene ``index`` of a sim split: ``sim.scene_seed``, so scene i of a
    split equals the i-th scene of ``sim.generate_scenes(count, split_seed, config)``."""
    from lengthbench.data.sim import scene_seed as sim_scene_seed

    return sim_scene_seed(split_seed, index)


def load_source(source: Source) -> Scene:
    """Read or generate the Scene of one source (top-level so a process pool can call it).

    Raises:
        DataError: a real file is missing, corrupt or incomplete.
    """
    if source.reader.startswith("sim-"):
        from lengthbench.data.sim import generate_scene, get_sim_config

        config = get_sim_config(source.reader.removeprefix("sim-"))
        return generate_scene(scene_seed(source.seed, source.index), config)
    if source.reader == "av2":
        from lengthbench.data.av2 import read_av2_scene

        return read_av2_scene(source.path, expected_steps=source.expected_steps)
    if source.reader == "av1":
        from lengthbench.data.av1 import read_av1_scene

        return read_av1_scene(source.path, source.map_dir, radius_m=source.lane_margin_m,
                              expected_steps=source.expected_steps)
    raise ValueError(f"unknown source reader {source.reader!r}")


def _sim_generator_version() -> str:
    """What identifies the generator's output: its ``GENERATOR_VERSION`` (bumped whenever a scene
    changes, enforced by the golden test) and a digest of the split's ``SimConfig`` values."""
    import dataclasses
    import json

    from lengthbench.data.sim import GENERATOR_VERSION, SIM_CONFIGS

    configs = json.dumps({k: dataclasses.asdict(v) for k, v in sorted(SIM_CONFIGS.items())}, sort_keys=True,
                         default=str)
    return f"v{GENERATOR_VERSION}-{hashlib.sha256(configs.encode()).hexdigest()[:12]}"


@dataclass(frozen=True)
class DatasetSpec:
    """A dataset the harness knows by name.

    Attributes:
        name: registry name (``av2``, ``sim-av2``, ...).
        protocol: its truncation protocol (timing and evaluated lengths).
        kind: ``"real"`` (files under a root) or ``"sim"`` (generated in memory).
        description: one line for ``lengthbench list`` and stats.
        root_env: real: environment variable naming the root.
        download: real: where to get the data.
        layout: real: how the root must look (shown in errors).
        splits: split names.
        sizes: sim: default scenes per split, ``((split, count), ...)``.
        seeds: sim: fixed seed per split, ``((split, seed), ...)``.
        feature_config: default Scene → Sample settings (slot counts suited to the data).
        min_obs_len: the shortest observation length whose inputs use visible steps only (AV1
            derives headings from two positions, so 2; see ``lengthbench.core.protocol``).
    """

    name: str
    protocol: TruncationProtocol
    kind: DatasetKind
    description: str
    root_env: Optional[str] = None
    download: str = ""
    layout: str = ""
    splits: tuple[str, ...] = SPLITS
    sizes: tuple[tuple[str, int], ...] = ()
    seeds: tuple[tuple[str, int], ...] = ()
    feature_config: FeatureConfig = field(default_factory=FeatureConfig)
    min_obs_len: int = 1

    def __post_init__(self) -> None:
        if self.kind not in ("real", "sim"):
            raise ValueError(f"dataset {self.name}: kind must be 'real' or 'sim', got {self.kind!r}")
        if self.kind == "sim" and {s for s, _ in self.sizes} != set(self.splits):
            raise ValueError(f"dataset {self.name}: give a default size for every split {self.splits}")
        if self.kind == "sim" and {s for s, _ in self.seeds} != set(self.splits):
            raise ValueError(f"dataset {self.name}: give a seed for every split {self.splits}")
        if self.kind == "real" and not self.root_env:
            raise ValueError(f"dataset {self.name}: a real dataset needs root_env")

    # -- splits and roots ------------------------------------------------------------------

    def check_split(self, split: str) -> str:
        if split not in self.splits:
            raise UserError(f"dataset {self.name} has no split {split!r}; choose one of {', '.join(self.splits)}")
        return split

    def default_size(self, split: str) -> Optional[int]:
        """Sim: the default number of scenes of ``split``; real: None (the whole split)."""
        self.check_split(split)
        return dict(self.sizes).get(split)

    def seed(self, split: str) -> int:
        self.check_split(split)
        if self.kind != "sim":
            raise ValueError(f"dataset {self.name} is real and has no seeds")
        return dict(self.seeds)[split]

    def resolve_root(self, data_root: Optional[os.PathLike | str]) -> Path:
        """The real data root (``data_root`` or ``$root_env``); UserError if missing or empty."""
        if self.kind != "real":
            raise ValueError(f"dataset {self.name} is built in and has no data root")
        hint = (f"download it from {self.download}, unpack it ({self.layout}) and pass --data-root DIR or set "
                f"{self.root_env}")
        text = str(data_root) if data_root not in (None, "") else os.environ.get(self.root_env or "", "")
        if not text:
            raise UserError(f"dataset {self.name} needs its data: {hint}")
        root = Path(text).expanduser()
        if not root.is_dir():
            raise UserError(f"dataset {self.name}: data root {root} does not exist; {hint}")
        if not any(root.iterdir()):
            raise UserError(f"dataset {self.name}: data root {root} is empty; {hint}")
        return root

    # -- sources ---------------------------------------------------------------------------

    def sources(self, split: str, data_root: Optional[os.PathLike | str] = None, size: Optional[int] = None,
                feature_config: Optional[FeatureConfig] = None) -> list[Source]:
        """The picklable source descriptors of a split, in a fixed order (first ``size`` only)."""
        self.check_split(split)
        if size is not None and (isinstance(size, bool) or not isinstance(size, int) or size < 1):
            raise UserError(f"--size must be a positive integer, got {size!r}")
        if self.kind == "sim":
            count = size if size is not None else self.default_size(split)
            seed = self.seed(split)
            return [Source(reader=self.name, name=f"{self.name}/{split}/{i}", seed=seed, index=i) for i in range(count)]
        root = self.resolve_root(data_root)
        config = feature_config or self.feature_config
        if self.name == "av2":
            from lengthbench.data.av2 import list_av2_scenarios

            paths = list_av2_scenarios(root, split)[:size]
            steps = None if split == "test" else AV2.t_total  # the AV2 test split holds only the history
            return [Source(reader="av2", name=p.relative_to(root).as_posix(), path=str(p), expected_steps=steps)
                    for p in paths]
        if self.name == "av1":
            return self._av1_sources(root, split, size, config)
        raise ValueError(f"dataset {self.name}: no reader for this real dataset")

    def _av1_sources(self, root: Path, split: str, size: Optional[int], config: FeatureConfig) -> list[Source]:
        from lengthbench.data.av1 import default_av1_map_dir, list_av1_sequences

        folder = _AV1_SPLIT_FOLDERS.get(split, split)
        if split in _AV1_SPLIT_FOLDERS and not (root / folder).is_dir() and (root / split).is_dir():
            folder = split
        paths = list_av1_sequences(root, folder)[:size]
        map_dir = str(default_av1_map_dir(root))
        margin = config.radius_m * math.sqrt(2.0) + _AV1_LANE_EXTRA_M
        steps = None if folder.startswith("test") else AV1.t_total
        return [Source(reader="av1", name=p.relative_to(root).as_posix(), path=str(p), map_dir=map_dir,
                       lane_margin_m=margin, expected_steps=steps) for p in paths]

    def source_identity(self, split: str, sources: list[Source]) -> dict:
        """What identifies a split's content in cache keys and run configs: sim seed, count and
        generator digest; real: a digest of every source's relative name and size in bytes (and of
        the AV1 city maps), so another copy of the same files matches and other files never do."""
        if self.kind == "sim":
            return {"kind": "sim", "seed": self.seed(split), "count": len(sources),
                    "generator": _sim_generator_version()}
        lines = [f"{s.name}\t{_size_on_disk(Path(s.path))}" for s in sources]
        for map_dir in sorted({s.map_dir for s in sources if s.map_dir}):
            lines += [f"map:{p.name}\t{p.stat().st_size}" for p in sorted(Path(map_dir).glob("*.xml"))]
        digest = hashlib.sha256("\n".join(lines).encode()).hexdigest()
        return {"kind": "real", "count": len(sources), "files_sha256": digest}


def _size_on_disk(path: Path) -> int:
    """Bytes of a file, or of the files directly inside a folder (an AV2 scenario); 0 if missing."""
    try:
        if path.is_dir():
            return sum(entry.stat().st_size for entry in os.scandir(path) if entry.is_file())
        return path.stat().st_size
    except OSError:
        return 0


def get_dataset(name: str) -> DatasetSpec:
    """The registered spec of ``name``; an unknown name is a UserError listing the known ones."""
    from lengthbench.core.registry import DATASETS, UnknownNameError

    try:
        return DATASETS.get(name)
    except UnknownNameError as error:
        raise UserError(str(error)) from None


_REAL_AV2_CONFIG: Final = FeatureConfig(max_agents=64, max_lanes=256)
_REAL_AV1_CONFIG: Final = FeatureConfig(max_agents=64, max_lanes=384)  # city maps: short, dense lanes
_SIM_CONFIG: Final = FeatureConfig(max_agents=32, max_lanes=96)
# Train split sizes: where the history probes find the old steps informative but not
# overwhelmingly so (issue 16's calibration: the per-length MLP probe loses 5-15 % FDE from the full
# history to the shortest length; `lengthbench data probe`, docs/probe.md). sim-av2, 50 -> 10 steps:
# +2.1 % at 2,000 train scenes, +4.4 % at 4,000, +6.6 % at 8,000 (10 seeds) -> 8,000. sim-av1,
# 20 -> 5 steps (10 seeds): +16.0 % at 8,000, +13.6 % at 6,000 -> 6,000. The probes are not
# benchmarked methods, and no method's result entered this choice.
# Test: 5,000 scenes, the split the benchmark's numbers are reported on (``eval --split test
# --into``), never used to choose anything. A minFDE_6 mean over 500 scenes has a standard error of
# 6-9 % (per-scene SD 1.7-2.7 m: the missed turns' heavy tail), as large as the effects measured;
# val stays 500 because it is part of every run's identity and scored after every epoch.
_SIM_AV2_SIZES: Final = (("train", 8000), ("val", 500), ("test", 5000))
_SIM_AV1_SIZES: Final = (("train", 6000), ("val", 500), ("test", 5000))

AV2_SPEC: Final = DatasetSpec(
    name="av2", protocol=AV2, kind="real",
    description="Argoverse 2 motion forecasting (110 steps at 10 Hz: 50 observed, 60 predicted)",
    root_env="LENGTHBENCH_AV2_ROOT", download="https://www.argoverse.org/av2.html",
    layout="<root>/{train,val,test}/<scenario_id>/scenario_<id>.parquet + log_map_archive_<id>.json",
    feature_config=_REAL_AV2_CONFIG,
)
AV1_SPEC: Final = DatasetSpec(
    name="av1", protocol=AV1, kind="real",
    description="Argoverse 1 motion forecasting (50 steps at 10 Hz: 20 observed, 30 predicted)",
    root_env="LENGTHBENCH_AV1_ROOT", download="https://www.argoverse.org/av1.html",
    layout="<root>/{train,val,test_obs}/data/*.csv, <root>/map_files/ (the unpacked hd_maps)",
    feature_config=_REAL_AV1_CONFIG, min_obs_len=MIN_DERIVED_OBS_LEN,
)
SIM_AV2_SPEC: Final = DatasetSpec(
    name="sim-av2", protocol=AV2, kind="sim",
    description="procedural scenes with AV2 timing (built in, fixed seeds)",
    sizes=_SIM_AV2_SIZES, seeds=(("train", 2_000_001), ("val", 2_000_002), ("test", 2_000_003)),
    feature_config=_SIM_CONFIG,
)
SIM_AV1_SPEC: Final = DatasetSpec(
    name="sim-av1", protocol=AV1, kind="sim",
    description="procedural scenes with AV1 timing (built in, fixed seeds)",
    sizes=_SIM_AV1_SIZES, seeds=(("train", 1_000_001), ("val", 1_000_002), ("test", 1_000_003)),
    feature_config=_SIM_CONFIG,
)

for _spec in (AV2_SPEC, AV1_SPEC, SIM_AV2_SPEC, SIM_AV1_SPEC):
    register_dataset(_spec.name)(_spec)
del _spec
