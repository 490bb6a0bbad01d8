"""Cache keys and paths: the settings a cache depends on, their hash, the folders, digests.

A setting's folder is ``<cache root>/<dataset>/<split>/<settings hash>``: the hash covers the
schema and feature versions, the feature config, the protocol, the dataset, the split, the
windows and the sources' identity (sim: seed, count and generator digest; real: the sorted
relative file names and sizes). The history is never truncated here: one cache serves every
observation length.

Names read from disk never become paths unchecked: a part folder must be named
``part-III-of-NNN`` and a shard file ``shard-KKKKK.pt`` (``shard_file`` also refuses a file that
resolves outside its part folder, e.g. through a link). JSON files (settings, manifests) that are
garbage, not an object, or nested deeper than ``MAX_JSON_DEPTH`` read as unusable, never raise.
"""

from __future__ import annotations

import hashlib
import json
import os
import re
from dataclasses import asdict
from pathlib import Path
from typing import Any, Callable, Final, Optional, Sequence

from lengthbench.core.errors import UserError
from lengthbench.data.datasets import DatasetSpec, Source
from lengthbench.data.features import FEATURE_VERSION, FeatureConfig, window_ends

__all__ = ["SCHEMA_VERSION", "CACHE_ENV", "MANIFEST", "SETTINGS", "MAX_JSON_DEPTH", "Log", "cache_root",
           "parse_shard", "split_settings", "settings_hash", "split_cache_dir", "part_name", "parse_part_name",
           "shard_name", "is_shard_name", "shard_file", "digest", "file_digest", "read_json", "one_line"]

SCHEMA_VERSION: Final = 1
CACHE_ENV: Final = "LENGTHBENCH_CACHE"
MANIFEST: Final = "manifest.json"
SETTINGS: Final = "settings.json"
MAX_JSON_DEPTH: Final = 32  # settings and manifests nest 4 levels; anything deeper is not ours
_PART_NAME: Final = re.compile(r"part-([0-9]{3,})-of-([0-9]{3,})", re.ASCII)
_SHARD_NAME: Final = re.compile(r"shard-[0-9]{5,}\.pt", re.ASCII)
Log = Callable[[str], None]


def cache_root(cache_dir: Optional[os.PathLike | str] = None) -> Path:
    """``cache_dir``, else ``$LENGTHBENCH_CACHE``, else ``~/.cache/lengthbench``."""
    if cache_dir not in (None, ""):
        return Path(cache_dir).expanduser()
    env = os.environ.get(CACHE_ENV, "")
    return Path(env).expanduser() if env else Path.home() / ".cache" / "lengthbench"


def parse_shard(text: str | Sequence[int] | None) -> tuple[int, int]:
    """``"i/N"`` (or ``(i, N)``) → ``(i, N)`` with ``0 <= i < N``; UserError otherwise."""
    if text is None:
        return (0, 1)
    if isinstance(text, str):
        parts = text.split("/")
        try:
            if len(parts) != 2:
                raise ValueError
            index, count = int(parts[0]), int(parts[1])
        except ValueError:
            raise UserError(f"--shard {text!r}: write it as i/N, e.g. 0/8 for the first of 8 slices") from None
    else:
        index, count = (int(v) for v in text)
    if count < 1 or not 0 <= index < count:
        raise UserError(f"--shard {index}/{count}: need N >= 1 and 0 <= i < N (slices are numbered from 0)")
    return index, count


def split_settings(spec: DatasetSpec, split: str, sources: list[Source], config: FeatureConfig,
              windows: str) -> dict[str, Any]:
    settings = {
        "schema_version": SCHEMA_VERSION,
        "feature_version": FEATURE_VERSION,
        "dataset": spec.name,
        "split": split,
        "protocol": asdict(spec.protocol),
        "feature_config": config.to_dict(),
        "windows": windows,
        "window_ends": list(window_ends(spec.protocol, windows)),
        "sources": spec.source_identity(split, sources),
    }
    return json.loads(json.dumps(settings))  # the form a manifest reads back (tuples → lists)


def settings_hash(settings: dict) -> str:
    text = json.dumps(settings, sort_keys=True, separators=(",", ":"))
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def split_cache_dir(root: Path, settings: dict) -> Path:
    """The folder of one setting: ``<root>/<dataset>/<split>/<hash>``."""
    return root / settings["dataset"] / settings["split"] / settings_hash(settings)


def part_name(index: int, count: int) -> str:
    return f"part-{index:03d}-of-{count:03d}"


def parse_part_name(name: str) -> Optional[tuple[int, int]]:
    """``(i, N)`` of a folder named exactly ``part_name(i, N)`` with ``0 <= i < N``, else None."""
    match = _PART_NAME.fullmatch(name)
    if match is None:
        return None
    index, count = int(match[1]), int(match[2])
    if not 0 <= index < count or part_name(index, count) != name:
        return None
    return index, count


def shard_name(number: int) -> str:
    return f"shard-{number:05d}.pt"


def is_shard_name(name: object) -> bool:
    """Whether ``name`` is a shard file name this cache writes (``shard-KKKKK.pt``, no folders)."""
    return isinstance(name, str) and _SHARD_NAME.fullmatch(name) is not None


def shard_file(part_dir: Path, name: object) -> Optional[Path]:
    """The path of shard ``name`` in ``part_dir``, or None when the name is not one of this cache's
    shard names or the file resolves outside the part folder (a link)."""
    if not is_shard_name(name):
        return None
    path = Path(part_dir) / str(name)
    try:
        inside = path.resolve().parent == Path(part_dir).resolve()
    except (OSError, RuntimeError):  # a link loop
        return None
    return path if inside else None


def digest(data: bytes) -> str:
    return hashlib.blake2b(data, digest_size=20).hexdigest()


def file_digest(path: Path) -> str:
    hasher = hashlib.blake2b(digest_size=20)
    with open(path, "rb") as handle:
        for block in iter(lambda: handle.read(1 << 22), b""):
            hasher.update(block)
    return hasher.hexdigest()


def read_json(path: Path) -> tuple[Optional[dict], str]:
    """``(value, "")`` or ``(None, reason)``: a missing, unreadable, garbage or too deeply nested file
    is a reason, never an exception."""
    if not path.is_file():
        return None, "missing"
    try:
        value = json.loads(path.read_text(encoding="utf-8"))
    except RecursionError:
        return None, "unreadable (nested too deeply)"
    except (OSError, ValueError) as error:  # ValueError: JSONDecodeError, UnicodeDecodeError
        return None, f"unreadable ({one_line(error)})"
    if not isinstance(value, dict):
        return None, "not a JSON object"
    if _depth(value) > MAX_JSON_DEPTH:
        return None, f"nested deeper than {MAX_JSON_DEPTH} levels"
    return value, ""


def _depth(value: Any) -> int:
    """How deeply lists and objects nest in a parsed JSON value (iterative: no recursion limit)."""
    deepest, stack = 0, [(value, 1)]
    while stack:
        item, level = stack.pop()
        if isinstance(item, (dict, list)):
            deepest = max(deepest, level)
            if level > MAX_JSON_DEPTH:
                break
            stack.extend((child, level + 1) for child in (item.values() if isinstance(item, dict) else item))
    return deepest


def one_line(error: BaseException, limit: int = 160) -> str:
    text = " ".join(str(error).split())
    return text if len(text) <= limit else text[: limit - 1] + "…"
