"""Resume by default: a rerun of a stopped run (same config hash and seed, checkpoints but no record)
continues from its last checkpoint without ``--resume``, finished stages loaded, every update counted
once; ``--restart`` deletes the old training state (logged) and trains anew; ``--resume`` is still
accepted; an interrupt says how to continue. Also: every file a run writes has the umask's mode."""

from __future__ import annotations

import csv
import os
import re
import stat
import subprocess
from pathlib import Path

import pytest

from lengthbench.cli import main
from lengthbench.core.config import RunConfig
from lengthbench.engine.records import ResultStore
from lengthbench.engine.runner import run_method
from tests.helpers_kill import killed_ori_run

# 8 training scenes in batches of 4 → 2 steps per epoch, 2 epochs → 4 updates per stage; a checkpoint
# after every step. IT on two lengths: two stages (len10, then len50).
TINY = {"backbone_size": "tiny", "train_size": 8, "val_size": 4, "batch_size": 4, "eval_batch_size": 4,
        "epochs": 2, "warmup_epochs": 1, "checkpoint_every_steps": 1}
CLI_TINY = [a for key, value in TINY.items() for a in ("--set", f"preset.{key}={value}")]


@pytest.fixture(scope="module")
def cache(tmp_path_factory) -> Path:
    return tmp_path_factory.mktemp("cache")


def _spec(runs: Path, cache: Path, method: str = "it", train_lengths=(10, 50)) -> RunConfig:
    return RunConfig(method=method, dataset="sim-av2", preset="smoke", preset_overrides=dict(TINY),
                     train_lengths=train_lengths, lengths=(10, 50), runs_dir=str(runs), cache_dir=str(cache),
                     device="cpu")


def _cli(runs: Path, cache: Path, *flags: str) -> list[str]:
    return ["run", "--method", "it", "--dataset", "sim-av2", "--preset", "smoke", *CLI_TINY, "--train-lengths",
            "10,50", "--lengths", "10,50", "--device", "cpu", "--runs-dir", str(runs), "--cache-dir", str(cache),
            *flags]


@pytest.fixture(scope="module")
def uninterrupted(tiny_demo, cache, tmp_path_factory):
    return run_method(_spec(tmp_path_factory.mktemp("full"), cache), log=lambda line: None)


class _Stopped(Exception):
    pass


def _stop_in(spec: RunConfig, stage: str, step: int, monkeypatch) -> Path:
    """Run ``spec`` and stop it after ``step`` steps of ``stage`` (checkpointed one step before); its folder."""
    import lengthbench.engine.trainer as trainer_module

    append = trainer_module.StepLog.append

    def stops(self, name, row):
        append(self, name, row)
        if name == stage and row["step"] == step:
            raise _Stopped

    with monkeypatch.context() as patch:
        patch.setattr(trainer_module.StepLog, "append", stops)
        with pytest.raises(_Stopped):
            run_method(spec, log=lambda line: None)
    (folder,) = Path(spec.runs_dir).glob("sim-av2/it/*")
    assert not (folder / "record.json").exists() and (folder / "checkpoints" / stage / "latest.pt").exists()
    return folder


def _counts(record):
    return {name: [(s["stage"], s["updates"], s["batches"], s["samples"]) for s in model["stages"]]
            for name, model in record.training["models"].items()}


def _loaded(record) -> dict[str, bool]:
    return {s["stage"]: s["loaded"] for model in record.training["models"].values() for s in model["stages"]}


def _segments(record) -> dict[str, list[dict]]:
    return {s["stage"]: s["segments"] for model in record.training["models"].values() for s in model["stages"]}


def _logged_steps(folder: Path, stage: str) -> list[int]:
    with (folder / "logs" / f"{stage}.csv").open(newline="") as handle:
        return [int(row["step"]) for row in csv.DictReader(handle)]


def test_a_rerun_without_flags_continues_a_stopped_run(uninterrupted, cache, tmp_path, monkeypatch) -> None:
    spec = _spec(tmp_path / "runs", cache)
    assert spec.resume, "resuming is the default"
    folder = _stop_in(spec, "len50", step=3, monkeypatch=monkeypatch)
    said: list[str] = []
    record = run_method(spec, log=said.append)  # the same call again: no flag
    assert record.metrics == uninterrupted.metrics
    assert _counts(record) == _counts(uninterrupted), "every update counted once"
    assert _loaded(record) == {"len10": True, "len50": False}, "the finished stage is loaded, not retrained"
    assert any(line.startswith("[len10] already trained") for line in said)
    assert any(line.startswith("[len50] resuming from") and "--restart starts over" in line for line in said)
    assert _logged_steps(folder, "len10") == [1, 2, 3, 4] and _logged_steps(folder, "len50") == [1, 2, 3, 4]
    segments = _segments(record)
    assert [len(segments["len10"]), len(segments["len50"])] == [1, 2], "one segment per process that trained"
    first, second = segments["len50"]
    assert first["from_update"] == 0 and 0 < first["to_update"] == second["from_update"] < second["to_update"] == 4
    assert all(isinstance(s["git_revision"], str) and s["git_revision"] for s in (first, second))
    assert {name: len(v) for name, v in _segments(uninterrupted).items()} == {"len10": 1, "len50": 1}


def test_restart_deletes_the_old_state_and_trains_anew(uninterrupted, cache, tmp_path, monkeypatch,
                                                       capsys) -> None:
    runs = tmp_path / "runs"
    folder = _stop_in(_spec(runs, cache), "len50", step=3, monkeypatch=monkeypatch)
    capsys.readouterr()
    assert main(_cli(runs, cache, "--restart")) == 0
    err = capsys.readouterr().err
    assert f"--restart: deleted the unfinished run's checkpoints, logs in {folder}; training from scratch" in err
    assert "resuming" not in err and "already trained" not in err
    (record,) = ResultStore(runs).find(method="it")
    assert record.location.parent == folder, "the CLI's run is the stopped one (same config hash)"
    assert _loaded(record) == {"len10": False, "len50": False}, "both stages trained again"
    assert record.metrics == uninterrupted.metrics and _counts(record) == _counts(uninterrupted)
    assert _logged_steps(folder, "len10") == [1, 2, 3, 4] and _logged_steps(folder, "len50") == [1, 2, 3, 4]
    # complete now: --restart and --resume reuse it (nothing to restart), and the two flags exclude each other
    assert main(_cli(runs, cache, "--restart")) == 0
    assert "nothing to restart" in capsys.readouterr().err
    assert main(_cli(runs, cache, "--resume")) == 0
    assert "reusing" in capsys.readouterr().err
    with pytest.raises(SystemExit) as exit_:
        main(_cli(runs, cache, "--resume", "--restart"))
    assert exit_.value.code == 2 and "not allowed with argument" in capsys.readouterr().err


def test_an_interrupt_says_to_rerun_the_same_command(monkeypatch, tmp_path, capsys) -> None:
    import lengthbench.engine.runner as runner_module

    def interrupted(spec, log=None):
        raise KeyboardInterrupt

    monkeypatch.setattr(runner_module, "run_method", interrupted)
    argv = ["run", "--method", "ori", "--dataset", "sim-av2", "--runs-dir", str(tmp_path)]
    assert main(argv) == 130
    err = capsys.readouterr().err
    assert "rerun the same command to continue from the last checkpoint (--restart starts over)" in err
    assert "--resume" not in err


def test_compare_on_slurm_refuses_restart(tmp_path, capsys) -> None:
    argv = ["compare", "--methods", "ori", "--launcher", "local", "--restart", "--runs-dir", str(tmp_path)]
    assert main(argv) == 2
    assert "jobs always resume" in capsys.readouterr().err


def test_a_killed_process_continues_on_a_plain_rerun(tmp_path) -> None:
    """``kill -9`` inside the second epoch, then the same command without flags: it resumes, and the
    record counts the stage's U updates exactly once."""
    argv, env = killed_ori_run(tmp_path, LENGTHBENCH_PROGRESS="lines")
    done = subprocess.run(argv, capture_output=True, text=True, timeout=300, env=env)
    assert done.returncode == 0, done.stderr[-2000:]
    assert "[main] resuming from" in done.stderr and "resuming" not in done.stdout
    assert re.search(r"^\[train main\] epoch [23]/3: 12 steps, from \d+$", done.stderr, re.M), done.stderr[-2000:]
    (record,) = ResultStore(tmp_path / "runs").find(method="ori")
    model = record.training["models"]["backbone"]
    assert (model["updates"], model["samples"], model["stages"][0]["batches"]) == (12, 48, 12)


# ------------------------------------------------------------------------------ file modes
def test_every_written_file_has_the_umask_mode(tiny_demo, tmp_path) -> None:
    """record.json, the model, checkpoints, logs, per-sample files, the cache, tables and figures: each
    with ``0o666 & ~umask`` (never the 0600 of a temporary file)."""
    from lengthbench.reporting.plots import write_plots
    from lengthbench.reporting.tables.kinds import make_tables

    old = os.umask(0o027)
    try:
        run_method(_spec(tmp_path / "runs", tmp_path / "cache", method="ori", train_lengths=None),
                   log=lambda line: None)
        store = ResultStore(tmp_path / "runs")
        make_tables(store, ["compare"], None, ("minADE_6",), "md", tmp_path / "tables", ["tables"],
                    log=lambda line: None)
        write_plots(store, "sim-av2", None, tmp_path / "plots", kinds=("length",))
    finally:
        os.umask(old)
    files = [p for p in tmp_path.rglob("*") if p.is_file()]
    names = {p.name for p in files}
    assert {"record.json", "model.pt", "per_sample.npz", "latest.pt", "final.pt", "main.csv", "compare.md",
            "README.md", "length_sim-av2.png"} <= names, names
    wrong = {str(p.relative_to(tmp_path)): oct(stat.S_IMODE(p.stat().st_mode)) for p in files
             if stat.S_IMODE(p.stat().st_mode) != 0o640}
    assert not wrong, f"files without the umask's mode 0o640: {wrong}"
