"""Run records: one JSON per trained method × dataset × config × seed, and the store that finds them.

Layout: ``<runs>/<dataset>/<method>/<config_hash>-s<seed>/record.json`` where ``<runs>`` is
``--runs-dir``, else ``$LENGTHBENCH_RUNS``, else ``./runs``. Records are written atomically
(temporary file in the same folder, fsync, rename), so a reader sees the old record or the new
one, never half of one. Records are validated against their schema when read; ``compare`` and
``tables`` read records and never retrain what a record with the same config hash holds.

A run folder is self-contained: the record names its checkpoint relative to the record's own
folder (``model.pt``) with the checkpoint's SHA-256, so a copied or moved folder still works and
a checkpoint that is not the one the run wrote is refused (``RunRecord.verified_checkpoint``).
"""

from __future__ import annotations

import datetime as _dt
import functools
import hashlib
import json
import math
import os
import re
import subprocess
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Final, Iterator, Mapping, Optional

from lengthbench.core.errors import DataError
from lengthbench.core.io import atomic_write_text

__all__ = [
    "SCHEMA_VERSION",
    "RunRecord",
    "ResultStore",
    "config_hash",
    "runs_root",
    "file_sha256",
    "git_revision",
    "package_versions",
]

# 2: checkpoint relative to the record's folder, with checkpoint_sha256.
# 3: training (the budget protocol and every trained model's updates, samples, seconds, val curve).
SCHEMA_VERSION = 3


def _canonical(value: Any) -> Any:
    """JSON-ready, order-independent form of a config (tuples → lists, keys sorted on dump)."""
    if isinstance(value, Mapping):
        return {str(k): _canonical(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_canonical(v) for v in value]
    if isinstance(value, float) and value.is_integer():
        return value  # keep floats as floats: 1.0 and 1 hash differently on purpose
    return value


def config_hash(config: Mapping[str, Any]) -> str:
    """12-hex-digit SHA-256 of the canonical JSON of ``config`` (the seed is not part of it)."""
    text = json.dumps(_canonical(config), sort_keys=True, separators=(",", ":"))
    return hashlib.sha256(text.encode()).hexdigest()[:12]


def file_sha256(path: str | os.PathLike) -> str:
    """SHA-256 of a file's bytes (hex), read in 1 MiB blocks."""
    digest = hashlib.sha256()
    with open(path, "rb") as handle:
        for block in iter(lambda: handle.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def runs_root(runs_dir: str | os.PathLike | None = None) -> Path:
    return Path(runs_dir or os.environ.get("LENGTHBENCH_RUNS") or "runs")


def git_revision(cwd: str | os.PathLike | None = None) -> str:
    """The current commit (with ``-dirty`` when the tree has changes), or ``"unknown"``."""
    where = Path(cwd) if cwd else Path(__file__).resolve().parent
    try:
        rev = subprocess.run(["git", "rev-parse", "HEAD"], cwd=where, capture_output=True, text=True,
                             timeout=10, check=True).stdout.strip()
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], cwd=where,
                               capture_output=True, text=True, timeout=10, check=True).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        return "unknown"
    return rev + ("-dirty" if dirty else "")


@functools.cache
def loaded_revision() -> str:
    """The revision of the code this process runs: ``git_revision()`` of the package, read once —
    ``run_method`` reads it when a run starts — so that a commit landing while a long run trains is
    not credited with the run (records and training segments use this, not the tree's HEAD)."""
    return git_revision()


def package_versions() -> dict[str, str]:
    """Versions of the packages that can change a number."""
    import platform
    from importlib import metadata

    versions = {"python": platform.python_version()}
    for name in ("lengthbench", "torch", "numpy", "av2", "pandas", "scipy"):
        try:
            versions[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            versions[name] = "not installed"
    return versions


def _now() -> str:
    return _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds")


@dataclass
class RunRecord:
    """Everything one run produced and everything needed to trust or redo it.

    ``metrics`` maps an observation length (as a string key in JSON, an int here) to
    ``{metric: mean}``, plus ``"count"`` samples; ``backfill_metrics`` likewise for methods
    that reconstruct the past.

    ``training`` is what the trainer counted (``engine.progress.training_record``): ``protocol``
    (``updates`` or ``paper``), ``target_updates`` (U), ``steps_per_epoch``, ``batch_size``,
    ``world_size``, ``warmup_fraction`` and ``models``: per trained model (``"oaf"``, ``"tbm"``,
    ``"backbone"``, ``"len10"`` …) ``deployed`` (a forecaster at evaluation, or auxiliary),
    ``updates``, ``samples``, ``seconds``, ``val_seconds``, its ``stages`` (each with its planned and
    taken updates, batches, samples, epochs and seconds, and its ``segments``: which code revision
    trained which updates, one per process that trained it) and its ``val_curve`` (one point per
    epoch: stage, epoch, updates, samples, obs_len, minADE_6, minFDE_6). ``{}`` for a run that trains
    nothing and in records written before schema 3. ``git_revision`` is the code of the process that
    wrote the record (and evaluated the model).
    """

    method: str
    dataset: str
    protocol: dict[str, Any]
    config: dict[str, Any]
    seed: int
    metrics: dict[int, dict[str, float]] = field(default_factory=dict)
    backfill_metrics: dict[int, dict[str, float]] = field(default_factory=dict)
    config_hash: str = ""
    git_revision: str = field(default_factory=loaded_revision)
    versions: dict[str, str] = field(default_factory=package_versions)
    timings: dict[str, float] = field(default_factory=dict)
    training: dict[str, Any] = field(default_factory=dict)
    checkpoint: Optional[str] = None
    checkpoint_sha256: Optional[str] = None
    notes: dict[str, Any] = field(default_factory=dict)
    status: str = "complete"
    created_at: str = field(default_factory=_now)
    schema_version: int = SCHEMA_VERSION
    # Where the record was read from or written to (not saved): relative paths resolve against it.
    location: Optional[Path] = field(default=None, compare=False, repr=False)

    def __post_init__(self) -> None:
        if not self.config_hash:
            self.config_hash = config_hash(self.config)
        self.metrics = {int(k): dict(v) for k, v in self.metrics.items()}
        self.backfill_metrics = {int(k): dict(v) for k, v in self.backfill_metrics.items()}

    def training_revisions(self) -> list[str]:
        """The code revisions that trained the run (from the stages' ``segments``), each once, in the
        order first seen going model by model and stage by stage; empty for a record written
        before segments were recorded."""
        revisions: list[str] = []
        for model in self.training.get("models", {}).values():
            for stage in model.get("stages", []):
                for segment in stage.get("segments", []):
                    if segment.get("git_revision") not in revisions:
                        revisions.append(segment.get("git_revision"))
        return revisions

    @property
    def run_id(self) -> str:
        return f"{self.config_hash}-s{self.seed}"

    @property
    def preset_name(self) -> Optional[str]:
        """The name of the preset the run trained under; None for a method that trains nothing
        (its config holds no preset, e.g. cv)."""
        preset = self.config.get("preset")
        return str(preset.get("name", "?")) if isinstance(preset, Mapping) else None

    def checkpoint_path(self) -> Optional[Path]:
        """The checkpoint file: ``checkpoint`` resolved against the record's folder (the working
        directory for a record never saved or loaded); None when the run has none. A name that
        leaves the run folder (absolute, or through ``..``) is refused with a ``DataError``."""
        if not self.checkpoint:
            return None
        folder = (self.location.parent if self.location is not None else Path.cwd()).resolve()
        path = (folder / self.checkpoint).resolve()
        if Path(self.checkpoint).is_absolute() or not path.is_relative_to(folder):
            raise DataError(self.location or "<record>", f"checkpoint {self.checkpoint!r} is outside the run folder; "
                                                         "a record names its checkpoint relative to itself: rerun")
        return path

    def verified_checkpoint(self, override: str | os.PathLike | None = None) -> Path:
        """The checkpoint to load (``override`` or the record's), checked to exist and to have the
        SHA-256 the record holds; ``DataError`` naming the file and what to do otherwise."""
        path = Path(override) if override else self.checkpoint_path()
        where = str(self.location or f"record {self.method}/{self.run_id}")
        if path is None:
            raise DataError(where, "names no checkpoint; rerun `lengthbench run`")
        if not path.is_file():
            raise DataError(path, f"the checkpoint of {where} is missing; copy the whole run folder or rerun")
        if not self.checkpoint_sha256:
            raise DataError(where, "holds no checkpoint digest (written by an older lengthbench); rerun the run")
        actual = file_sha256(path)
        if actual != self.checkpoint_sha256:
            raise DataError(path, f"SHA-256 {actual[:12]}… is not the {self.checkpoint_sha256[:12]}… that {where} "
                                  "recorded: not this run's checkpoint; rerun or restore the run folder")
        return path

    def to_json(self) -> str:
        data = asdict(self)
        data.pop("location")
        data["metrics"] = {str(k): v for k, v in sorted(self.metrics.items())}
        data["backfill_metrics"] = {str(k): v for k, v in sorted(self.backfill_metrics.items())}
        return json.dumps(data, indent=2, sort_keys=True) + "\n"

    @classmethod
    def from_json(cls, text: str, source: str = "<record>") -> "RunRecord":
        try:
            data = json.loads(text)
        except json.JSONDecodeError as error:
            raise DataError(source,
                            f"not valid JSON ({error.msg} at line {error.lineno}); restore it from a copy, or "
                            "delete it and rerun the run that wrote it") from None
        except RecursionError:
            raise DataError(source, "nested too deeply to be a run record; restore it from a copy, or delete it and "
                                    "rerun the run that wrote it") from None
        return cls.from_dict(data, source)

    @classmethod
    def from_dict(cls, data: Any, source: str = "<record>") -> "RunRecord":
        _validate(data, source)
        return cls(**{k: data[k] for k in _FIELD_TYPES if k in data})


# Schema: field → accepted JSON types. Validation rejects anything else before use.
_FIELD_TYPES: dict[str, tuple[type, ...]] = {
    "method": (str,), "dataset": (str,), "protocol": (dict,), "config": (dict,), "seed": (int,),
    "metrics": (dict,), "backfill_metrics": (dict,), "config_hash": (str,), "git_revision": (str,),
    "versions": (dict,), "timings": (dict,), "training": (dict,), "checkpoint": (str, type(None)),
    "checkpoint_sha256": (str, type(None)), "notes": (dict,),
    "status": (str,), "created_at": (str,), "schema_version": (int,),
}
_REQUIRED = ("method", "dataset", "protocol", "config", "seed", "metrics", "config_hash", "schema_version")


# Names that become folder names: no separators, no "..", nothing a shell or a filesystem reads specially.
SAFE_NAME: Final = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._-]*$")
_HASH: Final = re.compile(r"^[0-9a-f]{12}$")


def is_config_hash(text: str) -> bool:
    """Whether ``text`` is a config hash as run folders and records spell it (12 hex digits)."""
    return bool(_HASH.match(text))


def check_path_name(value: str, what: str) -> str:
    """``value`` if it can be a folder name of the runs layout, else ``ValueError`` saying why."""
    if not isinstance(value, str) or not SAFE_NAME.match(value) or ".." in value:
        raise ValueError(f"{what} {value!r} cannot name a folder: use letters, digits, '.', '_' and '-' only")
    return value


def _validate(data: Any, source: str) -> None:
    def fail(reason: str) -> None:
        raise DataError(source, f"{reason}; the record is invalid: restore it from a copy, or delete it and rerun the "
                                "run that wrote it")

    if not isinstance(data, dict):
        fail("top level is not an object")
    for key in _REQUIRED:
        if key not in data:
            fail(f"missing field {key!r}")
    for key, types in _FIELD_TYPES.items():
        if key in data and (not isinstance(data[key], types) or isinstance(data[key], bool) and bool not in types):
            fail(f"field {key!r} has type {type(data[key]).__name__}")
    if data["schema_version"] > SCHEMA_VERSION:
        fail(f"schema version {data['schema_version']} is newer than this lengthbench ({SCHEMA_VERSION})")
    for key in ("method", "dataset"):
        try:
            check_path_name(data[key], f"field {key!r}")
        except ValueError as error:
            fail(str(error))
    if not _HASH.match(data["config_hash"]):
        fail(f"config_hash {data['config_hash']!r} is not 12 hex digits")
    if data["seed"] < 0:
        fail(f"seed {data['seed']} is negative")
    for table in ("metrics", "backfill_metrics"):
        for length, values in data.get(table, {}).items():
            if not str(length).isdigit() or not isinstance(values, dict):
                fail(f"{table} key {length!r} is not an observation length with a metric table")
            for name, value in values.items():
                if not isinstance(value, (int, float)) or isinstance(value, bool):
                    fail(f"{table}[{length}][{name}] is not a number")
                if not math.isfinite(value):
                    fail(f"{table}[{length}][{name}] is {value} (not finite)")


class ResultStore:
    """Finds and writes run records under one runs root."""

    def __init__(self, root: str | os.PathLike | None = None) -> None:
        self.root = runs_root(root)

    def run_dir(self, dataset: str, method: str, hash_: str, seed: int) -> Path:
        """``<root>/<dataset>/<method>/<hash>-s<seed>``; names that could leave the root are refused."""
        check_path_name(dataset, "dataset")
        check_path_name(method, "method")
        check_path_name(f"{hash_}-s{int(seed)}", "run id")
        return self.root / dataset / method / f"{hash_}-s{seed}"

    def record_path(self, dataset: str, method: str, hash_: str, seed: int) -> Path:
        return self.run_dir(dataset, method, hash_, seed) / "record.json"

    def save(self, record: RunRecord) -> Path:
        path = self.record_path(record.dataset, record.method, record.config_hash, record.seed)
        record.location = path
        return atomic_write_text(path, record.to_json())

    def load(self, path: str | os.PathLike) -> RunRecord:
        path = Path(path)
        try:
            text = path.read_text(encoding="utf-8")
        except OSError as error:
            raise DataError(path, f"cannot be read ({error.strerror})") from None
        record = RunRecord.from_json(text, str(path))
        record.location = path
        return record

    def _load_in_layout(self, path: Path) -> RunRecord:
        """A record found in the store's layout, checked to sit where its fields say it does."""
        record = self.load(path)
        if path.resolve() != self.record_path(record.dataset, record.method, record.config_hash, record.seed).resolve():
            raise DataError(path, f"holds the record of {record.dataset}/{record.method}/{record.run_id}, not of "
                                  "this folder; move it back or delete it")
        return record

    def find(self, method: str | None = None, dataset: str | None = None, hash_: str | None = None,
             seed: int | None = None, complete_only: bool = True) -> list[RunRecord]:
        """Records matching every given field, sorted by dataset, method, hash, seed."""
        pattern = f"{dataset or '*'}/{method or '*'}/{hash_ or '*'}-s{'*' if seed is None else seed}/record.json"
        records = []
        for path in sorted(self.root.glob(pattern)):
            record = self._load_in_layout(path)
            if complete_only and record.status != "complete":
                continue
            records.append(record)
        return records

    def get(self, method: str, dataset: str, hash_: str, seed: int) -> Optional[RunRecord]:
        path = self.record_path(dataset, method, hash_, seed)
        return self._load_in_layout(path) if path.exists() else None

    def __iter__(self) -> Iterator[RunRecord]:
        return iter(self.find())
