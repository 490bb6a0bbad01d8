"""Plots write non-empty PNG and PDF files: error versus length, the gap, and the scene figure."""

from __future__ import annotations

import torch

import lengthbench.reporting.plots as plots
from lengthbench.cli import main
from lengthbench.core.config import RunConfig
from lengthbench.core.method import Prediction
from lengthbench.data.sample import collate
from lengthbench.engine.records import ResultStore, RunRecord
from lengthbench.engine.runner import build_method
from lengthbench.reporting.tables.groups import group_records
from tests.fake_samples import FakeSamples

PROTOCOL = {"name": "av2", "t_obs": 50, "t_fut": 60, "lengths": [10, 20, 30, 40, 50]}


def _store(tmp_path) -> ResultStore:
    store = ResultStore(tmp_path / "runs")
    for method, base in (("ori", 0.9), ("tapd", 0.5)):
        for seed in (0, 1):
            metrics = {n: {"minADE_6": base + 1 / n + 0.01 * seed,
                           "minFDE_6": 2 * base + 2 / n} for n in PROTOCOL["lengths"]}
            store.save(RunRecord(method=method, dataset="sim-av2", protocol=PROTOCOL, seed=seed, metrics=metrics,
                                 config={"method": method, "backbone": "demo", "train_lengths": PROTOCOL["lengths"]}))
    return store


def _nonempty(paths) -> None:
    assert sorted(p.suffix for p in paths) == [".pdf", ".png"]
    assert all(p.exists() and p.stat().st_size > 0 for p in paths)


def test_length_and_gap_plots(tmp_path) -> None:
    store = _store(tmp_path)
    groups = group_records(store.find(), store)
    _nonempty(plots.plot_error_vs_length(groups, tmp_path / "out" / "length"))
    _nonempty(plots.plot_gap(groups, tmp_path / "out" / "gap"))


def _batch(size: int = 2) -> dict:
    return collate([FakeSamples(size, seed=3)[i] for i in range(size)])


def test_scene_figure_with_backfill(tmp_path) -> None:
    batch = _batch()
    modes = batch["agent_fut_pos"][:, 0, None].repeat(1, 6, 1, 1) + torch.randn(2, 6, 60, 2)
    plain = Prediction(traj=modes, prob=torch.full((2, 6), 1 / 6))
    filled = Prediction(traj=modes, prob=torch.full((2, 6), 1 / 6),
                        backfill=batch["agent_hist_pos"][:, 0, None] + 0.5, backfill_prob=torch.ones(2, 1))
    _nonempty(plots.plot_scenes(batch, {"DeMo_IT": plain, "DeMo_TaPD": filled}, 10, tmp_path / "scene"))


def test_cli_plots_everything_for_a_cv_record(tmp_path, monkeypatch) -> None:
    """The scene path rebuilds the method from its record (cv: no checkpoint) and draws validation scenes."""
    _, _, _, config = build_method(RunConfig.parse(method="cv", dataset="sim-av2"))
    store = _store(tmp_path)
    store.save(RunRecord(method="cv", dataset="sim-av2", protocol=PROTOCOL, config=config, seed=0,
                         metrics={n: {"minADE_6": 2.0, "minFDE_6": 4.0} for n in PROTOCOL["lengths"]}))
    monkeypatch.setattr(plots, "_validation_batch", lambda dataset, count, size, *roots: _batch(count))
    out = tmp_path / "plots"
    assert main(["plot", "--kind", "all", "--dataset", "sim-av2", "--methods", "cv", "--out", str(out),
                 "--runs-dir", str(store.root)]) == 0
    names = sorted(p.name for p in out.iterdir())
    assert names == ["gap_sim-av2.pdf", "gap_sim-av2.png", "length_sim-av2.pdf", "length_sim-av2.png",
                     "scene_sim-av2_10.pdf", "scene_sim-av2_10.png"]
    assert all((out / n).stat().st_size > 0 for n in names)

    asked = []
    monkeypatch.setattr(plots, "_validation_batch",
                        lambda dataset, count, size, *roots: asked.append(count) or _batch(count))
    assert main(["plot", "--kind", "scene", "--dataset", "sim-av2", "--methods", "cv", "--out", str(out),
                 "--runs-dir", str(store.root), "--obs-len", "25", "--scenes", "1"]) == 0
    assert asked == [1] and (out / "scene_sim-av2_25.png").stat().st_size > 0
    assert main(["plot", "--kind", "scene", "--dataset", "sim-av2", "--methods", "cv", "--out", str(out),
                 "--runs-dir", str(store.root), "--obs-len", "51"]) == 2


def test_cli_plot_without_records_is_a_user_error(tmp_path, capsys) -> None:
    assert main(["plot", "--runs-dir", str(tmp_path), "--out", str(tmp_path / "p")]) == 2
    assert "lengthbench compare" in capsys.readouterr().err


def _setup_store(tmp_path) -> ResultStore:
    """ori under preset quick with both budget protocols, tapd under updates only; seeds 0, 1."""
    store = ResultStore(tmp_path / "setups")
    for method, budget, base in (("ori", "updates", 0.9), ("ori", "paper", 0.85), ("tapd", "updates", 0.5)):
        for seed in (0, 1):
            metrics = {n: {"minADE_6": base + 1 / n, "minFDE_6": 2 * base + 2 / n} for n in PROTOCOL["lengths"]}
            store.save(RunRecord(method=method, dataset="sim-av2", protocol=PROTOCOL, seed=seed, metrics=metrics,
                                 config={"method": method, "backbone": "demo", "train_lengths": PROTOCOL["lengths"],
                                         "preset": {"name": "quick", "budget": budget}},
                                 training={"protocol": budget}))
    return store


def _drawn(monkeypatch) -> list:
    figures = []
    monkeypatch.setattr(plots, "save_figure", lambda figure, stem: figures.append(figure) or [])
    return figures


def test_a_method_of_several_setups_gets_a_curve_per_setup_and_titles_name_them(tmp_path, monkeypatch) -> None:
    store = _setup_store(tmp_path)
    figures = _drawn(monkeypatch)
    plots.write_plots(store, "sim-av2", None, tmp_path / "out", kinds=("length", "gap"))
    length, gap = figures
    labels = length.axes[0].get_legend_handles_labels()[1]
    assert labels == ["DeMo_Ori (preset quick, budget updates)", "DeMo_Ori (preset quick, budget paper)",
                      "DeMo_TaPD"]
    assert [t.get_text() for t in gap.axes[0].get_xticklabels()] == labels
    for figure in figures:
        assert figure.get_suptitle().endswith("\npreset quick, budget updates | preset quick, budget paper; seeds 0, 1")


def test_plot_filters_by_budget_and_preset(tmp_path, monkeypatch, capsys) -> None:
    store = _setup_store(tmp_path)
    figures = _drawn(monkeypatch)
    assert main(["plot", "--kind", "length", "--dataset", "sim-av2", "--budget", "paper", "--out",
                 str(tmp_path / "out"), "--runs-dir", str(store.root)]) == 0
    (figure,) = figures
    assert figure.axes[0].get_legend_handles_labels()[1] == ["DeMo_Ori"]
    assert figure.get_suptitle().endswith("\npreset quick, budget paper; seeds 0, 1")
    assert main(["plot", "--kind", "length", "--dataset", "sim-av2", "--preset", "paper", "--out",
                 str(tmp_path / "out"), "--runs-dir", str(store.root)]) == 2
    assert "no run records of preset paper" in capsys.readouterr().err
