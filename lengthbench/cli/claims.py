"""``lengthbench claims``: a paper's claims checked on run records, 95 % intervals over seeds (never trains)."""

from __future__ import annotations

import argparse
from pathlib import Path

from lengthbench.cli.options import add_setup_filters

__all__ = ["add_parser", "command"]


def add_parser(sub: argparse._SubParsersAction) -> None:
    parser = sub.add_parser("claims", help="check a paper's claims on run records (95 %% intervals over seeds)",
                            description="Check each claim of a paper (default: TaPD's) on the run records of one "
                                        "dataset and training setup: estimate, 95 % interval with seeds as the "
                                        "unit, and whether the records confirm, refute or cannot tell it.")
    parser.add_argument("--dataset", default="sim-av2", help="dataset (default sim-av2)")
    parser.add_argument("--paper", default="tapd", help="claim set (default tapd)")
    parser.add_argument("--metric", default="minFDE_6", help="the metric the claims are about (default minFDE_6)")
    parser.add_argument("--format", choices=("md", "csv"), default="md")
    parser.add_argument("--out", default=None, help="folder to write claims.<format> into (default: print)")
    add_setup_filters(parser)
    parser.set_defaults(func=command)


def command(args: argparse.Namespace) -> int:
    from lengthbench.core.errors import UserError
    from lengthbench.core.io import atomic_write_text
    from lengthbench.core.registry import DATASETS, load_plugins
    from lengthbench.engine.records import ResultStore
    from lengthbench.reporting.claims import CLAIM_SETS, ClaimInputs, render_claims
    from lengthbench.reporting.tables.budget import record_setup, target_updates_text
    from lengthbench.reporting.tables.groups import (
        check_records_found,
        choose_configs,
        group_records,
        load_records,
        on_demo_with_default_lengths,
        setups_in,
    )
    from lengthbench.reporting.tables.rows import parse_metric
    from lengthbench.results import scored_on

    load_plugins()
    if args.paper not in CLAIM_SETS:
        raise UserError(f"--paper {args.paper}: no such claim set; known: {', '.join(sorted(CLAIM_SETS)) or 'none'}")
    DATASETS.get(args.dataset)  # an unknown name is the registry's error, naming the known ones
    metric = parse_metric(args.metric, "each claim")
    store = ResultStore(args.runs_dir)
    records = load_records(store, [args.dataset], args.preset, args.budget)
    check_records_found(store, records, [args.dataset], args.preset, args.budget)
    notes: list[str] = []
    by_setup: dict[str, list] = {}
    for record in records:
        setup = record_setup(record)
        by_setup.setdefault(setup.label if setup else "", []).append(record)
    trained = {label: rs for label, rs in by_setup.items() if label}
    if len(trained) > 1:  # the setup of the sweep, not of its sizing runs: most methods, then most records
        label = max(trained, key=lambda k: (len({r.method for r in trained[k]}), len(trained[k]), "=" not in k))
        notes.append(f"setup {label} ({len(trained[label])} records); also in the store: "
                     + "; ".join(f"{k} ({len(v)})" for k, v in trained.items() if k != label))
        records = by_setup.get("", []) + trained[label]
    setups = setups_in(records)
    groups = [g for g in group_records(records, store) if on_demo_with_default_lengths(g)]
    chosen = {g.method: g for g in choose_configs(groups, lambda g: g.method, notes)}
    scenes = {m: scored_on(g.records) for m, g in chosen.items()}
    inputs = ClaimInputs(dataset=args.dataset, groups=chosen, metric=metric, scored_on=scenes)
    results = CLAIM_SETS[args.paper](inputs)
    seeds = ", ".join(f"{m} {len(g.records)} ({target_updates_text(g.records) or 'no training'})"
                      for m, g in sorted(chosen.items()))
    caption = (f"{args.paper} claims on {args.dataset}, {metric}, setup {setups[0] if setups else '?'}, "
               f"scored on {scored_on([r for g in chosen.values() for r in g.records])}, records in {store.root} "
               f"(seeds per method, with the updates of its deployed forecaster: {seeds})")
    text = render_claims(results, args.format, caption)
    if notes and args.format == "md":
        text += "\n" + "\n".join(f"- {note}" for note in notes) + "\n"
    if args.out:
        path = Path(args.out) / f"claims.{args.format}"
        path.parent.mkdir(parents=True, exist_ok=True)
        atomic_write_text(path, text)
        print(f"wrote {path}")
    else:
        print(text, end="")
    return 0
