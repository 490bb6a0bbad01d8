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
import torch

from lengthbench.cli import main
from lengthbench.core.errors import DataError, UserError
from lengthbench.engine.records import ResultStore, RunRecord
from lengthbench.reporting.statistics import load_per_sample, paired_comparison, pool_seeds, PerSample
from lengthbench.reporting.tables.kinds import KINDS, build_tables, parse_metrics
from lengthbench.reporting.tables.render import render, render_csv

AV2 = {"name": "av2", "hz": 10, "step": 10, "t_obs": 50, "t_fut": 60, "lengths": [10, 20, 30, 40, 50]}
AV1 = {"name": "av1", "hz": 10, "step": 5, "t_obs": 20, "t_fut": 30, "lengths": [5, 10, 15, 20]}


def save(store: ResultStore, method: str, base: float, dataset: str = "sim-av2", seed: int = 0,
         backbone: str | None = "demo", train_lengths=None, backfill: bool = False, **config) -> RunRecord:
    """A record whose minADE_6 at length n is ``base + 1/n`` and minFDE_6 twice that."""
    protocol = AV2 if dataset.endswith("av2") else AV1
    metrics = {n: {"minADE_6": base + 1.0 / n, "minFDE_6": 2 * (base + 1.0 / n), "MR_6": base / 10, "count": 100.0}
               for n in protocol["lengths"]}
    cfg = {"method": method, "dataset": dataset, "train_lengths": list(train_lengths or protocol["lengths"]), **config}
    if backbone:
        cfg["backbone"] = backbone
    fill = {n: {"minADE_6": base / 2, "minFDE_6": base} for n in protocol["lengths"][:-1]} if backfill else {}
    record = RunRecord(method=method, dataset=dataset, protocol=protocol, config=cfg, seed=seed, metrics=metrics,
                       backfill_metrics=fill)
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
    assert rows["DeMo_TaPD"][1] == "**0.600**/**1.200**"      # 0.5 + 1/10
    assert rows["DeMo_IT"][1] == "<u>0.800</u>/<u>1.600</u>"
    assert rows["DeMo_Ori"][1] == "1.000/2.000"
    assert "DeMo_TaPD-PS" not in rows, "ablation variants belong to the ablation table"


def test_latex_marks_and_escapes(store) -> None:
    (table,) = build_tables(store, ["compare"])
    lines = {line.split(" & ")[0]: line for line in render(table, "tex").splitlines() if " & " in line}
    assert r"\textbf{0.600}/\textbf{1.200}" in lines[r"DeMo\_TaPD"]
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
             "latency_ms_p90": 25.0 + n, "device": "cpu"} for m, p in (("it", 3.4e6), ("tapd", 6.8e6)) for n in (10, 20)]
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
    bodies = "\n\n".join(r"\begin{table}" + "\n" + render(t, "tex") + r"\end{table}" for t in build_tables(full_store, KINDS))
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
    assert cell == f"**0.700 ± {np.std([0.6, 0.8], ddof=1):.3f}**"
    rows = list(csv.DictReader(io.StringIO(render_csv([table]))))
    first = next(r for r in rows if r["method"] == "it" and r["obs_len"] == "10")
    assert first["n_seeds"] == "2" and float(first["std"]) == pytest.approx(np.std([0.6, 0.8], ddof=1))


# --- significance ----------------------------------------------------------------------------


def _per_sample(store: ResultStore, record: RunRecord, values: dict[int, np.ndarray], ids: np.ndarray) -> None:
    """Write per_sample.npz and make the record's means equal the arrays' (minADE_6 only)."""
    arrays = {"scenario_id": ids}
    for length, array in values.items():
        arrays[f"{length}/minADE_6"] = array
        record.metrics[length]["minADE_6"] = float(np.nanmean(array))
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


def test_clear_lead_is_not_daggered(tmp_path) -> None:
    (table,) = build_tables(_significance_store(tmp_path, lead=0.2), ["compare"], metrics=("minADE_6",))
    row = md_rows(render(table, "md"))["DeMo_TaPD"]
    assert row[1].startswith("**") and "†" not in row[1]
    entry = table.rows[[r.method for r in table.rows].index("tapd")].cells[0][0]
    assert entry.test is not None and entry.test.significant and entry.test.ci_high < 0


def test_indistinguishable_lead_is_daggered(tmp_path) -> None:
    (table,) = build_tables(_significance_store(tmp_path, lead=0.0005), ["compare"], metrics=("minADE_6",))
    text = render(table, "md")
    best = next(cells for label, cells in md_rows(text).items() if cells[1].startswith("**"))
    assert best[1].endswith("†")
    assert "not significant" in text and "Wilcoxon" in text
    assert r"$^\dagger$" in render(table, "tex")
    rows = list(csv.DictReader(io.StringIO(render(table, "csv"))))
    tested = [r for r in rows if r["p_value"]]
    assert len(tested) == 1 and float(tested[0]["p_value"]) >= 0.05 and tested[0]["test"] == "wilcoxon"
    # lengths without per-sample values stay untested, without a dagger
    assert all("†" not in cell for cell in best[2:])


def test_paired_comparison_and_fallbacks() -> None:
    rng = np.random.default_rng(0)
    a = rng.normal(1.0, 0.1, 300)
    clear = paired_comparison(a - 0.1, a + rng.normal(0, 0.01, 300))
    assert clear.significant and clear.test == "wilcoxon" and clear.ci_low < clear.mean_diff < clear.ci_high < 0
    same = paired_comparison(a, a.copy())
    assert not same.significant and same.p_value == 1.0 and same.test == "ttest"
    with_nan = a.copy()
    with_nan[:10] = np.nan
    assert paired_comparison(with_nan, a).n == 290
    assert paired_comparison(a[:1], a[:1]) is None


def test_pool_seeds_averages_per_scenario() -> None:
    ids = np.array(["a", "b", "c"])
    seeds = [PerSample(ids, {"10/minFDE_6": np.array([1.0, 2.0, 3.0])}),
             PerSample(ids[::-1], {"10/minFDE_6": np.array([5.0, 4.0, np.nan])})]
    pooled_ids, pooled = pool_seeds(seeds, "10/minFDE_6")
    assert list(pooled_ids) == ["a", "b", "c"]
    np.testing.assert_allclose(pooled, [1.0, 3.0, 4.0])
    assert pool_seeds(seeds, "20/minFDE_6") is None


def test_per_sample_pt_and_malformed_files(tmp_path) -> None:
    torch.save({"scenario_id": ["x", "y"], "10/minADE_6": torch.tensor([0.5, 0.7], dtype=torch.float64)}, tmp_path / "per_sample.pt")
    loaded = load_per_sample(tmp_path)
    assert list(loaded.scenario_ids) == ["x", "y"] and loaded.values["10/minADE_6"].tolist() == [0.5, 0.7]
    np.savez(tmp_path / "per_sample.npz", **{"10/minADE_6": np.ones(2)})
    with pytest.raises(DataError, match="scenario_id"):
        load_per_sample(tmp_path)
    np.savez(tmp_path / "per_sample.npz", scenario_id=np.array(["x"]), **{"10/minADE_6": np.ones(2)})
    with pytest.raises(DataError, match="2 values for 1"):
        load_per_sample(tmp_path)
    assert load_per_sample(tmp_path / "nothing") is None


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
    assert md_rows(plug_text)["HiVT_TaPD"][1] == "**0.700**/**1.400**"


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


def test_cli_writes_every_kind(full_store, tmp_path, capsys) -> None:
    out = tmp_path / "tables"
    assert main(["tables", "--runs-dir", str(full_store.root), "--kind", "all", "--format", "tex", "--out", str(out)]) == 0
    assert sorted(p.name for p in out.iterdir()) == sorted([f"{k}.tex" for k in KINDS] + ["README.md"])
    index = (out / "README.md").read_text()
    assert "--kind all" in index and "lengthbench tables" in index and all(f"({k}.tex)" in index for k in KINDS)
    assert "preset" in index and "seeds" in index and "git" in index
    assert main(["tables", "--runs-dir", str(full_store.root), "--kind", "compare", "--metric", "MR_6"]) == 0
    assert "MR_6 by observation length" in capsys.readouterr().out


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
    assert rows["DeMo_TaPD"][2] == "**0.220**"         # 0.5 + 1/50 - 0.3, not the official 0.520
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
    assert all(r["notes"] == "" for r in csv.DictReader(io.StringIO(render(table, "csv"))))
