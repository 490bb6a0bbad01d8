"""Checkpoint files: atomic writes, checked loads, and the training state that makes a resume exact.

A training checkpoint (``checkpoints/<stage>/latest.pt`` after every epoch and every N steps,
``final.pt`` when the stage is done) holds the modules, the optimiser, the GradScaler, every RNG
state and where in the epoch training stopped, plus the run's identity (method, config hash) and
protocol, so that a checkpoint of another run is refused rather than silently resumed, and the
stage's progress (updates, samples, seconds and val curve so far), so that a resumed run counts
the work its model holds exactly once.
"""

from __future__ import annotations

import random
from pathlib import Path
from typing import Any, Mapping, Optional

import numpy as np
import torch
from torch import nn

from lengthbench.core.errors import UserError
from lengthbench.core.io import atomic_write_with

__all__ = ["CHECKPOINT_VERSION", "atomic_torch_save", "load_checkpoint", "rng_state", "set_rng_state",
           "StageCheckpoints"]

CHECKPOINT_VERSION = 1


def atomic_torch_save(obj: Any, path: Path) -> None:
    """``torch.save`` through the atomic writer: a checkpoint is whole or absent."""
    atomic_write_with(path, lambda tmp: torch.save(obj, tmp))


def load_checkpoint(path: Path) -> dict[str, Any]:
    """Load a checkpoint as untrusted input (``weights_only=True``); one-line error if unusable."""
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except FileNotFoundError:
        raise UserError(f"{path}: checkpoint not found") from None
    except Exception as error:  # torch raises several types for corrupt or foreign files
        first = str(error).strip().splitlines()[0] if str(error).strip() else type(error).__name__
        raise UserError(f"{path}: not a readable lengthbench checkpoint ({first[:160]}); delete it and rerun") from None
    if not isinstance(state, dict) or state.get("checkpoint_version") != CHECKPOINT_VERSION:
        version = state.get("checkpoint_version") if isinstance(state, dict) else "?"
        raise UserError(f"{path}: not a lengthbench checkpoint (version {version}); delete it and rerun")
    return state


def rng_state() -> dict[str, Any]:
    """Every RNG a training step draws from (torch, numpy, Python, CUDA), as tensors."""
    return {
        "torch": torch.get_rng_state(),
        "numpy": torch.from_numpy(np.frombuffer(np.random.get_state()[1].tobytes(), dtype=np.uint8).copy()),
        "numpy_pos": int(np.random.get_state()[2]),
        "python": torch.tensor(list(random.getstate()[1]), dtype=torch.int64),
        "cuda": torch.cuda.get_rng_state_all() if torch.cuda.is_available() else [],
    }


def set_rng_state(state: Mapping[str, Any]) -> None:
    """Restore what ``rng_state`` saved."""
    torch.set_rng_state(state["torch"])
    keys = np.frombuffer(state["numpy"].numpy().tobytes(), dtype=np.uint32)
    np.random.set_state(("MT19937", keys, int(state["numpy_pos"]), 0, 0.0))
    python_state = tuple(int(x) for x in state["python"].tolist())
    random.setstate((3, python_state, None))
    if torch.cuda.is_available() and state.get("cuda"):
        torch.cuda.set_rng_state_all(state["cuda"])


class StageCheckpoints:
    """The checkpoints of one run's stages under ``run_dir/checkpoints/<stage>/``.

    Args:
        run_dir: the run's folder.
        protocol_name: stored in every checkpoint; one of another protocol is refused.
        identity: a dict (method, config hash) stored in every checkpoint and checked on load.
    """

    def __init__(self, run_dir: Path, protocol_name: str = "", identity: Optional[Mapping[str, Any]] = None) -> None:
        self.run_dir = Path(run_dir)
        self.protocol_name = protocol_name
        self.identity = dict(identity or {})

    def folder(self, stage: str) -> Path:
        return self.run_dir / "checkpoints" / stage

    def final(self, stage: str) -> Path:
        """Written when the stage is done: its presence means "trained"."""
        return self.folder(stage) / "final.pt"

    def latest(self, stage: str) -> Path:
        """The newest mid-stage state (every epoch, every N steps)."""
        return self.folder(stage) / "latest.pt"

    def save(self, path: Path, stage: str, modules: Mapping[str, nn.Module], optimizer: torch.optim.Optimizer,
             scaler: Optional[torch.amp.GradScaler], epoch: int, step_in_epoch: int,
             rng_by_rank: Optional[list] = None, progress: Optional[Mapping[str, Any]] = None) -> None:
        """Everything a resume needs, at the start of ``(epoch, step_in_epoch)``; ``rng_by_rank``:
        every process's RNG state (multi-process runs), else this process's; ``progress``: the
        stage's counts so far (plain numbers, lists and dicts)."""
        state = {
            "checkpoint_version": CHECKPOINT_VERSION,
            "stage": stage,
            "protocol": self.protocol_name,
            "identity": dict(self.identity),
            "epoch": epoch,
            "step_in_epoch": step_in_epoch,
            "modules": {name: module.state_dict() for name, module in modules.items()},
            "optimizer": optimizer.state_dict(),
            "scaler": scaler.state_dict() if scaler is not None else {},
            "rng": rng_state(),
            "rng_by_rank": rng_by_rank or [],
            "progress": dict(progress or {}),
        }
        atomic_torch_save(state, path)

    def load_checked(self, path: Path) -> dict[str, Any]:
        """The checkpoint at ``path``, refused (UserError) when it belongs to another run or protocol."""
        state = load_checkpoint(path)
        if state.get("identity") != self.identity or state.get("protocol") != self.protocol_name:
            raise UserError(f"{path}: checkpoint belongs to {state.get('identity')} ({state.get('protocol')}), "
                            f"not to this run {self.identity} ({self.protocol_name}); use another --runs-dir or "
                            "delete it")
        return state

    def load_modules(self, path: Path, modules: Mapping[str, nn.Module]) -> dict[str, Any]:
        """Load the modules' weights from a checked checkpoint; returns the whole state."""
        state = self.load_checked(path)
        for name, module in modules.items():
            module.load_state_dict(state["modules"][name])
        return state

    def restore(self, path: Path, modules: Mapping[str, nn.Module], optimizer: torch.optim.Optimizer,
                scaler: Optional[torch.amp.GradScaler], rank: int = 0) -> tuple[int, int, dict[str, Any]]:
        """Load modules, optimiser, scaler and this ``rank``'s RNG states; returns ``(epoch,
        step_in_epoch, progress)``: where to continue and the stage's counts at that point."""
        state = self.load_modules(path, modules)
        optimizer.load_state_dict(state["optimizer"])
        if scaler is not None and state.get("scaler"):
            scaler.load_state_dict(state["scaler"])
        by_rank = state.get("rng_by_rank") or []
        set_rng_state(by_rank[rank] if rank < len(by_rank) else state["rng"])
        return int(state["epoch"]), int(state["step_in_epoch"]), dict(state.get("progress") or {})
