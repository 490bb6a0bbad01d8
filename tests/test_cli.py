"""The command line: help for every subcommand, `list`, and one-line user errors with exit 2."""

from __future__ import annotations

import argparse
import subprocess
import sys

import pytest

from lengthbench.cli import main
from lengthbench.cli.app import build_parser


def _command_paths(parser: argparse.ArgumentParser, prefix: tuple = ()) -> list:
    """Every (sub)command path the parser knows, nested ones (``data prepare``) included."""
    paths = []
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for name, child in action.choices.items():
                paths.append(prefix + (name,))
                paths.extend(_command_paths(child, prefix + (name,)))
    return paths


COMMAND_PATHS = _command_paths(build_parser())


def test_top_level_help_lists_every_subcommand(capsys) -> None:
    # argparse %-formats each subcommand's help line here only: a bare "95 %" crashed `lengthbench --help`
    with pytest.raises(SystemExit) as info:
        main(["--help"])
    assert info.value.code == 0
    out = capsys.readouterr().out
    assert all(path[0] in out for path in COMMAND_PATHS)


@pytest.mark.parametrize("command", COMMAND_PATHS, ids=" ".join)
def test_every_subcommand_has_help(command: tuple, capsys) -> None:
    with pytest.raises(SystemExit) as info:
        main([*command, "--help"])
    assert info.value.code == 0
    assert "usage: lengthbench" in capsys.readouterr().out


def test_list_prints_methods_backbones_datasets(capsys) -> None:
    assert main(["list"]) == 0
    out = capsys.readouterr().out
    assert out.startswith("methods: ") and "cv" in out and "ori" in out
    assert "\nbackbones: " in out and "\ndatasets: " in out


@pytest.mark.parametrize(
    "argv, message",
    [(["run", "--method", "nosuch", "--dataset", "sim-av2"], "unknown method 'nosuch'"),
     (["run", "--method", "cv", "--dataset", "nowhere"], "unknown dataset 'nowhere'"),
     (["run", "--method", "ori", "--dataset", "sim-av2", "--preset", "huge"], "unknown preset 'huge'"),
     (["run", "--method", "cv", "--dataset", "sim-av2", "--set", "speed=3"], "has no option 'speed'"),
     (["run", "--method", "cv", "--dataset", "sim-av2", "--set", "novalue"], "key=value")],
    ids=["unknown-method", "unknown-dataset", "unknown-preset", "unknown-set-key", "malformed-set"],
)
def test_user_errors_are_one_line_exit_2(argv, message, capsys) -> None:
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: ") and message in err
    assert err.count("\n") == 1 and "Traceback" not in err


def test_console_script_exit_status_and_no_traceback() -> None:
    proc = subprocess.run([sys.executable, "-m", "lengthbench.cli", "run", "--method", "nosuch", "--dataset",
                           "sim-av2"],
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2
    assert "Traceback" not in proc.stderr and proc.stderr.startswith("error: unknown method 'nosuch'")
    assert "known methods: " in proc.stderr and "cv" in proc.stderr


def _cv_store(root) -> str:
    from lengthbench.engine.records import ResultStore, RunRecord

    protocol = {"name": "av2", "hz": 10, "step": 10, "t_obs": 50, "t_fut": 60, "lengths": [10, 20, 30, 40, 50]}
    ResultStore(root).save(RunRecord(method="cv", dataset="sim-av2", protocol=protocol,
                                     config={"method": "cv", "dataset": "sim-av2"}, seed=0,
                                     metrics={n: {"minFDE_6": 5.0, "count": 10.0} for n in protocol["lengths"]}))
    return str(root)


@pytest.mark.parametrize("extra, message", [
    (["--runs-dir", "{empty}"], "no run records under"),
    (["--runs-dir", "{missing}"], "(no such folder)"),
    (["--runs-dir", "{store}", "--dataset", "nosuch"], "unknown dataset 'nosuch'"),
    (["--runs-dir", "{store}", "--metric", "nosuch"], "--metric nosuch: unknown metric"),
    (["--runs-dir", "{store}", "--metric", "minFDE_6,minADE_6"], "about one metric"),
    (["--runs-dir", "{store}", "--preset", "nosuch"], "no run records of preset nosuch"),
], ids=["empty-root", "missing-root", "unknown-dataset", "unknown-metric", "two-metrics", "unmatched-preset"])
def test_claims_refuses_what_it_cannot_check(tmp_path, capsys, extra, message) -> None:
    # claims used to print an empty table and exit 0 for all of these
    (tmp_path / "empty").mkdir()
    paths = {"empty": tmp_path / "empty", "missing": tmp_path / "missing", "store": _cv_store(tmp_path / "store")}
    assert main(["claims", *[a.format(**paths) for a in extra]]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: ") and message in err and err.count("\n") == 1


def test_claims_caption_names_the_runs_root_it_read(tmp_path, capsys, monkeypatch) -> None:
    monkeypatch.setenv("LENGTHBENCH_RUNS", _cv_store(tmp_path / "store"))
    assert main(["claims"]) == 0
    assert f"records in {tmp_path / 'store'}" in capsys.readouterr().out  # was "records in None"


def test_a_path_that_cannot_be_written_is_a_one_line_error(tmp_path, capsys) -> None:
    store = _cv_store(tmp_path / "store")
    blocker = tmp_path / "a-file"
    blocker.write_text("x")
    assert main(["claims", "--runs-dir", store, "--out", str(blocker)]) == 2  # a file where the folder should be
    err = capsys.readouterr().err
    assert err.startswith(f"error: {blocker}: ") and err.count("\n") == 1 and "Traceback" not in err
    (tmp_path / "out" / "claims.md").mkdir(parents=True)  # a folder where the file should be: named, not the temp file
    assert main(["claims", "--runs-dir", store, "--out", str(tmp_path / "out")]) == 2
    assert capsys.readouterr().err.startswith(f"error: {tmp_path / 'out' / 'claims.md'}: Is a directory")


def test_no_records_names_a_command_that_writes_where_it_reads(tmp_path, capsys) -> None:
    assert main(["claims", "--runs-dir", str(tmp_path / "none"), "--preset", "bench", "--dataset", "sim-av1"]) == 2
    err = capsys.readouterr().err
    assert ("`lengthbench compare --methods ori,it,tapd --dataset sim-av1 --preset bench "
            f"--runs-dir {tmp_path / 'none'}` (or `lengthbench run`) writes them") in err
    assert main(["tables", "--runs-dir", str(tmp_path), "--format", "md,csv"]) == 2
    assert "several formats need --out" in capsys.readouterr().err


@pytest.mark.parametrize("argv, message", [
    (["run", "--method", "ori", "--dataset", "sim-av2", "--preset", "smoke", "--set", "preset.lr=-1"],
     "lr must be positive"),
    (["run", "--method", "ori", "--dataset", "sim-av2", "--preset", "smoke", "--set", "preset.val_size=0"],
     "val_size must be at least 1 scene"),
    (["run", "--method", "ori", "--dataset", "sim-av2", "--preset", "smoke", "--set", "preset.lr=5e-6"],
     "a smaller lr needs a smaller preset.min_lr too"),
    (["run", "--method", "ori", "--dataset", "sim-av2", "--preset", "smoke", "--set", "preset.weight_decay=nan"],
     "weight_decay and grad_clip must be 0 or more"),
    (["run", "--method", "cv", "--dataset", "sim-av2", "--set", "window_steps=0"], "window_steps must be at least 1"),
    (["tables", "--dataset", "nosuch", "--runs-dir", "{tmp}"], "unknown dataset 'nosuch'"),
    (["plot", "--dataset", "nosuch", "--runs-dir", "{tmp}", "--out", "{tmp}/plots"], "unknown dataset 'nosuch'"),
    (["data", "sim", "--out", "{tmp}/sim", "--count", "1", "--split", "a/../../x"], "not a path"),
    (["doubling", "--dataset", "sim-av2", "--base", "a", "--doubled", "b", "--metric", "nosuch", "--runs-dir", "{tmp}"],
     "--metric nosuch: unknown metric"),
], ids=["negative-lr", "zero-val-size", "lr-below-min-lr", "nan-weight-decay", "cv-window-0", "tables-unknown-dataset",
        "plot-unknown-dataset", "sim-split-path", "doubling-unknown-metric"])
def test_values_that_would_run_wrongly_are_refused(tmp_path, capsys, argv, message) -> None:
    # each of these used to run (nonsense numbers, a training with a negative learning rate, files written
    # outside --out) or to exit 0
    assert main([a.format(tmp=tmp_path) for a in argv]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: ") and message in err and err.count("\n") == 1
    assert not (tmp_path / "x").exists()  # where --split a/../../x under {tmp}/sim would land

