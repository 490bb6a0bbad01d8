"""Reliability of training runs: kill -9 then --resume gives the uninterrupted result; the same
command and seed give identical metrics; concurrent runs of one config train it once."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

TINY = ["--dataset", "sim-av2", "--preset", "smoke", "--set", "preset.train_size=16", "--set", "preset.val_size=6",
        "--set", "preset.batch_size=4", "--set", "preset.eval_batch_size=6", "--set", "preset.epochs=3",
        "--set", "preset.checkpoint_every_steps=1"]
ENV = {**os.environ, "OMP_NUM_THREADS": "1"}


def _cli(*args: str) -> list[str]:
    return [sys.executable, "-m", "lengthbench.cli", *args]


def _run(tmp: Path, name: str, method: list[str], cache: Path, resume: bool = False) -> dict:
    argv = _cli("run", *method, *TINY, "--runs-dir", str(tmp / name), "--cache-dir", str(cache))
    if resume:
        argv.append("--resume")
    proc = subprocess.run(argv, capture_output=True, text=True, timeout=600, env=ENV)
    assert proc.returncode == 0, proc.stderr[-3000:]
    (record,) = (tmp / name).glob("sim-av2/*/*/record.json")
    return json.loads(record.read_text())


def _kill_during(tmp: Path, name: str, method: list[str], cache: Path, stage: str, steps: int) -> None:
    """Start a run and kill -9 it once ``stage`` has checkpointed ``steps`` optimiser steps."""
    argv = _cli("run", *method, *TINY, "--runs-dir", str(tmp / name), "--cache-dir", str(cache))
    proc = subprocess.Popen(argv, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, env=ENV)
    deadline = time.time() + 600
    try:
        while time.time() < deadline:
            logs = list((tmp / name).glob(f"sim-av2/*/*/logs/{stage}.csv"))
            if logs and len(logs[0].read_text().splitlines()) > steps and list(
                    (tmp / name).glob(f"sim-av2/*/*/checkpoints/{stage}/latest.pt")):
                break
            assert proc.poll() is None, f"run ended before the kill: {proc.stderr.read().decode()[-2000:]}"
            time.sleep(0.05)
        os.kill(proc.pid, signal.SIGKILL)
    finally:
        proc.wait(timeout=60)
    assert proc.returncode == -signal.SIGKILL
    assert not list((tmp / name).glob("sim-av2/*/*/record.json")), "a killed run must not leave a record"


@pytest.fixture(scope="module")
def cache(tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("cache")
    for split, size in (("train", "16"), ("val", "6")):
        subprocess.run(_cli("data", "prepare", "--dataset", "sim-av2", "--split", split, "--size", size,
                            "--cache-dir", str(path)), check=True, capture_output=True, timeout=300, env=ENV)
    return path


def test_kill_and_resume_equals_uninterrupted_and_runs_are_deterministic(tmp_path, cache) -> None:
    method = ["--method", "ori"]
    first = _run(tmp_path, "first", method, cache)
    second = _run(tmp_path, "second", method, cache)
    assert first["metrics"] == second["metrics"], "same command and seed must give identical metrics on CPU"
    _kill_during(tmp_path, "killed", method, cache, stage="main", steps=5)
    resumed = _run(tmp_path, "killed", method, cache, resume=True)
    assert resumed["metrics"] == first["metrics"]


@pytest.mark.slow
@pytest.mark.parametrize("method, stage", [
    (["--method", "it", "--train-lengths", "10,50"], "len50"),
    (["--method", "tapd", "--train-lengths", "10,30,50"], "tbm"),
    (["--method", "tapd", "--train-lengths", "10,30,50"], "oaf_finetune"),
], ids=["it-second-stage", "tapd-stage2", "tapd-stage3"])
def test_kill_in_a_later_stage_of_a_multi_stage_method(tmp_path, cache, method, stage) -> None:
    uninterrupted = _run(tmp_path, "full", method, cache)
    _kill_during(tmp_path, "killed", method, cache, stage=stage, steps=3)
    resumed = _run(tmp_path, "killed", method, cache, resume=True)
    assert resumed["metrics"] == uninterrupted["metrics"]


def test_concurrent_runs_of_one_config_train_once(tmp_path, cache) -> None:
    argv = _cli("run", "--method", "ori", *TINY, "--runs-dir", str(tmp_path / "runs"), "--cache-dir", str(cache))
    procs = [subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=ENV)
             for _ in range(2)]
    outputs = [p.communicate(timeout=900) for p in procs]
    assert all(p.returncode == 0 for p in procs), [o[1][-2000:] for o in outputs]
    records = list((tmp_path / "runs").glob("sim-av2/ori/*/record.json"))
    assert len(records) == 1
    json.loads(records[0].read_text())  # whole, valid JSON
    trained = [o for o in outputs if "epoch 3/3" in o[0] + o[1]]
    reused = [o for o in outputs if "reusing" in o[0] + o[1]]
    assert len(trained) == 1 and len(reused) == 1, "one process trains, the other waits and reuses its record"
