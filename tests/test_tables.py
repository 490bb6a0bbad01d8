"""Tables from hand-made run records: marks, formats, seeds, significance, every kind, the CLI."""

from __future__ import annotations

import csv
import io
import json
import re
import shutil
import subprocess

import numpy as np
import pytest

import tapd.tables  # noqa: F401  TaPD's kinds (ablation, combination, backfill) and its ablation variants
from lengthbench.cli import main
from lengthbench.core.errors import DataError, UserError
from lengthbench.core.registry import METHODS, UnknownNameError
from lengthbench.engine.records import ResultStore, RunRecord
from lengthbench.reporting.statistics import load_per_sample
from lengthbench.reporting.tables.kinds import TABLE_KINDS, TableKind, build_tables, table_kinds
from lengthbench.reporting.tables.model import Table
from lengthbench.reporting.tables.render import render, render_csv
from lengthbench.reporting.tables.rows import parse_metrics

KINDS = table_kinds()

AV2 = {"name": "av2", "hz": 10, "step": 10, "t_obs": 50, "t_fut": 60, "lengths": [10, 20, 30, 40, 50]}
AV1 = {"name": "av1", "hz": 10, "step": 5, "t_obs": 20, "t_fut": 30, "lengths": [5, 10, 15, 20]}


def save(store: ResultStore, method: str, base: float, dataset: str = "sim-av2", seed: int = 0,
         backbone: str | None = "demo", train_lengths=None, backfill: bool = False, training=None,
         **config) -> RunRecord:
    """A record whose minADE_6 at length n is ``base + 1/n`` and minFDE_6 twice that."""
    protocol = AV2 if dataset.endswith("av2") else AV1
    metrics = {n: {"minADE_6": base + 1.0 / n, "minFDE_6": 2 * (base + 1.0 / n), "MR_6": base / 10, "count": 100.0}
               for n in protocol["lengths"]}
    cfg = {"method": method, "dataset": dataset, "train_lengths": list(train_lengths or protocol["lengths"]), **config}
    if backbone:
        cfg["backbone"] = backbone
    fill = {n: {"minADE_6": base / 2, "minFDE_6": base} for n in protocol["lengths"][:-1]} if backfill else {}
    record = RunRecord(method=method, dataset=dataset, protocol=protocol, config=cfg, seed=seed, metrics=metrics,
                       backfill_metrics=fill, training=training or {})
    store.save(record)
    return record


@pytest.fixture
def store(tmp_path) -> ResultStore:
    store = ResultStore(tmp_path / "runs")
    save(store, "ori", 0.9)
    save(store, "it", 0.7)
    save(store, "tapd", 0.5, backfill=True)
    save(store, "tapd-ps", 0.65)
    save(store, "tapd-oaf", 0.6)
    return store


def md_rows(text: str) -> dict[str, list[str]]:
    """``{first cell: cells}`` of the Markdown table's body rows."""
    rows = {}
    for line in text.splitlines():
        if line.startswith("|") and not line.startswith("|:"):
            cells = [c.strip() for c in line.strip("|").split(" | ")]
            rows[cells[0]] = cells
    return rows


def test_markdown_marks_best_bold_and_second_underlined(store) -> None:
    (table,) = build_tables(store, ["compare"])
    rows = md_rows(render(table, "md"))
    assert rows["DeMo_TaPD"][1] == "**0.600**°/**1.200**°"    # 0.5 + 1/10; ° untested (no per-sample files)
    assert rows["DeMo_IT"][1] == "<u>0.800</u>/<u>1.600</u>"
    assert rows["DeMo_Ori"][1] == "1.000/2.000"
    assert "DeMo_TaPD-PS" not in rows, "ablation variants belong to the ablation table"


def test_latex_marks_and_escapes(store) -> None:
    (table,) = build_tables(store, ["compare"])
    lines = {line.split(" & ")[0]: line for line in render(table, "tex").splitlines() if " & " in line}
    assert r"\textbf{0.600}$^\circ$/\textbf{1.200}$^\circ$" in lines[r"DeMo\_TaPD"]
    assert r"\underline{0.800}/\underline{1.600}" in lines[r"DeMo\_IT"]
    assert r"\textbf" not in lines[r"DeMo\_Ori"] and r"\underline" not in lines[r"DeMo\_Ori"]


# --- LaTeX structure ------------------------------------------------------------------------


def _braces_balanced(text: str) -> bool:
    depth = 0
    for match in re.finditer(r"\\.|[{}]", text):
        token = match.group()
        if token in ("{", "}"):
            depth += 1 if token == "{" else -1
            if depth < 0:
                return False
    return depth == 0


def _split_cells(row: str) -> list[str]:
    """Cells of a row at top-level ``&`` (not ``\\&``, not inside braces)."""
    cells, depth, current, i = [], 0, "", 0
    while i < len(row):
        ch = row[i]
        if ch == "\\":
            current += row[i:i + 2]
            i += 2
            continue
        depth += {"{": 1, "}": -1}.get(ch, 0)
        if ch == "&" and depth == 0:
            cells.append(current)
            current = ""
        else:
            current += ch
        i += 1
    return cells + [current]


def check_latex_structure(text: str) -> None:
    """Balanced braces, one tabular, booktabs rules in order, every row spanning every column."""
    assert _braces_balanced(text), "unbalanced braces"
    body = "\n".join(line for line in text.splitlines() if not line.startswith("%"))
    assert body.count(r"\begin{tabular}") == 1 and body.count(r"\end{tabular}") == 1
    spec = re.search(r"\\begin\{tabular\}\{([lcr]+)\}", body).group(1)
    columns = len(spec)
    top, mid, bottom = (body.index(rule) for rule in (r"\toprule", r"\midrule", r"\bottomrule"))
    assert top < mid < bottom
    for line in body.splitlines():
        if not line.rstrip().endswith(r"\\"):
            continue
        cells = _split_cells(line.rstrip()[:-2])
        spans = [int(m.group(1)) if (m := re.match(r"\s*\\multicolumn\{(\d+)\}", c)) else 1 for c in cells]
        assert sum(spans) == columns, f"row spans {sum(spans)} of {columns} columns: {line}"
        if all(span == 1 for span in spans):
            assert line.count("&") - line.count(r"\&") == columns - 1, line


def _efficiency(store: ResultStore, dataset: str = "sim-av2") -> None:
    folder = store.root / dataset / "efficiency"
    folder.mkdir(parents=True, exist_ok=True)
    rows = [{"method": m, "obs_len": n, "params": p, "flops": 1e9 * (1 + n / 100), "latency_ms_median": 20.0 + n,
             "latency_ms_p90": 25.0 + n, "device": "cpu"} for m, p in (("it", 3.4e6), ("tapd", 6.8e6)) for n in (10,
                                                                                                                 20)]
    (folder / "20250101T000000.json").write_text(json.dumps(rows))


@pytest.fixture
def full_store(store) -> ResultStore:
    save(store, "it", 0.72, dataset="sim-av1")
    save(store, "tapd", 0.52, dataset="sim-av1", backfill=True)
    save(store, "tapd", 0.55, train_lengths=[30, 40, 50])
    save(store, "tapd", 0.53, train_lengths=[20, 30, 40, 50])
    save(store, "it", 0.8, backbone="hivt")
    save(store, "tapd", 0.6, backbone="hivt")
    save(store, "cv", 1.5, backbone=None)
    _efficiency(store)
    return store


def test_structure_check_catches_a_short_row() -> None:
    good = "\\begin{tabular}{lc}\n\\toprule\nA & B \\\\\n\\midrule\nx & 1 \\\\\n\\bottomrule\n\\end{tabular}\n"
    check_latex_structure(good)
    with pytest.raises(AssertionError, match="spans 1 of 2"):
        check_latex_structure(good.replace("x & 1", "x 1"))
    with pytest.raises(AssertionError, match="unbalanced"):
        check_latex_structure(good.replace("x & 1", "\\textbf{x & 1"))


@pytest.mark.parametrize("kind", KINDS)
def test_latex_is_structurally_valid_for_every_kind(full_store, kind) -> None:
    (table,) = build_tables(full_store, [kind])
    check_latex_structure(render(table, "tex"))


def test_latex_compiles_with_pdflatex(full_store, tmp_path) -> None:
    if shutil.which("pdflatex") is None:
        pytest.skip("pdflatex is not installed")
    bodies = "\n\n".join(r"\begin{table}" + "\n" + render(t, "tex") + r"\end{table}" for t in build_tables(full_store,
                                                                                                           KINDS))
    document = tmp_path / "tables.tex"
    document.write_text("\\documentclass{article}\n\\usepackage[margin=5mm,paperwidth=60cm,paperheight=80cm]{geometry}\n"
                        "\\usepackage{booktabs,amssymb}\n\\begin{document}\n" + bodies + "\n\\end{document}\n")
    done = subprocess.run(["pdflatex", "-interaction=nonstopmode", "-halt-on-error", document.name],
                          cwd=tmp_path, capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stdout[-2000:]


# --- CSV and seeds ---------------------------------------------------------------------------


def test_csv_has_one_row_per_method_length_metric(store) -> None:
    (table,) = build_tables(store, ["compare"], metrics=("minADE_6", "minFDE_6"))
    rows = list(csv.DictReader(io.StringIO(render(table, "csv"))))
    assert len(rows) == 3 * 5 * 2
    tapd10 = next(r for r in rows if r["method"] == "tapd" and r["obs_len"] == "10" and r["metric"] == "minADE_6")
    assert float(tapd10["mean"]) == pytest.approx(0.6) and tapd10["n_seeds"] == "1" and tapd10["rank"] == "1"
    assert tapd10["std"] == "" and tapd10["source"] == "ours" and tapd10["config_hash"]


def test_two_seeds_give_mean_plus_minus_std(tmp_path) -> None:
    store = ResultStore(tmp_path)
    save(store, "it", 0.5, seed=0)
    save(store, "it", 0.7, seed=1)
    save(store, "ori", 0.9)
    (table,) = build_tables(store, ["compare"], metrics=("minADE_6",))
    cell = md_rows(render(table, "md"))["DeMo_IT"][1]
    assert cell == f"**0.700 ± {np.std([0.6, 0.8], ddof=1):.3f}**°"
    rows = list(csv.DictReader(io.StringIO(render_csv([table]))))
    first = next(r for r in rows if r["method"] == "it" and r["obs_len"] == "10")
    assert first["n_seeds"] == "2" and float(first["std"]) == pytest.approx(np.std([0.6, 0.8], ddof=1))


# --- significance (the statistics themselves: tests/test_statistics.py) ----------------------


def _per_sample(store: ResultStore, record: RunRecord, values: dict[int, np.ndarray], ids: np.ndarray) -> None:
    """Write per_sample.npz and make the record's means and counts equal the arrays' (minADE_6 only)."""
    arrays = {"scenario_id": ids}
    for length, array in values.items():
        arrays[f"{length}/minADE_6"] = array
        record.metrics[length]["minADE_6"] = float(np.mean(array))
        record.metrics[length]["count"] = float(len(array))
    run_dir = store.run_dir(record.dataset, record.method, record.config_hash, record.seed)
    np.savez(run_dir / "per_sample.npz", **arrays)
    store.save(record)


def _significance_store(tmp_path, lead: float) -> ResultStore:
    rng = np.random.default_rng(1)
    ids = np.array([f"s{i}" for i in range(200)])
    base = rng.uniform(0.5, 1.5, size=200)
    store = ResultStore(tmp_path / f"runs{lead}")
    recs = {m: save(store, m, 0.0) for m in ("ori", "it", "tapd")}
    _per_sample(store, recs["tapd"], {10: base + rng.normal(0, 0.05, 200) - lead}, ids)
    # the second best's file lists the same scenarios in another order: pairing goes by scenario_id
    order = rng.permutation(200)
    _per_sample(store, recs["it"], {10: (base + rng.normal(0, 0.05, 200))[order]}, ids[order])
    _per_sample(store, recs["ori"], {10: base + 1.0}, ids)
    return store


def _entry(table: Table, method: str, column: int = 0, metric: int = 0):
    return table.rows[[r.method for r in table.rows].index(method)].cells[column][metric]


def test_clear_lead_is_unmarked_and_says_it_is_about_the_trained_models(tmp_path) -> None:
    (table,) = build_tables(_significance_store(tmp_path, lead=0.2), ["compare"], metrics=("minADE_6",))
    text = render(table, "md")
    row = md_rows(text)["DeMo_TaPD"]
    assert re.fullmatch(r"\*\*0\.8\d\d\*\*", row[1]), "a significant lead carries no mark"
    assert all(cell.endswith("°") for cell in row[2:]), "the tied bests of the other lengths are marked untested"
    entry = _entry(table, "tapd")
    assert entry.lead == "significant" and entry.test.test == "paired-t" and entry.test.ci_high < 0
    assert entry.test.p_adjusted == pytest.approx(entry.test.p_value), "one test in the table: Holm changes nothing"
    assert "about those two trained models only" in text and "Holm-adjusted" in text
    assert "° the lead is untested (12 bests): several rows tie for best at the printed precision (12)" in text


def test_indistinguishable_lead_is_daggered(tmp_path) -> None:
    (table,) = build_tables(_significance_store(tmp_path, lead=0.0005), ["compare"], metrics=("minADE_6",))
    text = render(table, "md")
    best = next(cells for label, cells in md_rows(text).items() if cells[1].startswith("**"))
    assert best[1].endswith("**†")
    assert "not significant" in text and "Wilcoxon" not in text
    assert r"$^\dagger$" in render(table, "tex")
    rows = list(csv.DictReader(io.StringIO(render(table, "csv"))))
    tested = [r for r in rows if r["p_value"]]
    assert len(tested) == 1 and float(tested[0]["p_adjusted"]) >= 0.05 and tested[0]["test"] == "paired-t"
    assert tested[0]["lead"] == "not significant" and tested[0]["unit"] == "scenarios"
    assert tested[0]["n_scenarios"] == "200"
    untested = [r for r in rows if r["lead"] == "untested"]
    assert len(untested) == 12 and all("lead untested: several rows tie" in r["notes"] for r in untested)
    assert {r["lead"] for r in rows if r["rank"] != "1"} == {""}


def test_every_best_is_in_exactly_one_marked_state(tmp_path) -> None:
    """Significant: no mark; not significant: †; untested: ° — on every best of every column."""
    store = _significance_store(tmp_path, lead=0.2)
    (table,) = build_tables(store, ["compare"], metrics=("minADE_6",))
    for row in table.rows:
        for cell in row.cells:
            for entry in cell:
                assert (entry.lead != "") == (entry.rank == 1)
                assert (entry.lead == "untested") == (entry.rank == 1 and entry.test is None)
                assert entry.lead != "untested" or entry.untested


def test_stale_or_partial_per_sample_file_is_not_tested(tmp_path) -> None:
    """A per-sample file whose count is not the record's (one process of a multi-process run) is
    reported, never tested as if it were the whole validation set."""
    store = _significance_store(tmp_path, lead=0.2)
    record = store.find(method="tapd")[0]
    record.metrics[10]["count"] = 400.0
    store.save(record)
    (table,) = build_tables(store, ["compare"], metrics=("minADE_6",))
    entry = _entry(table, "tapd")
    assert entry.lead == "untested" and "holds 200 values" in entry.untested and "counts 400" in entry.untested
    assert "per_sample.npz" in render(table, "md")


def _seeded_store(tmp_path, shift: float, seeds: int = 3) -> ResultStore:
    """ori far behind; it and tapd with ``seeds`` seeds each, tapd better by ``shift`` per seed."""
    rng = np.random.default_rng(7)
    ids = np.array([f"s{i}" for i in range(300)])
    base = rng.uniform(0.5, 1.5, size=300)
    store = ResultStore(tmp_path / "seeded")
    for method, offset in (("ori", 1.0), ("it", 0.0), ("tapd", -shift)):
        for seed in range(seeds if method != "ori" else 1):
            record = save(store, method, 0.0, seed=seed)
            values = {n: base + offset + rng.normal(0, 0.01) + rng.normal(0, 0.3, 300) for n in (10, 20)}
            _per_sample(store, record, values, ids)
    return store


def test_seeds_are_the_unit_and_holm_adjusts_over_the_table(tmp_path) -> None:
    from scipy import stats

    store = _seeded_store(tmp_path, shift=0.3)
    (table,) = build_tables(store, ["compare"], metrics=("minADE_6",))
    text = render(table, "md")
    tests = [e.test for row in table.rows for cell in row.cells for e in cell if e.test is not None]
    assert len(tests) == 2 and all(t.test == "welch" and t.unit == "seeds" for t in tests)
    raw = sorted(t.p_value for t in tests)
    assert sorted(t.p_adjusted for t in tests) == pytest.approx([2 * raw[0], max(2 * raw[0], raw[1])])
    per_seed = {m: [load_per_sample(store.run_dir("sim-av2", m, r.config_hash, r.seed)).values["10/minADE_6"].mean()
                    for r in store.find(method=m)] for m in ("tapd", "it")}
    expected = stats.ttest_ind(per_seed["tapd"], per_seed["it"], equal_var=False).pvalue
    assert _entry(table, "tapd").test.p_value == pytest.approx(expected, rel=1e-9)
    assert "Welch's t-test on the per-seed means" in text and "two trained models" not in text
    rows = list(csv.DictReader(io.StringIO(render(table, "csv"))))
    assert {r["p_adjusted"] != "" for r in rows if r["rank"] == "1" and r["obs_len"] in ("10", "20")} == {True}


def test_one_seed_against_several_is_untested(tmp_path) -> None:
    store = _seeded_store(tmp_path, shift=0.3)
    for record in store.find(method="it"):
        if record.seed:
            shutil.rmtree(store.run_dir("sim-av2", "it", record.config_hash, record.seed))
    (table,) = build_tables(store, ["compare"], metrics=("minADE_6",))
    entry = _entry(table, "tapd")
    assert entry.lead == "untested" and "3 seed(s) against 1" in entry.untested
    assert "°" in md_rows(render(table, "md"))["DeMo_TaPD"][1]


def test_a_cell_states_its_own_seed_count(tmp_path) -> None:
    store = _seeded_store(tmp_path, shift=0.3)
    record = next(r for r in store.find(method="tapd") if r.seed == 2)
    del record.metrics[20]                              # seed 2 was not evaluated at length 20
    store.save(record)
    (table,) = build_tables(store, ["compare"], metrics=("minADE_6",))
    cells = md_rows(render(table, "md"))["DeMo_TaPD"]
    assert cells[2].endswith("(2 of 3 seeds)") and "of 3 seeds" not in cells[1]
    assert "(2 of 3 seeds)" in render(table, "tex")
    row = next(r for r in csv.DictReader(io.StringIO(render(table, "csv")))
               if r["method"] == "tapd" and r["obs_len"] == "20")
    assert row["n_seeds"] == "2" and "2 of 3 seeds (seeds 0, 1 have a value here)" in row["notes"]


def test_non_finite_per_sample_value_is_a_data_error_naming_the_file(tmp_path) -> None:
    store = _significance_store(tmp_path, lead=0.2)
    record = store.find(method="it")[0]
    path = store.run_dir("sim-av2", "it", record.config_hash, 0) / "per_sample.npz"
    arrays = dict(np.load(path))
    arrays["10/minADE_6"][3] = np.inf
    np.savez(path, **arrays)
    with pytest.raises(DataError, match=r"it/.*per_sample\.npz: key '10/minADE_6' holds 1 non-finite"):
        build_tables(store, ["compare"], metrics=("minADE_6",))
    assert main(["tables", "--kind", "compare", "--runs-dir", str(store.root)]) == 2


def test_non_finite_record_value_is_never_dropped_from_a_cell(tmp_path) -> None:
    from lengthbench.reporting.tables.groups import group_records

    store = ResultStore(tmp_path)
    records = [save(store, "it", 0.5, seed=s) for s in range(3)]
    records[2].metrics[10]["minADE_6"] = float("nan")  # in memory: loaded records are validated
    (group,) = group_records(records, store)
    with pytest.raises(DataError, match=r"metrics\[10\]\[minADE_6\] is nan"):
        group.stat(10, "minADE_6")


# --- every kind ------------------------------------------------------------------------------


def test_ablation_rows_carry_check_marks(store) -> None:
    (table,) = build_tables(store, ["ablation"])
    rows = [line for line in render(table, "md").splitlines() if line.startswith("| ") and "Ts" not in line]
    marks = [tuple(c.strip() for c in line.strip("|").split("|")[:3]) for line in rows]
    assert marks == [("", "", ""), ("✓", "", ""), ("✓", "✓", ""), ("✓", "✓", "✓")]
    assert r"\checkmark" in render(table, "tex")
    assert "**0.600**" in rows[-1]


def test_combination_rows_by_training_lengths(full_store) -> None:
    (table,) = build_tables(full_store, ["combination"], datasets=["sim-av2"])
    rows = md_rows(render(table, "md"))
    assert [r[1] for r in rows.values()][1:] == ["-", "30/40/50", "20/30/40/50", "10/20/30/40/50"]
    assert list(rows)[1:] == ["DeMo_IT", "DeMo_TaPD-3", "DeMo_TaPD-4", "DeMo_TaPD-5"]


def test_compare_puts_av2_left_of_av1(full_store) -> None:
    (table,) = build_tables(full_store, ["compare"])
    groups = [c.group for c in table.columns]
    assert groups == ["sim-av2"] * 5 + ["sim-av1"] * 4
    assert "CV" in md_rows(render(table, "md"))


def test_backfill_efficiency_fixed_length_plugplay(full_store) -> None:
    backfill, efficiency, fixed, plug = build_tables(full_store, ["backfill", "efficiency", "fixed-length", "plugplay"])
    assert [c.obs_len for c in backfill.columns] == [10, 20, 30, 40, 5, 10, 15]
    assert md_rows(render(backfill, "md"))["DeMo_TaPD"][1] == "0.250/0.500"  # a lone row is not ranked
    eff = md_rows(render(efficiency, "md"))
    assert eff["10Ts"][1:4] == ["3.400", "1.100", "30.000"] and eff["20Ts"][5] == "6.800"
    text = render(fixed, "md")
    assert "published" in text and "QCNet [paper]" in text and "other data" in text
    qcnet = md_rows(text)["QCNet [paper]"]
    assert qcnet[1:4] == ["1.270", "0.730", "0.160"] and "**" not in "".join(qcnet)
    plug_text = render(plug, "md")
    assert "*HiVT*" in plug_text and "*DeMo*" in plug_text
    assert md_rows(plug_text)["HiVT_TaPD"][1] == "**0.700**°/**1.400**°"


def test_efficiency_absent_and_malformed(store) -> None:
    with pytest.raises(UserError, match="lengthbench efficiency"):
        build_tables(store, ["efficiency"])
    folder = store.root / "sim-av2" / "efficiency"
    folder.mkdir(parents=True)
    (folder / "bad.json").write_text(json.dumps([{"method": "it", "obs_len": 10}]))
    with pytest.raises(DataError, match="lacks"):
        build_tables(store, ["efficiency"])


def test_empty_store_names_the_command(tmp_path, capsys) -> None:
    with pytest.raises(UserError, match="lengthbench compare"):
        build_tables(ResultStore(tmp_path), ["compare"])
    assert main(["tables", "--runs-dir", str(tmp_path)]) == 2
    assert "error: no run records" in capsys.readouterr().err


def test_unknown_metric_is_a_user_error() -> None:
    with pytest.raises(UserError, match="unknown metric"):
        parse_metrics("minADE_7")


# --- what tables learn from the registries -----------------------------------------------------


def test_kinds_come_from_one_registry_in_the_papers_order() -> None:
    assert KINDS == ("compare", "ablation", "combination", "backfill", "efficiency", "fixed-length", "plugplay")
    with pytest.raises(UnknownNameError, match="did you mean 'ablation'"):
        build_tables(ResultStore(None), ["ablatoin"])


def test_a_registered_kind_is_built_by_kind_all(store, monkeypatch) -> None:
    def build(inputs) -> Table:
        return Table("mine", f"{len(inputs.groups)} groups", ["Method"], [])

    monkeypatch.setitem(TABLE_KINDS._entries, "mine", TableKind("mine", build, order=15))
    assert table_kinds().index("mine") == 1
    assert [t.caption for t in build_tables(store, ["mine"])] == ["5 groups"]


def test_labels_and_order_come_from_the_method_classes(store, monkeypatch) -> None:
    monkeypatch.setattr(METHODS.get("ori"), "label", "Original")
    monkeypatch.setattr(METHODS.get("ori"), "order", 95)
    save(store, "retired", 0.8)  # a record of a method that is no longer registered
    (table,) = build_tables(store, ["compare"])
    assert [r.stub[0] for r in table.rows] == ["DeMo_IT", "DeMo_TaPD", "DeMo_Original", "DeMo_retired"]


def test_cli_writes_every_kind(full_store, tmp_path, capsys) -> None:
    out = tmp_path / "tables"
    assert main(["tables", "--runs-dir", str(full_store.root), "--kind", "all", "--format", "tex", "--out",
                 str(out)]) == 0
    assert sorted(p.name for p in out.iterdir()) == sorted([f"{k}.tex" for k in KINDS] + ["README.md"])
    index = (out / "README.md").read_text()
    assert "--kind all" in index and "lengthbench tables" in index and all(f"({k}.tex)" in index for k in KINDS)
    assert "preset" in index and "seeds" in index and "git" in index
    assert main(["tables", "--runs-dir", str(full_store.root), "--kind", "compare", "--metric", "MR_6"]) == 0
    assert "MR_6 by observation length" in capsys.readouterr().out


def test_one_command_writes_several_formats_and_the_index_names_other_files(full_store, tmp_path, capsys) -> None:
    out = tmp_path / "board"
    out.mkdir()
    (out / "claims.md").write_text("written by `lengthbench claims`")
    assert main(["tables", "--runs-dir", str(full_store.root), "--kind", "compare", "--format", "md,csv",
                 "--out", str(out)]) == 0
    assert {"compare.md", "compare.csv"} <= {p.name for p in out.iterdir()}
    index = (out / "README.md").read_text()
    assert "--format md,csv" in index and "- [compare.md](compare.md)\n" in index
    assert "- [claims.md](claims.md) (not written by this command)" in index
    assert main(["tables", "--runs-dir", str(full_store.root), "--format", "md,xls"]) == 2
    assert "--format xls: choose one of md, tex, csv" in capsys.readouterr().err


# --- minADE conventions beside the paper's numbers ---------------------------------------------


def _with_paper_minade(store: ResultStore, record: RunRecord, offset: float = 0.25) -> RunRecord:
    """Give the record a paper-convention minADE_6_indep distinct from its official minADE_6."""
    for values in record.metrics.values():
        values["minADE_6_indep"] = values["minADE_6"] - offset
    store.save(record)
    return record


def test_fixed_length_shows_the_paper_convention_beside_the_paper(tmp_path) -> None:
    store = ResultStore(tmp_path)
    _with_paper_minade(store, save(store, "ori", 0.9))
    _with_paper_minade(store, save(store, "tapd", 0.5), offset=0.3)
    (table,) = build_tables(store, ["fixed-length"])
    assert [c.metrics for c in table.columns] == [("minFDE_6",), ("minADE_6_indep",), ("MR_6",)]
    text = render(table, "md")
    rows = md_rows(text)
    assert rows["DeMo_TaPD"][2] == "**0.220**°"        # 0.5 + 1/50 - 0.3, not the official 0.520
    assert rows["DeMo_Ori"][2] == "<u>0.670</u>"
    assert rows["QCNet [paper]"][2] == "0.730"          # the paper's minADE_6 is the same quantity
    assert "0.520" not in text
    assert "minADE_6_indep: the TaPD paper's convention" in text and "independently of the FDE" in text
    assert "paper's convention" in table.caption
    published = [r for r in csv.DictReader(io.StringIO(render(table, "csv"))) if r["row"] == "QCNet [paper]"]
    assert {r["metric"] for r in published} == {"minFDE_6", "minADE_6_indep", "MR_6"}


def test_record_without_the_paper_minade_is_unavailable_not_the_official_value(tmp_path) -> None:
    store = ResultStore(tmp_path)
    _with_paper_minade(store, save(store, "ori", 0.9))
    save(store, "tapd", 0.5)                            # an older record: official minADE_6 only
    save(store, "it", 0.7, seed=0)
    _with_paper_minade(store, save(store, "it", 0.7, seed=1))
    (table,) = build_tables(store, ["fixed-length"])
    text = render(table, "md")
    rows = md_rows(text)
    assert rows["DeMo_TaPD"][2] == "—" and rows["DeMo_IT"][2] == "—", "a seed without it makes the cell unavailable"
    assert rows["DeMo_Ori"][2] == "0.670", "a lone value is not marked best"
    assert "0.520" not in rows["DeMo_TaPD"][2]
    note = next(n for n in table.notes if n.startswith("— minADE_6_indep unavailable"))
    assert "predates minADE_6_indep" in note and "rerun eval" in note
    assert "DeMo_TaPD (tapd), sim-av2 seed 0" in note and "DeMo_IT (it), sim-av2 seed 0" in note
    assert "seeds 0, 1" not in note, "only the seed that lacks it is named"
    tex = render(table, "tex")
    check_latex_structure(tex)
    assert " & --- & " in tex and "predates minADE\\_6\\_indep" in tex
    rows_csv = list(csv.DictReader(io.StringIO(render(table, "csv"))))
    tapd = next(r for r in rows_csv if r["method"] == "tapd" and r["metric"] == "minADE_6_indep")
    assert tapd["mean"] == "" and tapd["notes"].startswith("unavailable: the record of seed 0 predates minADE_6_indep")


@pytest.mark.parametrize("kind", ["compare", "ablation", "combination", "plugplay"])
def test_official_minade_columns_say_their_convention(full_store, kind) -> None:
    (table,) = build_tables(full_store, [kind])
    note = next(n for n in table.notes if n.startswith("minADE_6: official Argoverse convention"))
    assert "lowest FDE" in note and "minADE_6_indep" in note
    (paper,) = build_tables(full_store, [kind], metrics=("minADE_6_indep", "minFDE_6"))
    assert any(n.startswith("minADE_6_indep: the TaPD paper's convention") for n in paper.notes)
    assert not any(n.startswith("minADE_6: official") for n in paper.notes)


# --- caveats recorded by methods -------------------------------------------------------------

MASK = "soft gradient mask never activated (ξ = 0 every epoch)"


@pytest.fixture
def caveat_store(full_store) -> ResultStore:
    """full_store with tapd (sim-av2, default config) on two seeds that record caveats."""
    first = next(r for r in full_store.find(method="tapd", dataset="sim-av2")
                 if r.config["train_lengths"] == AV2["lengths"] and r.config.get("backbone") == "demo")
    first.notes["caveats"] = [MASK, "50% of batches & more"]
    full_store.save(first)
    second = save(full_store, "tapd", 0.5, seed=1, backfill=True)
    second.notes["caveats"] = [MASK, MASK]
    full_store.save(second)
    return full_store


@pytest.mark.parametrize("kind", [k for k in KINDS if k != "efficiency"])
def test_every_record_table_prints_caveats_once_naming_method_and_seeds(caveat_store, kind) -> None:
    (table,) = build_tables(caveat_store, [kind])
    text = render(table, "md")
    mask_notes = [line for line in text.splitlines() if MASK in line]
    assert len(mask_notes) == 1, "one footnote per distinct caveat"
    assert mask_notes[0].startswith("[c1] caveat recorded by ") and re.search(r"TaPD[^:]* \(tapd[,)]", mask_notes[0])
    assert "sim-av2 seeds 0, 1" in mask_notes[0]
    other = next(line for line in text.splitlines() if "50% of batches" in line)
    assert other.startswith("[c2]") and "sim-av2 seed 0:" in other
    marked = [line for line in text.splitlines() if line.startswith("| ") and "[c1,c2]" in line]
    assert marked, "the row of the runs carries the marks"
    tex = render(table, "tex")
    check_latex_structure(tex)
    assert r"\textsuperscript{[c1,c2]}" in tex and r"$\xi$" in tex and r"50\% of batches \& more" in tex
    rows = list(csv.DictReader(io.StringIO(render(table, "csv"))))
    hash_ = caveat_store.find(method="tapd", seed=1)[0].config_hash
    tapd = [r for r in rows if r["method"] == "tapd" and r["dataset"] == "sim-av2" and r["config_hash"] == hash_]
    assert tapd and all(f"[c1] {MASK} (seeds 0, 1)" in r["notes"] for r in tapd)
    assert all("[c2] 50% of batches & more (seed 0)" in r["notes"] for r in tapd)
    assert not any(MASK in r["notes"] for r in rows if r["method"] != "tapd")


def test_records_without_caveats_add_no_marks(store) -> None:
    (table,) = build_tables(store, ["compare"])
    assert not any(row.marks for row in table.rows) and not any("caveat" in n for n in table.notes)
    assert all(r["notes"] in ("", "lead untested: no per-sample file beside a run's record")
               for r in csv.DictReader(io.StringIO(render(table, "csv"))))


# --- training setups named, filters, printed Markdown --------------------------------------------


@pytest.fixture
def setup_store(tmp_path) -> ResultStore:
    """ori and it under preset quick with both budget protocols (seeds 0, 1), cv trained nothing."""
    store = ResultStore(tmp_path / "setups")
    for budget, shift in (("updates", 0.0), ("paper", 0.05)):
        for method, base in (("ori", 0.9), ("it", 0.7), ("tapd", 0.5)):
            for seed in (0, 1):
                save(store, method, base + shift + 0.001 * seed, seed=seed, preset={"name": "quick", "budget": budget})
    save(store, "cv", 1.5, backbone=None)
    return store


def test_captions_name_the_setups_and_the_seeds(setup_store) -> None:
    (both,) = build_tables(setup_store, ["compare"])
    assert both.caption.endswith(" — 2 training setups, each in its own section: preset quick, budget updates | "
                                 "preset quick, budget paper; seeds 0, 1")
    assert len(both.sections) == 2
    (paper,) = build_tables(setup_store, ["compare"], preset="quick", budget="paper")
    assert paper.caption.endswith(" — preset quick, budget paper; seeds 0, 1")
    assert {s.label for row in paper.rows for s in row.setups} == {"preset quick, budget paper"}
    assert {row.method for row in paper.rows} == {"cv", "ori", "it", "tapd"}, "cv (no training) joins every setup"
    tapd = next(row for row in paper.rows if row.method == "tapd")
    assert tapd.cells[0][0].stat.mean == pytest.approx(0.5 + 0.05 + 0.0005 + 0.1), "the paper runs' values"


def test_cli_filters_by_preset_and_budget_and_prints_no_html(setup_store, tmp_path, capsys) -> None:
    assert main(["tables", "--runs-dir", str(setup_store.root), "--budget", "updates"]) == 0
    printed = capsys.readouterr().out
    assert "budget updates; seeds 0, 1" in printed and "budget paper" not in printed
    assert "<u>" not in printed, "printed Markdown carries no HTML tags"
    assert "| DeMo_IT | 0.800 ± 0.001*/1.601 ± 0.001* | 0.750 ± 0.001*/1.501 ± 0.001* |" in printed, printed
    assert "best in **bold**, second best marked * after the value" in printed
    out = tmp_path / "written"
    assert main(["tables", "--runs-dir", str(setup_store.root), "--preset", "quick", "--budget", "paper",
                 "--out", str(out)]) == 0
    written = (out / "compare.md").read_text()
    assert "<u>" in written and "second best <u>underlined</u>" in written and "* after the value" not in written
    assert "--preset quick --budget paper" in (out / "README.md").read_text()
    assert "budget paper" in (out / "README.md").read_text()
    assert main(["tables", "--runs-dir", str(setup_store.root), "--preset", "paper"]) == 2
    err = capsys.readouterr().err
    assert "no run records of preset paper" in err and "preset quick, budget updates; preset quick, budget paper" in err


def test_the_budget_note_and_the_csv_give_each_rows_samples_and_training_time(tmp_path) -> None:
    store = ResultStore(tmp_path / "runs")
    for seed, seconds in ((0, 100.0), (1, 260.0)):
        models = {"backbone": {"deployed": True, "updates": 10, "samples": 160, "seconds": seconds, "stages": []}}
        save(store, "ori", 0.9, seed=seed, preset={"name": "quick", "budget": "updates"},
             training={"models": models, "protocol": "updates", "target_updates": 10})
    save(store, "cv", 1.5, backbone=None)
    (table,) = build_tables(store, ["compare"])
    note = next(n for n in table.notes if n.startswith("training: "))
    assert note.endswith("DeMo_Ori (ori) 160 samples, 3 min (mean of 2 seeds)"), note
    cells = {(r["method"], r["training_cost"]) for r in csv.DictReader(io.StringIO(render_csv([table])))}
    assert cells == {("ori", "160 samples, 3 min (mean of 2 seeds)"), ("cv", "")}


def test_latex_says_how_ranks_are_marked(setup_store) -> None:
    (table,) = build_tables(setup_store, ["compare"], budget="updates")
    tex = render(table, "tex")
    check_latex_structure(tex)
    assert "best in bold, second best underlined" in tex


def test_skipped_kinds_suggest_a_command_for_the_dataset_preset_and_runs_root_asked(tmp_path) -> None:
    # The hints used to name sim-av2 whatever the table was asked for: following one wrote records
    # that the same `tables --dataset sim-av1 --preset bench --runs-dir R` never reads.
    from lengthbench.reporting.tables.groups import NoRecords

    store = ResultStore(tmp_path / "elsewhere")
    save(store, "ori", 0.9, dataset="sim-av1")
    lines: list[str] = []
    build_tables(store, table_kinds(), datasets=["sim-av1"], strict=False, log=lines.append)
    ablation = next(line for line in lines if line.startswith("skipped ablation"))
    assert ablation.endswith(f"`lengthbench compare --methods it,tapd-ps,tapd-oaf,tapd --dataset sim-av1 "
                             f"--runs-dir {store.root}` writes them")
    assert not any("sim-av2" in line for line in lines)
    with_preset = NoRecords("backfill: none", "lengthbench run --method tapd", "sim-av2").hint(preset="bench")
    assert with_preset == "backfill: none; `lengthbench run --method tapd --dataset sim-av2 --preset bench` writes them"
    probe = NoRecords("efficiency: none", "lengthbench efficiency --methods it,tapd", "sim-av2", presets=False)
    assert "--preset" not in probe.hint("sim-av1", "bench") and "--dataset sim-av1" in probe.hint("sim-av1", "bench")
    assert str(probe) == "efficiency: none; `lengthbench efficiency --methods it,tapd --dataset sim-av2` writes them"


def test_a_lead_tested_on_fewer_common_scenarios_says_so_in_the_csv(tmp_path) -> None:
    """The best scored 150 of the second's 200 scenarios: its test's estimate is over those 150, not
    the difference of the shown means, and the CSV row says so (the md says it in a footnote)."""
    rng = np.random.default_rng(7)
    ids = np.array([f"s{i}" for i in range(200)])
    base = rng.uniform(0.5, 1.5, size=200)
    store = ResultStore(tmp_path)
    recs = {m: save(store, m, 0.0) for m in ("it", "tapd")}
    _per_sample(store, recs["tapd"], {10: base[:150] - 0.2}, ids[:150])
    _per_sample(store, recs["it"], {10: base + rng.normal(0, 0.05, 200)}, ids)
    (table,) = build_tables(store, ["compare"], metrics=("minADE_6",))
    assert "common to all the runs" in render(table, "md")
    rows = list(csv.DictReader(io.StringIO(render(table, "csv"))))
    tested = next(r for r in rows if r["p_value"])
    assert "estimate over the 150 scenarios common to the runs (they scored 150–200)" in tested["notes"]


def test_the_intervals_level_follows_alpha(tmp_path, monkeypatch) -> None:
    """α = 0.1 tests at 90 % intervals, so "adjusted p < α" and "interval below 0" are one criterion."""
    import lengthbench.reporting.tables.significance as significance

    (table,) = build_tables(_significance_store(tmp_path, lead=0.2), ["compare"], metrics=("minADE_6",))
    levels = []
    compare = significance.compare_runs
    monkeypatch.setattr(significance, "compare_runs",
                        lambda best, second, key, alpha, level: levels.append(level) or compare(best, second, key,
                                                                                               alpha, level))
    table.notes = []
    significance.attach_tests(table, alpha=0.1)
    assert levels and levels == pytest.approx([0.9] * len(levels))
    assert any("90 % confidence interval" in note for note in table.notes)


def test_the_claims_command_does_not_compare_methods_scored_on_other_scenes(tmp_path, capsys) -> None:
    """``lengthbench claims`` hands each method's scored scenes to the claims: Ori scored on 100 val
    scenes and IT on 500 are "not comparable"; Ori's own gap is still tested. The caption names
    each method's updates."""
    store = ResultStore(tmp_path / "runs")
    for seed, shift in ((0, 0.0), (1, 0.02)):
        save(store, "ori", 0.9 + shift, seed=seed, training={"target_updates": 310})
        it = save(store, "it", 0.7 + shift, seed=seed, training={"target_updates": 310})
        for values in it.metrics.values():
            values["count"] = 500.0
        store.save(it)
    assert main(["claims", "--runs-dir", str(tmp_path / "runs")]) == 0
    out = capsys.readouterr().out
    row = next(line for line in out.splitlines() if line.startswith("| IT recovers"))
    assert "**not comparable**" in row and "ori val (100 samples); it val (500 samples)" in row
    assert "**not comparable**" not in next(line for line in out.splitlines() if line.startswith("| Ori degrades"))
    assert "it 2 (sim-av2 U=310), ori 2 (sim-av2 U=310)" in out
    assert "| **not comparable** | — |" in row and "over the 1 claim tested" in out  # Holm leaves it out


def test_rows_scored_on_other_scenes_get_a_footnote(tmp_path) -> None:
    store = ResultStore(tmp_path)
    save(store, "ori", 0.9)
    cv = save(store, "cv", 1.5, backbone=None)
    for values in cv.metrics.values():
        values["count"] = 500.0
    store.save(cv)
    (table,) = build_tables(store, ["compare"])
    note = next(n for n in table.notes if "scored on different scenes" in n)
    assert "CV (cv) val (500 samples)" in note and "DeMo_Ori (ori) val (100 samples)" in note
