"""The step log: one CSV row per optimiser step (``logs/<stage>.csv``), mirrored to TensorBoard.

The CSV is the durable training history (a resumed run first drops the rows its checkpoint does
not hold, then appends); TensorBoard (``tensorboard/<stage>``) is written too when the optional
``tensorboard`` package is installed. Only rank 0 writes.
"""

from __future__ import annotations

import csv
import io
from pathlib import Path
from typing import Any, Mapping

from lengthbench.core.io import atomic_write_text

__all__ = ["StepLog"]


class StepLog:
    """The step logs of one run's stages under ``run_dir``.

    Args:
        run_dir: the run's folder (``logs/`` and ``tensorboard/`` go inside).
        enabled: False on ranks other than 0 (nothing is written there).
    """

    def __init__(self, run_dir: Path, enabled: bool = True) -> None:
        self.run_dir = Path(run_dir)
        self.enabled = enabled
        self._tb_writers: dict[str, Any] = {}

    def path(self, stage: str) -> Path:
        return self.run_dir / "logs" / f"{stage}.csv"

    def rows(self, stage: str) -> list[dict[str, str]]:
        """The stage's rows (values as text), in step order; ``[]`` when it has no log."""
        path = self.path(stage)
        if not path.is_file():
            return []
        with path.open(newline="") as handle:
            return list(csv.DictReader(handle))

    def truncate(self, stage: str, last_step: int) -> None:
        """Drop the rows of steps after ``last_step`` (a killed run logged steps its last
        checkpoint does not hold; the resumed run logs them again)."""
        if not self.enabled:
            return
        rows = self.rows(stage)
        kept = [row for row in rows if int(row["step"]) <= last_step]
        if len(kept) == len(rows):
            return
        fields = list(rows[0]) if rows else []
        buffer = io.StringIO()
        writer = csv.DictWriter(buffer, fieldnames=fields)
        writer.writeheader()
        writer.writerows(kept)
        atomic_write_text(self.path(stage), buffer.getvalue())

    def append(self, stage: str, row: Mapping[str, Any]) -> None:
        """One row (``epoch``, ``step``, ``lr`` and the step's values)."""
        if not self.enabled:
            return
        self._tensorboard(stage, row)
        path = self.path(stage)
        path.parent.mkdir(parents=True, exist_ok=True)
        new = not path.exists()
        with path.open("a", newline="") as handle:
            writer = csv.DictWriter(handle, fieldnames=list(row), extrasaction="ignore")
            if new:
                writer.writeheader()
            writer.writerow(row)

    def flush(self, stage: str) -> None:
        """Flush the stage's TensorBoard writer (once per epoch, not on every step)."""
        if self._tb_writers.get(stage) is not None:
            self._tb_writers[stage].flush()

    def _tensorboard(self, stage: str, row: Mapping[str, Any]) -> None:
        writer = self._tb_writers.get(stage)
        if writer is None and stage not in self._tb_writers:
            try:
                from torch.utils.tensorboard import SummaryWriter
            except ImportError:  # optional: the CSV log is the record
                writer = None
            else:
                writer = SummaryWriter(log_dir=str(self.run_dir / "tensorboard" / stage))
            self._tb_writers[stage] = writer
        if writer is None:
            return
        step = int(row["step"])
        for key, value in row.items():
            if key not in ("epoch", "step"):
                writer.add_scalar(key, float(value), step)
