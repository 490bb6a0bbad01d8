"""A run's config hash holds everything that shapes its result, so no other run's record is reused.

Each test changes one thing a user or a maintainer can change — the data root, the files in it,
a model's internal configuration, the feature settings, the generator — and checks that the
config hash moves, while things that must not matter (where a copy of the same files lives) keep it.
"""

from __future__ import annotations

import dataclasses
import shutil

import pytest

from lengthbench.backbones import CONFIGS as DEMO_CONFIGS
from lengthbench.core.config import RunConfig
from lengthbench.core.registry import DATASETS
from lengthbench.data import datasets as datasets_module
from lengthbench.data.sim import write_sim_dataset
from lengthbench.engine.records import config_hash
from lengthbench.engine.runner import build_method


def _hash(**changes) -> str:
    spec = RunConfig.parse(method="ori", dataset="sim-av2", preset="smoke", **changes)
    return config_hash(build_method(spec)[3])


@pytest.fixture(scope="module")
def av2_roots(tmp_path_factory):
    """Two AV2 roots with other scenes, and a copy of the first elsewhere."""
    base = tmp_path_factory.mktemp("roots")
    for name, seed in (("a", 1), ("b", 2)):
        for split in ("train", "val"):
            write_sim_dataset(base / name, "av2", 2, seed + (10 if split == "val" else 0), split)
    shutil.copytree(base / "a", base / "a-copy")
    return base


def _real_hash(root) -> str:
    spec = RunConfig.parse(method="ori", dataset="av2", preset="smoke", data_root=str(root))
    return config_hash(build_method(spec)[3])


def test_another_data_root_with_other_files_is_another_run(av2_roots) -> None:
    assert _real_hash(av2_roots / "a") != _real_hash(av2_roots / "b")


def test_a_copy_of_the_same_files_is_the_same_run(av2_roots) -> None:
    assert _real_hash(av2_roots / "a") == _real_hash(av2_roots / "a-copy")


def test_a_changed_file_is_another_run(av2_roots, tmp_path) -> None:
    root = tmp_path / "changed"
    shutil.copytree(av2_roots / "a", root)
    parquet = next((root / "val").glob("*/*.parquet"))
    parquet.write_bytes(parquet.read_bytes() + b"\0")
    assert _real_hash(root) != _real_hash(av2_roots / "a")


def test_a_model_config_change_is_another_run(monkeypatch) -> None:
    before = _hash()
    monkeypatch.setitem(DEMO_CONFIGS, "small", dataclasses.replace(DEMO_CONFIGS["small"], ssm_init="mamba"))
    assert _hash() != before


def test_a_feature_setting_change_is_another_run(monkeypatch) -> None:
    before = _hash()
    spec = DATASETS.get("sim-av2")
    changed = dataclasses.replace(spec, feature_config=dataclasses.replace(spec.feature_config, radius_m=100.0))
    monkeypatch.setitem(DATASETS._entries, "sim-av2", changed)
    assert _hash() != before


def test_a_generator_change_is_another_run(monkeypatch) -> None:
    before = _hash()
    monkeypatch.setattr(datasets_module, "_sim_generator_version", lambda: "another-generator")
    assert _hash() != before


def test_options_preset_and_seedless_identity() -> None:
    base = _hash()
    assert _hash(set_options=["preset.lr=0.002"]) != base
    assert _hash(windows="all-ends") != base
    assert _hash(seed=3) == base  # the seed is part of the run folder, not of the config hash


def test_the_runners_record_finder_finds_the_matching_ori_run(tmp_path) -> None:
    """IT's and DTO's lookup of Ori's model: a complete Ori run of the same data, preset and seed
    whose checkpoint verifies is found; another seed or other training lengths are not."""
    from lengthbench.engine.runner import record_finder
    from tests.helpers_ori import write_ori_record

    path = write_ori_record(tmp_path)  # sim-av2, --preset smoke, seed 0
    lengths = DATASETS.get("sim-av2").protocol.lengths
    find = record_finder(RunConfig.parse("dto", "sim-av2", preset="smoke", runs_dir=str(tmp_path)))
    assert find("ori", train_lengths=lengths) == path
    assert find("ori", train_lengths=lengths[-2:]) is None
    other_seed = record_finder(RunConfig.parse("dto", "sim-av2", preset="smoke", seed=1, runs_dir=str(tmp_path)))
    assert other_seed("ori", train_lengths=lengths) is None


def test_under_torchrun_each_rank_takes_its_own_gpu(monkeypatch) -> None:
    import torch

    from lengthbench.engine.runner import resolve_device

    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    monkeypatch.setenv("WORLD_SIZE", "4")
    monkeypatch.setenv("LOCAL_RANK", "3")
    assert resolve_device("cuda:0") == torch.device("cuda:3") and resolve_device("cuda") == torch.device("cuda:3")
    assert resolve_device("cpu") == torch.device("cpu")
    monkeypatch.setenv("WORLD_SIZE", "1")
    assert resolve_device("cuda:1") == torch.device("cuda:1")
