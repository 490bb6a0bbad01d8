"""What is cached or recorded under one identity is never served for another.

* Feature cache: a split prepared with another ``FeatureConfig`` (radius 150 m, then 10 m) gets its
  own cache folder and its own samples — the cache key is of the settings passed in, not of the
  dataset's default.
* Run records: a run with another method option (``cv`` with ``window_steps=10``, then ``2``) or
  another preset value (``ori``, another ``preset.lr``) in the same runs folder gets its own
  config hash and its own record, through the real ``run_method``; the same config again reuses
  its record. Validation data are fake samples (``load_split`` monkeypatched, as in
  ``test_compare.py``); ``ori`` trains the ``tiny`` DeMo on 4 of them.
"""

from __future__ import annotations

import dataclasses

import pytest
import torch
from fake_samples import FakeSamples

import lengthbench.data.cache as cache
from lengthbench.core.config import RunConfig
from lengthbench.data.cache import load_split, split_identity
from lengthbench.data.datasets import get_dataset
from lengthbench.data.features import FeatureConfig
from lengthbench.engine.records import ResultStore
from lengthbench.engine.runner import run_method

# ----------------------------------------------------------------------------- the feature cache


def _lanes(split) -> list[int]:
    return [int(split[i]["lane_mask"].sum()) for i in range(len(split))]


def test_a_changed_feature_setting_gets_its_own_cache_and_samples(tmp_path) -> None:
    default = get_dataset("sim-av2").feature_config
    wide = dataclasses.replace(default, radius_m=150.0)
    narrow = dataclasses.replace(default, radius_m=10.0)
    assert wide == default  # the first prepare is the dataset's own setting, the second is not

    def load(config: FeatureConfig):
        return load_split("sim-av2", "val", cache_dir=tmp_path, size=2, feature_config=config, log=None)

    first = load(wide)
    second = load(narrow)
    (first_dir,), (second_dir,) = first.part_dirs, second.part_dirs
    assert first_dir.parent != second_dir.parent, "radius 10 m was served from the 150 m cache folder"
    assert first.settings["feature_config"]["radius_m"] == 150.0
    assert second.settings["feature_config"]["radius_m"] == 10.0
    # the samples are of their own radius: lanes clipped to the ±10 m box, fewer of them
    assert sum(_lanes(second)) < sum(_lanes(first))
    for i in range(len(second)):
        item = second[i]
        points = item["lane_points"][item["lane_valid"]]  # a scene may have no lane point within 10 m
        assert points.numel() == 0 or float(points.abs().max()) <= 10.0 + 1e-4
    assert float(max(first[i]["lane_points"][first[i]["lane_valid"]].abs().max() for i in range(len(first)))) > 10.0
    # the run identity of a split follows the same settings
    assert (split_identity("sim-av2", "val", size=2, feature_config=narrow)["cache_key"]
            != split_identity("sim-av2", "val", size=2, feature_config=wide)["cache_key"])
    assert split_identity("sim-av2", "val", size=2, feature_config=narrow)["feature_config"]["radius_m"] == 10.0
    # and each setting keeps its own cache: loading 150 m again reuses the first folder, same samples
    again = load(wide)
    assert again.part_dirs == first.part_dirs and _lanes(again) == _lanes(first)
    assert torch.equal(again[0]["lane_points"], first[0]["lane_points"])


# ----------------------------------------------------------------------------- run records
@pytest.fixture
def fake_data(monkeypatch):
    """``load_split`` gives fake samples (sim-av2 shapes); the calls are counted."""
    calls = []

    def fake_split(dataset, split, **kwargs):
        calls.append(split)
        return FakeSamples(4 if split == "train" else 6, seed=1 if split == "train" else 2)

    monkeypatch.setattr(cache, "load_split", fake_split)
    return calls


def _run(tmp_path, method: str, *options: str, lines=None):
    spec = RunConfig.parse(method, "sim-av2", preset="smoke", lengths="10,50", set_options=list(options),
                           runs_dir=str(tmp_path / "runs"), device="cpu")
    log = lines.append if lines is not None else (lambda s: None)
    return run_method(spec, log=log)


def test_a_changed_method_option_gets_its_own_record(tmp_path, fake_data, one_thread) -> None:
    long_window = _run(tmp_path, "cv", "window_steps=10")
    lines: list[str] = []
    short_window = _run(tmp_path, "cv", "window_steps=2", lines=lines)
    assert not any("reusing" in line for line in lines), f"window_steps=2 reused a record: {lines}"
    assert short_window.config_hash != long_window.config_hash
    assert (long_window.config["options"], short_window.config["options"]) == ({"window_steps": 10},
                                                                               {"window_steps": 2})
    records = ResultStore(tmp_path / "runs").find(method="cv", dataset="sim-av2", seed=0)
    assert sorted(r.config_hash for r in records) == sorted([long_window.config_hash, short_window.config_hash])
    assert {r.config_hash: r.config["options"]["window_steps"] for r in records} == {
        long_window.config_hash: 10, short_window.config_hash: 2}
    # the same option again is the same run: reused, not rerun
    lines.clear()
    fake_data.clear()
    again = _run(tmp_path, "cv", "window_steps=2", lines=lines)
    assert any("reusing" in line for line in lines) and not fake_data
    assert (again.config_hash, again.created_at) == (short_window.config_hash, short_window.created_at)


TINY_SMOKE = ("preset.backbone_size=tiny", "preset.batch_size=4", "preset.train_size=4", "preset.val_size=6",
              "preset.eval_batch_size=6")


def test_a_changed_preset_value_gets_its_own_record(tmp_path, fake_data, tiny_backbones) -> None:
    first = _run(tmp_path, "ori", *TINY_SMOKE)
    lines: list[str] = []
    fake_data.clear()
    second = _run(tmp_path, "ori", *TINY_SMOKE, "preset.lr=0.002", lines=lines)
    assert not any("reusing" in line for line in lines), f"another preset.lr reused a record: {lines}"
    assert "train" in fake_data, "the second config was not trained"
    assert first.config_hash != second.config_hash
    assert (first.config["preset"]["lr"], second.config["preset"]["lr"]) == (1e-3, 0.002)
    records = ResultStore(tmp_path / "runs").find(method="ori", dataset="sim-av2", seed=0)
    assert {r.config_hash: r.config["preset"]["lr"] for r in records} == {first.config_hash: 1e-3,
                                                                           second.config_hash: 0.002}
    for record in records:  # each record's checkpoint is its own run's
        assert record.verified_checkpoint().parent == record.location.parent
