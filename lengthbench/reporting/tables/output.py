"""Writing tables: ``<kind>.<format>`` files (or stdout) and the folder's ``README.md`` index, which
names the command that made them and each run's preset, seeds, dates and git revisions."""

from __future__ import annotations

from pathlib import Path
from typing import Optional, Sequence

from lengthbench.core.errors import UserError
from lengthbench.core.io import atomic_write_text
from lengthbench.engine.records import ResultStore, RunRecord
from lengthbench.reporting.methods import method_sort_key
from lengthbench.reporting.tables.groups import group_records
from lengthbench.reporting.tables.model import Table
from lengthbench.reporting.tables.render import FORMATS, render, render_csv

__all__ = ["check_formats", "write_tables", "provenance_lines", "write_index"]


def check_formats(formats: Sequence[str]) -> None:
    """A ``UserError`` unless ``formats`` names one or more of ``FORMATS``."""
    if not formats:
        raise UserError(f"--format: name one or more of {', '.join(FORMATS)}")
    for fmt in formats:
        if fmt not in FORMATS:
            raise UserError(f"--format {fmt}: choose one of {', '.join(FORMATS)} (or several, comma-separated)")


def write_tables(tables: Sequence[Table], fmt: str, out: Optional[str | Path]) -> list[Path]:
    """Write ``<kind>.<fmt>`` files into ``out`` (returns their paths), or print when ``out`` is None
    (Markdown then without HTML tags: ``render(..., terminal=True)``)."""
    check_formats([fmt])
    if out is None:
        if fmt == "csv":
            print(render_csv(tables), end="")
        else:
            print("\n".join(render(t, fmt, terminal=True) for t in tables), end="")
        return []
    folder = Path(out)
    if folder.exists() and not folder.is_dir():
        raise UserError(f"--out {folder}: exists and is not a folder; name a folder")
    return [atomic_write_text(folder / f"{table.kind}.{fmt}", render(table, fmt)) for table in tables]


def provenance_lines(records: Sequence[RunRecord]) -> list[str]:
    """One Markdown bullet per (dataset, method, config): preset, budget, backbone, seeds, dates, revisions."""
    lines = []
    groups = group_records(records, ResultStore(None))
    for group in sorted(groups, key=lambda g: (g.dataset, method_sort_key(g.method))):
        first = group.records[0]
        seeds = ",".join(str(r.seed) for r in group.records)
        dates = sorted({r.created_at[:10] for r in group.records})
        revisions = sorted({str(r.git_revision)[:12] for r in group.records})
        trained_by = sorted({str(rev)[:12] for r in group.records for rev in r.training_revisions()} - set(revisions))
        if trained_by:
            revisions.append(f"(training also from {' '.join(trained_by)})")
        setup = group.setup
        budget = f", budget {setup.budget or 'not recorded'}" if setup is not None else ""
        lines.append(f"- {group.dataset} / {group.method}: config {group.config_hash}, preset "
                     f"{first.preset_name or '- (trains nothing)'}{budget}, backbone "
                     f"{first.config.get('backbone', '-')}, windows {first.config.get('windows', '-')}, "
                     f"seeds {seeds}, trained {' '.join(dates)}, git {' '.join(revisions)}")
    return lines


def write_index(folder: Path, records: Sequence[RunRecord], argv: Sequence[str],
                written: Optional[Sequence[str]] = None) -> Path:
    """``README.md`` in ``folder``: the tables there and how they were produced (the command and
    each run's preset, seeds, date and git revision). ``written``: the file names this command wrote;
    the folder's other files are marked as another command's (``claims.md``, or an older format)."""
    files = sorted(p.name for p in folder.iterdir() if p.is_file() and p.name != "README.md")
    ours = set(files if written is None else written)
    text = "\n".join([
        f"# Tables in `{folder.name}`", "",
        "Generated from run records by `lengthbench " + " ".join(argv) + "` (records only; nothing was trained "
        "by this command).", "",
        "## Files", "",
        *[f"- [{name}]({name})" + ("" if name in ours else " (not written by this command)") for name in files], "",
        "## Runs behind them", "", *provenance_lines(records), "",
    ])
    return atomic_write_text(folder / "README.md", text)
