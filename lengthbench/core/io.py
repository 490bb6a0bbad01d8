"""Atomic file writes: a reader sees the old file or the new one, never a partial one.

Every writer here fills a temporary file in the target's own folder (so the final rename never
crosses a file system), flushes it to disk (``fsync``), gives it the mode a plain ``open()``
would (``0o666`` less the umask; ``mkstemp`` alone makes ``0o600``) and renames it over the
target with ``os.replace``. On any failure, a full disk or an exception in the caller's
``write``, the temporary file is removed and whatever was at the target is left untouched.
The target's folder is created when missing.

- ``atomic_write_bytes`` / ``atomic_write_text`` / ``atomic_write_json``: content in memory.
- ``atomic_write_with(path, write)``: a library that writes to a path itself (``torch.save``,
  ``np.savez_compressed``, ``DataFrame.to_csv``, a parquet serializer) gets the temporary path.
  Its name ends with the target's suffix (``.npz`` stays ``.npz``), so writers that append a
  missing suffix write where they are told.
"""

from __future__ import annotations

import json
import os
import tempfile
from contextlib import contextmanager
from pathlib import Path
from typing import Any, Callable

__all__ = ["atomic_write_bytes", "atomic_write_text", "atomic_write_json", "atomic_write_with"]

PathLike = str | os.PathLike


def atomic_write_bytes(path: PathLike, data: bytes) -> Path:
    """Write ``data`` to ``path`` atomically; returns ``path`` as a ``Path``."""

    def write(tmp: Path) -> None:
        with open(tmp, "wb") as handle:
            handle.write(data)
            handle.flush()
            os.fsync(handle.fileno())

    return _replace_with(Path(path), write, synced=True)


def atomic_write_text(path: PathLike, text: str, encoding: str = "utf-8") -> Path:
    """Write ``text`` (no newline translation) to ``path`` atomically; returns the path."""
    return atomic_write_bytes(path, text.encode(encoding))


def atomic_write_json(path: PathLike, value: Any, indent: int | None = 2, sort_keys: bool = False) -> Path:
    """Write ``json.dumps(value, indent=indent, sort_keys=sort_keys)`` and a final newline atomically."""
    return atomic_write_text(path, json.dumps(value, indent=indent, sort_keys=sort_keys) + "\n")


def atomic_write_with(path: PathLike, write: Callable[[Path], object]) -> Path:
    """Call ``write(tmp)`` on a temporary path beside ``path``, then move the result over ``path``.

    ``write`` may create, truncate or replace the file at ``tmp`` (it exists, empty, on entry);
    what it returns is ignored. Returns ``path`` as a ``Path``."""
    return _replace_with(Path(path), write, synced=False)


def _temp_prefix(path: Path) -> str:
    return f".{path.name}."


@contextmanager
def _naming(path: Path):
    """An ``OSError`` naming the temporary file (a read-only folder, a folder where the file should go,
    a full disk while writing it) re-raised naming ``path``, the file the caller asked for; others pass
    unchanged."""
    try:
        yield
    except OSError as error:
        if error.filename is None or not Path(str(error.filename)).name.startswith(_temp_prefix(path)):
            raise  # about something else, or about nothing named: its own message is the better one
        raise OSError(error.errno, error.strerror, str(path)) from error


def _replace_with(path: Path, write: Callable[[Path], object], synced: bool) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    with _naming(path):
        handle, name = tempfile.mkstemp(prefix=_temp_prefix(path), suffix=f".tmp{path.suffix}", dir=path.parent)
        os.close(handle)
        tmp = Path(name)
        try:
            write(tmp)
            if not synced:
                _fsync(tmp)
            os.chmod(tmp, 0o666 & ~_umask())
            os.replace(tmp, path)
        finally:
            tmp.unlink(missing_ok=True)  # gone after a successful replace
    return path


def _fsync(path: Path) -> None:
    descriptor = os.open(path, os.O_RDONLY)
    try:
        os.fsync(descriptor)
    finally:
        os.close(descriptor)


def _umask() -> int:
    """The process umask, read without changing it where the system allows (Linux ``/proc``)."""
    try:
        with open("/proc/self/status", encoding="ascii") as status:
            for line in status:
                if line.startswith("Umask:"):
                    return int(line.split()[1], 8)
    except (OSError, ValueError):
        pass
    mask = os.umask(0o022)  # elsewhere: set and restore at once (the only portable way to read it)
    os.umask(mask)
    return mask
