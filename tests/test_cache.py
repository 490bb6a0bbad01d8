"""The canonical cache: bad inputs skipped and reported, rebuilds on mismatch and corruption,
``--shard i/N`` merges, plain-tensor shard files."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch
from test_features import av2_sample_root, make_scene

from lengthbench.core.errors import UserError
from lengthbench.core.io import atomic_write_bytes, atomic_write_json, atomic_write_text, atomic_write_with
from lengthbench.data import datasets
from lengthbench.data.cache import CachedSplit, load_split, parse_shard, prepare_split
from lengthbench.data.cache import prepare as cache_prepare
from lengthbench.data.sample import META_KEYS, TENSOR_KEYS, collate

av2_io = pytest.importorskip("lengthbench.data.av2", reason="lengthbench.data.av2 not written yet")


@pytest.fixture
def fake_sim(monkeypatch):
    """Sim sources become hand-built scenes (in-process only: use workers=1)."""
    real = datasets.load_source

    def load(source):
        if source.reader.startswith("sim-"):
            steps = 110 if source.reader == "sim-av2" else 50
            return make_scene(source.index, num_steps=steps, scenario_id=f"sim-{source.index}")
        return real(source)

    monkeypatch.setattr(datasets, "load_source", load)


@pytest.fixture
def small_shards(monkeypatch):
    monkeypatch.setattr(cache_prepare, "SAMPLES_PER_SHARD", 4)  # read where shards are planned


@pytest.fixture
def av2_root(tmp_path) -> Path:
    """An AV2-layout root with 5 written scenes in ``val``; scene ``s2``'s parquet is truncated."""
    root = tmp_path / "av2"
    for i in range(5):
        av2_io.write_av2_scene(make_scene(i, scenario_id=f"s{i}"), root / "val")
    parquet = root / "val" / "s2" / "scenario_s2.parquet"
    parquet.write_bytes(parquet.read_bytes()[:200])
    return root


def _items(dataset) -> list[dict]:
    """Copies of every item (items are views of memory-mapped shard files)."""
    return [{k: (v.clone() if isinstance(v, torch.Tensor) else v) for k, v in dataset[i].items()}
            for i in range(len(dataset))]


def _assert_same_items(a: list[dict], b: list[dict]) -> None:
    assert len(a) == len(b)
    for x, y in zip(a, b, strict=True):
        for key in TENSOR_KEYS:
            assert torch.equal(x[key], y[key]), key
        for key in META_KEYS:
            assert x[key] == y[key]


def test_bad_file_reported_and_good_files_cached(av2_root, tmp_path, capsys):
    summary = prepare_split("av2", "val", data_root=av2_root, cache_dir=tmp_path / "cache")
    assert (summary.good, summary.bad, summary.samples) == (4, 1, 4)
    assert summary.bad_files[0]["source"] == "val/s2" and "s2" in summary.bad_files[0]["path"]
    err = capsys.readouterr().err.strip().splitlines()
    warnings = [line for line in err if line.startswith("warning:")]
    assert len(warnings) == 1 and "scenario_s2.parquet" in warnings[0]
    assert "4 good and 1 bad" in err[-1]
    manifest = json.loads(summary.manifest_path.read_text())
    for key in ("schema_version", "feature_version", "feature_config", "protocol", "dataset", "split", "windows",
                "sources", "shards", "bad_files"):
        assert key in manifest, key
    assert [s["samples"] for s in manifest["sources"]] == [1, 1, 0, 1, 1]
    data = load_split("av2", "val", data_root=av2_root, cache_dir=tmp_path / "cache")
    assert [d["scenario_id"] for d in _items(data)] == ["s0", "s1", "s3", "s4"]


def test_reuse_then_manifest_mismatch_rebuilds(fake_sim, tmp_path, capsys):
    kwargs = dict(cache_dir=tmp_path, size=6)
    first = prepare_split("sim-av2", "val", **kwargs)
    assert not first.reused
    assert prepare_split("sim-av2", "val", **kwargs).reused
    manifest = json.loads(first.manifest_path.read_text())
    manifest["settings"]["feature_config"]["radius_m"] = 50.0
    first.manifest_path.write_text(json.dumps(manifest))
    capsys.readouterr()
    again = prepare_split("sim-av2", "val", **kwargs)
    assert not again.reused
    assert "settings differ (feature_config)" in capsys.readouterr().err


def test_unreadable_manifest_rebuilds(fake_sim, tmp_path):
    first = prepare_split("sim-av2", "val", cache_dir=tmp_path, size=3)
    first.manifest_path.write_text("{not json")
    assert not prepare_split("sim-av2", "val", cache_dir=tmp_path, size=3).reused


def test_corrupt_shard_is_detected_and_rebuilt(fake_sim, small_shards, tmp_path, capsys):
    kwargs = dict(cache_dir=tmp_path, size=10)
    summary = prepare_split("sim-av2", "val", **kwargs)
    before = _items(load_split("sim-av2", "val", **kwargs))
    shard = summary.part_dir / "shard-00001.pt"
    data = bytearray(shard.read_bytes())
    data[len(data) // 2] ^= 0xFF  # same size, flipped byte
    shard.write_bytes(bytes(data))
    capsys.readouterr()
    again = prepare_split("sim-av2", "val", **kwargs)
    assert again.rebuilt_shards == 1 and not again.reused
    assert "shard-00001.pt" in capsys.readouterr().err
    _assert_same_items(before, _items(load_split("sim-av2", "val", **kwargs)))
    (summary.part_dir / "shard-00002.pt").unlink()  # a missing shard too
    _assert_same_items(before, _items(load_split("sim-av2", "val", **kwargs)))


def test_shard_slices_merge_equal_full_prepare(fake_sim, small_shards, tmp_path):
    kwargs = dict(size=11, windows="all-ends")
    full = load_split("sim-av2", "train", cache_dir=tmp_path / "full", **kwargs)
    for i in range(3):
        summary = prepare_split("sim-av2", "train", cache_dir=tmp_path / "sliced", shard=f"{i}/3", **kwargs)
        assert summary.sources == len(range(i, 11, 3))
    merged = load_split("sim-av2", "train", cache_dir=tmp_path / "sliced", **kwargs)
    assert len(merged) == len(full) == 55
    assert len(merged.manifests) == 3
    _assert_same_items(_items(full), _items(merged))
    assert merged.window_end[:5].tolist() == [10, 20, 30, 40, 50]


def test_missing_slice_is_prepared_on_load(fake_sim, tmp_path):
    prepare_split("sim-av1", "val", cache_dir=tmp_path, shard="0/2", size=5)
    data = load_split("sim-av1", "val", cache_dir=tmp_path, size=5)
    assert len(data.manifests) == 2 and len(data) == 5
    assert data.source_index.tolist() == [0, 1, 2, 3, 4]


def test_shards_are_plain_tensors(fake_sim, tmp_path):
    summary = prepare_split("sim-av2", "val", cache_dir=tmp_path, size=3)
    payload = torch.load(summary.part_dir / "shard-00000.pt", weights_only=True)
    for key in TENSOR_KEYS:
        assert isinstance(payload[key], torch.Tensor) and payload[key].shape[0] == 3
    for key in META_KEYS:
        assert isinstance(payload[key], list) and all(isinstance(v, str) for v in payload[key])


def test_loader_batches_and_settings_change_the_key(fake_sim, tmp_path):
    end = load_split("sim-av2", "val", cache_dir=tmp_path, size=4)
    all_ends = load_split("sim-av2", "val", cache_dir=tmp_path, size=4, windows="all-ends")
    assert len(end) == 4 and len(all_ends) == 20
    assert end.part_dirs[0].parent != all_ends.part_dirs[0].parent
    settings = json.loads((end.part_dirs[0].parent / "settings.json").read_text())
    assert settings["sources"]["count"] == 4 and settings["windows"] == "end"
    loader = torch.utils.data.DataLoader(end, batch_size=3, collate_fn=collate)
    batch = next(iter(loader))
    # collate crops the agent padding to the batch's largest scene (as DeMo's collate does)
    most_agents = max(int(end[i]["agent_mask"].sum()) for i in range(3))
    assert batch["agent_hist_pos"].shape == (3, most_agents, 50, 2) and len(batch["scenario_id"]) == 3
    assert isinstance(end, CachedSplit)


def test_cache_env(fake_sim, tmp_path, monkeypatch):
    monkeypatch.setenv("LENGTHBENCH_CACHE", str(tmp_path / "env-cache"))
    summary = prepare_split("sim-av1", "test", size=2)
    assert summary.cache_dir.is_relative_to(tmp_path / "env-cache")


@pytest.mark.parametrize("text", ["3/2", "a/b", "1", "-1/4", "0/0", "1/2/3"])
def test_bad_shard_is_user_error(text):
    with pytest.raises(UserError, match="--shard"):
        parse_shard(text)


def test_user_errors(tmp_path):
    with pytest.raises(UserError, match="choose one of train, val, test"):
        prepare_split("sim-av2", "nope", cache_dir=tmp_path)
    with pytest.raises(UserError, match="--windows"):
        prepare_split("sim-av2", "val", cache_dir=tmp_path, windows="some")
    with pytest.raises(UserError, match="did you mean 'sim-av2'"):
        load_split("sim-av3", "val", cache_dir=tmp_path)


def test_process_pool(av2_root, small_shards, tmp_path):
    """Two spawn workers give the same cache as one process."""
    one = load_split("av2", "val", data_root=av2_root, cache_dir=tmp_path / "one", log=None)
    two = load_split("av2", "val", data_root=av2_root, cache_dir=tmp_path / "two", workers=2, log=None)
    _assert_same_items(_items(one), _items(two))


def test_real_av2_sample_loads(tmp_path):
    root = av2_sample_root()
    if not (root / "val").is_dir():
        pytest.skip(f"real AV2 sample not found at {root} (set LENGTHBENCH_AV2_SAMPLE)")
    data = load_split("av2", "val", data_root=root, cache_dir=tmp_path, log=None)
    assert len(data) == 1
    item = data[0]
    assert item["scenario_id"] == "0a1e6f0a-1817-4a98-b02e-db8c9327d151" and item["city"] == "austin"
    assert int(item["agent_mask"].sum()) == 20 and int(item["lane_mask"].sum()) == 71  # DeMo's counts (spec §1.2)


def _data_parser():
    import argparse

    from lengthbench.cli.data import add_data_commands

    parser = argparse.ArgumentParser(prog="lengthbench data")
    add_data_commands(parser.add_subparsers(dest="data_command", required=True))
    return parser


def test_prepare_command(fake_sim, tmp_path, capsys):
    args = _data_parser().parse_args(["prepare", "--dataset", "sim-av1", "--split", "val", "--size", "3",
                                      "--cache-dir", str(tmp_path), "--shard", "1/2", "--windows", "all-ends"])
    assert args.func(args) == 0
    assert "sim-av1/val slice 1/2: 1 good and 0 bad" in capsys.readouterr().err
    bad = _data_parser().parse_args(["prepare", "--dataset", "sim-av1", "--split", "val", "--shard", "2/2"])
    with pytest.raises(UserError, match="--shard 2/2"):
        bad.func(bad)


# ---------------------------------------------------------------------------------------------
# The atomic writer every cache file goes through (lengthbench.core.io)


def test_atomic_write_replaces_whole_files(tmp_path):
    target = tmp_path / "new" / "settings.json"
    assert atomic_write_json(target, {"b": 1, "a": [1, 2]}, indent=1, sort_keys=True) == target
    assert target.read_text() == '{\n "a": [\n  1,\n  2\n ],\n "b": 1\n}\n'
    atomic_write_bytes(target, b"second")
    assert target.read_bytes() == b"second" and [p.name for p in target.parent.iterdir()] == ["settings.json"]
    plain = tmp_path / "plain"
    plain.write_bytes(b"")
    assert target.stat().st_mode & 0o777 == plain.stat().st_mode & 0o777, "the mode a plain open() gives"


def test_atomic_write_failure_keeps_the_old_file(tmp_path):
    target = tmp_path / "manifest.json"
    atomic_write_text(target, "old")

    def broken(tmp: Path) -> None:
        tmp.write_text("half")
        raise OSError("disk full")

    with pytest.raises(OSError, match="disk full"):
        atomic_write_with(target, broken)
    assert target.read_text() == "old" and [p.name for p in tmp_path.iterdir()] == ["manifest.json"]


def test_atomic_write_with_keeps_the_suffix(tmp_path):
    """Writers that append a missing suffix (``np.savez``) still write the temporary file."""
    target = tmp_path / "per_sample.npz"
    atomic_write_with(target, lambda tmp: np.savez_compressed(tmp, values=np.arange(3)))
    assert np.load(target)["values"].tolist() == [0, 1, 2] and len(list(tmp_path.iterdir())) == 1


def test_sample_ids_are_unique_where_a_split_repeats_a_scenario_id() -> None:
    from lengthbench.data.cache import sample_identities

    names = np.array(["a", "b", "a", "c", "c"])
    ids = sample_identities(names, np.array([0, 1, 2, 3, 3]), np.array([20, 20, 20, 10, 20]))
    assert ids.tolist() == ["a#0", "b", "a#2", "c#3@10", "c#3@20"]  # a name seen once keeps its plain id
    assert sample_identities(np.array(["x", "y"]), np.array([0, 1]), np.array([5, 5])).tolist() == ["x", "y"]


def test_a_cache_whose_scenes_share_a_name_gives_each_sample_its_own_id(tmp_path, monkeypatch) -> None:
    """Procedural AV1 names are random 31-bit integers and repeat by chance (sim-av1's 5,000 val
    scenes hold one repeat); here every scene is given the same name."""
    import lengthbench.data.sim.observe as observe

    monkeypatch.setattr(observe, "AV1_SCENARIO_IDS", (7, 8))
    split = load_split("sim-av1", "val", cache_dir=tmp_path, size=3, log=lambda message: None)
    assert [split[i]["scenario_id"] for i in range(3)] == ["7", "7", "7"]
    assert split.sample_ids.tolist() == ["7#0", "7#1", "7#2"]
