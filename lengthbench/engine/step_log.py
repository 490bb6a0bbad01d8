"""The step log: one CSV row per optimiser step (``logs/<stage>.csv``), mirrored to TensorBoard.

The CSV is the durable training history (a resumed run first drops the rows its checkpoint does
not hold, then appends); TensorBoard (``tensorboard/<stage>``) is written too when the optional
``tensorboard`` package is installed. Only rank 0 writes. Columns: ``epoch``, ``step``, ``lr``,
``updates``, then the step's values in natural order (``natural_key``: ``pred_L5`` before
``pred_L10``); a stage's columns are those of its first row (later rows fill them by name).
"""

from __future__ import annotations

import csv
import io
import re
from pathlib import Path
from typing import Any, Mapping, Optional

from lengthbench.core.io import atomic_write_text

__all__ = ["StepLog", "natural_key"]

_LEADING: tuple[str, ...] = ("epoch", "step", "lr", "updates")


def natural_key(name: str) -> tuple:
    """Sort key that orders the numbers inside names by value: ``pred_L5 < pred_L10 < pred_L15``."""
    return tuple((0, int(part), "") if part.isdigit() else (1, 0, part) for part in re.split(r"(\d+)", name) if part)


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
        self._fields: dict[str, list[str]] = {}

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
        fields = self._header(stage) or (list(rows[0]) if rows else [])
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
        fields = self._header(stage)
        new = fields is None
        if fields is None:
            fields = [k for k in _LEADING if k in row] + sorted((k for k in row if k not in _LEADING), key=natural_key)
            self._fields[stage] = fields
        with path.open("a", newline="") as handle:
            writer = csv.DictWriter(handle, fieldnames=fields, extrasaction="ignore")
            if new:
                writer.writeheader()
            writer.writerow(row)

    def _header(self, stage: str) -> Optional[list[str]]:
        """The stage's columns: as first written (kept in memory), or the existing file's header."""
        if stage not in self._fields:
            path = self.path(stage)
            if not path.is_file() or path.stat().st_size == 0:
                return None
            with path.open(newline="") as handle:
                header = next(csv.reader(handle), None)
            if not header:
                return None
            self._fields[stage] = header
        return self._fields[stage]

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
