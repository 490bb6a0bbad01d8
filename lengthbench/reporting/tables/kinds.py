"""``lengthbench tables``: one registry of table kinds, and building them from run records (never trains).

A kind is a name, a builder ``TableInputs -> Table``, and its place among the kinds (``order``);
``register_table_kind`` adds one, ``table_kinds()`` lists them in order (what ``--kind all``
builds), ``table_kind(name)`` finds one, ``build_tables`` builds the named ones. Plugins register
their own kinds when their package is imported; a name not registered yet, and every listing,
first imports the registry's plugin modules (``lengthbench.core.registry.load_plugins``). Kinds:

- ``compare`` (``tables.compare``): methods × observation lengths, datasets side by side.
- ``ablation``, ``combination``, ``backfill``: TaPD's tables, registered by ``tapd.tables``.
- ``efficiency`` (``tables.efficiency``): params (M), FLOPs (G), latency (ms) from
  ``<runs>/<dataset>/efficiency/*.json``; needs no run records.
- ``fixed-length`` (``tables.fixed_length``): the full history beside the paper's published rows.
- ``plugplay`` (``tables.plugplay``): methods on ``hivt`` beside the same methods on ``demo``.

Choices shared by the kinds built from run records: when a dataset holds several configs of one
method for a table, the one with the most seeds (then the newest) is shown and a note names the
others (``tables.groups``); ``--preset``/``--budget`` keep the runs of one training setup, and a
table of several setups gives each its own section (its caption names them and the seeds). Cells
are ``mean ± std`` over seeds (sample std). Best is bold and second underlined (``x*`` when
printed) per column, metric and section (lower is better, compared at the printed
precision; ties share a mark). Each best's lead over the second is tested on the runs' per-sample
files (``tables.significance``: seeds as the unit with ≥ 2 seeds of each, Holm-adjusted within the
table): an unmarked best leads significantly, ``†`` marks a lead that is not significant and ``°``
one that is untested (the reason footnoted). A value over fewer seeds than its row has says "2 of
3 seeds". Every such
table carries the footnotes of ``tables.footnotes`` (minADE conventions, values a record lacks,
method caveats). Rows are labelled and ordered by the method classes (``reporting.methods``).
"""

from __future__ import annotations

import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Optional, Sequence

from lengthbench.core.errors import UserError
from lengthbench.core.registry import Registry, load_plugins
from lengthbench.engine.records import ResultStore
from lengthbench.reporting.tables.compare import build_compare
from lengthbench.reporting.tables.efficiency import build_efficiency
from lengthbench.reporting.tables.fixed_length import build_fixed_length
from lengthbench.reporting.tables.groups import (
    NoRecords,
    RunGroup,
    check_records_found,
    empty_store_message,
    group_records,
    load_records,
)
from lengthbench.reporting.tables.model import Table
from lengthbench.reporting.tables.output import check_formats, write_index, write_tables
from lengthbench.reporting.tables.plugplay import build_plugplay
from lengthbench.reporting.tables.rows import DEFAULT_METRICS

__all__ = ["TableInputs", "TableKind", "TABLE_KINDS", "register_table_kind", "table_kind", "table_kinds",
           "build_tables", "make_tables"]


@dataclass(frozen=True)
class TableInputs:
    """What a kind's builder gets.

    Attributes:
        store: the runs folder.
        groups: the run records of the chosen datasets, grouped by seeds (``tables.groups``).
        datasets: the datasets asked for, or else every dataset with records or efficiency records.
        metrics: the cell metrics (``--metric``).
    """

    store: ResultStore
    groups: Sequence[RunGroup]
    datasets: Sequence[str]
    metrics: tuple[str, ...]


@dataclass(frozen=True)
class TableKind:
    """A registered table kind. ``needs_records``: it is built from run records (else from other
    files, like ``efficiency``), so an empty runs folder is an error only for such kinds."""

    name: str
    build: Callable[[TableInputs], Table]
    order: int = 100
    needs_records: bool = True


TABLE_KINDS: Registry = Registry("table kind")


def register_table_kind(name: str, build: Callable[[TableInputs], Table], *, order: int = 100,
                        needs_records: bool = True) -> TableKind:
    """Add a kind (a duplicate name is refused); ``order`` places it among the kinds (lower first)."""
    kind = TableKind(name, build, order, needs_records)
    TABLE_KINDS.add(name, kind)
    return kind


def table_kind(name: str) -> TableKind:
    """The kind ``name`` (plugins imported first when it is not registered yet); an unknown name is
    the registry's error, naming the known kinds."""
    if name not in TABLE_KINDS:
        load_plugins()
    return TABLE_KINDS.get(name)


def table_kinds() -> tuple[str, ...]:
    """Every kind's name (plugins imported), by ``order`` then name: what ``--kind all`` builds."""
    load_plugins()
    return tuple(sorted(TABLE_KINDS.names(), key=lambda name: (TABLE_KINDS.get(name).order, name)))


register_table_kind("compare", lambda inputs: build_compare(inputs.groups, inputs.metrics), order=10)
register_table_kind("efficiency", lambda inputs: build_efficiency(inputs.store, inputs.datasets), order=50,
                    needs_records=False)
register_table_kind("fixed-length", lambda inputs: build_fixed_length(inputs.groups), order=60)
register_table_kind("plugplay", lambda inputs: build_plugplay(inputs.groups, inputs.metrics), order=70)


def _stderr(text: str) -> None:
    print(text, file=sys.stderr)


def build_tables(store: ResultStore, kinds: Sequence[str], datasets: Optional[Sequence[str]] = None,
                 metrics: tuple[str, ...] = DEFAULT_METRICS, strict: bool = True,
                 log: Callable[[str], None] = _stderr, preset: Optional[str] = None,
                 budget: Optional[str] = None) -> list[Table]:
    """Build each kind from the store. ``strict``: a kind without data is an error (else it is skipped
    with a line on ``log``). ``preset``/``budget``: only runs of that preset and budget protocol
    (``--preset``, ``--budget``; runs that train nothing join them). An unknown kind is the
    registry's error, naming the known ones."""
    chosen = [table_kind(kind) for kind in kinds]
    records = load_records(store, datasets, preset, budget)
    check_records_found(store, records, datasets, preset, budget,
                        need_any=all(kind.needs_records for kind in chosen))
    groups = group_records(records, store)
    with_efficiency = {p.parent.name for p in store.root.glob("*/efficiency")}
    all_datasets = list(datasets or sorted(with_efficiency | {g.dataset for g in groups}))
    inputs = TableInputs(store, groups, all_datasets, metrics)
    tables, reasons = [], []
    for kind in chosen:
        try:
            tables.append(kind.build(inputs))
        except NoRecords as error:
            # the suggested command writes what this very table reads: its dataset, preset and runs root
            message = error.hint(datasets[0] if datasets and len(datasets) == 1 else None, preset, store.root)
            if strict:
                raise UserError(empty_store_message(store, datasets, preset) if not records else message) from None
            reasons.append(message)
            log(f"skipped {message}")
    if not tables:
        raise UserError(empty_store_message(store, datasets, preset) if not records else "; ".join(reasons))
    return tables


def make_tables(store: ResultStore, kinds: Optional[Sequence[str]], datasets: Optional[Sequence[str]],
                metrics: tuple[str, ...], fmt: str | Sequence[str], out: Optional[Path], invocation: Sequence[str],
                log: Callable[[str], None] = _stderr, preset: Optional[str] = None,
                budget: Optional[str] = None) -> list[Path]:
    """``lengthbench tables``: build ``kinds`` (None: every kind, skipping those without data) of the
    runs of ``preset``/``budget`` (None: all), print them or write them into ``out`` in each format of
    ``fmt`` (one or several of ``md``, ``tex``, ``csv``) with a README naming ``invocation``; the
    written paths."""
    formats = (fmt,) if isinstance(fmt, str) else tuple(fmt)
    check_formats(formats)
    if len(formats) > 1 and out is None:
        raise UserError(f"--format {','.join(formats)}: several formats need --out DIR (printed, they would run "
                        "into one another)")
    tables = build_tables(store, kinds or table_kinds(), datasets, metrics, strict=kinds is not None, log=log,
                          preset=preset, budget=budget)
    written = [path for one in formats for path in write_tables(tables, one, out)]
    if out is not None:
        written.append(write_index(Path(out), load_records(store, datasets, preset, budget), invocation,
                                   [p.name for p in written]))
    for path in written:
        log(f"wrote {path}")
    return written
