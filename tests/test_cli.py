"""The command line: help for every subcommand, `list`, and one-line user errors with exit 2."""

from __future__ import annotations

import subprocess
import sys

import pytest

from lengthbench.cli import main

SUBCOMMANDS = ["run", "eval", "compare", "efficiency", "tables", "doubling", "plot", "data", "list"]


@pytest.mark.parametrize("command", SUBCOMMANDS)
def test_every_subcommand_has_help(command: str, capsys) -> None:
    with pytest.raises(SystemExit) as info:
        main([command, "--help"])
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
