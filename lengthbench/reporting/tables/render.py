"""Render a ``Table`` as Markdown (GitHub), LaTeX (a booktabs ``tabular``) or long-format CSV.

- Markdown: best ``**x**``, second ``<u>x</u>`` in a written file; printed (``terminal=True``: to a
  terminal, where HTML tags show as text) the second is ``x*`` instead, and a note says so. After a
  best, ``†`` when its lead over the second best is not significant and ``°`` when it is untested
  (no mark: a significant lead; see ``tables.significance``); a value over fewer seeds than its
  row has says so (``0.6 (2 of 3 seeds)``); ``–`` no value, ``—`` a value the record lacks
  (footnoted); a row's caveat marks (``[c1]``) after its first stub cell; sections as italic rows;
  caption above, notes below, the first note saying how best and second are marked (every ranked
  table).
- LaTeX: one ``tabular`` environment (``\\toprule``/``\\midrule``/``\\bottomrule``, grouped
  headers with ``\\multicolumn`` and ``\\cmidrule``, ``\\textbf``/``\\underline``); notes are
  full-width rows after ``\\bottomrule``, so the output is a complete table body for a
  ``table`` float. Needs ``booktabs`` and ``amssymb`` (for ``\\checkmark``).
- CSV: one row per table row × column × metric with the seed statistics (``CSV_COLUMNS``); an
  entry the record lacks has a row with an empty ``mean`` and the reason in ``notes``, which also
  holds the caveats of the row's runs on that dataset (``[c1] text (seeds 0, 1)``, ``; ``-joined).
  A best's row has its ``lead`` (significant / not significant / untested), the test's
  ``p_value`` and Holm-adjusted ``p_adjusted``, the ``estimate`` (best − second) with its
  ``ci_low``/``ci_high``, the ``test`` (welch / paired-t), its ``unit`` (seeds / scenarios) and
  ``n_scenarios``; an untested one has the reason in ``notes``, as has a value over fewer seeds.
  ``training`` is the row's training setup (preset and budget protocol, ``tables.budget``) and
  ``updates`` its runs' counted updates per model (`` / ``-joined where seeds differ);
  ``scored_on`` the split and samples its values come from (``test (5000 samples)``), so a reader
  of the file (``reporting.published``) can tell a test-scored board from a val-scored one.
"""

from __future__ import annotations

import csv
import io
import math
import unicodedata
from typing import Callable, Final, Sequence

from lengthbench.reporting.tables.model import NOT_SIGNIFICANT, UNTESTED, Column, Entry, Row, Table

__all__ = ["FORMATS", "CSV_COLUMNS", "DAGGER", "UNTESTED_MARK", "SECOND_MARK", "render", "render_markdown",
           "render_latex",
           "render_csv", "latex_escape",
           "format_stat"]

FORMATS: Final = ("md", "tex", "csv")
MISSING: Final = "–"
UNAVAILABLE: Final = "—"
DAGGER: Final = "†"
UNTESTED_MARK: Final = "°"
SECOND_MARK: Final = "*"  # the second best in printed (terminal) Markdown, where <u> would show as text
CSV_COLUMNS: Final = ("kind", "section", "row", "method", "setting", "dataset", "config_hash", "obs_len",
                      "column", "metric", "mean", "std", "n_seeds", "rank", "lead", "p_value", "p_adjusted",
                      "estimate", "ci_low", "ci_high", "test", "unit", "n_scenarios", "source", "notes", "training",
                      "updates", "training_cost", "scored_on")


def format_stat(entry: Entry, digits: int) -> str:
    """``0.617`` or ``0.617 ± 0.004`` (with several seeds); ``—`` when the record lacks the value
    (``entry.unavailable``), ``–`` when the row has nothing there."""
    if entry.stat is None:
        return UNAVAILABLE if entry.unavailable else MISSING
    text = f"{entry.stat.mean:.{digits}f}"
    if entry.stat.n > 1 and math.isfinite(entry.stat.std):
        text += f" ± {entry.stat.std:.{digits}f}"
    return text


def _seeds_suffix(entry: Entry) -> str:
    """`` (2 of 3 seeds)`` when fewer seeds are behind the value than its row has."""
    if not entry.seeds_short:
        return ""
    return f" ({entry.stat.n} of {entry.n_runs} seed{'s' if entry.n_runs > 1 else ''})"


def _cell(entries: Sequence[Entry], digits: int, escape: Callable[[str], str], bold: Callable[[str], str],
          under: Callable[[str], str], dagger: str, untested: str) -> str:
    """The entries of one cell joined by ``/``, each escaped, marked by rank; a best's lead marked
    ``dagger`` (not significant) or ``untested``; the seed count where it is short of the row's."""
    parts = []
    for entry in entries:
        text = escape(format_stat(entry, digits))
        text = bold(text) if entry.rank == 1 else under(text) if entry.rank == 2 else text
        mark = {NOT_SIGNIFICANT: dagger, UNTESTED: untested}.get(entry.lead, "")
        parts.append(text + mark + escape(_seeds_suffix(entry)))
    return "/".join(parts)


def _md_escape(text: str) -> str:
    """``|`` escaped for a Markdown table cell."""
    return text.replace("|", "\\|")


def _md_cell(entries: Sequence[Entry], digits: int, terminal: bool = False) -> str:
    under = (lambda t: f"{t}{SECOND_MARK}") if terminal else (lambda t: f"<u>{t}</u>")
    return _cell(entries, digits, _md_escape, lambda t: f"**{t}**", under, DAGGER, UNTESTED_MARK)


def _ranked(table: Table) -> bool:
    return any(entry.rank for row in table.rows for entries in row.cells for entry in entries)


def rank_legend(table: Table, fmt: str, terminal: bool = False) -> str:
    """How the renderer marks the best and second (``""`` for a table without ranks)."""
    if not table.ranked or not _ranked(table):
        return ""
    scope = "in its column, metric and section; lower is better"
    if fmt == "md" and terminal:
        return f"best in **bold**, second best marked {SECOND_MARK} after the value ({scope})"
    if fmt == "md":
        return f"best in **bold**, second best <u>underlined</u> ({scope})"
    return f"best in bold, second best underlined ({scope})"


def _tex_cell(entries: Sequence[Entry], digits: int) -> str:
    return _cell(entries, digits, latex_escape, lambda t: rf"\textbf{{{t}}}", lambda t: rf"\underline{{{t}}}",
                 r"$^\dagger$", r"$^\circ$")


def _stub(row: Row, mark: Callable[[str], str], escape: Callable[[str], str]) -> list[str]:
    """The row's stub cells, escaped, with its footnote marks after the first one."""
    cells = [escape(s) for s in row.stub]
    if row.marks and cells:
        text = mark("[" + ",".join(row.marks) + "]")
        cells[0] = f"{cells[0]} {text}" if cells[0] else text
    return cells


def _header_labels(table: Table) -> list[str]:
    return [f"{c.group} {c.label}".strip() for c in table.columns]


def render_markdown(table: Table, terminal: bool = False) -> str:
    """GitHub-flavoured Markdown; ``|`` inside cells is escaped. ``terminal``: for printing, no HTML
    (the second best ``x*``, explained in the first note)."""
    esc = _md_escape
    header = [esc(h) for h in table.stub_headers] + [esc(h) for h in _header_labels(table)]
    lines = [f"**{esc(table.caption)}**", "", "| " + " | ".join(header) + " |",
             "|" + "|".join([":--"] * len(table.stub_headers) + [":-:"] * len(table.columns)) + "|"]
    show_sections = len(table.sections) > 1 or table.sections[0]
    for section in table.sections:
        if show_sections:
            lines.append("| " + " | ".join([f"*{esc(section)}*"] + [""] * (len(header) - 1)) + " |")
        for row in table.rows_in(section):
            cells = _stub(row, lambda m: m, esc) + [_md_cell(entries, table.digits, terminal)
                                                    for entries in row.cells]
            lines.append("| " + " | ".join(cells) + " |")
    notes = [n for n in [rank_legend(table, "md", terminal)] if n] + list(table.notes)
    if notes:
        lines += [""] + [f"{note}  " for note in notes]
    return "\n".join(lines) + "\n"


_LATEX_CHARS: Final = {
    "\\": r"\textbackslash{}", "&": r"\&", "%": r"\%", "$": r"\$", "#": r"\#", "_": r"\_", "{": r"\{",
    "}": r"\}", "~": r"\textasciitilde{}", "^": r"\textasciicircum{}", "±": r"$\pm$", "✓": r"\checkmark",
    "†": r"$^\dagger$", "–": "--", "—": "---", "·": r"$\cdot$", "≥": r"$\geq$", "≤": r"$\leq$", "−": "$-$",
    "↓": r"$\downarrow$", "×": r"$\times$", "<": r"$<$", ">": r"$>$", "‡": r"$^\ddagger$", "→": r"$\rightarrow$",
    "≈": r"$\approx$", "≠": r"$\neq$", "∞": r"$\infty$", "…": r"\ldots{}", "°": r"$^\circ$", "µ": r"$\mu$",
    "ς": r"$\varsigma$", "‘": "`", "’": "'", "“": "``", "”": "''", "\u00a0": "~",
}
# Greek letters without a LaTeX command of their own look like these Latin letters.
_GREEK_AS_LATIN: Final = {"omicron": "o", "Alpha": "A", "Beta": "B", "Epsilon": "E", "Zeta": "Z", "Eta": "H",
                          "Iota": "I", "Kappa": "K", "Mu": "M", "Nu": "N", "Omicron": "O", "Rho": "P", "Tau": "T",
                          "Chi": "X"}


def _latex_char(ch: str) -> str:
    """One character for pdflatex: ASCII as is (specials escaped), Greek letters as math
    (``ξ`` → ``$\\xi$``), other non-ASCII characters by their base letter without accents (``é`` → ``e``)
    or, failing that, as ``[U+XXXX]``."""
    if ch in _LATEX_CHARS:
        return _LATEX_CHARS[ch]
    if ch.isascii():
        return ch
    words = unicodedata.name(ch, "").split()
    if len(words) == 4 and words[:3] in (["GREEK", "SMALL", "LETTER"], ["GREEK", "CAPITAL", "LETTER"]):
        letter = words[3].lower() if words[1] == "SMALL" else words[3].capitalize()
        letter = letter.replace("amda", "ambda")  # Unicode spells lambda LAMDA
        return _GREEK_AS_LATIN.get(letter, f"$\\{letter}$")
    base = "".join(c for c in unicodedata.normalize("NFKD", ch) if not unicodedata.combining(c))
    return latex_escape(base) if base and base != ch else f"[U+{ord(ch):04X}]"


def latex_escape(text: str) -> str:
    """Plain (unicode) text → LaTeX source that typesets it with pdflatex (see ``_latex_char``)."""
    return "".join(_latex_char(ch) for ch in text)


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
    cells = _stub(row, lambda m: rf"\textsuperscript{{{m}}}", latex_escape) + [_tex_cell(entries, table.digits)
                                                                                 for entries in row.cells]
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
    notes = [n for n in [rank_legend(table, "tex")] if n] + list(table.notes)
    lines += [rf"\multicolumn{{{width}}}{{l}}{{\footnotesize {latex_escape(note)}}} \\" for note in notes]
    lines.append(r"\end{tabular}")
    return "\n".join(lines) + "\n"


def _number(value: float) -> str:
    return "" if value is None or not math.isfinite(value) else format(float(value), ".10g")


def _caveat_notes(row: Row, dataset: str) -> list[str]:
    """``[c1] text (seeds 0, 1)`` for each caveat of the row's runs on ``dataset`` (marks as in md/tex)."""
    texts: dict[str, list[int]] = {}
    for caveat in row.caveats:
        if caveat.dataset == dataset:
            texts.setdefault(caveat.text, []).append(caveat.seed)
    # add_footnotes gives row.marks in the order of the row's distinct caveat texts
    marks = dict(zip(dict.fromkeys(c.text for c in row.caveats), row.marks, strict=False))
    out = []
    for text, seeds in texts.items():
        seeds = sorted(set(seeds))
        mark = f"[{marks[text]}] " if text in marks else ""
        out.append(f"{mark}{text} (seed{'s' if len(seeds) > 1 else ''} {', '.join(map(str, seeds))})")
    return out


def _training(row: Row) -> dict[str, str]:
    """The row's ``training``, ``updates`` and ``training_cost`` (samples, time per seed) cells."""
    return {"training": "; ".join(s.label for s in row.setups), "updates": " / ".join(dict.fromkeys(row.updates)),
            "training_cost": row.cost}


def csv_rows(table: Table) -> list[dict[str, str]]:
    """One dict per row × column × metric that has a value or is unavailable (keys ``CSV_COLUMNS``)."""
    out = []
    for row in table.rows:
        training = _training(row)
        for column, entries in zip(table.columns, row.cells, strict=True):
            caveats = _caveat_notes(row, column.dataset)
            for entry in entries:
                if entry.stat is None:
                    if entry.unavailable:
                        out.append({**dict.fromkeys(CSV_COLUMNS, ""), "kind": table.kind, "section": row.section,
                                    "row": " ".join(s for s in row.stub if s), "method": row.method,
                                    "setting": row.setting, "dataset": column.dataset,
                                    "config_hash": row.config_hashes.get(column.dataset, ""),
                                    "scored_on": row.scored_on.get(column.dataset, ""),
                                    "obs_len": "" if column.obs_len is None else str(column.obs_len),
                                    "column": column.label, "metric": entry.metric, "source": row.source,
                                    "notes": "; ".join([f"unavailable: {entry.unavailable}"] + caveats),
                                    **training})
                    continue
                test = entry.test
                notes = []
                if entry.lead == UNTESTED:
                    notes.append(f"lead untested: {entry.untested or 'no test was run for this table'}")
                if test is not None and test.scenarios_differ:
                    notes.append(f"estimate over the {test.n_scenarios} scenarios common to the runs (they scored "
                                 f"{min(test.scenario_counts)}–{max(test.scenario_counts)}), not the difference of "
                                 "the shown means")
                if entry.seeds_short:
                    notes.append(f"{entry.stat.n} of {entry.n_runs} seeds (seeds "
                                 f"{', '.join(str(r.seed) for r in entry.runs)} have a value here)")
                out.append({
                    "kind": table.kind, "section": row.section, "row": " ".join(s for s in row.stub if s),
                    "method": row.method, "setting": row.setting, "dataset": column.dataset,
                    "config_hash": row.config_hashes.get(column.dataset, ""),
                    "scored_on": row.scored_on.get(column.dataset, ""),
                    "obs_len": "" if column.obs_len is None else str(column.obs_len), "column": column.label,
                    "metric": entry.metric, "mean": _number(entry.stat.mean), "std": _number(entry.stat.std),
                    "n_seeds": "" if entry.published else str(entry.stat.n), "rank": str(entry.rank or ""),
                    "lead": entry.lead,
                    "p_value": _number(test.p_value) if test else "",
                    "p_adjusted": _number(test.p_adjusted) if test and test.p_adjusted is not None else "",
                    "estimate": _number(test.estimate) if test else "",
                    "ci_low": _number(test.ci_low) if test else "", "ci_high": _number(test.ci_high) if test else "",
                    "test": test.test if test else "", "unit": test.unit if test else "",
                    "n_scenarios": str(test.n_scenarios) if test else "",
                    "source": row.source, "notes": "; ".join(notes + caveats), **training,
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


def render(table: Table, fmt: str, terminal: bool = False) -> str:
    """The table in ``fmt`` (``md``, ``tex`` or ``csv``); ``terminal``: Markdown for printing (no HTML)."""
    if fmt == "md":
        return render_markdown(table, terminal)
    if fmt == "tex":
        return render_latex(table)
    if fmt == "csv":
        return render_csv([table])
    raise ValueError(f"render: unknown format {fmt!r}; choose one of {', '.join(FORMATS)}")
