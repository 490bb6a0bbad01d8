"""The published reference numbers in ``leaderboards/reference/*.csv`` equal the TaPD paper's tables.

The paper's LaTeX (``../shared/specs/tapd_paper.tex``) is parsed here independently of the
library: each ``%% file: table/...`` block's tabular rows are split into cells, markup is
stripped, and every numeric cell becomes one (source, method, setting, dataset, obs_len, metric)
fact with its value and its mark (bold / underline). The layout of each table (which column is
which length and metric) is written out below from reading the paper. The CSV rows must be
exactly these facts: none missing, none extra, every value and mark equal. "-" cells (not
reported) have no row.
"""

from __future__ import annotations

import csv
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Iterator, Optional

import pytest

PAPER = Path(__file__).resolve().parents[2] / "shared/specs/tapd_paper.tex"
REFERENCE = Path(__file__).resolve().parents[1] / "leaderboards/reference"
COLUMNS = ["source", "table", "method", "method_key", "backbone", "dataset", "obs_len", "setting",
           "metric", "value", "mark"]

AV2_LENGTHS = (10, 20, 30, 40, 50)
AV1_LENGTHS = (5, 10, 15, 20)
PAIR = ("minADE_6", "minFDE_6")


@dataclass(frozen=True)
class ValueColumn:
    """What the numbers of one tabular column are."""

    dataset: str
    obs_len: Optional[int]          # None: taken from the row's first cell (efficiency)
    metrics: tuple[str, ...]        # one per '/'-separated number in the cell
    method: Optional[str] = None    # for tables whose method is the column group (efficiency)


@dataclass(frozen=True)
class Layout:
    """One paper table: its label, our table kind, and per tabular the label and value columns."""

    label: str
    kind: str
    label_columns: int
    tabulars: tuple[tuple[ValueColumn, ...], ...]


def _lengths(dataset: str, lengths: tuple[int, ...], metrics=PAIR) -> tuple[ValueColumn, ...]:
    return tuple(ValueColumn(dataset, n, metrics) for n in lengths)


LAYOUTS = {
    "table_compare": Layout("tab:av2_av1_compare", "compare", 1,
                            (_lengths("av2", AV2_LENGTHS) + _lengths("av1", AV1_LENGTHS),)),
    "table_av2_single_val": Layout("tab:av2_single", "fixed-length", 1,
                                   (tuple(ValueColumn("av2", 50, (m,)) for m in ("minFDE_6", "minADE_6", "MR_6")),)),
    "table_av1": Layout("tab:table_av1", "fixed-length", 1,
                        (tuple(ValueColumn("av1", 20, (m,)) for m in ("minADE_6", "minFDE_6", "MR_6")),)),
    "table_ab_main": Layout("tab:ab_main", "ablation", 3, (_lengths("av2", AV2_LENGTHS),)),
    "table_ab_combination": Layout("tab:combination", "combination", 2, (_lengths("av2", AV2_LENGTHS),)),
    "table_av2_moremodel": Layout("tab:moremodel", "plugplay", 1, (_lengths("av1", AV1_LENGTHS),)),
    "table_HRM": Layout("tab:table_HRM", "backfill", 1,
                        (_lengths("av2", (10, 20, 30, 40)), _lengths("av1", (5, 10, 15)))),
    "table_efficiency": Layout("tab:model_efficiency", "efficiency", 1,
                               tuple([tuple(ValueColumn("av2", None, (m,), method)
                                            for method in ("DeMo_IT", "DeMo_TaPD")
                                            for m in ("params_M", "flops_G", "latency_ms"))])),
}

# Paper row names → our registry's method and backbone (empty: a method lengthbench does not have).
METHOD_KEYS = {
    "DeMo_Ori": ("ori", "demo"), "DeMo_IT": ("it", "demo"), "DeMo_DTO": ("dto", "demo"),
    "DeMo_FLN": ("fln", "demo"), "DeMo_LaKD": ("lakd", "demo"), "DeMo_CLLS": ("clls", "demo"),
    "DeMo_TaPD(Ours)": ("tapd", "demo"), "DeMo_TaPD": ("tapd", "demo"), "DeMo": ("ori", "demo"),
    "TaPD(Ours)": ("tapd", "demo"),
    "DeMo_TaPD-3": ("tapd", "demo"), "DeMo_TaPD-4": ("tapd", "demo"), "DeMo_TaPD-5": ("tapd", "demo"),
    "HiVT_Ori": ("ori", "hivt"), "HiVT_IT": ("it", "hivt"), "HiVT_FLN": ("fln", "hivt"),
    "HiVT_TaPD(Ours)": ("tapd", "hivt"), "HiVT": ("ori", "hivt"), "TBM": ("tapd", "demo"),
}
ABLATION_KEYS = {"": "it", "PS": "tapd-ps", "PS+PKD": "tapd-oaf", "PS+PKD+TBM": "tapd"}
ABLATION_FLAGS = ("PS", "PKD", "TBM")


# ---------------------------------------------------------------------------------------------
# LaTeX parsing


def _blocks(text: str) -> dict[str, str]:
    """``{file stem: LaTeX}`` of the ``%% file: table/<stem>.tex`` sections."""
    parts = re.split(r"^%% file: (\S+)\s*$", text, flags=re.M)
    return {Path(name).stem: body for name, body in zip(parts[1::2], parts[2::2]) if name.startswith("table/")}


def _strip_comments(text: str) -> str:
    return re.sub(r"(?<!\\)%.*", "", text)


def _skip_group(text: str, start: int) -> int:
    """Index just after the brace group opening at ``text[start] == "{"``."""
    depth = 0
    for index in range(start, len(text)):
        depth += {"{": 1, "}": -1}.get(text[index], 0)
        if depth == 0:
            return index + 1
    raise AssertionError("unbalanced braces in the paper")


def _tabular_bodies(block: str) -> list[str]:
    """The rows text of each ``tabular``/``tabular*`` environment (its width and column spec skipped)."""
    text = _strip_comments(block)
    bodies = []
    for match in re.finditer(r"\\begin\{(tabular\*?)\}", text):
        position = match.end()
        for _ in range(2 if match.group(1).endswith("*") else 1):
            position = _skip_group(text, text.index("{", position))
        bodies.append(text[position:text.index("\\end{" + match.group(1) + "}", position)])
    return bodies


_RULES = re.compile(r"\\(?:toprule|midrule|bottomrule|hline)(?:\[[^\]]*\])?|\\cmidrule(?:\([^)]*\))?\{[^}]*\}"
                    r"|\\noalign\{\\vskip [^}]*\}")


def _rows(body: str) -> Iterator[list[str]]:
    """Cells of each ``\\\\``-terminated row, rules and row-spacing options removed."""
    for raw in re.split(r"\\\\", body):
        row = re.sub(r"^\s*\[[^\]]*\]", "", raw)
        row = _RULES.sub("", row).strip()
        if row:
            yield [cell.strip() for cell in row.split("&")]


_NUMBER = re.compile(r"-?\d+\.\d+")


def _clean_label(cell: str) -> str:
    """Row label text: citations, markup and spacing removed (``DeMo\\_IT`` → ``DeMo_IT``)."""
    text = re.sub(r"\\cite\{[^}]*\}", "", cell)
    text = re.sub(r"\\(?:bf|textbf|underline)(?![a-zA-Z])", "", text)
    text = text.replace("\\netName", "TaPD").replace("\\_", "_").replace("~", " ")
    text = re.sub(r"[{}$]", "", text)
    return re.sub(r"\s+", "", text) if "(Ours)" in text else re.sub(r"\s+", " ", text).strip()


def _marked_numbers(cell: str) -> Optional[list[tuple[float, str]]]:
    """``\\underline{0.639}/1.262`` → ``[(0.639, "underline"), (1.262, "")]``; None if not numeric."""
    pieces = []
    for piece in cell.split("/"):
        bare = re.sub(r"\\(?:bf|textbf|underline)(?![a-zA-Z])|[{}\s]", "", piece)
        if not _NUMBER.fullmatch(bare):
            return None
        mark = "bold" if re.search(r"\\(?:bf|textbf)(?![a-zA-Z])",
                                   piece) else "underline" if "\\underline" in piece else ""
        pieces.append((float(bare), mark))
    return pieces


@dataclass(frozen=True)
class Fact:
    source: str
    table: str
    method: str
    method_key: str
    backbone: str
    dataset: str
    obs_len: str
    setting: str
    metric: str
    value: float
    mark: str


def _row_identity(stem: str, labels: list[str]) -> tuple[str, str, str]:
    """(method as printed, setting, obs_len override) from a row's label cells."""
    if stem == "table_ab_main":
        setting = "+".join(flag for flag, cell in zip(ABLATION_FLAGS, labels) if "checkmark" in cell)
        return "DeMo_" + ABLATION_KEYS[setting].upper().replace("TAPD", "TaPD"), setting or "none", ""
    if stem == "table_ab_combination":
        return _clean_label(labels[0]), labels[1].strip() if labels[1].strip() != "-" else "none", ""
    if stem == "table_efficiency":
        return "", "", labels[0].replace("Ts", "")
    return _clean_label(labels[0]), "", ""


def _keys(stem: str, method: str, setting: str) -> tuple[str, str]:
    if stem == "table_ab_main":
        return ABLATION_KEYS["" if setting == "none" else setting], "demo"
    return METHOD_KEYS.get(method, ("", ""))


def paper_facts(text: str) -> list[Fact]:
    """Every numeric cell of every table in the paper, as a Fact."""
    facts = []
    blocks = _blocks(text)
    for stem, layout in LAYOUTS.items():
        bodies = _tabular_bodies(blocks[stem])
        assert len(bodies) == len(layout.tabulars), f"{stem}: expected {len(layout.tabulars)} tabulars"
        for body, columns in zip(bodies, layout.tabulars):
            for cells in _rows(body):
                values = [_marked_numbers(c) for c in cells[layout.label_columns:]]
                if not any(v is not None for v in values) or "multicolumn" in cells[0]:
                    continue
                assert len(values) == len(columns), f"{stem}: row {cells} has {len(values)} value cells"
                method, setting, length = _row_identity(stem, cells[:layout.label_columns])
                for column, numbers, raw in zip(columns, values, cells[layout.label_columns:]):
                    if numbers is None:
                        assert raw.strip() == "-", f"{stem}: unparsed cell {raw!r}"
                        continue
                    name = column.method or method
                    key, backbone = _keys(stem, name, setting)
                    obs_len = str(column.obs_len) if column.obs_len is not None else length
                    for metric, (value, mark) in zip(column.metrics, numbers, strict=True):
                        facts.append(Fact(layout.label, layout.kind, name, key, backbone, column.dataset,
                                          obs_len, setting, metric, value, mark))
    return facts


def csv_facts() -> list[Fact]:
    facts = []
    for path in sorted(REFERENCE.glob("*.csv")):
        with path.open(newline="", encoding="utf-8") as handle:
            reader = csv.DictReader(handle)
            assert reader.fieldnames == COLUMNS, f"{path.name}: columns {reader.fieldnames}"
            for row in reader:
                facts.append(Fact(**{**row, "value": float(row["value"])}))
    return facts


@pytest.fixture(scope="module")
def paper() -> list[Fact]:
    if not PAPER.exists():
        pytest.skip(f"the TaPD paper source is not at {PAPER} (it lives in the shared specs checkout)")
    return paper_facts(PAPER.read_text(encoding="utf-8"))


def test_parser_reads_known_cells(paper) -> None:
    """Spot checks typed from the PDF, so a parser bug cannot hide behind a matching CSV."""
    index = {(f.source, f.method, f.setting, f.dataset, f.obs_len, f.metric): f for f in paper}
    expect = [
        (("tab:av2_av1_compare", "DeMo_TaPD(Ours)", "", "av2", "10", "minADE_6"), 0.617, "bold"),
        (("tab:av2_av1_compare", "DeMo_LaKD", "", "av2", "10", "minADE_6"), 0.639, "underline"),
        (("tab:av2_av1_compare", "DeMo_Ori", "", "av1", "20", "minFDE_6"), 1.003, ""),
        (("tab:av2_single", "LGT", "", "av2", "50", "MR_6"), 0.30, ""),
        (("tab:table_av1", "HPNet", "", "av1", "20", "minFDE_6"), 0.87, "bold"),
        (("tab:ab_main", "DeMo_TaPD-OAF", "PS+PKD", "av2", "30", "minFDE_6"), 1.196, ""),
        (("tab:combination", "DeMo_TaPD-3", "30/40/50", "av2", "10", "minADE_6"), 0.671, ""),
        (("tab:moremodel", "HiVT_TaPD(Ours)", "", "av1", "15", "minADE_6"), 0.674, "bold"),
        (("tab:table_HRM", "TBM", "", "av1", "15", "minFDE_6"), 0.111, ""),
        (("tab:model_efficiency", "DeMo_TaPD", "", "av2", "10", "latency_ms"), 88.568, ""),
    ]
    for key, value, mark in expect:
        assert key in index, f"paper parse lacks {key}"
        assert index[key].value == value and index[key].mark == mark, index[key]
    counts = {}
    for fact in paper:
        counts[fact.source] = counts.get(fact.source, 0) + 1
    assert counts == {"tab:av2_av1_compare": 126, "tab:av2_single": 38, "tab:table_av1": 50, "tab:ab_main": 40,
                      "tab:combination": 40, "tab:moremodel": 32, "tab:table_HRM": 14, "tab:model_efficiency": 24}


def test_every_reference_value_equals_the_paper(paper) -> None:
    ours = csv_facts()
    assert len(ours) == len(set(ours)), "duplicate reference rows"
    missing = set(paper) - set(ours)
    extra = set(ours) - set(paper)
    assert not missing, f"{len(missing)} paper values lack a CSV row, e.g. {sorted(missing, key=str)[:3]}"
    assert not extra, f"{len(extra)} CSV rows are not in the paper, e.g. {sorted(extra, key=str)[:3]}"


def test_reference_reader_loads_every_file() -> None:
    from lengthbench.reporting.tables.reference import load_reference

    rows = load_reference()
    assert {r.source for r in rows} >= {"tab:av2_av1_compare", "tab:av2_single", "tab:table_av1"}
    assert all(isinstance(r.value, float) for r in rows)


def test_paper_defines_minade_as_the_independent_minimum() -> None:
    """The paper's minADE_K is min over k of ADE_k (our minADE_K_indep), its minFDE_K min over k of FDE_k."""
    if not PAPER.exists():
        pytest.skip(f"the TaPD paper source is not at {PAPER}")
    text = re.sub(r"\s+", " ", PAPER.read_text(encoding="utf-8"))
    assert re.search(r"\\mathrm\{minADE\}_\{K\}=\\min_\{k\\in\\\{1,\\dots,K\\\}\} \\mathrm\{ADE\}", text)
    assert re.search(r"\\mathrm\{minFDE\}_\{K\}=\\min_\{k\\in\\\{1,\\dots,K\\\}\} \\mathrm\{FDE\}", text)


@pytest.mark.parametrize(
    "ours, reference",
    [("minADE_6_indep", "minADE_6"), ("minADE_6", None), ("minADE_1", "minADE_1"), ("minFDE_6", "minFDE_6"),
     ("MR_6", "MR_6")],
    ids=["paper-minADE-is-reference-minADE", "official-minADE-is-unpublished", "K1-minADE", "minFDE", "MR"],
)
def test_reference_metric_maps_our_keys_to_the_papers(ours, reference) -> None:
    from lengthbench.reporting.tables.reference import reference_metric

    assert reference_metric(ours) == reference
