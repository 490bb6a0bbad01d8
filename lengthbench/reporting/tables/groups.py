"""Run records → groups of seeds (one method × dataset × config), and choosing one config per row.

A ``RunGroup`` holds the seeds of one (dataset, method, config hash); its ``stat`` is the seed
statistic a cell shows. When a dataset holds several configs of one method for a table,
``choose_configs`` keeps the one with the most seeds (then the newest) and names the others in a
note — per training setup (preset and budget protocol, ``tables.budget``), so runs of another
setup are kept for their own section, never swapped in silently. ``NoRecords`` is what a table
kind raises when it has nothing to show.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Iterable, Optional, Sequence

from lengthbench.core.errors import DataError, UserError
from lengthbench.engine.records import ResultStore, RunRecord, runs_root
from lengthbench.reporting.tables.budget import TrainingSetup, record_setup
from lengthbench.reporting.tables.model import Caveat, SeedRun, Stat

__all__ = ["NoRecords", "RunGroup", "record_caveats", "group_records", "load_records", "select_setup", "setups_in",
           "require_groups", "check_records_found", "empty_store_message",
           "choose_configs", "ordered_datasets", "on_demo_with_default_lengths"]


class NoRecords(UserError):
    """A table kind has nothing to show; the message says which command writes what it needs.

    ``command`` is that command without ``--dataset`` / ``--preset`` / ``--runs-dir``: ``hint`` adds
    the ones the table was asked for (``build_tables``), so the command it suggests writes records that
    the same table would read. ``dataset`` is the example dataset when none was asked for; ``note``
    stands between the command and "writes them"; ``presets``: whether the command takes ``--preset``.
    """

    def __init__(self, reason: str, command: Optional[str] = None, dataset: Optional[str] = None,
                 note: str = "", presets: bool = True) -> None:
        self.reason, self.command, self.dataset, self.note, self.presets = reason, command, dataset, note, presets
        super().__init__(self.hint())

    def hint(self, dataset: Optional[str] = None, preset: Optional[str] = None,
             runs_dir: Optional[Path] = None) -> str:
        """The message, its command completed with the dataset, preset and runs root given."""
        if self.command is None:
            return self.reason
        options = [f"--dataset {dataset or self.dataset}"] if dataset or self.dataset else []
        if preset and self.presets:
            options.append(f"--preset {preset}")
        if runs_dir is not None and Path(runs_dir) != runs_root():
            options.append(f"--runs-dir {runs_dir}")
        command = " ".join([self.command, *options])
        return f"{self.reason}; `{command}` {self.note + ' ' if self.note else ''}writes them"


@dataclass
class RunGroup:
    """The seeds of one method × dataset × config.

    Attributes:
        records: one RunRecord per seed (sorted by seed); ``run_dirs`` their folders.
    """

    dataset: str
    method: str
    config_hash: str
    records: list[RunRecord]
    run_dirs: list[Path] = field(default_factory=list)

    @property
    def config(self) -> dict:
        return self.records[0].config

    @property
    def backbone(self) -> Optional[str]:
        return self.config.get("backbone")

    @property
    def protocol_name(self) -> str:
        return str(self.records[0].protocol.get("name", ""))

    @property
    def standard_lengths(self) -> tuple[int, ...]:
        return tuple(int(x) for x in self.records[0].protocol.get("lengths", ()))

    @property
    def t_obs(self) -> int:
        protocol = self.records[0].protocol
        return int(protocol.get("t_obs") or max(self.standard_lengths or max(self.records[0].metrics)))

    @property
    def train_lengths(self) -> Optional[tuple[int, ...]]:
        lengths = self.config.get("train_lengths")
        return tuple(int(x) for x in lengths) if lengths is not None else None

    @property
    def default_lengths(self) -> bool:
        """Trained on the protocol's standard lengths (or trains nothing)."""
        return self.train_lengths is None or not self.standard_lengths or self.train_lengths == self.standard_lengths

    @property
    def setup(self) -> Optional[TrainingSetup]:
        """The preset and budget protocol the seeds trained under (None: the method trains nothing)."""
        return record_setup(self.records[0])

    @property
    def newest(self) -> str:
        return max(r.created_at for r in self.records)

    def _tables(self, backfill: bool) -> list[dict]:
        return [r.backfill_metrics if backfill else r.metrics for r in self.records]

    def lengths(self, backfill: bool = False) -> set[int]:
        return set().union(*(set(t) for t in self._tables(backfill)))

    def seed_runs(self, obs_len: int, metric: str, backfill: bool = False) -> tuple[SeedRun, ...]:
        """The seeds with a value of ``metric`` at ``obs_len``: folder, value and sample count.

        Raises:
            DataError: a seed's value is not finite (a record built in memory; loaded records
                are validated), naming the record — never dropped from the seed statistic.
        """
        runs = []
        for record, run_dir, table in zip(self.records, self._dirs(), self._tables(backfill), strict=True):
            if metric not in table.get(obs_len, {}):
                continue
            value = float(table[obs_len][metric])
            if not math.isfinite(value):
                raise DataError(record.location or f"{self.dataset}/{self.method}/{record.run_id}",
                                f"{'backfill_' if backfill else ''}metrics[{obs_len}][{metric}] is {value} "
                                "(not finite); rerun eval")
            count = table[obs_len].get("count")
            runs.append(SeedRun(record.seed, run_dir, value, float(count) if count is not None else None))
        return tuple(runs)

    def _dirs(self) -> list[Optional[Path]]:
        return list(self.run_dirs) if len(self.run_dirs) == len(self.records) else [None] * len(self.records)

    def stat(self, obs_len: int, metric: str, backfill: bool = False) -> Optional[Stat]:
        """The seed statistic of ``metric`` at ``obs_len`` over the seeds that have it (None when
        none has; ``seed_runs`` names them; a non-finite value is a ``DataError``)."""
        return Stat.of([run.value for run in self.seed_runs(obs_len, metric, backfill)])

    def lacking(self, obs_len: int, metric: str, backfill: bool = False) -> list[int]:
        """Seeds evaluated at ``obs_len`` whose record has no ``metric`` there (older records)."""
        return [record.seed for record, table in zip(self.records, self._tables(backfill), strict=True)
                if obs_len in table and metric not in table[obs_len]]

    def caveats(self) -> list[Caveat]:
        """Every seed's ``record.notes["caveats"]``."""
        return [Caveat(self.dataset, r.seed, text) for r in self.records for text in record_caveats(r)]


def record_caveats(record: RunRecord) -> list[str]:
    """The human-readable caveats a method recorded (``record.notes["caveats"]``: a list of strings;
    a lone string counts as one), without empty or repeated ones."""
    value = record.notes.get("caveats") or []
    texts = list(value) if isinstance(value, (list, tuple)) else [value]
    return list(dict.fromkeys(" ".join(str(text).split()) for text in texts if str(text).strip()))


def group_records(records: Iterable[RunRecord], store: ResultStore) -> list[RunGroup]:
    """Records grouped by (dataset, method, config hash), seeds sorted; groups in a stable order."""
    groups: dict[tuple[str, str, str], RunGroup] = {}
    for record in sorted(records, key=lambda r: (r.dataset, r.method, r.config_hash, r.seed)):
        key = (record.dataset, record.method, record.config_hash)
        group = groups.setdefault(key, RunGroup(record.dataset, record.method, record.config_hash, []))
        group.records.append(record)
        group.run_dirs.append(store.run_dir(record.dataset, record.method, record.config_hash, record.seed))
    return list(groups.values())


def load_records(store: ResultStore, datasets: Optional[Sequence[str]] = None, preset: Optional[str] = None,
                 budget: Optional[str] = None) -> list[RunRecord]:
    """Complete records of the given datasets (all when None), of one preset and budget protocol
    when given (``select_setup``); may be empty."""
    records = store.find() if not datasets else [r for dataset in datasets for r in store.find(dataset=dataset)]
    return select_setup(records, preset, budget)


def select_setup(records: Iterable[RunRecord], preset: Optional[str] = None,
                 budget: Optional[str] = None) -> list[RunRecord]:
    """The records trained under preset ``preset`` and budget protocol ``budget`` (None: any), and
    those of methods that train nothing (cv: no setup, they join every table)."""
    kept = []
    for record in records:
        setup = record_setup(record)
        if setup is None or ((preset is None or setup.preset == preset)
                             and (budget is None or setup.budget == budget)):
            kept.append(record)
    return kept


def check_records_found(store: ResultStore, records: Sequence[RunRecord], datasets: Optional[Sequence[str]],
                        preset: Optional[str], budget: Optional[str], need_any: bool = True) -> None:
    """A ``UserError`` when a ``--preset`` / ``--budget`` filter matched no trained run (naming the
    setups the store holds), or, with ``need_any``, when there is no record at all (naming the command
    that writes some); ``records`` is what ``load_records(store, datasets, preset, budget)`` returned."""
    if (preset or budget) and not any(record_setup(r) for r in records):
        everything = load_records(store, datasets)
        if everything:
            wanted = ", ".join(p for p in (preset and f"preset {preset}", budget and f"budget {budget}") if p)
            there = "; ".join(setups_in(everything)) or "none (only methods that train nothing)"
            raise UserError(f"no run records of {wanted} under {store.root}; the training setups there: {there}")
    if need_any and not records:
        raise UserError(empty_store_message(store, datasets, preset))


def empty_store_message(store: ResultStore, datasets: Optional[Sequence[str]], preset: Optional[str] = None) -> str:
    """No record at all: the command that writes some where this command reads (its dataset, preset, runs root)."""
    where = f" for dataset {','.join(datasets)}" if datasets else ""
    missing = "" if store.root.is_dir() else " (no such folder)"
    hint = NoRecords(f"no run records under {store.root}{missing}{where}", "lengthbench compare --methods ori,it,tapd",
                     dataset=(datasets or ["sim-av2"])[0], note="(or `lengthbench run`)")
    return hint.hint(preset=preset, runs_dir=store.root) + ", or point --runs-dir at an existing runs folder"


def setups_in(records: Iterable[RunRecord]) -> list[str]:
    """The training setups of ``records`` (labels, sorted), for a message that names what there is."""
    setups = {s for s in map(record_setup, records) if s is not None}
    return [s.label for s in sorted(setups, key=lambda s: s.sort_key)]


def require_groups(groups: Sequence[RunGroup], reason: str, command: Optional[str] = None,
                   dataset: str = "sim-av2", note: str = "") -> None:
    """``NoRecords(reason, command, …)`` when ``groups`` is empty."""
    if not groups:
        raise NoRecords(reason, command, dataset, note)


def on_demo_with_default_lengths(group: RunGroup) -> bool:
    """The groups most tables show: the ``demo`` backbone (or none) and the default training lengths."""
    return group.backbone in (None, "demo") and group.default_lengths


def choose_configs(groups: Sequence[RunGroup], key: Callable[[RunGroup], tuple], notes: list[str]) -> list[RunGroup]:
    """One group per ``(dataset, key(group), training setup)``: most seeds, then newest; the others
    are named in ``notes``."""
    chosen: dict[tuple, list[RunGroup]] = {}
    for group in groups:
        chosen.setdefault((group.dataset, key(group), group.setup), []).append(group)
    kept = []
    for (dataset, _, _), candidates in chosen.items():
        candidates.sort(key=lambda g: (len(g.records), g.newest), reverse=True)
        kept.append(candidates[0])
        if len(candidates) > 1:
            others = ", ".join(g.config_hash for g in candidates[1:])
            seeds = len(candidates[0].records)
            notes.append(f"{candidates[0].method} on {dataset}: showing config {candidates[0].config_hash} "
                         f"({seeds} seed{'s' if seeds != 1 else ''}); also in the store: {others}")
    return kept


def _dataset_rank(groups: Sequence[RunGroup], dataset: str) -> tuple[int, str]:
    protocol = next((g.protocol_name for g in groups if g.dataset == dataset), "")
    return ({"av2": 0, "av1": 1}.get(protocol, 2), dataset)


def ordered_datasets(groups: Sequence[RunGroup]) -> list[str]:
    """Datasets of the groups, AV2-protocol ones first (left), then AV1, then others."""
    return sorted({g.dataset for g in groups}, key=lambda d: _dataset_rank(groups, d))
