"""Render a ``Table`` as Markdown (GitHub), LaTeX (a booktabs ``tabular``) or long-format CSV.

- Markdown: best ``**x**``, second ``<u>x</u>``, a ``†`` after a best whose lead over the second
  best is not significant; sections as italic rows; caption above, notes below.
- LaTeX: one ``tabular`` environment (``\\toprule``/``\\midrule``/``\\bottomrule``, grouped
  headers with ``\\multicolumn`` and ``\\cmidrule``, ``\\textbf``/``\\underline``); notes are
  full-width rows after ``\\bottomrule``, so the output is a complete table body for a
  ``table`` float. Needs ``booktabs`` and ``amssymb`` (for ``\\checkmark``).
- CSV: one row per table row × column × metric with the seed statistics (``CSV_COLUMNS``).
"""

from __future__ import annotations

import csv
import io
import math
from typing import Callable, Final, Sequence

from lengthbench.tables_model import Column, Entry, Row, Table

__all__ = ["FORMATS", "CSV_COLUMNS", "render", "render_markdown", "render_latex", "render_csv", "latex_escape",
           "format_stat"]

FORMATS: Final = ("md", "tex", "csv")
MISSING: Final = "–"
DAGGER: Final = "†"
CSV_COLUMNS: Final = ("kind", "section", "row", "method", "setting", "dataset", "config_hash", "obs_len",
                      "column", "metric", "mean", "std", "n_seeds", "rank", "p_value", "ci_low", "ci_high",
                      "test", "source")


def format_stat(entry: Entry, digits: int) -> str:
    """``0.617`` or ``0.617 ± 0.004`` (with several seeds); ``–`` when there is no value."""
    if entry.stat is None:
        return MISSING
    text = f"{entry.stat.mean:.{digits}f}"
    if entry.stat.n > 1 and math.isfinite(entry.stat.std):
        text += f" ± {entry.stat.std:.{digits}f}"
    return text


def _cell(entries: Sequence[Entry], digits: int, escape: Callable[[str], str], bold: Callable[[str], str],
          under: Callable[[str], str], dagger: str) -> str:
    """The entries of one cell joined by ``/``, each escaped, marked by rank, daggered if its lead is not significant."""
    parts = []
    for entry in entries:
        text = escape(format_stat(entry, digits))
        text = bold(text) if entry.rank == 1 else under(text) if entry.rank == 2 else text
        parts.append(text + (dagger if entry.lead_not_significant else ""))
    return "/".join(parts)


def _md_cell(entries: Sequence[Entry], digits: int) -> str:
    return _cell(entries, digits, lambda t: t.replace("|", "\\|"), lambda t: f"**{t}**", lambda t: f"<u>{t}</u>", DAGGER)


def _tex_cell(entries: Sequence[Entry], digits: int) -> str:
    return _cell(entries, digits, latex_escape, lambda t: rf"\textbf{{{t}}}", lambda t: rf"\underline{{{t}}}",
                 r"$^\dagger$")


def _header_labels(table: Table) -> list[str]:
    return [f"{c.group} {c.label}".strip() for c in table.columns]


def render_markdown(table: Table) -> str:
    """GitHub-flavoured Markdown; ``|`` inside cells is escaped."""
    esc = lambda text: text.replace("|", "\\|")
    header = [esc(h) for h in table.stub_headers] + [esc(h) for h in _header_labels(table)]
    lines = [f"**{esc(table.caption)}**", "", "| " + " | ".join(header) + " |",
             "|" + "|".join([":--"] * len(table.stub_headers) + [":-:"] * len(table.columns)) + "|"]
    show_sections = len(table.sections) > 1 or table.sections[0]
    for section in table.sections:
        if show_sections:
            lines.append("| " + " | ".join([f"*{esc(section)}*"] + [""] * (len(header) - 1)) + " |")
        for row in table.rows_in(section):
            cells = [esc(s) for s in row.stub] + [_md_cell(entries, table.digits) for entries in row.cells]
            lines.append("| " + " | ".join(cells) + " |")
    if table.notes:
        lines += [""] + [f"{note}  " for note in table.notes]
    return "\n".join(lines) + "\n"


_LATEX_CHARS: Final = {
    "\\": r"\textbackslash{}", "&": r"\&", "%": r"\%", "$": r"\$", "#": r"\#", "_": r"\_", "{": r"\{",
    "}": r"\}", "~": r"\textasciitilde{}", "^": r"\textasciicircum{}", "±": r"$\pm$", "✓": r"\checkmark",
    "†": r"$^\dagger$", "–": "--", "—": "---", "·": r"$\cdot$", "≥": r"$\geq$", "≤": r"$\leq$", "−": "$-$",
    "↓": r"$\downarrow$", "×": r"$\times$", "<": r"$<$", ">": r"$>$",
}


def latex_escape(text: str) -> str:
    """Plain (unicode) text → LaTeX source that typesets it."""
    return "".join(_LATEX_CHARS.get(ch, ch) for ch in text)


def _group_spans(columns: Sequence[Column]) -> list[tuple[str, int, int]]:
    """Consecutive runs of equal ``group``: ``(group, first, last)`` column indices (0-based)."""
    spans: list[tuple[str, int, int]] = []
    for index, column in enumerate(columns):
        if spans and spans[-1][0] == column.group:
            spans[-1] = (column.group, spans[-1][1], index)
        else:
            spans.append((column.group, index, index))
    return spans


def _latex_header(table: Table) -> list[str]:
    stub = len(table.stub_headers)
    lines = []
    if any(c.group for c in table.columns):
        spans = _group_spans(table.columns)
        cells = [""] * stub + [rf"\multicolumn{{{last - first + 1}}}{{c}}{{{latex_escape(group)}}}"
                               for group, first, last in spans]
        lines.append(" & ".join(cells) + r" \\")
        lines.append(" ".join(rf"\cmidrule(lr){{{stub + first + 1}-{stub + last + 1}}}"
                              for group, first, last in spans if group))
    labels = [latex_escape(h) for h in table.stub_headers] + [latex_escape(c.label) for c in table.columns]
    lines.append(" & ".join(labels) + r" \\")
    return lines


def _latex_row(table: Table, row: Row) -> str:
    cells = [latex_escape(s) for s in row.stub] + [_tex_cell(entries, table.digits) for entries in row.cells]
    return " & ".join(cells) + r" \\"


def render_latex(table: Table) -> str:
    """A booktabs ``tabular`` (caption as a leading comment; see module docstring)."""
    width = len(table.stub_headers) + len(table.columns)
    spec = "l" * len(table.stub_headers) + "c" * len(table.columns)
    lines = [f"% {table.caption}", "% needs \\usepackage{booktabs,amssymb}", rf"\begin{{tabular}}{{{spec}}}",
             r"\toprule", *_latex_header(table), r"\midrule"]
    show_sections = len(table.sections) > 1 or table.sections[0]
    for number, section in enumerate(table.sections):
        if number:
            lines.append(r"\midrule")
        if show_sections:
            lines.append(rf"\multicolumn{{{width}}}{{l}}{{\textit{{{latex_escape(section)}}}}} \\")
        lines += [_latex_row(table, row) for row in table.rows_in(section)]
    lines.append(r"\bottomrule")
    lines += [rf"\multicolumn{{{width}}}{{l}}{{\footnotesize {latex_escape(note)}}} \\" for note in table.notes]
    lines.append(r"\end{tabular}")
    return "\n".join(lines) + "\n"


def _number(value: float) -> str:
    return "" if value is None or not math.isfinite(value) else format(float(value), ".10g")


def csv_rows(table: Table) -> list[dict[str, str]]:
    """One dict per row × column × metric that has a value (keys ``CSV_COLUMNS``)."""
    out = []
    for row in table.rows:
        for column, entries in zip(table.columns, row.cells):
            for entry in entries:
                if entry.stat is None:
                    continue
                test = entry.test
                out.append({
                    "kind": table.kind, "section": row.section, "row": " ".join(s for s in row.stub if s),
                    "method": row.method, "setting": row.setting, "dataset": column.dataset,
                    "config_hash": row.config_hashes.get(column.dataset, ""),
                    "obs_len": "" if column.obs_len is None else str(column.obs_len), "column": column.label,
                    "metric": entry.metric, "mean": _number(entry.stat.mean), "std": _number(entry.stat.std),
                    "n_seeds": "" if entry.published else str(entry.stat.n), "rank": str(entry.rank or ""),
                    "p_value": _number(test.p_value) if test else "", "ci_low": _number(test.ci_low) if test else "",
                    "ci_high": _number(test.ci_high) if test else "", "test": test.test if test else "",
                    "source": row.source,
                })
    return out


def render_csv(tables: Sequence[Table]) -> str:
    """All tables' rows under one header (the ``kind`` column tells them apart)."""
    buffer = io.StringIO()
    writer = csv.DictWriter(buffer, fieldnames=CSV_COLUMNS, lineterminator="\n")
    writer.writeheader()
    for table in tables:
        writer.writerows(csv_rows(table))
    return buffer.getvalue()


def render(table: Table, fmt: str) -> str:
    """The table in ``fmt`` (``md``, ``tex`` or ``csv``)."""
    if fmt == "md":
        return render_markdown(table)
    if fmt == "tex":
        return render_latex(table)
    if fmt == "csv":
        return render_csv([table])
    raise ValueError(f"render: unknown format {fmt!r}; choose one of {', '.join(FORMATS)}")
