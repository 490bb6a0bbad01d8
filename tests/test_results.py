"""Run records: schema, atomic writes, store lookups."""

from __future__ import annotations

import json
import os
from pathlib import Path

import pytest

from lengthbench.core.errors import DataError
from lengthbench.core.io import atomic_write_text
from lengthbench.engine.records import ResultStore, RunRecord, config_hash


def _record(**overrides) -> RunRecord:
    fields = dict(method="cv", dataset="sim-av2", protocol={"name": "av2"}, config={"method": "cv", "x": 1},
                  seed=0, metrics={10: {"minFDE_6": 2.5, "count": 4.0}, 50: {"minFDE_6": 1.0, "count": 4.0}})
    fields.update(overrides)
    return RunRecord(**fields)


def test_config_hash_is_order_independent_and_seed_free() -> None:
    assert config_hash({"a": 1, "b": [1, 2]}) == config_hash({"b": (1, 2), "a": 1})
    assert config_hash({"a": 1}) != config_hash({"a": 2})


def test_round_trip_and_layout(tmp_path) -> None:
    store = ResultStore(tmp_path)
    record = _record()
    path = store.save(record)
    assert path == tmp_path / "sim-av2" / "cv" / f"{record.config_hash}-s0" / "record.json"
    loaded = store.load(path)
    assert loaded.metrics == record.metrics and loaded.config_hash == record.config_hash
    assert store.find(method="cv")[0].metrics[10]["minFDE_6"] == 2.5
    assert store.get("cv", "sim-av2", record.config_hash, 1) is None


def test_runs_root_from_environment(tmp_path, monkeypatch) -> None:
    monkeypatch.setenv("LENGTHBENCH_RUNS", str(tmp_path / "elsewhere"))
    assert ResultStore().root == tmp_path / "elsewhere"


@pytest.mark.parametrize(
    "mutate, message",
    [(lambda d: d.pop("metrics"), "missing field 'metrics'"),
     (lambda d: d.update(seed="zero"), "field 'seed'"),
     (lambda d: d["metrics"].update({"ten": {}}), "not an observation length"),
     (lambda d: d["metrics"]["10"].update(minFDE_6="1.0"), "not a number"),
     (lambda d: d.update(schema_version=99), "newer")],
    ids=["missing-metrics", "seed-not-int", "bad-length-key", "metric-not-number", "future-schema"],
)
def test_invalid_records_are_rejected(tmp_path, mutate, message) -> None:
    data = json.loads(_record().to_json())
    mutate(data)
    path = tmp_path / "record.json"
    path.write_text(json.dumps(data))
    with pytest.raises(DataError, match=message):
        ResultStore(tmp_path).load(path)


def test_corrupt_json_is_a_one_line_error(tmp_path) -> None:
    path = tmp_path / "record.json"
    path.write_text('{"method": "cv", ')
    with pytest.raises(DataError, match="not valid JSON") as info:
        ResultStore(tmp_path).load(path)
    assert "\n" not in str(info.value)


def test_failed_write_keeps_previous_file(tmp_path, monkeypatch) -> None:
    path = tmp_path / "record.json"
    atomic_write_text(path, "old\n")

    def full_disk(fd):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(os, "fsync", full_disk)
    with pytest.raises(OSError, match="No space"):
        atomic_write_text(path, "new\n")
    assert path.read_text() == "old\n"
    assert [p.name for p in tmp_path.iterdir()] == ["record.json"], "temporary file left behind"


# ------------------------------------------------------------------ results on disk: eval sets, tables, run states
TINY_RUN = ["--dataset", "sim-av2", "--preset", "smoke", "--set", "preset.train_size=8", "--set", "preset.val_size=4",
            "--set", "preset.batch_size=4", "--set", "preset.eval_batch_size=4", "--lengths", "10,50"]


@pytest.fixture(scope="module")
def tiny_runs(tmp_path_factory):
    """A runs folder with a tiny trained ori run and a cv run (and their cache)."""
    import torch

    from lengthbench.cli import main

    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    base = tmp_path_factory.mktemp("results")
    for method in ("ori", "cv"):
        assert main(["run", "--method", method, *TINY_RUN, "--runs-dir", str(base / "runs"),
                     "--cache-dir", str(base / "cache")]) == 0
    yield base
    torch.set_num_threads(threads)


def _copy_runs(tiny_runs, tmp_path):
    import shutil

    shutil.copytree(tiny_runs / "runs", tmp_path / "runs")
    return tmp_path / "runs", str(tiny_runs / "cache")


def test_a_runs_root_scored_on_test_is_a_runs_root_the_tables_read(tiny_runs, tmp_path, capsys) -> None:
    """``eval --runs-dir SRC --split test --into DST``: every record scored on the held-out split,
    written as a record of DST (same hash, seed and training; metrics and per-sample values of test;
    no checkpoint; its source named); a rerun skips what is current; --config-hash and --preset
    filter; ``tables`` reads DST."""
    import shutil

    from lengthbench.cli import main
    from lengthbench.engine.records import ResultStore
    from lengthbench.reporting.statistics import load_per_sample

    runs, cache = _copy_runs(tiny_runs, tmp_path)
    into = tmp_path / "test-scored"
    # all 5,000 test scenes are the default (every record on the same scenes, whatever its preset's
    # val_size); a test takes the first 6
    common = ["eval", "--runs-dir", str(runs), "--split", "test", "--size", "6", "--cache-dir", cache,
              "--device", "cpu"]
    assert main([*common, "--into", str(into)]) == 0
    assert "2 record(s) scored on test" in capsys.readouterr().err
    for source in ResultStore(runs).find():
        derived = ResultStore(into).get(source.method, source.dataset, source.config_hash, source.seed)
        assert derived.notes["eval_split"] == "test-6" and derived.checkpoint is None
        assert derived.notes["eval_scenes"] == 6
        assert derived.notes["evaluated_from"]["checkpoint_sha256"] == source.checkpoint_sha256
        assert derived.training == source.training and sorted(derived.metrics) == sorted(source.metrics)
        assert derived.metrics != source.metrics, "other scenes, other errors"
        per_sample = load_per_sample(into / source.dataset / source.method / f"{source.config_hash}-s{source.seed}")
        assert per_sample is not None and len(per_sample.scenario_ids) == int(derived.metrics[50]["count"])
    stamps = {p: p.stat().st_mtime_ns for p in into.rglob("record.json")}
    assert main([*common, "--into", str(into)]) == 0
    assert capsys.readouterr().err.count("already scored on test-6") == 2
    (ori,) = ResultStore(runs).find(method="ori")
    assert main([*common, "--into", str(tmp_path / "one"), "--config-hash", ori.config_hash]) == 0
    assert [r.method for r in ResultStore(tmp_path / "one").find()] == ["ori"], "only that config's runs"
    assert main([*common, "--into", str(tmp_path / "bench"), "--preset", "bench"]) == 0  # ori trained under smoke
    assert [r.method for r in ResultStore(tmp_path / "bench").find()] == ["cv"], "cv trains nothing: any preset's"
    assert main([*common, "--into", str(tmp_path / "none"), "--method", "ori", "--preset", "bench"]) == 2
    assert "trained under preset bench" in capsys.readouterr().err
    assert stamps == {p: p.stat().st_mtime_ns for p in into.rglob("record.json")}, "nothing re-scored"
    assert main(["tables", "--runs-dir", str(into), "--kind", "compare"]) == 0
    assert "DeMo_Ori" in capsys.readouterr().out
    assert main(["tables", "--runs-dir", str(into), "--kind", "compare", "--out", str(tmp_path / "tables")]) == 0
    index = (tmp_path / "tables" / "README.md").read_text()  # the runs behind the tables, each with its preset
    assert "sim-av2 / cv: config" in index and "preset - (trains nothing)," in index
    assert "sim-av2 / ori: config" in index and "preset smoke, budget" in index
    assert main([*common, "--into", str(runs)]) == 2
    assert "give another runs root" in capsys.readouterr().err
    assert main([*common[:4], "val", "--into", str(into)]) == 2
    assert "give --split test" in capsys.readouterr().err
    assert main([*common[:6], "3", *common[7:], "--into", str(tmp_path / "three")]) == 0  # the first 3 test scenes
    (three,) = ResultStore(tmp_path / "three").find(method="ori")
    assert three.notes["eval_split"] == "test-3" and three.metrics[50]["count"] == 3.0
    (source,) = runs.glob("sim-av2/ori/*/record.json")
    (source.parent / "model.pt").write_bytes(b"not this run's weights")  # one bad run among good ones
    assert main([*common, "--into", str(tmp_path / "partial")]) == 2
    err = capsys.readouterr().err
    assert "ori" in err and "skipped:" in err and "1 record(s) could not be scored" in err and "1 scored" in err
    assert [r.method for r in ResultStore(tmp_path / "partial").find()] == ["cv"], "the good one was written"
    assert not list((tmp_path / "partial").glob("sim-av2/ori/*/per_sample.npz")), "nothing half-written"
    shutil.copy(tiny_runs / "runs" / source.relative_to(runs).parent / "model.pt", source.parent / "model.pt")
    assert main(["eval", "--record", str(source), "--split", "val", "--size", "3", "--cache-dir", cache,
                 "--device", "cpu"]) == 0
    assert len(list(source.parent.glob("eval/val-3-*.json"))) == 1, "an eval set of 3 val scenes, labelled so"


def test_a_record_is_scored_on_its_val_size_on_val_and_on_the_whole_test_split(tiny_runs, monkeypatch) -> None:
    """``evaluate_record``'s default scene count: the preset's ``val_size`` on val (as the run was
    scored while training), every scene on test whatever the preset (so every record scored on test
    sees the same scenes); ``size`` overrides both."""
    import lengthbench.data.cache as cache
    from lengthbench.engine.runner import evaluate_record

    class Loaded(Exception):
        pass

    asked = []

    def load_split(dataset, split, **kwargs):
        asked.append((split, kwargs["size"]))
        raise Loaded

    monkeypatch.setattr(cache, "load_split", load_split)
    (record,) = ResultStore(tiny_runs / "runs").find(method="ori")
    for split, size in (("val", None), ("test", None), ("test", 6)):
        with pytest.raises(Loaded):
            evaluate_record(record, split=split, size=size, cache_dir=str(tiny_runs / "cache"), device="cpu")
    val_size = record.config["preset"]["val_size"]
    assert val_size == 4  # TINY_RUN's preset.val_size, not the smoke preset's own
    assert asked == [("val", 4), ("test", None), ("test", 6)]


def test_eval_out_writes_json_and_csv_and_stores_the_eval_set(tiny_runs, tmp_path, capsys) -> None:
    import csv

    from lengthbench.cli import main
    from lengthbench.results import load_eval_set, merged_metrics

    runs, cache = _copy_runs(tiny_runs, tmp_path)
    (record_path,) = runs.glob("sim-av2/ori/*/record.json")
    capsys.readouterr()
    assert main(["eval", "--record", str(record_path), "--lengths", "1-3,50", "--cache-dir", cache,
                 "--device", "cpu", "--out", str(tmp_path / "out" / "ori.json")]) == 0
    printed = capsys.readouterr().out
    document = json.loads((tmp_path / "out" / "ori.json").read_text())
    assert document["split"] == "val" and document["lengths"] == [1, 2, 3, 50]
    assert f"{document['metrics']['2']['minFDE_6']:.3f}" in printed, "the JSON holds what eval printed"
    rows = list(csv.DictReader((tmp_path / "out" / "ori.csv").open()))
    assert [int(r["obs_len"]) for r in rows] == [1, 2, 3, 50] and {r["split"] for r in rows} == {"val"}
    assert float(rows[1]["minFDE_6"]) == pytest.approx(document["metrics"]["2"]["minFDE_6"])
    (stored,) = (record_path.parent / "eval").glob("val-*.json")
    record = ResultStore(runs).load(record_path)
    assert load_eval_set(stored, record)["metrics"][3] == {k: float(v) for k, v in document["metrics"]["3"].items()}
    assert sorted(merged_metrics(record)) == [1, 2, 3, 10, 50]
    assert merged_metrics(record)[50] == record.metrics[50], "the record's own values are kept"
    # into an existing folder: the eval set's own name
    (tmp_path / "folder").mkdir()
    assert main(["eval", "--record", str(record_path), "--lengths", "50", "--cache-dir", cache, "--device", "cpu",
                 "--out", str(tmp_path / "folder")]) == 0
    assert sorted(p.suffix for p in (tmp_path / "folder").iterdir()) == [".csv", ".json"]
    assert len(list((record_path.parent / "eval").glob("*.json"))) == 2


def test_an_eval_set_of_another_run_is_refused(tiny_runs, tmp_path) -> None:
    from lengthbench.results import merged_metrics

    runs, _ = _copy_runs(tiny_runs, tmp_path)
    (ori,) = runs.glob("sim-av2/ori/*/record.json")
    (cv,) = runs.glob("sim-av2/cv/*/record.json")
    document = {"kind": "lengthbench-eval-set", "schema_version": 1, "method": "cv", "dataset": "sim-av2",
                "config_hash": ResultStore(runs).load(cv).config_hash, "seed": 0, "split": "val", "lengths": [7],
                "metrics": {"7": {"minFDE_6": 1.0}}, "created_at": "2024-01-01T00:00:00+00:00"}
    atomic_write_text(ori.parent / "eval" / "val-000000000000.json", json.dumps(document))
    with pytest.raises(DataError, match="not of this run") as info:
        merged_metrics(ResultStore(runs).load(ori))
    assert "val-000000000000.json" in str(info.value) and "\n" not in str(info.value)


def test_plot_length_draws_the_stored_eval_sets(tiny_runs, tmp_path, monkeypatch) -> None:
    import lengthbench.reporting.plots as plots
    from lengthbench.cli import main

    runs, cache = _copy_runs(tiny_runs, tmp_path)
    drawn = []
    original = plots.plot_error_vs_length

    def spy(groups, stem, *args, **kwargs):
        drawn.append({g.method: sorted(g.lengths()) for g in groups})
        return original(groups, stem, *args, **kwargs)

    monkeypatch.setattr(plots, "plot_error_vs_length", spy)
    plot = ["plot", "--kind", "length", "--dataset", "sim-av2", "--runs-dir", str(runs), "--out", str(tmp_path / "p")]
    assert main(plot) == 0
    assert drawn[-1] == {"cv": [10, 50], "ori": [10, 50]}, "without stored eval sets: the records' lengths"
    (record_path,) = runs.glob("sim-av2/ori/*/record.json")
    assert main(["eval", "--record", str(record_path), "--lengths", "1-50", "--cache-dir", cache,
                 "--device", "cpu"]) == 0
    assert main(plot) == 0
    assert drawn[-1] == {"cv": [10, 50], "ori": list(range(1, 51))}
    assert (tmp_path / "p" / "length_sim-av2.png").stat().st_size > 0


def test_load_results_one_row_per_run_length_metric(tiny_runs, tmp_path) -> None:
    from lengthbench.cli import main
    from lengthbench.results import RESULT_COLUMNS, load_results

    runs, cache = _copy_runs(tiny_runs, tmp_path)
    records = ResultStore(runs).find()
    frame = load_results(runs)
    assert tuple(frame.columns) == RESULT_COLUMNS
    assert len(frame) == sum(len(v) for r in records for v in r.metrics.values())
    assert set(frame.method) == {"ori", "cv"} and set(frame.split) == {"val"} and set(frame.source) == {"record"}
    ori = next(r for r in records if r.method == "ori")
    row = frame[(frame.method == "ori") & (frame.length == 50) & (frame.metric == "minFDE_6")]
    assert row.value.item() == ori.metrics[50]["minFDE_6"] and row.seed.item() == 0
    assert row.config_hash.item() == ori.config_hash and row.preset.item() == "smoke"
    assert Path(row.run_dir.item()) == ori.location.parent
    assert set(load_results(runs, preset="smoke").method) == {"ori"}, "cv trains nothing: it has no preset"
    assert set(load_results(runs, method="cv").method) == {"cv"}
    assert load_results(runs, dataset="sim-av1").empty and list(load_results(runs, dataset="sim-av1").columns)
    assert main(["eval", "--record", str(ori.location), "--lengths", "5", "--cache-dir", cache,
                 "--device", "cpu"]) == 0
    with_sets = load_results(runs, method="ori", include_eval_sets=True)
    extra = with_sets[with_sets.source != "record"]
    assert set(extra.length) == {5} and extra.source.str.startswith("eval/val-").all()


def test_runs_lists_done_partial_running_and_invalid(tiny_runs, tmp_path, capsys) -> None:
    import os
    import shutil
    import socket

    from lengthbench.cli import main
    from lengthbench.run_folders import list_runs

    runs, _ = _copy_runs(tiny_runs, tmp_path)
    (done,) = runs.glob("sim-av2/ori/*-s0")
    partial = done.parent / "0123456789ab-s3"  # a run killed in its first stage: checkpoints, no record
    shutil.copytree(done, partial)
    (partial / "record.json").unlink()
    (partial / "checkpoints" / "main" / "final.pt").unlink()
    running = done.parent / "ba9876543210-s1"
    (running / "logs").mkdir(parents=True)
    (running / ".lock").write_text(json.dumps({"pid": os.getpid(), "host": socket.gethostname()}))
    invalid = done.parent / "aaaaaaaaaaaa-s2"
    invalid.mkdir()
    (invalid / "record.json").write_text("{")
    statuses = {(s.method, s.run_id): s for s in list_runs(runs)}
    ori = statuses[("ori", done.name)]
    assert ori.state == "done" and ori.preset == "smoke" and ori.seed == 0 and ori.wall_s > 0
    # training time sums the models' seconds over every process that trained them, not the last one's wall
    assert ori.train_s == sum(m["seconds"] for m in ori.record.training["models"].values()) > 0
    assert [stage.describe() for stage in ori.stages] == ["main done"] and ori.lengths == (10, 50)
    steps = len((partial / "logs" / "main.csv").read_text().splitlines()) - 1
    assert statuses[("ori", partial.name)].state == "partial"
    assert [s.describe() for s in statuses[("ori", partial.name)].stages] == [f"main at epoch 1, step {steps}"]
    assert statuses[("ori", running.name)].state == "running"
    assert statuses[("ori", invalid.name)].state == "invalid"
    assert statuses[("cv", next(runs.glob("sim-av2/cv/*")).name)].state == "done"
    capsys.readouterr()
    assert main(["runs", "--runs-dir", str(runs), "--method", "ori"]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert lines[0].split()[:6] == ["state", "dataset", "method", "hash", "seed", "preset"]
    body = {line.split()[3]: line for line in lines[2:]}
    assert set(body) == {"0123456789ab", "ba9876543210", "aaaaaaaaaaaa", done.name[:12]}
    assert body["0123456789ab"].startswith("partial") and " 3 " in body["0123456789ab"]
    assert body[done.name[:12]].startswith("done") and "smoke" in body[done.name[:12]]
    assert main(["runs", "--runs-dir", str(tmp_path / "none")]) == 0
    assert f"no run folders under {tmp_path / 'none'} (no such folder)" in capsys.readouterr().err


def test_drop_training_state_keeps_done_runs_usable_and_partial_runs_resumable(tiny_runs, tmp_path, capsys) -> None:
    import shutil

    from lengthbench.cli import main
    from lengthbench.run_folders import list_runs

    runs, cache = _copy_runs(tiny_runs, tmp_path)
    (done,) = runs.glob("sim-av2/ori/*-s0")
    partial = done.parent / "0123456789ab-s3"
    shutil.copytree(done, partial)
    (partial / "record.json").unlink()
    other_root = tmp_path / "other"
    shutil.copytree(runs, other_root)
    (broken,) = other_root.glob("sim-av2/ori/*-s0")  # done, but its model.pt is not the one its record names
    (broken / "model.pt").write_bytes(b"not this run's weights")
    assert main(["runs", "--runs-dir", str(runs), "--drop-training-state"]) == 0
    assert "dropped the training state of 1 done run(s)" in capsys.readouterr().err  # ori s0 (cv trains nothing)
    assert not (done / "checkpoints").exists() and not (done / "logs").exists() and (done / "model.pt").is_file()
    assert main(["runs", "--runs-dir", str(other_root), "--drop-training-state"]) == 0
    err = capsys.readouterr().err
    assert "dropped the training state of 0 done run(s)" in err
    assert f"kept the training state of {broken}" in err and "SHA-256" in err
    assert (broken / "checkpoints" / "main" / "final.pt").is_file()  # the only good copy of its weights
    assert (partial / "checkpoints" / "main" / "final.pt").is_file() and (partial / "logs" / "main.csv").is_file()
    statuses = {s.run_id: s for s in list_runs(runs, method="ori")}
    assert [stage.describe() for stage in statuses[done.name].stages] == ["main done"]  # from the record
    assert statuses[partial.name].state == "partial"
    # the done run is still evaluated from its model.pt
    assert main(["eval", "--record", str(done / "record.json"), "--lengths", "5", "--cache-dir", cache,
                 "--device", "cpu"]) == 0


def test_the_revisions_that_trained_a_run_reach_the_tables_index() -> None:
    from lengthbench.reporting.tables.output import provenance_lines

    segments = [{"from_update": 0, "git_revision": "aaaa1111", "to_update": 6},
                {"from_update": 6, "git_revision": "bbbb2222", "to_update": 9}]
    training = {"models": {"backbone": {"stages": [{"stage": "main", "segments": segments}]}}}
    resumed = _record(git_revision="bbbb2222", training=training)
    assert resumed.training_revisions() == ["aaaa1111", "bbbb2222"]
    assert _record().training_revisions() == [], "a record written before segments has none"
    (line,) = provenance_lines([resumed])
    assert line.endswith("git bbbb2222 (training also from aaaa1111)")


def test_segments_of_old_checkpoints_and_of_processes_that_took_no_update() -> None:
    from types import SimpleNamespace

    from lengthbench.engine.progress import StageProgress

    budget = SimpleNamespace(stage="main", model="backbone", deployed=True, updates=10, updates_per_batch=1)
    old = StageProgress.start(budget, {"updates": 6, "batches": 6})  # a checkpoint from before segments
    old.begin_segment("rev2")
    old.updates = 10
    assert old.stage_entry(5)["segments"] == [{"from_update": 0, "git_revision": "unknown", "to_update": 6},
                                              {"from_update": 6, "git_revision": "rev2", "to_update": 10}]
    finished = StageProgress.start(budget, old.state())  # killed after its last update, rerun
    finished.begin_segment("rev3")
    assert [s["git_revision"] for s in finished.stage_entry(5)["segments"]] == ["unknown", "rev2"]
    fresh = StageProgress.start(budget)
    fresh.begin_segment("rev1")
    fresh.begin_segment("rev1b")  # restarted before its first update: the empty segment is replaced
    assert fresh.segments == [{"from_update": 0, "git_revision": "rev1b"}]


def test_a_record_names_the_revision_the_process_loaded_not_a_later_head(monkeypatch) -> None:
    """A commit landing while a run trains must not be credited with it: the revision is read once."""
    from lengthbench.engine import records

    records.loaded_revision.cache_clear()
    monkeypatch.setattr(records, "git_revision", lambda cwd=None: "rev-loaded")
    try:
        assert records.loaded_revision() == "rev-loaded"
        monkeypatch.setattr(records, "git_revision", lambda cwd=None: "rev-landed-later")
        assert _record().git_revision == "rev-loaded"
    finally:
        records.loaded_revision.cache_clear()


def test_training_time_adds_every_model_and_skips_those_without_seconds() -> None:
    """``lengthbench runs``' training column: the models' seconds summed (e.g. DTO's teacher and
    student), a model that recorded none left out, no models at all → None."""
    from types import SimpleNamespace

    from lengthbench.run_folders import _training_seconds

    two = SimpleNamespace(training={"models": {"teacher": {"seconds": 60.5}, "student": {"seconds": 120.0},
                                               "tbm": {"updates": 3}}})
    assert _training_seconds(two) == 180.5
    assert _training_seconds(SimpleNamespace(training={})) is None
