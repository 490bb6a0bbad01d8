"""Bad input, end to end: every case gives one clear line (exit 2, no traceback) or a reported
skip that loses nothing good."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pandas as pd
import pytest
import torch

from lengthbench.cli import main

pytestmark = pytest.mark.filterwarnings("ignore")


def _one_line_error(capsys, *expected: str) -> str:
    err = capsys.readouterr().err.strip()
    lines = [line for line in err.splitlines() if line.startswith("error: ")]
    assert len(lines) == 1, err
    assert "Traceback" not in err
    for text in expected:
        assert text in lines[0], lines[0]
    return lines[0]


# ------------------------------------------------------------------ AV2 files
@pytest.fixture(scope="module")
def av2_root(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("av2")
    assert main(["data", "sim", "--out", str(root), "--format", "av2", "--count", "3", "--seed", "1", "--split",
                 "val"]) == 0
    return root


def _scenario(root: Path, index: int = 0) -> Path:
    return sorted((root / "val").iterdir())[index]


def _rewrite_parquet(scenario: Path, change) -> None:
    path = next(scenario.glob("scenario_*.parquet"))
    frame = pd.read_parquet(path)
    change(frame).to_parquet(path)


def _focal_rows(frame: pd.DataFrame) -> pd.Series:
    return frame["track_id"] == frame["focal_track_id"].iloc[0]


AV2_CORRUPTIONS = {
    "corrupt-parquet": lambda s: next(s.glob("*.parquet")).write_bytes(b"PAR1 this is not parquet"),
    "truncated-map-json": lambda s: next(s.glob("log_map_archive_*.json")).write_text(
        next(s.glob("log_map_archive_*.json")).read_text()[:200]),
    "malformed-map-json": lambda s: next(s.glob("log_map_archive_*.json")).write_text(json.dumps({"lane_segments": 3})),
    "parquet-without-map": lambda s: next(s.glob("log_map_archive_*.json")).unlink(),
    "nan-coordinates": lambda s: _rewrite_parquet(s, lambda f: f.assign(
        position_x=f["position_x"].where(~_focal_rows(f) | (f["timestep"] != 10), float("nan")))),
    "inf-coordinates": lambda s: _rewrite_parquet(s, lambda f: f.assign(
        position_y=f["position_y"].where(~_focal_rows(f) | (f["timestep"] != 3), float("inf")))),
    "no-focal-track": lambda s: _rewrite_parquet(s, lambda f: f[~_focal_rows(f)]),
    "focal-track-too-short": lambda s: _rewrite_parquet(s, lambda f: f[~_focal_rows(f) | (f["timestep"] < 80)]),
    "duplicate-timestamps": lambda s: _rewrite_parquet(s, lambda f: pd.concat(
        [f, f[_focal_rows(f) & (f["timestep"] == 5)]]).sort_values(["track_id", "timestep"])),
}


@pytest.mark.parametrize("corruption", sorted(AV2_CORRUPTIONS))
def test_bad_av2_file_is_reported_and_skipped(corruption, av2_root, tmp_path, capsys) -> None:
    root = tmp_path / "root"
    shutil.copytree(av2_root, root)
    bad = _scenario(root, 1)
    AV2_CORRUPTIONS[corruption](bad)
    code = main(["data", "prepare", "--dataset", "av2", "--split", "val", "--data-root", str(root),
                 "--cache-dir", str(tmp_path / "cache")])
    captured = capsys.readouterr()
    assert code == 0, captured.err
    warnings = [line for line in captured.err.splitlines() if bad.name in line]
    assert len(warnings) == 1, captured.err  # one line naming the bad scenario and why
    assert "Traceback" not in captured.err
    assert "2 good and 1 bad" in captured.err


# ------------------------------------------------------------------ AV1 files
@pytest.fixture(scope="module")
def av1_root(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("av1")
    assert main(["data", "sim", "--out", str(root), "--format", "av1", "--count", "3", "--seed", "2", "--split",
                 "val"]) == 0
    return root


def _rewrite_csv(path: Path, change) -> None:
    frame = pd.read_csv(path)
    change(frame).to_csv(path, index=False)


AV1_CORRUPTIONS = {
    "missing-column": lambda p: _rewrite_csv(p, lambda f: f.drop(columns=["Y"])),
    "non-numeric-coordinates": lambda p: _rewrite_csv(p, lambda f: f.assign(X=f["X"].astype(str).where(f.index != 4,
                                                                                                       "abc"))),
    "nan-coordinates": lambda p: _rewrite_csv(p, lambda f: f.assign(X=f["X"].where(f.index != 2, float("nan")))),
    "no-agent": lambda p: _rewrite_csv(p, lambda f: f[f["OBJECT_TYPE"] != "AGENT"]),
}


@pytest.mark.parametrize("corruption", sorted(AV1_CORRUPTIONS))
def test_bad_av1_csv_is_reported_and_skipped(corruption, av1_root, tmp_path, capsys) -> None:
    root = tmp_path / "root"
    shutil.copytree(av1_root, root)
    bad = sorted((root / "val" / "data").glob("*.csv"))[0]
    AV1_CORRUPTIONS[corruption](bad)
    code = main(["data", "prepare", "--dataset", "av1", "--split", "val", "--data-root", str(root),
                 "--cache-dir", str(tmp_path / "cache")])
    captured = capsys.readouterr()
    assert code == 0, captured.err
    assert len([line for line in captured.err.splitlines() if bad.name in line]) == 1, captured.err
    assert "2 good and 1 bad" in captured.err and "Traceback" not in captured.err


# ------------------------------------------------------------------ roots and splits
def test_empty_split_folder(tmp_path, capsys) -> None:
    (tmp_path / "val").mkdir()
    assert main(["data", "prepare", "--dataset", "av2", "--split", "val", "--data-root", str(tmp_path),
                 "--cache-dir", str(tmp_path / "c")]) == 2
    _one_line_error(capsys, "val")


def test_data_root_that_does_not_exist(tmp_path, capsys) -> None:
    assert main(["run", "--method", "cv", "--dataset", "av2", "--data-root", str(tmp_path / "nowhere"),
                 "--cache-dir", str(tmp_path / "c"), "--runs-dir", str(tmp_path / "r")]) == 2
    _one_line_error(capsys, "nowhere", "argoverse.org")


def test_missing_root_without_flag_names_the_env_var(tmp_path, capsys, monkeypatch) -> None:
    monkeypatch.delenv("LENGTHBENCH_AV2_ROOT", raising=False)
    assert main(["data", "prepare", "--dataset", "av2", "--split", "val", "--cache-dir", str(tmp_path)]) == 2
    _one_line_error(capsys, "LENGTHBENCH_AV2_ROOT")


def test_unknown_split(av2_root, tmp_path, capsys) -> None:
    assert main(["data", "prepare", "--dataset", "av2", "--split", "nosuch", "--data-root", str(av2_root),
                 "--cache-dir", str(tmp_path)]) == 2
    _one_line_error(capsys, "nosuch")
    assert main(["data", "prepare", "--dataset", "sim-av2", "--split", "nosuch", "--cache-dir", str(tmp_path)]) == 2
    _one_line_error(capsys, "nosuch")


# ------------------------------------------------------------------ lengths, names, options
@pytest.mark.parametrize("lengths", ["0", "-5", "2.5", "51", "ten", "10,,70"], ids=["zero", "negative", "non-integer",
                                                                                  "too-long", "word",
                                                                                    "too-long-in-list"])
def test_bad_lengths(lengths, tmp_path, capsys) -> None:
    assert main(["run", "--method", "cv", "--dataset", "sim-av2", "--lengths", lengths,
                 "--runs-dir", str(tmp_path), "--cache-dir", str(tmp_path)]) == 2
    _one_line_error(capsys, "1..50")


@pytest.mark.parametrize(
    "argv, expected",
    [(["--method", "nosuch"], "unknown method 'nosuch'"),
     (["--method", "cv", "--backbone", "resnet"], "unknown backbone 'resnet'"),
     (["--method", "ori", "--preset", "huge"], "unknown preset 'huge'"),
     (["--method", "cv", "--set", "nosuch=1"], "has no option 'nosuch'"),
     (["--method", "ori", "--set", "preset.nosuch=1"], "no such preset setting"),
     (["--method", "cv", "--set", "window_steps=abc"], "expects a int"),
     (["--method", "ori", "--device", "tpu"], "--device tpu")],
    ids=["method", "backbone", "preset", "set-key", "preset-key", "set-value", "device"],
)
def test_unknown_names_and_options(argv, expected, tmp_path, capsys) -> None:
    assert main(["run", "--dataset", "sim-av2", "--runs-dir", str(tmp_path), "--cache-dir", str(tmp_path)] + argv) == 2
    _one_line_error(capsys, expected)


# ------------------------------------------------------------------ checkpoints
@pytest.fixture(scope="module")
def trained_ori(tmp_path_factory) -> Path:
    base = tmp_path_factory.mktemp("ori")
    argv = ["run", "--method", "ori", "--dataset", "sim-av2", "--preset", "smoke", "--runs-dir", str(base / "runs"),
            "--cache-dir", str(base / "cache"), "--set", "preset.train_size=8", "--set", "preset.val_size=4",
            "--set", "preset.batch_size=4"]
    assert main(argv) == 0
    return next((base / "runs").glob("sim-av2/ori/*/record.json"))


def _run_folder_with(trained_ori: Path, tmp_path: Path, checkpoint_bytes: bytes | None = None,
                     state: dict | None = None) -> Path:
    """A copy of the trained run folder whose record names (with its digest) a replaced checkpoint:
    a consistent record of a bad file, so the checks beyond the digest are reached."""
    from lengthbench.engine.records import file_sha256

    folder = tmp_path / "run"
    shutil.copytree(trained_ori.parent, folder)
    if checkpoint_bytes is not None:
        (folder / "model.pt").write_bytes(checkpoint_bytes)
    if state is not None:
        torch.save(state, folder / "model.pt")
    record = json.loads((folder / "record.json").read_text())
    record["checkpoint_sha256"] = file_sha256(folder / "model.pt")
    (folder / "record.json").write_text(json.dumps(record))
    return folder / "record.json"


def test_corrupt_checkpoint(trained_ori, tmp_path, capsys) -> None:
    record = _run_folder_with(trained_ori, tmp_path, checkpoint_bytes=b"garbage")
    assert main(["eval", "--record", str(record), "--cache-dir", str(tmp_path)]) == 2
    _one_line_error(capsys, "model.pt", "not a readable lengthbench checkpoint")


def test_checkpoint_whose_digest_is_not_the_records(trained_ori, tmp_path, capsys) -> None:
    other = tmp_path / "other.pt"
    state = torch.load(trained_ori.parent / "model.pt", weights_only=True)
    torch.save({**state, "note": "retrained elsewhere"}, other)
    assert main(["eval", "--record", str(trained_ori), "--checkpoint", str(other), "--cache-dir", str(tmp_path)]) == 2
    _one_line_error(capsys, "other.pt", "not this run's checkpoint")


def test_copied_record_without_its_model_is_refused(trained_ori, tmp_path, capsys) -> None:
    folder = tmp_path / "copy"
    folder.mkdir()
    shutil.copy(trained_ori, folder / "record.json")  # the record alone, not its model.pt
    assert main(["eval", "--record", str(folder / "record.json"), "--cache-dir", str(tmp_path)]) == 2
    _one_line_error(capsys, "model.pt", "missing")


def test_eval_of_a_copied_run_folder_from_another_directory(trained_ori, tmp_path, capsys, monkeypatch) -> None:
    from lengthbench.engine.records import ResultStore

    folder = tmp_path / "moved" / "run"
    shutil.copytree(trained_ori.parent, folder)
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    monkeypatch.chdir(elsewhere)
    capsys.readouterr()
    assert main(["eval", "--record", str(folder / "record.json"), "--lengths", "50",
                 "--cache-dir", str(tmp_path / "cache")]) == 0
    printed = capsys.readouterr().out
    expected = ResultStore().load(trained_ori).metrics[50]["minFDE_6"]
    assert f"{expected:.3f}" in printed


def test_checkpoint_of_another_method(trained_ori, tmp_path, capsys) -> None:
    state = torch.load(trained_ori.parent / "model.pt", weights_only=True)
    state["method"] = "it"
    record = _run_folder_with(trained_ori, tmp_path, state=state)
    assert main(["eval", "--record", str(record), "--cache-dir", str(tmp_path)]) == 2
    _one_line_error(capsys, "model.pt", "not of this run")


def test_checkpoint_of_another_config(trained_ori, tmp_path, capsys) -> None:
    state = torch.load(trained_ori.parent / "model.pt", weights_only=True)
    first = next(iter(state["modules"]["backbone"]))
    state["modules"]["backbone"][first] = torch.zeros(3, 3, 3)
    record = _run_folder_with(trained_ori, tmp_path, state=state)
    assert main(["eval", "--record", str(record), "--cache-dir", str(tmp_path)]) == 2
    _one_line_error(capsys, "checkpoint does not fit")


def test_record_that_is_not_json(tmp_path, capsys) -> None:
    (tmp_path / "record.json").write_text("{oops")
    assert main(["eval", "--record", str(tmp_path / "record.json")]) == 2
    _one_line_error(capsys, "record.json", "not valid JSON")


@pytest.mark.parametrize("name", ["../../../../etc/passwd", "/etc/passwd"], ids=["dotdot", "absolute"])
def test_checkpoint_outside_the_run_folder_is_refused(trained_ori, tmp_path, capsys, name) -> None:
    folder = tmp_path / "run"
    shutil.copytree(trained_ori.parent, folder)
    record = json.loads((folder / "record.json").read_text())
    record["checkpoint"] = name
    (folder / "record.json").write_text(json.dumps(record))
    assert main(["eval", "--record", str(folder / "record.json"), "--cache-dir", str(tmp_path)]) == 2
    _one_line_error(capsys, "outside the run folder")


# ------------------------------------------------------------------ records that could harm
def _crafted_record(trained_ori, tmp_path, **changes) -> Path:
    folder = tmp_path / "run"
    shutil.copytree(trained_ori.parent, folder)
    record = json.loads((folder / "record.json").read_text())
    record.update(changes)
    (folder / "record.json").write_text(json.dumps(record))
    return folder / "record.json"


@pytest.mark.parametrize("field, value, expected", [
    ("method", "../../../escaped", "cannot name a folder"),
    ("dataset", "a/b", "cannot name a folder"),
    ("config_hash", "../x", "not 12 hex digits"),
    ("metrics", {"10": {"minFDE_6": float("nan")}}, "not finite"),
    ("metrics", {"10": {"minFDE_6": float("inf")}}, "not finite"),
], ids=["method-traversal", "dataset-slash", "hash", "nan-metric", "inf-metric"])
def test_crafted_record_fields_are_refused(trained_ori, tmp_path, capsys, field, value, expected) -> None:
    path = _crafted_record(trained_ori, tmp_path, **{field: value})
    assert main(["eval", "--record", str(path), "--cache-dir", str(tmp_path)]) == 2
    _one_line_error(capsys, "record.json", expected)


def test_deeply_nested_record_is_a_clear_error(tmp_path, capsys) -> None:
    (tmp_path / "record.json").write_text('{"notes": ' + "[" * 100_000 + "]" * 100_000 + "}")
    assert main(["eval", "--record", str(tmp_path / "record.json")]) == 2
    _one_line_error(capsys, "record.json")


def test_record_in_another_runs_folder_is_refused_by_tables(trained_ori, tmp_path, capsys) -> None:
    """A record whose fields name another run than its folder (copied by hand) is reported, never
    read as that other run."""
    runs = tmp_path / "runs"
    wrong = runs / "sim-av2" / "ori" / "aaaaaaaaaaaa-s0"
    shutil.copytree(trained_ori.parent, wrong)
    assert main(["tables", "--kind", "compare", "--runs-dir", str(runs)]) == 2
    _one_line_error(capsys, "record.json", "not of this folder")


def test_checkpoint_of_another_seed(trained_ori, tmp_path, capsys) -> None:
    state = torch.load(trained_ori.parent / "model.pt", weights_only=True)
    state["seed"] = 5
    record = _run_folder_with(trained_ori, tmp_path, state=state)
    assert main(["eval", "--record", str(record), "--cache-dir", str(tmp_path)]) == 2
    _one_line_error(capsys, "model.pt", "seed 5, not of this run")
