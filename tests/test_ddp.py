"""Two CPU processes under torchrun (gloo): the record is of the same kind, and its evaluation
equals a single-process evaluation of the same checkpoint."""

from __future__ import annotations

import os
import subprocess
import sys

import numpy as np
import pytest

from lengthbench.engine.evaluate import evaluate
from lengthbench.engine.records import ResultStore
from lengthbench.engine.runner import load_trained_method


@pytest.mark.slow  # about a minute on 2 idle cores: two processes each import torch and train
def test_two_process_gloo_run_matches_single_process_evaluation(tmp_path) -> None:
    runs, cache = tmp_path / "runs", tmp_path / "cache"
    common = ["--method", "ori", "--dataset", "sim-av2", "--preset", "smoke", "--runs-dir", str(runs),
              "--cache-dir", str(cache), "--set", "preset.train_size=16", "--set", "preset.val_size=10",
              "--set", "preset.batch_size=4", "--set", "preset.eval_batch_size=4"]
    # No cache yet: rank 0 prepares it while rank 1 waits (no two processes build one cache).
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    proc = subprocess.run([sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node=2",
                           "-m", "lengthbench.cli", "run", *common], capture_output=True, text=True, timeout=600,
                          env=env)
    assert proc.returncode == 0, proc.stderr[-3000:]
    for split in ("val", "train"):  # built once, by rank 0 (rank 1 opens it quietly after the barrier)
        built = [line for line in proc.stderr.splitlines() if line.startswith(f"sim-av2/{split}:")]
        assert len(built) == 1 and "prepared in" in built[0], built
    records = ResultStore(runs).find(method="ori")
    assert len(records) == 1, "exactly one record, written by rank 0"
    record = records[0]
    assert record.notes["world_size"] == 2
    assert sorted(record.metrics) == [10, 20, 30, 40, 50]
    method, dataset, preset = load_trained_method(record)
    from lengthbench.data.cache import load_split

    data = load_split("sim-av2", "val", cache_dir=str(cache), size=10, log=None)
    single = evaluate(method, data, dataset.protocol, dataset.protocol.lengths, batch_size=3)
    for length, values in record.metrics.items():
        assert values["count"] == single.metrics[length]["count"] == 10
        for key, value in values.items():
            assert value == pytest.approx(single.metrics[length][key], rel=1e-6, abs=1e-6), (length, key)
    saved = np.load(record.location.parent / "per_sample.npz")
    assert sorted(saved["scenario_id"].tolist()) == sorted(single.per_sample["scenario_id"].tolist())  # every rank's
    for length in record.metrics:
        assert saved[f"{length}/minFDE_6"].mean() == pytest.approx(record.metrics[length]["minFDE_6"], rel=1e-6)
    # Re-running the finished run under torchrun reuses its record on every rank (no rank trains
    # alone and waits for a partner), and adds a missing length on rank 0.
    again = subprocess.run([sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node=2",
                            "-m", "lengthbench.cli", "run", *common, "--lengths", "5,10"],
                           capture_output=True, text=True, timeout=600, env=env)
    assert again.returncode == 0, again.stderr[-3000:]
    assert "reusing" in again.stdout + again.stderr
    records = ResultStore(runs).find(method="ori")
    assert len(records) == 1 and sorted(records[0].metrics) == [5, 10, 20, 30, 40, 50]
