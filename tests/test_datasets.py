"""Dataset specs: registration, roots, splits, sources."""

from __future__ import annotations

import pickle

import pytest

from lengthbench.core.errors import UserError
from lengthbench.core.protocol import AV1, AV2
from lengthbench.core.registry import DATASETS
from lengthbench.data import datasets
from lengthbench.data.datasets import DatasetSpec, Source, get_dataset, scene_seed


def test_registered():
    for name in ("av2", "av1", "sim-av2", "sim-av1"):
        assert isinstance(DATASETS.get(name), DatasetSpec)
    assert get_dataset("av2").protocol is AV2 and get_dataset("sim-av1").protocol is AV1
    assert get_dataset("sim-av2").kind == "sim" and get_dataset("av1").kind == "real"


@pytest.mark.parametrize("name, env", [("av2", "LENGTHBENCH_AV2_ROOT"), ("av1", "LENGTHBENCH_AV1_ROOT")])
def test_missing_root_is_one_line_user_error(name, env, monkeypatch, tmp_path):
    monkeypatch.delenv(env, raising=False)
    spec = get_dataset(name)
    with pytest.raises(UserError) as error:
        spec.sources("val")
    message = str(error.value)
    assert "\n" not in message and env in message and "--data-root" in message and "argoverse.org" in message
    with pytest.raises(UserError, match="does not exist"):
        spec.sources("val", tmp_path / "nowhere")
    with pytest.raises(UserError, match="is empty"):
        spec.sources("val", tmp_path)
    monkeypatch.setenv(env, str(tmp_path / "nowhere"))
    with pytest.raises(UserError, match="does not exist"):
        spec.sources("val")


@pytest.mark.parametrize("name", ["av2", "av1", "sim-av2", "sim-av1"])
def test_unknown_split_lists_splits(name):
    with pytest.raises(UserError, match="has no split 'dev'; choose one of train, val, test"):
        get_dataset(name).sources("dev")


def test_unknown_dataset_suggests():
    with pytest.raises(UserError, match="did you mean 'sim-av2'"):
        get_dataset("sim_av2")


def test_sim_sources_fixed_seeds_and_sizes():
    spec = get_dataset("sim-av2")
    assert spec.default_size("train") == 8000 and spec.default_size("val") == 500
    train = spec.sources("train")
    assert len(train) == 8000 and len(spec.sources("val", size=7)) == 7
    assert spec.sources("train", size=5) == train[:5]  # a smaller size is a prefix
    assert len({s.seed for s in spec.sources("val", size=1) + spec.sources("test", size=1) + train[:1]}) == 3
    assert pickle.loads(pickle.dumps(train[3])) == train[3]
    assert get_dataset("sim-av1").default_size("train") == 6000  # the probe calibration (docs/probe.md)
    assert scene_seed(1, 2) == scene_seed(1, 2) != scene_seed(2, 1)
    with pytest.raises(UserError, match="--size"):
        spec.sources("val", size=0)


def test_sim_identity_in_cache_key():
    spec = get_dataset("sim-av1")
    identity = spec.source_identity("val", spec.sources("val", size=9))
    assert identity["seed"] == spec.seed("val") and identity["count"] == 9


def test_real_sources_from_written_files(tmp_path):
    av2_io = pytest.importorskip("lengthbench.data.av2")
    from test_features import make_scene

    for i in range(3):
        av2_io.write_av2_scene(make_scene(i, scenario_id=f"s{i}"), tmp_path / "val")
    spec = get_dataset("av2")
    sources = spec.sources("val", tmp_path)
    assert [s.name for s in sources] == ["val/s0", "val/s1", "val/s2"]
    assert spec.sources("val", tmp_path, size=2) == sources[:2]
    scene = datasets.load_source(sources[1])
    assert scene.scenario_id == "s1"
    identity = spec.source_identity("val", sources)
    assert identity["count"] == 3 and len(identity["files_sha256"]) == 64
    with pytest.raises(UserError, match="split 'train'"):
        spec.sources("train", tmp_path)


def test_source_is_self_contained():
    source = Source(reader="sim-av2", name="sim-av2/val/0", seed=1, index=0)
    with pytest.raises(ValueError, match="unknown source reader"):
        datasets.load_source(Source(reader="nope", name="x"))
    assert source.reader == "sim-av2"


def test_stats_table(monkeypatch):
    from test_features import make_scene

    from lengthbench.data.stats import dataset_stats

    monkeypatch.setattr(datasets, "load_source", lambda source: make_scene(source.index))
    table = dataset_stats("sim-av2", "val", size=3, reference_av2_sample=False)
    lines = table.splitlines()
    assert "sim-av2/val" in lines[0] and any(line.startswith("| scenes ") and " 3 " in line for line in lines)
    assert any("focal speed" in line for line in lines) and any("type pedestrian" in line for line in lines)


def test_stats_beside_real_sample(monkeypatch):
    from test_features import av2_sample_root, make_scene

    from lengthbench.data.stats import dataset_stats

    root = av2_sample_root()
    if not (root / "val").is_dir():
        pytest.skip(f"real AV2 sample not found at {root} (set LENGTHBENCH_AV2_SAMPLE)")
    monkeypatch.setattr(datasets, "load_source", lambda source: make_scene(source.index))
    header = dataset_stats("sim-av1", "val", size=2, reference_av2_sample=root).splitlines()[0]
    assert "real AV2 sample" in header


def test_sim_sources_generate_when_the_generator_exists():
    pytest.importorskip("lengthbench.data.sim.generate", reason="lengthbench.data.sim.generate not written yet")
    from lengthbench.data.features import extract_sample

    for name in ("sim-av2", "sim-av1"):
        spec = get_dataset(name)
        source = spec.sources("val", size=1)[0]
        scene = datasets.load_source(source)
        assert scene.num_steps == spec.protocol.t_total
        assert extract_sample(scene, spec.protocol, spec.feature_config)["agent_mask"][0]


def test_the_readme_shows_each_real_dataset_layout_as_its_errors_do() -> None:
    """A user reads the layout in the README and in the missing-data error: they must agree."""
    from pathlib import Path

    readme = (Path(__file__).resolve().parents[1] / "README.md").read_text(encoding="utf-8")
    for name in ("av2", "av1"):
        layout = get_dataset(name).layout
        assert layout.replace("<root>/", "", 1) in readme or layout in readme, name


def test_eval_says_when_data_root_is_ignored_on_built_in_data(capsys) -> None:
    from lengthbench.cli.evaluate import _warn_ignored_data_root

    _warn_ignored_data_root("sim-av2", "/data/av2")
    assert "warning: --data-root /data/av2 is ignored: sim-av2 is built in" in capsys.readouterr().err
    _warn_ignored_data_root("av2", "/data/av2")
    _warn_ignored_data_root("sim-av2", None)
    assert capsys.readouterr().err == ""
