"""A complete, untrained Ori record of the smoke preset's config (what ``record_finder`` finds)."""

from __future__ import annotations

from pathlib import Path


def write_ori_record(runs_dir: Path) -> Path:
    """Write Ori's record (untrained weights, a verifiable ``model.pt``) for ``--preset smoke`` on
    sim-av2, seed 0, under the config hash the runner builds; returns its ``record.json``."""
    from lengthbench.core.config import RunConfig
    from lengthbench.engine.checkpoint import CHECKPOINT_VERSION, atomic_torch_save
    from lengthbench.engine.records import ResultStore, RunRecord, config_hash, file_sha256
    from lengthbench.engine.runner import build_method

    method, _, _, config = build_method(RunConfig(method="ori", dataset="sim-av2", preset="smoke",
                                                  runs_dir=str(runs_dir)))
    store, hash_ = ResultStore(runs_dir), config_hash(config)
    checkpoint = store.run_dir("sim-av2", "ori", hash_, 0) / "model.pt"
    atomic_torch_save({"checkpoint_version": CHECKPOINT_VERSION, "method": "ori", "config_hash": hash_,
                       "modules": method.state_dict()}, checkpoint)
    store.save(RunRecord(method="ori", dataset="sim-av2", protocol={}, config=config, seed=0,
                         metrics={50: {"minADE_6": 1.0}}, config_hash=hash_, checkpoint="model.pt",
                         checkpoint_sha256=file_sha256(checkpoint)))
    return store.record_path("sim-av2", "ori", hash_, 0)
