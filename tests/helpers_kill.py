"""A smoke-preset Ori run started as its own process and killed (``kill -9``) inside its second epoch."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

__all__ = ["killed_ori_run"]

SETTINGS = {"train_size": 16, "val_size": 6, "batch_size": 4, "eval_batch_size": 6, "epochs": 3,
            "checkpoint_every_steps": 1}


def killed_ori_run(tmp_path: Path, **env_extra: str) -> tuple[list[str], dict]:
    """Start ``lengthbench run`` (Ori, smoke, 3 epochs of 4 steps, a checkpoint every step), kill it
    once its step log is into the second epoch; returns ``(argv, env)`` to run it again."""
    argv = [sys.executable, "-m", "lengthbench.cli", "run", "--method", "ori", "--dataset", "sim-av2",
            "--preset", "smoke", *[a for k, v in SETTINGS.items() for a in ("--set", f"preset.{k}={v}")],
            "--lengths", "50", "--runs-dir", str(tmp_path / "runs"), "--cache-dir", str(tmp_path / "cache")]
    env = {**os.environ, "OMP_NUM_THREADS": "1", **env_extra}
    proc = subprocess.Popen(argv, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, env=env)
    deadline = time.time() + 300
    try:
        while time.time() < deadline:
            logs = list(tmp_path.glob("runs/sim-av2/ori/*/logs/main.csv"))
            if logs and len(logs[0].read_text().splitlines()) > 6:  # into the second epoch
                break
            assert proc.poll() is None, proc.stderr.read().decode()[-2000:]
            time.sleep(0.05)
        os.kill(proc.pid, signal.SIGKILL)
    finally:
        proc.wait(timeout=60)
    assert not list(tmp_path.glob("runs/sim-av2/ori/*/record.json")), "killed before it finished"
    return argv, env
