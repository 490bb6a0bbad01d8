"""One lock per run (config hash × seed), so concurrent ``run``/``compare`` processes never train
the same config at the same time.

The lock is an ``fcntl.flock`` on ``<run_dir>/.lock``: the operating system releases it when its
holder exits or is killed, so a crashed holder can never block a run forever. The file also
records the holder's pid and host; a process that finds the file but gets the lock reports the
stale holder it replaced. (``flock`` is local to one machine; on a shared file system across
nodes, give each node its own ``--runs-dir`` or prepare runs from one node.)
"""

from __future__ import annotations

import fcntl
import json
import os
import socket
import time
from contextlib import contextmanager
from pathlib import Path
from typing import Callable, Iterator

__all__ = ["run_lock"]


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


@contextmanager
def run_lock(run_dir: Path, log: Callable[[str], None] = print, poll_s: float = 2.0) -> Iterator[None]:
    """Hold the run's lock for the ``with`` block, waiting (and saying so) while another process has it."""
    run_dir.mkdir(parents=True, exist_ok=True)
    path = run_dir / ".lock"
    handle = open(path, "a+")
    try:
        waited = False
        while True:
            try:
                fcntl.flock(handle.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
                break
            except BlockingIOError:
                if not waited:
                    log(f"waiting for {path}: another process is training this config ({_holder(path)})")
                    waited = True
                time.sleep(poll_s)
        previous = _holder_info(path)
        if previous and previous.get("host") == socket.gethostname() and not _pid_alive(int(previous.get("pid", -1))):
            log(f"taking over stale lock {path} left by pid {previous['pid']} (no longer running)")
        handle.seek(0)
        handle.truncate()
        handle.write(json.dumps({"pid": os.getpid(), "host": socket.gethostname(), "since": time.time()}))
        handle.flush()
        try:
            yield
        finally:
            handle.seek(0)
            handle.truncate()
            handle.flush()
            fcntl.flock(handle.fileno(), fcntl.LOCK_UN)
    finally:
        handle.close()


def _holder_info(path: Path) -> dict:
    try:
        return json.loads(path.read_text() or "{}")
    except (OSError, json.JSONDecodeError):
        return {}


def _holder(path: Path) -> str:
    info = _holder_info(path)
    return f"pid {info.get('pid', '?')} on {info.get('host', '?')}" if info else "unknown holder"
