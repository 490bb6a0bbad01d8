"""``lengthbench compare``: configs pass through, records are reused by config hash, the table is of
exactly those records."""

from __future__ import annotations

import argparse

import pytest

import lengthbench.cli.compare as compare_module
from lengthbench.cli import main
from lengthbench.cli.app import build_parser
from lengthbench.core.registry import UnknownNameError
from lengthbench.engine.records import ResultStore, RunRecord
from tests.fake_samples import FakeSamples


def _args(tmp_path, *extra: str) -> argparse.Namespace:
    return build_parser().parse_args(["compare", "--methods", "cv", "--dataset", "sim-av2", "--runs-dir",
                                      str(tmp_path / "runs"), "--cache-dir", str(tmp_path / "cache"), *extra])


def test_specs_cover_dataset_method_seed_and_pass_options(tmp_path) -> None:
    args = build_parser().parse_args(["compare", "--methods", "cv,ori", "--dataset", "sim-av2,sim-av1", "--seeds",
                                      "0,3",
                                      "--preset", "smoke", "--lengths", "10", "--set", "preset.lr=0.002",
                                      "--device", "cpu", "--workers", "2", "--runs-dir", str(tmp_path)])
    specs = compare_module.compare_configs(args)
    assert [(s.dataset, s.method, s.seed) for s in specs] == [
        (d, m, s) for d in ("sim-av2", "sim-av1") for m in ("cv", "ori") for s in (0, 3)]
    first = specs[0]
    assert (first.preset, first.lengths, dict(first.preset_overrides), first.device, first.workers, first.runs_dir) == (
        "smoke", (10,), {"lr": 0.002}, "cpu", 2, str(tmp_path))


def test_unknown_method_is_the_registry_error(tmp_path, capsys) -> None:
    with pytest.raises(UnknownNameError, match="did you mean 'cv'"):
        compare_module.compare_configs(argparse.Namespace(**{**vars(_args(tmp_path)), "methods": "ori,cvv"}))
    assert main(["compare", "--methods", "nope", "--runs-dir", str(tmp_path)]) == 2
    assert "unknown method 'nope'" in capsys.readouterr().err


def test_rerun_reuses_records_and_prints_their_table(tmp_path, monkeypatch, capsys) -> None:
    """cv trains nothing; the real run_method runs on fake validation samples instead of the sim data."""
    import lengthbench.data.cache as cache

    loads = []

    def fake_split(dataset, split, **kwargs):
        loads.append(split)
        return FakeSamples(8, seed=1)

    monkeypatch.setattr(cache, "load_split", fake_split)
    assert main(["compare", "--methods", "cv", "--dataset", "sim-av2", "--seeds", "0,1", "--lengths", "10,50",
                 "--runs-dir", str(tmp_path / "runs"), "--device", "cpu"]) == 0
    first = capsys.readouterr()
    records = ResultStore(tmp_path / "runs").find(method="cv")
    assert len(records) == 2 and loads, "two seeds, two records"
    stamps = [r.created_at for r in records]
    loads.clear()
    assert main(["compare", "--methods", "cv", "--dataset", "sim-av2", "--seeds", "0,1", "--lengths", "10,50",
                 "--runs-dir", str(tmp_path / "runs"), "--device", "cpu"]) == 0
    second = capsys.readouterr()
    assert "reusing" in second.err and not loads, "a reused record needs no data"
    assert [r.created_at for r in ResultStore(tmp_path / "runs").find(method="cv")] == stamps
    assert second.out == first.out
    assert "10Ts" in second.out and "50Ts" in second.out and "20Ts" not in second.out
    out = tmp_path / "tables"
    assert main(["compare", "--methods", "cv", "--dataset", "sim-av2", "--seeds", "0,1", "--lengths", "10,50",
                 "--runs-dir", str(tmp_path / "runs"), "--device", "cpu", "--metric", "MR_6", "--out", str(out)]) == 0
    assert "MR_6 by observation length" in (out / "compare.md").read_text() and not capsys.readouterr().out


def test_table_is_of_exactly_the_records_run(tmp_path, monkeypatch, capsys) -> None:
    """Other records in the store (another method) do not appear; the format flag is honoured."""
    store = ResultStore(tmp_path / "runs")
    protocol = {"name": "av2", "t_obs": 50, "lengths": [10, 20, 30, 40, 50]}
    store.save(RunRecord(method="ori", dataset="sim-av2", protocol=protocol, config={"method": "ori"}, seed=0,
                         metrics={10: {"minADE_6": 0.1, "minFDE_6": 0.2}}))
    calls = []

    def fake_run(spec, log=print):
        calls.append(spec)
        record = RunRecord(method=spec.method, dataset=spec.dataset, protocol=protocol,
                           config={"method": spec.method, "seed_independent": True}, seed=spec.seed,
                           metrics={n: {"minADE_6": 1.0 + spec.seed, "minFDE_6": 2.0} for n in protocol["lengths"]})
        store.save(record)
        return record

    import lengthbench.engine.runner as runner_module

    monkeypatch.setattr(runner_module, "run_method", fake_run)
    assert main(["compare", "--methods", "cv", "--seeds", "0,1", "--format", "csv", "--runs-dir", str(store.root)]) == 0
    out = capsys.readouterr().out
    assert len(calls) == 2
    lines = out.strip().splitlines()
    assert lines[0].startswith("kind,") and len(lines) == 1 + 5 * 2
    assert all(",cv," in line for line in lines[1:]) and ",ori," not in out
    assert all(",2," in line for line in lines[1:]), "both seeds pooled into n_seeds = 2"


def test_jobs_run_in_parallel_processes_and_give_the_sequential_records(tmp_path, capsys) -> None:
    """`compare --jobs 2`: each run in its own process; the same records as one at a time."""
    common = ["compare", "--methods", "cv", "--dataset", "sim-av2", "--seeds", "0,1", "--lengths", "10,50",
              "--set", "preset.val_size=6", "--cache-dir", str(tmp_path / "cache"), "--device", "cpu"]
    assert main([*common, "--runs-dir", str(tmp_path / "serial")]) == 0
    assert main([*common, "--runs-dir", str(tmp_path / "parallel"), "--jobs", "2"]) == 0
    assert "2 at a time" in capsys.readouterr().err
    serial = {r.seed: r.metrics for r in ResultStore(tmp_path / "serial").find(method="cv")}
    parallel = {r.seed: r.metrics for r in ResultStore(tmp_path / "parallel").find(method="cv")}
    assert sorted(parallel) == [0, 1] and parallel == serial


def test_a_failing_job_is_reported_at_once_and_no_queued_one_starts() -> None:
    """``run_in_pool`` (``compare --jobs N``): the first failure is logged when it happens, no queued
    run starts after it, the running one finishes, and the error is raised after it."""
    import threading
    from concurrent.futures import ThreadPoolExecutor

    from lengthbench.engine.sweep import run_in_pool

    started, lines, release = [], [], threading.Event()

    def slow(name: str) -> str:
        started.append(name)
        assert release.wait(10)
        return name

    def fails() -> str:
        started.append("bad")
        raise RuntimeError("diverged")

    def log(line: str) -> None:
        lines.append(line)
        release.set()  # the slow run ends only after the failure was logged

    calls = [("[1/4 ori s0]", slow, ("first",)), ("[2/4 it s0]", fails, ()), ("[3/4 tapd s0]", slow, ("q3",)),
             ("[4/4 tapd s1]", slow, ("q4",))]
    with ThreadPoolExecutor(max_workers=2) as pool, pytest.raises(RuntimeError, match="diverged"):
        run_in_pool(pool, calls, 2, log)
    assert lines == ["[2/4 it s0] failed: diverged; 2 queued run(s) will not start, waiting for the 1 running"]
    assert sorted(started) == ["bad", "first"], "the queued runs never started"
    release.set()
    with ThreadPoolExecutor(max_workers=2) as pool:
        ok = [(f"[{i}]", slow, (f"r{i}",)) for i in range(5)]
        assert run_in_pool(pool, ok, 2, log) == [f"r{i}" for i in range(5)], "results in the calls' order"


def test_threads_are_split_between_jobs() -> None:
    from lengthbench.engine.sweep import threads_per_job

    assert [threads_per_job(jobs, cpus=8) for jobs in (1, 2, 3, 16)] == [8, 4, 2, 1]


def test_seeds_default_to_three_on_built_in_data_and_one_on_real_data(tmp_path) -> None:
    configs = compare_module.compare_configs(_args(tmp_path).__class__(**{**vars(_args(tmp_path)),
                                                                          "dataset": "sim-av2,av2"}))
    assert sorted((c.dataset, c.seed) for c in configs) == [("av2", 0), ("sim-av2", 0), ("sim-av2", 1),
                                                           ("sim-av2", 2)]
    assert [c.seed for c in compare_module.compare_configs(_args(tmp_path, "--seeds", "5"))] == [5]
