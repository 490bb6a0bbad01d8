"""Complete Ori records with a checkpoint that verifies (what ``record_finder`` finds and
``baselines.ori.load_ori_record`` loads), written without training."""

from __future__ import annotations

from pathlib import Path
from typing import Any, Mapping


def save_ori_record(store: Any, config: Mapping[str, Any], hash_: str, modules: Mapping[str, Any],
                    length: int) -> Path:
    """Save Ori's ``modules`` (its ``state_dict``) as ``model.pt`` and a complete record of
    ``config`` under ``hash_`` (sim-av2, seed 0, a metric at ``length``) in the ``ResultStore``
    ``store``; returns the record's path."""
    from lengthbench.engine.checkpoint import CHECKPOINT_VERSION, atomic_torch_save
    from lengthbench.engine.records import RunRecord, file_sha256

    checkpoint = store.run_dir("sim-av2", "ori", hash_, 0) / "model.pt"
    atomic_torch_save({"checkpoint_version": CHECKPOINT_VERSION, "method": "ori", "config_hash": hash_,
                       "modules": dict(modules)}, checkpoint)
    store.save(RunRecord(method="ori", dataset="sim-av2", protocol={}, config=dict(config), seed=0,
                         metrics={length: {"minADE_6": 1.0}}, config_hash=hash_, checkpoint="model.pt",
                         checkpoint_sha256=file_sha256(checkpoint)))
    return store.record_path("sim-av2", "ori", hash_, 0)


def write_ori_record(runs_dir: Path) -> Path:
    """Ori's record (untrained weights) for ``--preset smoke`` on sim-av2, seed 0, under the config
    hash the runner builds; returns its ``record.json``."""
    from lengthbench.core.config import RunConfig
    from lengthbench.engine.records import ResultStore, config_hash
    from lengthbench.engine.runner import build_method

    method, _, _, config = build_method(RunConfig(method="ori", dataset="sim-av2", preset="smoke",
                                                  runs_dir=str(runs_dir)))
    return save_ori_record(ResultStore(runs_dir), config, config_hash(config), method.state_dict(), 50)
