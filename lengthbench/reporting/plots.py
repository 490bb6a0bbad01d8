"""``lengthbench plot``: error versus observation length, the short-to-full gap, and scene figures.

Every figure is written as PNG and PDF (``<stem>.png``, ``<stem>.pdf``). Figures are drawn with
matplotlib's object API on an Agg canvas created inside each function (no pyplot, no global
backend switch at import or call time), so plotting works headless and leaves an interactive
session's backend alone.

- ``plot_error_vs_length``: minADE_6 / minFDE_6 per method against the observation length,
  error bars = std over seeds; each method's curve runs through the lengths it has. ``write_plots``
  draws it from the records merged with the eval sets stored beside them on the records' split
  (``with_stored_eval_sets``: ``eval --lengths 1-50`` then ``plot`` shows the 1..50 curve).
- ``plot_gap``: per method, metric at the shortest length minus metric at the full history.
- ``plot_scenes``: scenes × methods; lanes grey, observed history black, ground-truth future red,
  predicted modes green dashed; for methods that backfill, the reconstructed past blue dashed
  and the hidden true past orange.

The CLI's scene figure loads each method from its run record the way ``lengthbench eval`` does
(``engine.runner.load_trained_method``) and predicts the first validation scenes
at the shortest standard length.

Runs come through ``tables.compare.compare_groups``: one group per method and training setup
(preset and budget protocol). A method with runs of several setups has one curve per setup, its
label naming the setup (``curve_labels``); ``write_plots(preset=..., budget=...)`` (``plot
--preset/--budget``) keeps one setup. Every figure's title names the setups and the seeds
(``setup_title``).
"""

from __future__ import annotations

import dataclasses
import math
import sys
from collections import Counter
from pathlib import Path
from typing import TYPE_CHECKING, Mapping, Optional, Sequence

import numpy as np
import torch

from lengthbench.core.errors import UserError
from lengthbench.engine.records import ResultStore, RunRecord
from lengthbench.reporting.methods import method_label, method_sort_key
from lengthbench.reporting.tables.compare import compare_groups
from lengthbench.reporting.tables.groups import RunGroup, group_records, select_setup, setups_in
from lengthbench.reporting.tables.rows import DEFAULT_METRICS, seeds_text

if TYPE_CHECKING:
    from matplotlib.axes import Axes
    from matplotlib.figure import Figure

    from lengthbench.core.method import Method, Prediction

__all__ = ["save_figure", "plot_error_vs_length", "plot_gap", "plot_scenes", "scene_predictions",
           "load_trained_method", "write_plots", "with_stored_eval_sets", "curve_labels", "setup_title",
           "SCENE_COUNT", "PLOT_KINDS"]

SCENE_COUNT = 4
PLOT_KINDS = ("length", "gap", "scene")
COLORS = {"history": "black", "future": "red", "modes": "green", "backfill": "tab:blue", "hidden": "orange",
          "lanes": "0.8", "agents": "0.6"}


def _figure(width: float, height: float) -> "Figure":
    """A new Figure on its own Agg canvas (no pyplot state)."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    figure = Figure(figsize=(width, height), layout="constrained")
    FigureCanvasAgg(figure)
    return figure


def save_figure(figure: "Figure", stem: str | Path) -> list[Path]:
    """Write ``<stem>.png`` (150 dpi) and ``<stem>.pdf``; returns both paths."""
    stem = Path(stem)
    stem.parent.mkdir(parents=True, exist_ok=True)
    paths = [stem.with_suffix(".png"), stem.with_suffix(".pdf")]
    for path in paths:
        figure.savefig(path, dpi=150)
    return paths


def _series(group: RunGroup, metric: str, lengths: Sequence[int]) -> tuple[np.ndarray, np.ndarray]:
    """``(mean [L], std [L])`` over seeds at ``lengths`` (NaN where absent; std 0 with one seed)."""
    stats = [group.stat(n, metric) for n in lengths]
    mean = np.array([s.mean if s else np.nan for s in stats])
    std = np.array([s.std if s and math.isfinite(s.std) else 0.0 for s in stats])
    return mean, std


def _lengths(groups: Sequence[RunGroup]) -> list[int]:
    return sorted(set().union(*(g.lengths() for g in groups)))


def curve_labels(groups: Sequence[RunGroup]) -> list[str]:
    """Each group's label (``DeMo_Ori``); a method with groups of several training setups gets the
    setup after it (``DeMo_Ori (preset quick, budget paper)``), so no two curves share a label."""
    base = [method_label(g.method, g.backbone) for g in groups]
    counts = Counter(base)
    return [f"{label} ({g.setup.label})" if counts[label] > 1 and g.setup is not None else label
            for label, g in zip(base, groups, strict=True)]


def setup_title(groups: Sequence[RunGroup]) -> str:
    """The training setups and seeds of the plotted runs: ``preset quick, budget updates; seeds 0, 1, 2``
    (setups joined by `` | ``; ``no training`` when only methods that train nothing are shown)."""
    setups = sorted({g.setup for g in groups if g.setup is not None}, key=lambda s: s.sort_key)
    parts = [" | ".join(s.label for s in setups) if setups else "no training"]
    seeds = [r.seed for g in groups for r in g.records]
    if seeds:
        parts.append(seeds_text(seeds))
    return "; ".join(parts)


def plot_error_vs_length(groups: Sequence[RunGroup], stem: str | Path,
                         metrics: Sequence[str] = DEFAULT_METRICS) -> list[Path]:
    """One panel per metric: mean over seeds against obs_len per method (error bars: std over seeds).

    Args:
        groups: run groups of one dataset (one per method).
        stem: output path without suffix.
    """
    _check_groups(groups)
    lengths = _lengths(groups)
    figure = _figure(4.2 * len(metrics), 3.4)
    axes = figure.subplots(1, len(metrics), squeeze=False)[0]
    labels = curve_labels(groups)
    for ax, metric in zip(axes, metrics, strict=True):
        for group, label in zip(groups, labels, strict=True):
            mean, std = _series(group, metric, lengths)
            has = np.isfinite(mean)  # a method's own lengths: its line is not broken by another's
            ax.errorbar(np.asarray(lengths)[has], mean[has], yerr=std[has], marker="o", markersize=3, capsize=3,
                        label=label)
        ax.set_xlabel("observed steps")
        ax.set_ylabel(metric)
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize="small")
    figure.suptitle(f"{groups[0].dataset}: error versus observation length (error bars: std over seeds)\n"
                    f"{setup_title(groups)}", fontsize="medium")
    return save_figure(figure, stem)


def plot_gap(groups: Sequence[RunGroup], stem: str | Path, metrics: Sequence[str] = DEFAULT_METRICS) -> list[Path]:
    """Bars per method: metric at the shortest evaluated length minus metric at the full history."""
    _check_groups(groups)
    lengths = _lengths(groups)
    short = lengths[0]
    full = groups[0].t_obs if groups[0].t_obs in lengths else lengths[-1]
    figure = _figure(4.2 * len(metrics), 3.4)
    axes = figure.subplots(1, len(metrics), squeeze=False)[0]
    labels = curve_labels(groups)
    for ax, metric in zip(axes, metrics, strict=True):
        gaps = []
        for group in groups:
            low, high = group.stat(short, metric), group.stat(full, metric)
            gaps.append(low.mean - high.mean if low and high else np.nan)
        ax.bar(range(len(groups)), gaps, color="tab:gray")
        ax.set_xticks(range(len(groups)), labels, rotation=30, ha="right", fontsize="small")
        ax.set_ylabel(f"{metric}({short}) − {metric}({full})")
        ax.axhline(0.0, color="black", linewidth=0.8)
        ax.grid(alpha=0.3, axis="y")
    figure.suptitle(f"{groups[0].dataset}: short-to-full gap ({short} vs {full} observed steps)\n"
                    f"{setup_title(groups)}", fontsize="medium")
    return save_figure(figure, stem)


def with_stored_eval_sets(groups: Sequence[RunGroup]) -> list[RunGroup]:
    """The groups with each record's metrics merged with the eval sets stored beside it on its own
    split (``lengthbench.results.merged_metrics``); groups without stored sets come back as they are."""
    from lengthbench.results import merged_metrics

    merged = []
    for group in groups:
        dirs = group.run_dirs if len(group.run_dirs) == len(group.records) else [None] * len(group.records)
        records = [dataclasses.replace(record, metrics=merged_metrics(record, run_dir))
                   for record, run_dir in zip(group.records, dirs, strict=True)]
        merged.append(dataclasses.replace(group, records=records))
    return merged


def _check_groups(groups: Sequence[RunGroup]) -> None:
    if not groups:
        raise UserError("plot: no run records to plot; `lengthbench compare --methods ori,it,tapd` writes them")
    if len({g.dataset for g in groups}) != 1:
        raise UserError("plot: give the run groups of one dataset at a time (--dataset)")


# ---------------------------------------------------------------------------------------------
# Scenes


def _np(tensor: torch.Tensor) -> np.ndarray:
    return tensor.detach().float().cpu().numpy()


def _arrow(ax: "Axes", points: np.ndarray, color: str, style: str = "-", label: Optional[str] = None) -> None:
    """A polyline ``[T, 2]`` with an arrow head at its last point."""
    if len(points) == 0:
        return
    ax.plot(points[:, 0], points[:, 1], style, color=color, linewidth=1.4, label=label)
    if len(points) >= 2:
        ax.annotate("", xy=points[-1], xytext=points[-2],
                    arrowprops={"arrowstyle": "->", "color": color, "linewidth": 1.4})


def _draw_lanes(ax: "Axes", batch: Mapping, index: int) -> None:
    lanes, lane_valid, lane_mask = (_np(batch[k][index]) for k in ("lane_points", "lane_valid", "lane_mask"))
    for points, valid, real in zip(lanes, lane_valid.astype(bool), lane_mask.astype(bool), strict=True):
        if real and valid.any():
            ax.plot(points[valid, 0], points[valid, 1], color=COLORS["lanes"], linewidth=0.8, zorder=0)


def _draw_scene(ax: "Axes", batch: Mapping, prediction: "Prediction", index: int, obs_len: int) -> None:
    """One scene (sample ``index`` of ``batch``, full history) with one method's prediction."""
    _draw_lanes(ax, batch, index)
    history, valid = _np(batch["agent_hist_pos"][index, 0]), _np(batch["agent_hist_valid"][index, 0]).astype(bool)
    hidden = history.shape[0] - obs_len
    observed = history[hidden:][valid[hidden:]]
    future = _np(batch["agent_fut_pos"][index, 0])[_np(batch["agent_fut_valid"][index, 0]).astype(bool)]
    modes = _np(prediction.traj[index])  # [K, T_f, 2]
    ax.plot(observed[:, 0], observed[:, 1], "-", color=COLORS["history"], linewidth=2.0, label="observed history")
    _arrow(ax, np.vstack([observed[-1:], future]), COLORS["future"], label="ground-truth future")
    for number, mode in enumerate(modes):
        _arrow(ax, np.vstack([observed[-1:], mode]), COLORS["modes"], "--",
               label="predicted modes" if number == 0 else None)
    shown = [observed, future, modes.reshape(-1, 2)]
    if prediction.backfill is not None and hidden > 0:
        true_past = history[:hidden + 1][valid[:hidden + 1]]
        best = int(torch.argmax(prediction.backfill_prob[index])) if prediction.backfill_prob is not None else 0
        filled = np.vstack([_np(prediction.backfill[index, best, :hidden]), observed[:1]])
        ax.plot(true_past[:, 0], true_past[:, 1], "-", color=COLORS["hidden"], linewidth=1.6, label="hidden true past")
        ax.plot(filled[:, 0], filled[:, 1], "--", color=COLORS["backfill"], linewidth=1.4, label="backfilled past")
        shown += [true_past, filled]
    _frame(ax, shown)


def _frame(ax: "Axes", parts: Sequence[np.ndarray], margin: float = 10.0) -> None:
    points = np.vstack([p for p in parts if len(p)])
    low, high = points.min(axis=0) - margin, points.max(axis=0) + margin
    half = (high - low).max() / 2
    centre = (high + low) / 2
    ax.set_xlim(centre[0] - half, centre[0] + half)
    ax.set_ylim(centre[1] - half, centre[1] + half)
    ax.set_aspect("equal")
    ax.set_xticks([])
    ax.set_yticks([])


def plot_scenes(batch: Mapping, predictions: Mapping[str, "Prediction"], obs_len: int, stem: str | Path,
                indices: Optional[Sequence[int]] = None, subtitle: str = "") -> list[Path]:
    """Scenes (rows) × methods (columns) in the focal agent's frame.

    Args:
        batch: a full-history Batch (``lengthbench.data.sample``); the hidden past is read from it.
        predictions: ``{method label: Prediction}`` made from ``batch`` truncated to ``obs_len``
            (``traj [B, K, T_f, 2]``, optional ``backfill [B, K_b, T_h, 2]``).
        obs_len: observed steps.
        indices: samples to draw (default: the first ``min(B, SCENE_COUNT)``).
        subtitle: a second title line (the CLI: the runs' setups and seeds, ``setup_title``).
    """
    if not predictions:
        raise UserError("plot scene: no predictions to draw")
    size = int(batch["agent_hist_pos"].shape[0])
    indices = list(indices if indices is not None else range(min(size, SCENE_COUNT)))
    figure = _figure(3.2 * len(predictions), 3.2 * len(indices))
    axes = figure.subplots(len(indices), len(predictions), squeeze=False)
    ids = batch.get("scenario_id") or [""] * size
    for row, index in enumerate(indices):
        for col, (label, prediction) in enumerate(predictions.items()):
            ax = axes[row][col]
            _draw_scene(ax, batch, prediction, index, obs_len)
            if row == 0:
                ax.set_title(label, fontsize="medium")
            if col == 0:
                ax.set_ylabel(str(ids[index])[:16], fontsize="small")
    handles, names = [], []
    for ax in axes.flat:
        for handle, name in zip(*ax.get_legend_handles_labels(), strict=True):
            if name not in names:
                handles.append(handle)
                names.append(name)
    figure.legend(handles, names, loc="outside lower center", ncols=min(3, max(1, len(names))), fontsize="small")
    figure.suptitle(f"{obs_len} observed steps: history black, future red, modes green dashed"
                    + (f"\n{subtitle}" if subtitle else ""), fontsize="medium")
    return save_figure(figure, stem)


def scene_predictions(methods: Mapping[str, "Method"], batch: Mapping, obs_len: int,
                      protocol) -> dict[str, "Prediction"]:
    """Each method's prediction on ``batch`` truncated to ``obs_len`` (the evaluator's one truncation)."""
    from lengthbench.core.protocol import truncate_batch

    truncated = truncate_batch(dict(batch), obs_len, protocol)
    out = {}
    with torch.inference_mode():
        for label, method in methods.items():
            method.train_mode(False)
            out[label] = method.predict(truncated, obs_len)
    return out


# ---------------------------------------------------------------------------------------------
# Loading trained methods (as ``lengthbench eval`` does)


def load_trained_method(record: RunRecord, record_path: str | Path = "<record>", data_root: Optional[str] = None,
                        cache_dir: Optional[str] = None):
    """``(method, preset)`` rebuilt from a record, weights loaded from its checkpoint when it trains."""
    from lengthbench.engine.runner import load_trained_method as rebuild

    method, _, preset = rebuild(record, record_path, data_root=data_root, cache_dir=cache_dir)
    return method, preset


def _validation_batch(dataset: str, count: int, size: Optional[int], data_root: Optional[str] = None,
                      cache_dir: Optional[str] = None) -> dict:
    """The first ``count`` validation Samples of ``dataset``, collated (full history)."""
    from lengthbench.data.cache import load_split
    from lengthbench.data.sample import collate

    data = load_split(dataset, "val", windows="end", size=size, data_root=data_root, cache_dir=cache_dir)
    if len(data) == 0:
        raise UserError(f"plot scene: dataset {dataset} has no validation samples")
    return collate([data[i] for i in range(min(count, len(data)))])


def _scene_figure(groups: Sequence[RunGroup], store: ResultStore, out: Path, obs_len: Optional[int] = None,
                  scenes: int = SCENE_COUNT, data_root: Optional[str] = None,
                  cache_dir: Optional[str] = None) -> list[Path]:
    from lengthbench.core.registry import DATASETS

    protocol = DATASETS.get(groups[0].dataset).protocol
    methods, size = {}, None
    for group, label in zip(groups, curve_labels(groups), strict=True):
        record = group.records[0]
        path = store.record_path(record.dataset, record.method, record.config_hash, record.seed)
        method, preset = load_trained_method(record, path, data_root=data_root, cache_dir=cache_dir)
        methods[label] = method
        size = preset.val_size if size is None else size
    obs_len = int(protocol.lengths[0]) if obs_len is None else int(obs_len)
    if not 1 <= obs_len <= protocol.t_obs:
        raise UserError(f"--obs-len {obs_len}: choose 1..{protocol.t_obs} for {groups[0].dataset}")
    if scenes < 1:
        raise UserError(f"--scenes {scenes}: draw at least one scene")
    batch = _validation_batch(groups[0].dataset, scenes, size, data_root, cache_dir)
    predictions = scene_predictions(methods, batch, obs_len, protocol)
    shown = [dataclasses.replace(g, records=g.records[:1]) for g in groups]  # each method's first seed
    return plot_scenes(batch, predictions, obs_len, out / f"scene_{groups[0].dataset}_{obs_len}",
                       indices=range(batch["agent_hist_pos"].shape[0]), subtitle=setup_title(shown))


def _plot_groups(store: ResultStore, dataset: str, methods: Optional[Sequence[str]], preset: Optional[str] = None,
                 budget: Optional[str] = None) -> list[RunGroup]:
    everything = store.find(dataset=dataset)
    records = select_setup(everything, preset, budget)
    if (preset or budget) and everything and not any(g.setup for g in group_records(records, store)):
        wanted = ", ".join(p for p in (preset and f"preset {preset}", budget and f"budget {budget}") if p)
        there = "; ".join(setups_in(everything)) or "none (only methods that train nothing)"
        raise UserError(f"plot: no run records of {wanted} on {dataset} under {store.root}; the training setups "
                        f"there: {there}")
    groups = compare_groups(group_records(records, store), methods=methods)
    groups.sort(key=lambda g: (method_sort_key(g.method), g.setup.sort_key if g.setup is not None else ()))
    if methods:
        missing = [m for m in methods if m not in {g.method for g in groups}]
        if missing:
            raise UserError(f"plot: no records of {', '.join(missing)} on {dataset} under {store.root}; "
                            f"`lengthbench compare --methods {','.join(missing)} --dataset {dataset}` writes them")
    if not groups:
        raise UserError(f"plot: no run records of {dataset} under {store.root}; "
                        f"`lengthbench compare --methods ori,it,tapd --dataset {dataset}` writes them")
    return groups


def write_plots(store: ResultStore, dataset: str, methods: Optional[Sequence[str]], out: Path,
                kinds: Optional[Sequence[str]] = None, obs_len: Optional[int] = None, scenes: int = SCENE_COUNT,
                data_root: Optional[str] = None, cache_dir: Optional[str] = None, preset: Optional[str] = None,
                budget: Optional[str] = None) -> list[Path]:
    """``lengthbench plot``: the figures of ``kinds`` (None: every kind in ``PLOT_KINDS``, skipping the
    scene figure with a line on stderr when it cannot be drawn) into ``out``; the written paths.
    ``preset``/``budget``: only the runs of that preset and budget protocol (None: every setup)."""
    groups = _plot_groups(store, dataset, methods, preset, budget)
    chosen = PLOT_KINDS if kinds is None else tuple(kinds)
    paths: list[Path] = []
    if "length" in chosen:
        paths += plot_error_vs_length(with_stored_eval_sets(groups), out / f"length_{dataset}")
    if "gap" in chosen:
        paths += plot_gap(groups, out / f"gap_{dataset}")
    if "scene" in chosen:
        try:
            paths += _scene_figure(groups, store, out, obs_len, scenes, data_root, cache_dir)
        except UserError as error:
            if kinds is not None:
                raise
            print(f"skipped the scene figure: {error}", file=sys.stderr)
    for path in paths:
        print(f"wrote {path}", file=sys.stderr)
    return paths
