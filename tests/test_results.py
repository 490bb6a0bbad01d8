"""Run records: schema, atomic writes, store lookups."""

from __future__ import annotations

import json
import os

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
