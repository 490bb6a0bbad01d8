"""Printing a probe record: FDE per probe and length, and the gap between the shortest and full length."""

from __future__ import annotations

from tabulate import tabulate

__all__ = ["format_table", "summary_lines"]


def _cell(stats: dict) -> str:
    """``mean`` or ``mean±std`` (metres, two decimals; the std only where seeds vary)."""
    if len(stats["per_seed"]) > 1:
        return f"{stats['mean']:.2f}±{stats['std']:.2f}"
    return f"{stats['mean']:.2f}"


def format_table(record: dict, metric: str = "fde") -> str:
    """Rows = probes, columns = observation lengths (``metric`` in metres), then the gap in percent."""
    short, full = record["shortest_length"], record["full_length"]
    lengths = sorted(int(length) for length in record["probes"][0]["per_length"])
    headers = ["probe"] + [f"L={length}" for length in lengths] + [f"gap {short}→{full}"]
    table = []
    for row in record["probes"]:
        gap = row["gap_pct"]
        gap_text = f"{gap['of_means']:+.1f}%" + (f" (±{gap['std']:.1f})" if len(gap["per_seed"]) > 1 else "")
        table.append([row["label"]] + [_cell(row["per_length"][str(length)][metric]) for length in lengths]
                     + [gap_text])
    return tabulate(table, headers=headers, disable_numparse=True)


def summary_lines(record: dict, path) -> list[str]:
    """The lines printed around the table: what was probed, how to read it, where it went."""
    data, settings = record["data"], record["settings"]
    short, full = record["shortest_length"], record["full_length"]
    off = settings["sim_off"]
    switched = ", ".join(off) if len(off) <= 3 else f"{len(off)} mechanisms ({', '.join(off[:2])}, …)"
    head = (f"probe {settings['dataset']}" + (f" with {switched} off" if off else "")
            + f": fit on {data['train']['used']} train, scored on {data['val']['used']} val focal histories; "
            f"seeds {','.join(map(str, settings['seeds']))}")
    how = (f"FDE (m, one mode, mean±std over seeds); gap = (FDE@{short} − FDE@{full}) / FDE@{full}: "
           "how much the older history helps these probes (a lower bound for a model)")
    wall = record["wall_seconds"]
    tail = (f"wall {wall['total']:.1f} s (data {wall['data']:.1f} s, probes {wall['probes']:.1f} s, "
            f"threads {record['environment']['threads']}); wrote {path}")
    return [head, how, format_table(record), tail]
