"""``lengthbench tables``: the TaPD paper's tables, rendered from run records only (never trains).

Kinds (``KINDS``), each a function ``build_<kind>`` returning a ``Table``:

- ``compare``: methods × observation lengths, ``minADE_6/minFDE_6`` cells (``--metric``), datasets
  side by side (AV2-protocol datasets left, AV1 right). Ablation variants (``tapd-ps``,
  ``tapd-oaf``), non-default training lengths and backbones other than ``demo`` are left to
  their own tables.
- ``ablation``: PS / PKD / TBM check marks × lengths, from ``it``, ``tapd-ps``, ``tapd-oaf``, ``tapd``.
- ``combination``: ``it`` and ``tapd`` trained on different ``train_lengths`` × lengths.
- ``backfill``: ``RunRecord.backfill_metrics`` (the reconstructed hidden past) per short length.
- ``efficiency``: params (M), FLOPs (G), latency (ms) from ``<runs>/<dataset>/efficiency/*.json``
  (``lengthbench.reporting.tables.efficiency``).
- ``fixed-length``: minFDE_6 / minADE_6 / MR_6 at the full history, our rows above the paper's
  published rows (``leaderboards/reference``), which are marked as numbers on other data. Both use
  the paper's minADE convention (min over modes, our ``minADE_6_indep``; see ``lengthbench.core.metrics``).
- ``plugplay``: methods on the ``hivt`` backbone beside the same methods on ``demo``.

Choices: when a dataset holds several configs of one method for a table, the one with the most
seeds (then the newest) is shown and a note names the others. Cells are ``mean ± std`` over
seeds (sample std). Best is bold and second underlined per column, metric and section (lower is
better, compared at the printed precision; ties share a mark). Where both have per-sample files
(``lengthbench.reporting.statistics``), the best's lead over the second is tested and a ``†`` marks a
lead that is not significant (p ≥ 0.05).

Footnotes (``add_footnotes``, every kind built from run records): each minADE column's convention
(official: ADE of the lowest-FDE mode; ``_indep``: the paper's min over modes); ``—`` for a value
a record lacks (written before lengthbench reported that metric), never replaced by another
metric; and the caveats methods record in ``record.notes["caveats"]`` (a list of strings), marked
``[c1]`` … after the row's name and printed once per distinct text, naming the row, method,
dataset and seeds.
"""

from __future__ import annotations

import argparse
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Final, Iterable, Mapping, Optional, Sequence

from lengthbench.core.errors import UserError
from lengthbench.core.metrics import INDEPENDENT, OFFICIAL, ade_convention, metric_keys, paper_key
from lengthbench.engine.records import ResultStore, RunRecord, atomic_write_text
from lengthbench.reporting.statistics import DEFAULT_ALPHA, PerSample, compare_runs, load_per_sample, per_sample_key
from lengthbench.reporting.tables.efficiency import EfficiencyRow, efficiency_dir, load_efficiency
from lengthbench.reporting.tables.model import Caveat, Column, Entry, Row, Stat, Table, rank_table
from lengthbench.reporting.tables.reference import load_reference, reference_metric
from lengthbench.reporting.tables.render import FORMATS, UNAVAILABLE, render, render_csv

__all__ = [
    "KINDS", "DEFAULT_METRICS", "NoRecords", "RunGroup", "group_records", "parse_metrics", "method_label",
    "compare_groups", "method_sort_key",
    "build_compare", "build_ablation", "build_combination", "build_backfill", "build_efficiency",
    "build_fixed_length", "build_plugplay", "build_tables", "load_records", "attach_tests", "add_footnotes",
    "record_caveats", "tables_from_args",
]

KINDS: Final = ("compare", "ablation", "combination", "backfill", "efficiency", "fixed-length", "plugplay")
DEFAULT_METRICS: Final = ("minADE_6", "minFDE_6")
FIXED_LENGTH_METRICS: Final = ("minFDE_6", "minADE_6", "MR_6")
METHOD_ORDER: Final = ("cv", "ori", "it", "dto", "fln", "lakd", "clls", "tapd-ps", "tapd-oaf", "tapd")
METHOD_LABELS: Final = {"cv": "CV", "ori": "Ori", "it": "IT", "dto": "DTO", "fln": "FLN", "lakd": "LaKD",
                        "clls": "CLLS", "tapd": "TaPD", "tapd-ps": "TaPD-PS", "tapd-oaf": "TaPD-OAF"}
BACKBONE_LABELS: Final = {"demo": "DeMo", "hivt": "HiVT"}
ABLATION_SWITCHES: Final = {"it": (False, False, False), "tapd-ps": (True, False, False),
                            "tapd-oaf": (True, True, False), "tapd": (True, True, True)}
ABLATION_VARIANTS: Final = ("tapd-ps", "tapd-oaf")
CHECK: Final = "✓"
_PUBLISHED_SOURCES: Final = {"av2": "tab:av2_single", "av1": "tab:table_av1"}
_DATASET_NAMES: Final = {"av2": "Argoverse 2 val", "av1": "Argoverse 1 val"}


class NoRecords(UserError):
    """A table kind has nothing to show; the message says which command writes what it needs."""


# ---------------------------------------------------------------------------------------------
# Records → groups of seeds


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
    def newest(self) -> str:
        return max(r.created_at for r in self.records)

    def lengths(self, backfill: bool = False) -> set[int]:
        tables = [r.backfill_metrics if backfill else r.metrics for r in self.records]
        return set().union(*(set(t) for t in tables))

    def stat(self, obs_len: int, metric: str, backfill: bool = False) -> Optional[Stat]:
        """The seed statistic of ``metric`` at ``obs_len`` (None when no seed has it)."""
        tables = [r.backfill_metrics if backfill else r.metrics for r in self.records]
        return Stat.of([t[obs_len][metric] for t in tables if metric in t.get(obs_len, {})])

    def lacking(self, obs_len: int, metric: str, backfill: bool = False) -> list[int]:
        """Seeds evaluated at ``obs_len`` whose record has no ``metric`` there (older records)."""
        seeds = []
        for record in self.records:
            table = record.backfill_metrics if backfill else record.metrics
            if obs_len in table and metric not in table[obs_len]:
                seeds.append(record.seed)
        return seeds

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


def load_records(store: ResultStore, datasets: Optional[Sequence[str]] = None) -> list[RunRecord]:
    """Complete records of the given datasets (all when None); may be empty."""
    if not datasets:
        return store.find()
    return [record for dataset in datasets for record in store.find(dataset=dataset)]


def _empty_store_message(store: ResultStore, datasets: Optional[Sequence[str]]) -> str:
    where = f" for dataset {','.join(datasets)}" if datasets else ""
    example = (datasets or ["sim-av2"])[0]
    return (f"no run records under {store.root}{where}; `lengthbench compare --methods ori,it,tapd --dataset {example}` "
            f"(or `lengthbench run`) writes them, or point --runs-dir at an existing runs folder")


def method_sort_key(method: str) -> tuple[int, str]:
    """Rows in the paper's order (cv, ori, it, dto, fln, lakd, clls, the TaPD variants, tapd), others after."""
    return (METHOD_ORDER.index(method) if method in METHOD_ORDER else len(METHOD_ORDER), method)


def _dataset_rank(groups: Sequence[RunGroup], dataset: str) -> tuple[int, str]:
    protocol = next((g.protocol_name for g in groups if g.dataset == dataset), "")
    return ({"av2": 0, "av1": 1}.get(protocol, 2), dataset)


def _datasets(groups: Sequence[RunGroup]) -> list[str]:
    """Datasets of the groups, AV2-protocol ones first (left), then AV1, then others."""
    return sorted({g.dataset for g in groups}, key=lambda d: _dataset_rank(groups, d))


def method_label(method: str, backbone: Optional[str]) -> str:
    """``DeMo_TaPD``-style row names (``CV`` for methods without a backbone)."""
    name = METHOD_LABELS.get(method, method)
    return f"{BACKBONE_LABELS.get(backbone, backbone)}_{name}" if backbone else name


def _canonical(groups: Sequence[RunGroup], key: Callable[[RunGroup], tuple], notes: list[str]) -> list[RunGroup]:
    """One group per ``(dataset, key(group))``: most seeds, then newest; the others are named in ``notes``."""
    chosen: dict[tuple, list[RunGroup]] = {}
    for group in groups:
        chosen.setdefault((group.dataset, key(group)), []).append(group)
    kept = []
    for (dataset, _), candidates in chosen.items():
        candidates.sort(key=lambda g: (len(g.records), g.newest), reverse=True)
        kept.append(candidates[0])
        if len(candidates) > 1:
            others = ", ".join(g.config_hash for g in candidates[1:])
            notes.append(f"{candidates[0].method} on {dataset}: showing config {candidates[0].config_hash} "
                         f"({len(candidates[0].records)} seeds); also in the store: {others}")
    return kept


def parse_metrics(text: str | Sequence[str], backfill: bool = False) -> tuple[str, ...]:
    """``"minADE_6,minFDE_6"`` → a tuple of metric keys; unknown keys are a UserError."""
    names = [m.strip() for m in (text.split(",") if isinstance(text, str) else text) if m.strip()]
    known = metric_keys((1, 6))
    if not names:
        raise UserError(f"--metric: name at least one metric, e.g. minADE_6,minFDE_6; known: {', '.join(known)}")
    for name in names:
        if name not in known:
            raise UserError(f"--metric {name}: unknown metric; known: {', '.join(known)}")
    return tuple(names)


# ---------------------------------------------------------------------------------------------
# Building methods × lengths tables


@dataclass
class _RowSpec:
    stub: list[str]
    method: str
    groups: dict[str, RunGroup]
    section: str = ""
    setting: str = ""


def _length_columns(groups: Sequence[RunGroup], metrics: tuple[str, ...], backfill: bool,
                    all_lengths: bool, only: Optional[Mapping[str, Sequence[int]]] = None) -> list[Column]:
    """Per dataset (AV2 left), its lengths: the protocol's standard ones present (all present when
    ``all_lengths`` or when none is standard; those of ``only[dataset]`` when given); backfill
    tables keep only lengths below ``t_obs``."""
    columns = []
    for dataset in _datasets(groups):
        mine = [g for g in groups if g.dataset == dataset]
        present = set().union(*(g.lengths(backfill) for g in mine))
        if backfill:
            present = {n for n in present if n < mine[0].t_obs}
        standard = present & set(mine[0].standard_lengths)
        lengths = sorted(present if all_lengths or not standard else standard)
        if only is not None and dataset in only:
            lengths = [n for n in lengths if n in set(only[dataset])]
        columns += [Column(label=f"{n}Ts", metrics=metrics, group=dataset, dataset=dataset, obs_len=n) for n in lengths]
    return columns


def _entry(group: Optional[RunGroup], obs_len: int, metric: str, backfill: bool) -> Entry:
    """The cell entry of ``group``; unavailable (never another metric) when a seed's record lacks ``metric``."""
    if group is None:
        return Entry(metric)
    lacking = group.lacking(obs_len, metric, backfill)
    if lacking:
        which = (f"the record of seed {lacking[0]} predates" if len(lacking) == 1
                 else f"the records of seeds {', '.join(map(str, lacking))} predate")
        return Entry(metric, unavailable=f"{which} {metric}; rerun eval", lacking_seeds=tuple(lacking))
    return Entry(metric, group.stat(obs_len, metric, backfill))


def _build_rows(specs: Sequence[_RowSpec], columns: Sequence[Column], backfill: bool) -> list[Row]:
    rows = []
    for spec in specs:
        cells = [[_entry(spec.groups.get(c.dataset), c.obs_len, m, backfill) for m in c.metrics] for c in columns]
        rows.append(Row(stub=spec.stub, cells=cells, section=spec.section, method=spec.method, setting=spec.setting,
                        config_hashes={d: g.config_hash for d, g in spec.groups.items()},
                        run_dirs={d: list(g.run_dirs) for d, g in spec.groups.items()},
                        caveats=[c for g in spec.groups.values() for c in g.caveats()]))
    return rows


def _rows_by(groups: Sequence[RunGroup], key: Callable[[RunGroup], tuple]) -> dict[tuple, dict[str, RunGroup]]:
    """``{row key: {dataset: group}}`` in the order of the sorted keys."""
    rows: dict[tuple, dict[str, RunGroup]] = {}
    for group in groups:
        rows.setdefault(key(group), {})[group.dataset] = group
    return dict(sorted(rows.items()))


def _seed_note(groups: Sequence[RunGroup]) -> Optional[str]:
    counts = sorted({len(g.records) for g in groups})
    if counts == [1]:
        return "one seed per run"
    return f"mean ± std over seeds ({'/'.join(map(str, counts))} seeds per row; n_seeds in the CSV)"


def _finish(table: Table, groups: Sequence[RunGroup], notes: Sequence[str], backfill: bool = False,
            alpha: float = DEFAULT_ALPHA) -> Table:
    rank_table(table)
    attach_tests(table, backfill=backfill, alpha=alpha)
    note = _seed_note(groups)
    table.notes = ([note] if note else []) + table.notes + list(notes)
    return add_footnotes(table)


def _need(groups: Sequence[RunGroup], message: str) -> None:
    if not groups:
        raise NoRecords(message)


def _caption_metrics(metrics: Sequence[str]) -> str:
    return "/".join(metrics)


def compare_groups(groups: Sequence[RunGroup], methods: Optional[Sequence[str]] = None,
                   notes: Optional[list[str]] = None) -> list[RunGroup]:
    """The groups a compare table shows: demo backbone (or none), default training lengths, one config
    per dataset × method (see ``_canonical``); ablation variants only when named in ``methods``."""
    notes = notes if notes is not None else []
    keep = [g for g in groups if g.backbone in (None, "demo") and g.default_lengths
            and (g.method in methods if methods else g.method not in ABLATION_VARIANTS)]
    return _canonical(keep, lambda g: (g.method,), notes)


def build_compare(groups: Sequence[RunGroup], metrics: tuple[str, ...] = DEFAULT_METRICS,
                  all_lengths: bool = False, select_default: bool = True,
                  lengths: Optional[Mapping[str, Sequence[int]]] = None) -> Table:
    """Methods × lengths (datasets side by side). ``select_default=False`` shows every group given
    (``lengthbench compare`` passes exactly its own records); ``lengths`` restricts a dataset's columns."""
    notes: list[str] = []
    if select_default:
        groups = compare_groups(groups, notes=notes)
    _need(groups, "compare: no records of methods on the demo backbone with the default training lengths; "
                  "`lengthbench compare --methods ori,it,tapd --dataset sim-av2` writes them")
    rows = _rows_by(groups, lambda g: (method_sort_key(g.method), method_label(g.method, g.backbone)))
    specs = [_RowSpec([label], next(iter(by.values())).method, by) for (_, label), by in rows.items()]
    columns = _length_columns(groups, metrics, backfill=False, all_lengths=all_lengths, only=lengths)
    table = Table("compare", f"{_caption_metrics(metrics)} by observation length (Ts = observed steps); "
                  "best bold, second underlined (lower is better)", ["Method"], columns,
                  _build_rows(specs, columns, backfill=False))
    notes.append("the paper's numbers (real Argoverse data): leaderboards/reference/compare.csv (tab:av2_av1_compare)")
    return _finish(table, groups, notes)


def build_ablation(groups: Sequence[RunGroup], metrics: tuple[str, ...] = DEFAULT_METRICS) -> Table:
    """PS / PKD / TBM check marks × lengths from ``it``, ``tapd-ps``, ``tapd-oaf``, ``tapd``."""
    notes: list[str] = []
    groups = [g for g in groups if g.method in ABLATION_SWITCHES and g.backbone in (None, "demo") and g.default_lengths]
    groups = _canonical(groups, lambda g: (g.method,), notes)
    _need(groups, "ablation: no records of it, tapd-ps, tapd-oaf or tapd; "
                  "`lengthbench compare --methods it,tapd-ps,tapd-oaf,tapd --dataset sim-av2` writes them")
    order = list(ABLATION_SWITCHES)
    rows = _rows_by(groups, lambda g: (order.index(g.method),))
    specs = [_RowSpec([CHECK if on else "" for on in ABLATION_SWITCHES[order[i]]], order[i], by,
                      setting="+".join(f for f, on in zip(("PS", "PKD", "TBM"), ABLATION_SWITCHES[order[i]]) if on) or "none")
             for (i,), by in rows.items()]
    columns = _length_columns(groups, metrics, backfill=False, all_lengths=False)
    table = Table("ablation", f"Ablation of TaPD ({_caption_metrics(metrics)}): PS parameter sharing, "
                  "PKD progressive distillation (OAF), TBM temporal backfilling", ["PS", "PKD", "TBM"], columns,
                  _build_rows(specs, columns, backfill=False))
    notes.append("rows: it (none), tapd-ps (PS), tapd-oaf (PS+PKD), tapd (PS+PKD+TBM)")
    return _finish(table, groups, notes)


def _combination_key(group: RunGroup) -> tuple[int, ...]:
    """Training lengths as positions counted from the full length (AV2 30/40/50 and AV1 10/15/20 are both
    ``(-3, -2, -1)``), so one row spans datasets; lengths off the standard grid keep their values."""
    lengths, standard = group.train_lengths or group.standard_lengths, group.standard_lengths
    if all(n in standard for n in lengths):
        return tuple(sorted(standard.index(n) - len(standard) for n in lengths))
    return tuple(sorted(1000 + n for n in lengths))


def _combination_text(lengths: Optional[tuple[int, ...]]) -> str:
    return "/".join(map(str, lengths)) if lengths else "-"


def build_combination(groups: Sequence[RunGroup], metrics: tuple[str, ...] = DEFAULT_METRICS) -> Table:
    """``it`` and ``tapd`` with each distinct ``train_lengths`` × lengths (TaPD-k: trained on k lengths)."""
    notes: list[str] = []
    tapd = [g for g in groups if g.method == "tapd" and g.backbone in (None, "demo")]
    _need(tapd, "combination: no tapd records; `lengthbench run --method tapd --train-lengths 30,40,50` "
                "(and 20,30,40,50 and the default) writes them")
    it = [g for g in groups if g.method == "it" and g.backbone in (None, "demo") and g.default_lengths]
    chosen = _canonical(it, lambda g: ("it",), notes) + _canonical(tapd, lambda g: (g.train_lengths,), notes)
    rows = _rows_by(chosen, lambda g: (g.method != "it", len(_combination_key(g)), _combination_key(g))
                    if g.method != "it" else (False, 0, ()))
    specs = []
    for (is_tapd, _, positions), by in rows.items():
        label = method_label("tapd", "demo") + f"-{len(positions)}" if is_tapd else method_label("it", "demo")
        texts = list(dict.fromkeys(_combination_text(g.train_lengths) for g in by.values()))
        text = "; ".join(texts) if is_tapd else "-"
        specs.append(_RowSpec([label, text], "tapd" if is_tapd else "it", by, setting=text))
    columns = _length_columns(chosen, metrics, backfill=False, all_lengths=False)
    table = Table("combination", f"TaPD trained on different length combinations ({_caption_metrics(metrics)})",
                  ["Method", "Combination"], columns, _build_rows(specs, columns, backfill=False))
    return _finish(table, chosen, notes)


def build_backfill(groups: Sequence[RunGroup], metrics: tuple[str, ...] = DEFAULT_METRICS) -> Table:
    """The reconstructed hidden past (``backfill_metrics``; FDE at the oldest step) per short length."""
    notes: list[str] = []
    groups = [g for g in groups if any(r.backfill_metrics for r in g.records) and g.default_lengths]
    groups = _canonical(groups, lambda g: (g.method, g.backbone), notes)
    _need(groups, "backfill: no records with backfill metrics; `lengthbench run --method tapd` writes them")
    rows = _rows_by(groups, lambda g: (method_sort_key(g.method), method_label(g.method, g.backbone)))
    specs = [_RowSpec([label], next(iter(by.values())).method, by) for (_, label), by in rows.items()]
    columns = _length_columns(groups, metrics, backfill=True, all_lengths=False)
    table = Table("backfill", f"Backfilled (hidden) past, {_caption_metrics(metrics)} against the true past; "
                  "FDE at the oldest hidden step", ["Method"], columns, _build_rows(specs, columns, backfill=True))
    return _finish(table, groups, notes, backfill=True)


def build_plugplay(groups: Sequence[RunGroup], metrics: tuple[str, ...] = DEFAULT_METRICS) -> Table:
    """Methods on the ``hivt`` backbone (upper section) beside the same methods on ``demo`` (lower)."""
    notes: list[str] = []
    hivt = [g for g in groups if g.backbone == "hivt" and g.default_lengths]
    _need(hivt, "plugplay: no records with backbone hivt; "
                "`lengthbench compare --backbone hivt --methods ori,it,fln,tapd --dataset sim-av1` writes them")
    methods = {g.method for g in hivt}
    demo = [g for g in groups if g.backbone == "demo" and g.method in methods and g.default_lengths]
    chosen = _canonical(hivt + demo, lambda g: (g.method, g.backbone), notes)
    rows = _rows_by(chosen, lambda g: (g.backbone != "hivt", method_sort_key(g.method), method_label(g.method, g.backbone)))
    specs = []
    for (on_demo, _, label), by in rows.items():
        backbone = "demo" if on_demo else "hivt"
        specs.append(_RowSpec([label], next(iter(by.values())).method, by, section=BACKBONE_LABELS[backbone],
                              setting=backbone))
    columns = _length_columns(chosen, metrics, backfill=False, all_lengths=False)
    table = Table("plugplay", f"Plug and play: the methods on HiVT and on DeMo ({_caption_metrics(metrics)})",
                  ["Method"], columns, _build_rows(specs, columns, backfill=False))
    return _finish(table, chosen, notes)


def _published_rows(protocol: str, dataset: str, columns: Sequence[Column]) -> list[Row]:
    """The paper's full-history rows for a protocol, in the columns of ``dataset``; a column of our
    metric ``m`` shows the paper's number for the same quantity (``reference_metric(m)``: the
    paper's minADE_6 under ``minADE_6_indep``), or nothing where the paper publishes none."""
    source = _PUBLISHED_SOURCES.get(protocol)
    reference = [r for r in load_reference(table="fixed-length") if r.source == source]
    by_method: dict[str, dict[str, float]] = {}
    for ref in reference:
        by_method.setdefault(ref.method, {})[ref.metric] = ref.value
    section = (f"published, {_DATASET_NAMES[protocol]} ({source}, TaPD paper): other data and training, "
               "for orientation only")
    rows = []
    for method, values in by_method.items():
        cells = [[Entry(m, Stat(values[reference_metric(m)], float("nan"), 1)
                        if c.dataset == dataset and reference_metric(m) in values else None, published=True)
                  for m in c.metrics] for c in columns]
        rows.append(Row(stub=[f"{method} [paper]"], cells=cells, section=section, method="", rankable=False,
                        source=source))
    return rows


def build_fixed_length(groups: Sequence[RunGroup], metrics: Sequence[str] = FIXED_LENGTH_METRICS) -> Table:
    """minFDE_6 / minADE_6 / MR_6 at the full history: our rows, then the paper's published rows.

    ``metrics`` name the paper's quantities; each column shows our metric for the same quantity
    (``paper_key``), so the minADE column is ``minADE_6_indep`` (min over modes) for our rows and
    the paper's alike. A record without ``minADE_6_indep`` shows ``—`` there (never the official
    minADE_6)."""
    notes: list[str] = []
    groups = [g for g in groups if g.method not in ABLATION_VARIANTS and g.backbone in (None, "demo") and g.default_lengths]
    groups = _canonical(groups, lambda g: (g.method,), notes)
    groups = [g for g in groups if g.t_obs in g.lengths()]
    _need(groups, "fixed-length: no records evaluated at the full history; "
                  "`lengthbench compare --methods ori,tapd --dataset sim-av2` writes them")
    datasets = _datasets(groups)
    t_obs = {d: next(g.t_obs for g in groups if g.dataset == d) for d in datasets}
    ours = [paper_key(m) for m in metrics]
    columns = [Column(label=m, metrics=(m,), group=f"{d} ({t_obs[d]}Ts)", dataset=d, obs_len=t_obs[d])
               for d in datasets for m in ours]
    rows_by = _rows_by(groups, lambda g: (method_sort_key(g.method), method_label(g.method, g.backbone)))
    specs = [_RowSpec([label], next(iter(by.values())).method, by, section="ours") for (_, label), by in rows_by.items()]
    table = Table("fixed-length", "Full-history accuracy: our runs above the TaPD paper's published numbers "
                  "(minADE in the paper's convention, min over modes, in both)",
                  ["Method"], columns, _build_rows(specs, columns, backfill=False))
    rank_table(table)
    attach_tests(table)
    shown: set[str] = set()
    for dataset in datasets:
        protocol = next(g.protocol_name for g in groups if g.dataset == dataset)
        if protocol in _PUBLISHED_SOURCES and protocol not in shown:
            shown.add(protocol)
            table.rows += _published_rows(protocol, dataset, columns)
    table.notes = [n for n in [_seed_note(groups)] if n] + table.notes + notes
    if shown:
        table.notes.append("[paper]: published numbers (leaderboards/reference) on the real validation sets with "
                           "the paper's training; not comparable with runs on other data. Their minADE_6 is the "
                           "paper's min over modes, shown under minADE_6_indep beside ours in the same convention; "
                           "minFDE_6 and MR_6 mean the same in both conventions")
    return add_footnotes(table)


def build_efficiency(store: ResultStore, datasets: Sequence[str]) -> Table:
    """Params (M), FLOPs (G) and latency (ms) per method × length from the efficiency records."""
    rows_by_dataset = {d: load_efficiency(store.root, d) for d in datasets}
    rows_by_dataset = {d: rows for d, rows in rows_by_dataset.items() if rows}
    if not rows_by_dataset:
        where = ", ".join(str(efficiency_dir(store.root, d)) for d in datasets) or f"{store.root}/<dataset>/efficiency"
        raise NoRecords(f"efficiency: no efficiency records (JSON) in {where}; "
                        "`lengthbench efficiency --methods it,tapd --dataset sim-av2` writes them")
    fields = (("Params (M)", "params_M", lambda r: r.params / 1e6), ("FLOPs (G)", "flops_G", lambda r: r.flops / 1e9),
              ("Lat. (ms)", "latency_ms_median", lambda r: r.latency_ms_median),
              ("Lat. p90 (ms)", "latency_ms_p90", lambda r: r.latency_ms_p90))
    columns: list[Column] = []
    sources: list[tuple[dict[int, EfficiencyRow], Callable[[EfficiencyRow], Optional[float]]]] = []
    for dataset, rows in rows_by_dataset.items():
        several_devices = len({r.device for r in rows}) > 1
        for method, device in sorted({(r.method, r.device) for r in rows}, key=lambda k: (method_sort_key(k[0]), k[1])):
            group = METHOD_LABELS.get(method, method) + (f" ({device})" if several_devices else "")
            group = f"{dataset}: {group}" if len(rows_by_dataset) > 1 else group
            by_length = {r.obs_len: r for r in rows if (r.method, r.device) == (method, device)}
            for label, metric, value_of in fields:
                columns.append(Column(label=label, metrics=(metric,), group=group, dataset=dataset))
                sources.append((by_length, value_of))
    lengths = sorted({r.obs_len for rows in rows_by_dataset.values() for r in rows})
    table_rows = []
    for length in lengths:
        cells = []
        for column, (by_length, value_of) in zip(columns, sources):
            value = value_of(by_length[length]) if length in by_length else None
            cells.append([Entry(column.metrics[0], Stat(value, float("nan"), 1) if value is not None else None)])
        table_rows.append(Row(stub=[f"{length}Ts"], cells=cells, setting=str(length)))
    devices = sorted({r.device or "unknown" for rows in rows_by_dataset.values() for r in rows})
    table = Table("efficiency", "Parameters (M), FLOPs (G) and latency (ms, median and 90th percentile) by input length",
                  ["Len"], columns, table_rows, notes=[f"device: {', '.join(devices)}"], ranked=False)
    return table


# ---------------------------------------------------------------------------------------------
# Footnotes: minADE conventions, values a record lacks, method caveats


def _convention_note(metric: str) -> Optional[str]:
    convention, k = ade_convention(metric), metric.split("_")[1]
    if convention == OFFICIAL:
        return (f"{metric}: official Argoverse convention, the ADE of the mode with the lowest FDE; the TaPD paper's "
                f"numbers (leaderboards/reference) take the minimum ADE over the modes instead ({paper_key(metric)}, "
                f"`--metric {paper_key(metric)}`), so they are not comparable with this column")
    if convention == INDEPENDENT:
        return (f"{metric}: the TaPD paper's convention, the minimum over the {k} modes of each mode's ADE, taken "
                f"independently of the FDE (the paper's minADE_{k}); never above the official minADE_{k} (the ADE "
                "of the lowest-FDE mode)")
    return None


def _row_name(row: Row) -> str:
    """``DeMo_LaKD (lakd)``; rows whose stub is only check marks: ``TaPD (tapd, PS+PKD+TBM)``."""
    label = " ".join(s for s in row.stub if s)
    if not any(ch.isalnum() for ch in label):
        label = METHOD_LABELS.get(row.method, row.method)
        return f"{label} ({row.method}, {row.setting})" if row.setting else f"{label} ({row.method})"
    return f"{label} ({row.method})" if row.method else label


def _seeds_text(pairs: Iterable[tuple[str, int]]) -> str:
    """``sim-av2 seeds 0, 1; sim-av1 seed 0`` from (dataset, seed) pairs."""
    by_dataset: dict[str, list[int]] = {}
    for dataset, seed in pairs:
        by_dataset.setdefault(dataset, [])
        if seed not in by_dataset[dataset]:
            by_dataset[dataset].append(seed)
    return "; ".join(f"{d} seed{'s' if len(seeds) > 1 else ''} {', '.join(map(str, sorted(seeds)))}"
                     for d, seeds in by_dataset.items())


def add_footnotes(table: Table) -> Table:
    """Append the footnotes every table built from run records carries (see module docstring):
    which convention each minADE column uses, why a ``—`` cell has no value, and the caveats of
    the runs behind each row (``[cN]`` marks on the rows, one note per distinct caveat text)."""
    shown = list(dict.fromkeys(m for c in table.columns for m in c.metrics))
    table.notes += [note for note in map(_convention_note, shown) if note]
    lacking: dict[str, dict[str, list[tuple[str, int]]]] = {}
    for row in table.rows:
        for column, entries in zip(table.columns, row.cells):
            for entry in entries:
                if entry.stat is None and entry.unavailable:
                    runs = lacking.setdefault(entry.metric, {}).setdefault(_row_name(row), [])
                    runs += [(column.dataset, seed) for seed in entry.lacking_seeds]
    for metric, rows in lacking.items():
        what = " (the paper-convention minADE)" if ade_convention(metric) == INDEPENDENT else ""
        runs = "; ".join(f"{name}, {_seeds_text(pairs)}" for name, pairs in rows.items())
        table.notes.append(f"{UNAVAILABLE} {metric} unavailable: the record predates {metric}{what}; rerun eval to "
                           f"fill it (no other metric is shown in its place). Records without it: {runs}")
    texts: dict[str, dict[str, list[tuple[str, int]]]] = {}
    for row in table.rows:
        for caveat in row.caveats:
            texts.setdefault(caveat.text, {}).setdefault(_row_name(row), []).append((caveat.dataset, caveat.seed))
    marks = {text: f"c{n}" for n, text in enumerate(texts, start=1)}
    for row in table.rows:
        row.marks = list(dict.fromkeys(marks[c.text] for c in row.caveats))
    for text, rows in texts.items():
        runs = " and ".join(f"{name}, {_seeds_text(pairs)}" for name, pairs in rows.items())
        table.notes.append(f"[{marks[text]}] caveat recorded by {runs}: {text}")
    return table


# ---------------------------------------------------------------------------------------------
# Significance


def attach_tests(table: Table, backfill: bool = False, alpha: float = DEFAULT_ALPHA) -> None:
    """Test each column's unique best against its second best on per-sample files; add the † note."""
    cache: dict[Path, Optional[PerSample]] = {}

    def runs(row: Row, dataset: str) -> Optional[list[PerSample]]:
        """Every seed's per-sample values of ``row`` on ``dataset``, or None if a seed has none."""
        loaded = []
        for run_dir in row.run_dirs.get(dataset, []):
            if run_dir not in cache:
                cache[run_dir] = load_per_sample(run_dir)
            loaded.append(cache[run_dir])
        return loaded if loaded and all(p is not None for p in loaded) else None

    tested = untested = lacking = 0
    for section in table.sections:
        rows = [row for row in table.rows_in(section) if row.rankable]
        for c, column in enumerate(table.columns):
            for m, metric in enumerate(column.metrics):
                best = [row for row in rows if row.cells[c][m].rank == 1]
                second = [row for row in rows if row.cells[c][m].rank == 2]
                if len(best) != 1 or not second or column.obs_len is None:
                    continue
                a, b = runs(best[0], column.dataset), runs(second[0], column.dataset)
                key = per_sample_key(column.obs_len, metric, backfill=backfill)
                result = compare_runs(a, b, key, alpha=alpha) if a and b else None
                best[0].cells[c][m].test = result
                if result is None:
                    lacking += 1
                else:
                    tested += 1
                    untested += not result.significant
    if tested:
        table.notes.append(f"† the best's lead over the second best is not significant (paired Wilcoxon signed-rank "
                           f"on per-sample values, seeds averaged per sample, p ≥ {alpha}); {untested} of {tested} "
                           f"tested leads" + (f"; {lacking} leads untested (no per-sample files)" if lacking else ""))


# ---------------------------------------------------------------------------------------------
# The command


def build_tables(store: ResultStore, kinds: Sequence[str], datasets: Optional[Sequence[str]] = None,
                 metrics: tuple[str, ...] = DEFAULT_METRICS, strict: bool = True,
                 log: Callable[[str], None] = lambda text: print(text, file=sys.stderr)) -> list[Table]:
    """Build each kind from the store. ``strict``: a kind without data is an error (else it is skipped
    with a line on ``log``)."""
    records = load_records(store, datasets)
    groups = group_records(records, store)
    all_datasets = list(datasets or sorted({p.parent.name for p in store.root.glob("*/efficiency")} | {g.dataset for g in groups}))
    builders: dict[str, Callable[[], Table]] = {
        "compare": lambda: build_compare(groups, metrics),
        "ablation": lambda: build_ablation(groups, metrics),
        "combination": lambda: build_combination(groups, metrics),
        "backfill": lambda: build_backfill(groups, metrics),
        "efficiency": lambda: build_efficiency(store, all_datasets),
        "fixed-length": lambda: build_fixed_length(groups),
        "plugplay": lambda: build_plugplay(groups, metrics),
    }
    if not records and "efficiency" not in kinds:
        raise UserError(_empty_store_message(store, datasets))
    tables, reasons = [], []
    for kind in kinds:
        try:
            tables.append(builders[kind]())
        except NoRecords as error:
            if strict:
                raise UserError(_empty_store_message(store, datasets) if not records else str(error)) from None
            reasons.append(str(error))
            log(f"skipped {error}")
    if not tables:
        raise UserError(_empty_store_message(store, datasets) if not records else "; ".join(reasons))
    return tables


def write_tables(tables: Sequence[Table], fmt: str, out: Optional[str]) -> list[Path]:
    """Write ``<kind>.<fmt>`` files into ``out`` (returns their paths), or print when ``out`` is None."""
    if fmt not in FORMATS:
        raise UserError(f"--format {fmt}: choose one of {', '.join(FORMATS)}")
    if out is None:
        if fmt == "csv":
            print(render_csv(tables), end="")
        else:
            print("\n".join(render(t, fmt) for t in tables), end="")
        return []
    folder = Path(out)
    if folder.exists() and not folder.is_dir():
        raise UserError(f"--out {folder}: exists and is not a folder; name a folder")
    return [atomic_write_text(folder / f"{table.kind}.{fmt}", render(table, fmt)) for table in tables]


def _split(text: Optional[str]) -> Optional[list[str]]:
    return [x.strip() for x in text.split(",") if x.strip()] if text else None


def tables_from_args(args: argparse.Namespace) -> int:
    """``lengthbench tables``: build ``--kind`` (or all) from ``--runs-dir`` and print or write them."""
    store = ResultStore(args.runs_dir)
    kinds = KINDS if args.kind == "all" else (args.kind,)
    metrics = parse_metrics(args.metric)
    tables = build_tables(store, kinds, _split(args.dataset), metrics, strict=args.kind != "all")
    written = write_tables(tables, args.format, args.out)
    if args.out is not None:
        written.append(write_index(Path(args.out), load_records(store, _split(args.dataset)), _command_line(args)))
    for path in written:
        print(f"wrote {path}", file=sys.stderr)
    return 0


def _command_line(args: argparse.Namespace) -> list[str]:
    """The ``tables`` invocation as options (from the parsed arguments, so it is true however it was called)."""
    words = ["tables"]
    for key in ("dataset", "kind", "format", "metric", "runs_dir", "out"):
        value = getattr(args, key, None)
        if value not in (None, ""):
            words += [f"--{key.replace('_', '-')}", str(value)]
    return words


def provenance_lines(records: Sequence[RunRecord]) -> list[str]:
    """One Markdown bullet per (dataset, method, config): preset, backbone, seeds, dates, revisions."""
    lines = []
    for group in sorted(group_records(records, ResultStore(None)), key=lambda g: (g.dataset, method_sort_key(g.method))):
        first = group.records[0]
        preset = first.config.get("preset", {})
        seeds = ",".join(str(r.seed) for r in group.records)
        dates = sorted({r.created_at[:10] for r in group.records})
        revisions = sorted({str(r.git_revision)[:12] for r in group.records})
        lines.append(f"- {group.dataset} / {group.method}: config {group.config_hash}, preset "
                     f"{preset.get('name', '?') if isinstance(preset, dict) else preset}, backbone "
                     f"{first.config.get('backbone', '-')}, windows {first.config.get('windows', '-')}, seeds {seeds}, trained {' '.join(dates)}, "
                     f"git {' '.join(revisions)}")
    return lines


def write_index(folder: Path, records: Sequence[RunRecord], argv: Sequence[str]) -> Path:
    """``README.md`` in ``folder``: the tables there and how they were produced (the command and
    each run's preset, seeds, date and git revision)."""
    files = sorted(p.name for p in folder.iterdir() if p.is_file() and p.name != "README.md")
    text = "\n".join([
        f"# Tables in `{folder.name}`", "",
        "Generated from run records by `lengthbench " + " ".join(argv) + "` (records only; nothing was trained "
        "by this command).", "",
        "## Files", "", *[f"- [{name}]({name})" for name in files], "",
        "## Runs behind them", "", *provenance_lines(records), "",
    ])
    return atomic_write_text(folder / "README.md", text)
