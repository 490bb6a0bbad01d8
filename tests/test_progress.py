"""Progress on stderr (``lengthbench.core.progress``): the cadence and content of the lines written when
stderr is not a terminal (a fake clock), the watchdog that keeps a silent phase saying it is alive, bars on
a terminal, nothing on stdout — in the module and through the trainer, evaluation and cache preparation —
and the natural order of loss names in the logs."""

from __future__ import annotations

import io
import re
import time

import pytest
import torch
from fake_samples import FakeSamples
from torch import nn

import lengthbench.core.progress as progress_module
from lengthbench.core.presets import PRESETS
from lengthbench.core.progress import Progress, duration
from lengthbench.engine.step_log import StepLog, natural_key
from lengthbench.engine.trainer import EpochTrainer
from lengthbench.engine.trainer_protocol import TrainTask


class FakeClock:
    def __init__(self) -> None:
        self.now = 1000.0

    def __call__(self) -> float:
        return self.now


def _lines(stream: io.StringIO) -> list[str]:
    return [line for line in stream.getvalue().splitlines() if line]


def test_lines_come_at_most_every_30_s_and_say_what_runs() -> None:
    clock, stream = FakeClock(), io.StringIO()
    shown = Progress("train main", 300, detail="epoch 1/3", stream=stream, clock=clock, mode="lines",
                     watchdog=False)
    times = [clock.now]  # the start line
    for step in range(300):  # one step a second for five minutes
        clock.now += 1.0
        before = len(_lines(stream))
        shown.update(1, samples=16, loss=2.0 - step / 300)
        if len(_lines(stream)) > before:
            times.append(clock.now)
        if step == 99:
            shown.segment("epoch 2/3", total=100)
    shown.close()
    lines = _lines(stream)
    assert lines[0] == "[train main] epoch 1/3: 300 steps"
    gaps = [b - a for a, b in zip(times, times[1:])]
    assert gaps and all(30.0 <= gap <= 60.0 for gap in gaps), gaps
    assert len(lines) == len(times) + 1  # and the end line
    assert lines[-1] == "[train main] epoch 2/3: done, 300/300 steps in 5m00s"
    first = lines[1]
    assert re.fullmatch(r"\[train main\] epoch 1/3, step 30/300 \(10%\), loss 1\.95\d+, 16\.0 samples/s, "
                        r"4m30s left", first), first
    assert any(line.startswith("[train main] epoch 2/3, step ") for line in lines)


def test_the_rate_and_time_left_forget_a_pause_after_five_minutes() -> None:
    """A process stopped for an hour (SIGSTOP, a suspended laptop: not even the watchdog runs) shows
    the pause in samples/s and the time left only until the window has moved past it."""
    clock, stream = FakeClock(), io.StringIO()
    shown = Progress("train main", 2000, stream=stream, clock=clock, mode="lines", watchdog=False)

    def run(steps: int) -> str:
        for _ in range(steps):  # one step of 16 samples a second
            clock.now += 1.0
            shown.update(1, samples=16)
        return _lines(stream)[-1]

    assert run(600).endswith("16.0 samples/s, 23m20s left")
    clock.now += 3600.0  # stopped
    just_after = run(30)
    rate = float(re.search(r"([\d.]+) samples/s", just_after).group(1))
    assert rate < 8.0, just_after  # the pause is in the window
    later = re.fullmatch(r"\[train main\] step (\d+)/2000 \(\d+%\), 16\.0 samples/s, (.+) left", run(360))
    assert later, "five minutes later the pause is out of the window"
    assert later.group(2) == duration(2000 - int(later.group(1)))  # one step a second again
    shown.close()


def test_a_silent_phase_still_says_it_is_alive_at_least_every_minute() -> None:
    clock, stream = FakeClock(), io.StringIO()
    shown = Progress("eval val", 10, unit="batch", stream=stream, clock=clock, mode="lines", watchdog=False,
                     announce=False)
    clock.now += 59.0
    shown.poll()
    assert _lines(stream) == [], "not yet: a phase may be quiet for up to a minute"
    clock.now += 1.0
    shown.poll()
    assert _lines(stream) == ["[eval val] batch 0/10 (0%), 1m00s in, no batch finished yet"]
    clock.now += 30.0
    shown.poll()
    assert len(_lines(stream)) == 1
    clock.now += 30.0
    shown.poll()
    assert len(_lines(stream)) == 2
    clock.now += 5.0
    shown.update(1, samples=4)  # within 30 s of the last line: no line
    assert len(_lines(stream)) == 2
    shown.close()
    assert _lines(stream)[-1] == "[eval val]: done, 1/10 batches in 2m05s"


def test_the_watchdog_thread_writes_while_a_step_hangs() -> None:
    clock, stream = FakeClock(), io.StringIO()
    with Progress("prepare sim-av2/train", 4, unit="scene", stream=stream, clock=clock, mode="lines",
                  max_silence=2.0, announce=False):
        clock.now += 3.0  # the step hangs; the thread polls every 0.5 s of real time
        deadline = time.monotonic() + 10
        while not _lines(stream) and time.monotonic() < deadline:
            time.sleep(0.05)
    assert _lines(stream)[0].startswith("[prepare sim-av2/train] scene 0/4 (0%)")


def test_a_short_unannounced_phase_says_nothing_and_off_is_silent() -> None:
    stream = io.StringIO()
    with Progress("val curve main", 3, stream=stream, mode="lines", announce=False, watchdog=False) as shown:
        for _ in range(3):
            shown.update(1)
    with Progress("eval", 3, stream=stream, mode="off") as shown:
        shown.update(3)
    with Progress("eval", 3, stream=stream, mode="lines", enabled=False) as shown:  # rank 1
        shown.update(3)
    assert stream.getvalue() == ""


def test_nothing_goes_to_stdout_in_either_mode(capsys, monkeypatch) -> None:
    for mode in ("lines", "bar"):
        with Progress("train main", 3, mode=mode, watchdog=False) as shown:
            for _ in range(3):
                shown.update(1, loss=0.5)
        progress_module.say("a message")
    captured = capsys.readouterr()
    assert captured.out == ""
    assert "[train main]: 3 steps" in captured.err and "a message" in captured.err
    monkeypatch.setenv("LENGTHBENCH_PROGRESS", "off")
    with Progress("train main", 3, watchdog=False) as shown:
        shown.update(3)
    assert capsys.readouterr().err == ""


def test_a_terminal_gets_a_bar_and_a_pipe_gets_lines(monkeypatch) -> None:
    class Terminal(io.StringIO):
        def isatty(self) -> bool:
            return True

    monkeypatch.delenv("LENGTHBENCH_PROGRESS", raising=False)
    assert Progress("x", 1, stream=Terminal(), watchdog=False).mode == "bar"
    assert Progress("x", 1, stream=io.StringIO(), watchdog=False).mode == "lines"
    assert Progress("x", 1, stream=Terminal(), watchdog=False, bar=False).mode == "off"  # the caller's own bar
    monkeypatch.setenv("LENGTHBENCH_PROGRESS", "lines")
    assert Progress("x", 1, stream=Terminal(), watchdog=False).mode == "lines"


def test_durations() -> None:
    assert [duration(s) for s in (0, 45.4, 65, 3599, 7620)] == ["0s", "45s", "1m05s", "59m59s", "2h07m"]


# ------------------------------------------------------------------------------ through the engine
class Toy(nn.Module):
    def __init__(self) -> None:
        super().__init__()
        self.net = nn.Linear(4, 2)

    def loss(self, batch, epoch, step):
        hist = batch["agent_hist_pos"][:, 0, -2:].reshape(-1, 4)
        error = nn.functional.smooth_l1_loss(self.net(hist), batch["agent_fut_pos"][:, 0, -1])
        return {"total": error, "pred_L20": error, "pred_L5": error, "pred_L15": error, "pred_L10": error}


def test_the_trainer_reports_steps_loss_and_rate_on_stderr(tmp_path, capsys, monkeypatch, one_thread) -> None:
    monkeypatch.setattr(progress_module, "INTERVAL_S", 0.0)  # a line after every step
    monkeypatch.setenv("LENGTHBENCH_PROGRESS", "lines")
    preset = PRESETS["smoke"].with_overrides({"epochs": "2", "batch_size": "4", "warmup_epochs": "1"})
    trainer = EpochTrainer(preset, tmp_path, torch.device("cpu"), seed=1, protocol_name="av2",
                           identity={"method": "toy"})
    model = Toy()
    trainer.fit(TrainTask(modules={"toy": model}, loss=model.loss), FakeSamples(8), stage="main", epochs=2)
    captured = capsys.readouterr()
    assert captured.out == "", "progress and messages never go to stdout"
    err = captured.err.splitlines()
    assert "[train main] epoch 1/2: 4 steps" in err
    assert any(re.match(r"\[train main\] epoch 2/2, step 3/4 \(75%\), loss \d+\.\d{4}, [\d.]+ samples/s, "
                        r"\d+s left$", line) for line in err), err
    epoch_lines = [line for line in err if line.startswith("[main] epoch")]
    assert len(epoch_lines) == 2
    assert re.search(r"total=\S+ pred_L5=\S+ pred_L10=\S+ pred_L15=\S+ pred_L20=\S+ \(updates", epoch_lines[0])
    header = (tmp_path / "logs" / "main.csv").read_text().splitlines()[0]
    assert header == "epoch,step,lr,updates,pred_L5,pred_L10,pred_L15,pred_L20,total"


def test_run_method_prepares_and_evaluates_with_progress_and_a_quiet_stdout(tmp_path, capsys, monkeypatch) -> None:
    """A run that trains nothing (cv): the cache preparation and the evaluation report progress lines on
    stderr; the runner's messages go there too, never to stdout."""
    from lengthbench.core.config import RunConfig
    from lengthbench.engine.runner import run_method

    monkeypatch.setattr(progress_module, "INTERVAL_S", 0.0)
    monkeypatch.setenv("LENGTHBENCH_PROGRESS", "lines")
    spec = RunConfig(method="cv", dataset="sim-av2", preset="smoke",
                     preset_overrides={"val_size": 4, "eval_batch_size": 2}, lengths=(10, 50),
                     runs_dir=str(tmp_path / "runs"), cache_dir=str(tmp_path / "cache"), device="cpu")
    run_method(spec)
    captured = capsys.readouterr()
    assert captured.out == ""
    err = captured.err
    assert "[prepare sim-av2/val]: 4 scenes" in err and "[prepare sim-av2/val]: done, 4/4 scenes" in err
    assert "[eval val] at 2 lengths (10..50): 2 batches" in err
    assert "[eval val] at 2 lengths (10..50), batch 1/2 (50%)" in err and "wrote " in err


def test_natural_order_of_names() -> None:
    names = ["pred_L20", "total", "pred_L5", "pred_L15", "pred_L10"]
    assert sorted(names, key=natural_key) == ["pred_L5", "pred_L10", "pred_L15", "pred_L20", "total"]


def test_a_resumed_step_log_keeps_its_columns(tmp_path) -> None:
    """Rows append by the header's names, whatever order a later row's values come in."""
    log = StepLog(tmp_path)
    log.append("main", {"epoch": 0, "step": 1, "lr": 0.1, "updates": 1, "b": 2.0, "a10": 1.0, "a2": 3.0})
    again = StepLog(tmp_path)  # a resumed run: a new writer on the old file
    again.append("main", {"epoch": 0, "step": 2, "lr": 0.1, "updates": 2, "a2": 30.0, "b": 20.0, "a10": 10.0})
    rows = again.rows("main")
    assert list(rows[0]) == ["epoch", "step", "lr", "updates", "a2", "a10", "b"]
    assert (rows[1]["a2"], rows[1]["a10"], rows[1]["b"]) == ("30.0", "10.0", "20.0")


@pytest.mark.parametrize("mode", ["lines", "bar"])
def test_efficiency_timing_reports_rounds(mode, capsys, monkeypatch) -> None:
    from lengthbench.reporting.efficiency.latency import time_interleaved

    monkeypatch.setattr(progress_module, "INTERVAL_S", 0.0)
    monkeypatch.setenv("LENGTHBENCH_PROGRESS", mode)
    times = time_interleaved([lambda: None, lambda: None], repeats=3, device=torch.device("cpu"), warmup=1,
                             progress="efficiency timing")
    assert [len(t) for t in times] == [3, 3]
    captured = capsys.readouterr()
    assert captured.out == "" and "efficiency timing" in captured.err
    if mode == "lines":
        assert "[efficiency timing] 2 cases, 1 warm-up + 3 timed rounds, round 4/4 (100%)" in captured.err


def test_checking_an_existing_cache_reports_when_slow(tmp_path, capsys, monkeypatch) -> None:
    from lengthbench.data.cache import prepare_split

    monkeypatch.setenv("LENGTHBENCH_PROGRESS", "lines")
    prepare_split("sim-av2", "val", cache_dir=tmp_path, size=4)
    capsys.readouterr()
    prepare_split("sim-av2", "val", cache_dir=tmp_path, size=4)  # reused: every shard read and checked
    assert "[verify" not in capsys.readouterr().err, "a quick check says nothing"
    monkeypatch.setattr(progress_module, "INTERVAL_S", 0.0)  # as if each shard took long
    prepare_split("sim-av2", "val", cache_dir=tmp_path, size=4)
    captured = capsys.readouterr()
    assert "[verify sim-av2/val] shard 1/1 (100%), " in captured.err and captured.out == ""


def test_a_phase_ended_by_an_error_says_stopped_not_done() -> None:
    clock, stream = FakeClock(), io.StringIO()
    with pytest.raises(KeyboardInterrupt):
        with Progress("train main", 10, stream=stream, clock=clock, mode="lines", watchdog=False) as shown:
            clock.now += 90.0
            shown.update(3)
            raise KeyboardInterrupt
    assert _lines(stream)[-1] == "[train main]: stopped at 3/10 steps after 1m30s"


def test_an_unknown_progress_mode_is_named_once_and_falls_back_to_auto(monkeypatch, capsys) -> None:
    import io

    from lengthbench.core import progress

    monkeypatch.setenv("LENGTHBENCH_PROGRESS", "nosuch")
    monkeypatch.setitem(progress._settings, "warned", False)
    monkeypatch.setitem(progress._settings, "mode", None)
    assert progress._mode(io.StringIO(), None, True, True) == "lines" == progress._mode(io.StringIO(), None, True, True)
    assert capsys.readouterr().err.count("warning: LENGTHBENCH_PROGRESS=nosuch") == 1
