"""`lengthbench predict`: forecasts of a tiny trained run in city coordinates, as a parquet table and as
an Argoverse 2 submission, on a test split (history only) and on scenario folders; one-line errors;
and the example method of docs/add_a_method.md trains."""

from __future__ import annotations

import dataclasses
import importlib
import json
import re
import sys
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
import torch

from lengthbench.cli import main
from lengthbench.core.protocol import AV2
from lengthbench.data.scene import Scene, Track
from lengthbench.engine.predict import FORECAST_COLUMNS, folder_inputs, to_city_frame
from lengthbench.engine.records import ResultStore

DOCS = Path(__file__).resolve().parents[1] / "docs"
TINY = ["--dataset", "sim-av2", "--preset", "smoke", "--set", "preset.train_size=8", "--set", "preset.val_size=4",
        "--set", "preset.batch_size=4", "--set", "preset.eval_batch_size=4", "--lengths", "10,50"]
SCENE_SEEDS = (1, 2, 3)


def _history_only(scene: Scene, steps: int = AV2.t_obs) -> Scene:
    """``scene`` as an AV2 test-split file holds it: the first ``steps`` timestamps, no future."""
    tracks = tuple(Track(t.track_id, t.object_type, t.category, t.positions[:steps], t.headings[:steps],
                         t.velocities[:steps], t.valid[:steps]) for t in scene.tracks if t.valid[:steps].any())
    return dataclasses.replace(scene, num_steps=steps, tracks=tracks, timestamps_ns=scene.timestamps_ns[:steps])


@pytest.fixture(scope="module")
def work(tmp_path_factory) -> dict:
    """A tiny trained ori run, a cv run, and an AV2 root whose ``test`` split holds history-only scenes."""
    from lengthbench.data.av2 import write_av2_scene
    from lengthbench.data.sim import generate_scene, get_sim_config

    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    base = tmp_path_factory.mktemp("predict")
    common = ["--runs-dir", str(base / "runs"), "--cache-dir", str(base / "cache")]
    assert main(["run", "--method", "ori", *TINY, *common]) == 0
    assert main(["run", "--method", "cv", *TINY, *common]) == 0
    scenes = {}
    for seed in SCENE_SEEDS:
        scene = _history_only(generate_scene(seed, get_sim_config("av2")))
        write_av2_scene(scene, base / "av2" / "test")
        scenes[scene.scenario_id] = scene
    yield {"base": base, "common": common, "scenes": scenes,
           "ori": next((base / "runs").glob("sim-av2/ori/*/record.json")),
           "cv": next((base / "runs").glob("sim-av2/cv/*/record.json"))}
    torch.set_num_threads(threads)


def _predict(work: dict, record: str, out: Path, *extra: str) -> pd.DataFrame:
    assert main(["predict", "--record", str(work[record]), "--out", str(out), "--cache-dir",
                 str(work["base"] / "cache"), "--device", "cpu", *extra]) == 0
    return pd.read_parquet(out)


def _focal(scene: Scene) -> np.ndarray:
    return next(t for t in scene.tracks if t.track_id == scene.focal_track_id).positions


def test_parquet_table_shapes_and_probabilities(work, tmp_path) -> None:
    table = _predict(work, "ori", tmp_path / "f.parquet", "--scenarios", str(work["base"] / "av2" / "test"))
    assert tuple(table.columns) == FORECAST_COLUMNS
    assert len(table) == len(SCENE_SEEDS) * 6 * AV2.t_fut
    assert set(table.scenario_id) == set(work["scenes"])
    for scenario_id, rows in table.groupby("scenario_id"):
        scene = work["scenes"][scenario_id]
        assert set(rows.track_id) == {scene.focal_track_id} and set(rows.city) == {scene.city}
        assert sorted(rows["mode"].unique()) == list(range(6)) and sorted(rows.step.unique()) == list(range(60))
        per_mode = rows[rows.step == 0].sort_values("mode").probability.to_numpy()
        assert per_mode.sum() == pytest.approx(1.0, abs=1e-12)
        assert np.all(np.diff(per_mode) <= 0), "modes are ordered most probable first"
        # city coordinates: the first predicted step lies near the last observed position, not near 0
        start = rows[(rows.step == 0) & (rows["mode"] == 0)][["x", "y"]].to_numpy()[0]
        assert np.linalg.norm(start - _focal(scene)[-1]) < 10.0 < np.linalg.norm(_focal(scene)[-1])
    assert (table.obs_len == AV2.t_obs).all()


@pytest.mark.parametrize("obs_len", [50, 5])
def test_constant_velocity_in_city_coordinates(work, tmp_path, obs_len) -> None:
    """cv's forecast, turned back into the city frame, is constant velocity computed on the raw file's
    positions over the visible window: the frame is undone exactly and the truncation is applied."""
    table = _predict(work, "cv", tmp_path / "cv.parquet", "--scenarios", str(work["base"] / "av2" / "test"),
                     "--obs-len", str(obs_len))
    for scenario_id, rows in table.groupby("scenario_id"):
        positions = _focal(work["scenes"][scenario_id])
        oldest = AV2.t_obs - min(obs_len, 10)  # cv's window: the newest 10 visible steps
        velocity = (positions[-1] - positions[oldest]) / (AV2.t_obs - 1 - oldest)
        expected = positions[-1] + np.arange(1, AV2.t_fut + 1)[:, None] * velocity
        best = rows[rows["mode"] == 0].sort_values("step")
        np.testing.assert_allclose(best[["x", "y"]].to_numpy(), expected, atol=2e-3)
        probabilities = rows[rows.step == 0].sort_values("mode").probability.to_numpy()
        assert probabilities.tolist() == [1.0, 0.0, 0.0, 0.0, 0.0, 0.0], "one mode, padded with zero-probability copies"


def test_sample_history_back_in_the_city_frame_is_the_raw_history(work) -> None:
    count, inputs = folder_inputs(work["base"] / "av2" / "test", "sim-av2")
    assert count == len(SCENE_SEEDS)
    for sample, track_id in inputs:
        scene = work["scenes"][sample["scenario_id"]]
        assert track_id == scene.focal_track_id
        assert not sample["agent_fut_valid"].any(), "a test-split file has no future"
        city = to_city_frame(sample["agent_hist_pos"][None, 0].numpy(), sample["origin"][None].numpy(),
                             sample["theta"][None].numpy())[0]
        np.testing.assert_allclose(city, _focal(scene), atol=1e-3)


@pytest.mark.filterwarnings("ignore:The inplace keyword")  # inside av2's from_parquet, on pandas >= 3
def test_av2_submission_is_written_and_read_back_by_av2(work, tmp_path) -> None:
    from av2.datasets.motion_forecasting.eval.submission import ChallengeSubmission

    folder = str(work["base"] / "av2" / "test")
    out = tmp_path / "submission.parquet"
    assert main(["predict", "--record", str(work["ori"]), "--scenarios", folder, "--format", "av2-submission",
                 "--obs-len", "20", "--out", str(out), "--device", "cpu"]) == 0
    submission = ChallengeSubmission.from_parquet(out)
    assert set(submission.predictions) == set(work["scenes"])
    table = _predict(work, "ori", tmp_path / "same.parquet", "--scenarios", folder, "--obs-len", "20")
    for scenario_id, (probabilities, tracks) in submission.predictions.items():
        scene = work["scenes"][scenario_id]
        assert list(tracks) == [scene.focal_track_id] and tracks[scene.focal_track_id].shape == (6, 60, 2)
        assert probabilities.sum() == pytest.approx(1.0)
        best = table[(table.scenario_id == scenario_id) & (table["mode"] == 0)].sort_values("step")
        np.testing.assert_allclose(tracks[scene.focal_track_id][0], best[["x", "y"]].to_numpy())


def test_test_split_through_the_cache_equals_the_folder(work, tmp_path) -> None:
    root = str(work["base"] / "av2")
    split = _predict(work, "ori", tmp_path / "split.parquet", "--dataset", "av2", "--data-root", root,
                     "--split", "test", "--obs-len", "30")
    folder = _predict(work, "ori", tmp_path / "folder.parquet", "--scenarios", str(work["base"] / "av2" / "test"),
                      "--obs-len", "30")
    keys = ["scenario_id", "mode", "step"]
    pd.testing.assert_frame_equal(split.sort_values(keys).reset_index(drop=True),
                                  folder.sort_values(keys).reset_index(drop=True), check_exact=False, atol=1e-9)
    sim = _predict(work, "ori", tmp_path / "sim.parquet", "--split", "test", "--size", "2", "--k", "3")
    assert sim.scenario_id.nunique() == 2 and sorted(sim["mode"].unique()) == [0, 1, 2]
    assert sim[sim.step == 0].groupby("scenario_id").probability.sum().to_numpy() == pytest.approx([1.0, 1.0])
    import pyarrow.parquet as pq

    meta = json.loads(pq.read_schema(tmp_path / "sim.parquet").metadata[b"lengthbench"])
    assert meta["inputs"] == "sim-av2/test" and meta["k"] == 3 and meta["frame"] == "city"


def _one_line_error(capsys, *parts: str) -> None:
    err = capsys.readouterr().err
    assert err.startswith("error: ") and err.count("\n") == 1 and "Traceback" not in err, err
    for part in parts:
        assert part in err, err


@pytest.mark.parametrize("obs_len, message", [("0", "--obs-len 0 is impossible"), ("51", "1..50"),
                                              ("ten", "'ten' is not a whole number")],
                         ids=["zero", "too-long", "word"])
def test_bad_obs_len_is_one_line(work, tmp_path, capsys, obs_len, message) -> None:
    assert main(["predict", "--record", str(work["ori"]), "--scenarios", str(work["base"] / "av2" / "test"),
                 "--obs-len", obs_len, "--out", str(tmp_path / "x.parquet")]) == 2
    _one_line_error(capsys, message)
    assert not (tmp_path / "x.parquet").exists()


def test_input_errors_are_one_line(work, tmp_path, capsys) -> None:
    out = str(tmp_path / "x.parquet")
    assert main(["predict", "--record", str(tmp_path / "nowhere" / "record.json"), "--split", "test",
                 "--out", out]) == 2
    _one_line_error(capsys, "nowhere/record.json", "no such file")
    (tmp_path / "empty").mkdir()
    assert main(["predict", "--record", str(work["ori"]), "--scenarios", str(tmp_path / "empty"), "--out", out]) == 2
    _one_line_error(capsys, str(tmp_path / "empty"), "holds no AV2 scenario folders")
    assert main(["predict", "--record", str(work["ori"]), "--scenarios", str(tmp_path / "missing"),
                 "--out", out]) == 2
    _one_line_error(capsys, "missing", "no such folder")
    assert main(["predict", "--record", str(work["ori"]), "--out", out]) == 2
    _one_line_error(capsys, "give either --split")
    assert main(["predict", "--record", str(work["ori"]), "--split", "test", "--dataset", "sim-av1",
                 "--out", out]) == 2
    _one_line_error(capsys, "sim-av1 has the av1 protocol")


# ------------------------------------------------------------------ docs/add_a_method.md
def doc_examples(path: Path = DOCS / "add_a_method.md") -> dict[str, str]:
    """The code blocks between ``<!-- example:begin NAME -->`` and ``<!-- example:end -->``, by NAME."""
    pattern = re.compile(r"<!-- example:begin (\S+) -->\s*```\w*\n(.*?)```\s*<!-- example:end -->", re.S)
    return {name: code for name, code in pattern.findall(path.read_text())}


def test_add_a_method_example_trains(tmp_path, monkeypatch, one_thread, request) -> None:
    from lengthbench.core.registry import METHODS

    examples = doc_examples()
    assert set(examples) == {"my_pkg/mine.py", "pyproject.toml"}
    assert len(examples["my_pkg/mine.py"].splitlines()) <= 50
    declared = dict(re.findall(r'^(\S+) = "(\S+)"$', examples["pyproject.toml"].split("lengthbench.methods")[1], re.M))
    assert declared == {"mine": "my_pkg.mine"}
    if sys.version_info >= (3, 11):  # tomllib: the block is valid TOML with that entry point
        import tomllib

        assert tomllib.loads(examples["pyproject.toml"])["project"]["entry-points"]["lengthbench.methods"] == declared
    package = tmp_path / "plugin" / "my_pkg"
    package.mkdir(parents=True)
    (package / "__init__.py").write_text("")
    (package / "mine.py").write_text(examples["my_pkg/mine.py"])
    monkeypatch.syspath_prepend(str(tmp_path / "plugin"))
    monkeypatch.setattr(METHODS, "_entries", dict(METHODS._entries))  # the registration ends with the test
    request.addfinalizer(lambda: [sys.modules.pop(name, None) for name in ("my_pkg", "my_pkg.mine")])
    importlib.import_module(declared["mine"])  # what the entry point makes `METHODS.get("mine")` do
    assert "mine" in METHODS.names()

    runs = tmp_path / "runs"
    argv = ["run", "--method", "mine", *TINY, "--runs-dir", str(runs), "--cache-dir", str(tmp_path / "cache")]
    assert main(argv) == 0
    (path,) = runs.glob("sim-av2/mine/*/record.json")
    record = ResultStore(runs).load(path)
    assert sorted(record.metrics) == [10, 50] and record.notes["trained_lengths"] == "uniform 10..50"
    assert (path.parent / "checkpoints" / "main" / "final.pt").is_file()
    assert main(argv + ["--set", "shortest=0"]) == 2


@pytest.mark.parametrize("command", ["predict", "runs"])
def test_new_subcommands_have_help(command, capsys) -> None:
    with pytest.raises(SystemExit) as info:
        main([command, "--help"])
    assert info.value.code == 0 and "usage: lengthbench" in capsys.readouterr().out
