"""Progress of long phases, on stderr: a tqdm bar on a terminal, else a line at least every minute.

One ``Progress`` per phase (a training stage, an evaluation, a cache preparation, efficiency
timing). On a terminal it draws a tqdm bar (gone when the phase ends). Elsewhere (a log file, a
Slurm job, a pipe) it writes one line when the phase starts (``announce``), then after an update
when ``interval`` (30 s) has passed since the last line, and from a background watchdog whenever
``max_silence`` (60 s) has passed without one, so a step that takes minutes still shows that its
phase is alive; and one line at the end of a phase that took ``interval`` or more (a quick phase
leaves its start line only)::

    [train main] epoch 2/5, step 130/310 (42%), loss 1.2345, 37.2 samples/s, 1m23s left

The numbers after the counts are the means of the values passed to ``update`` since the last line;
samples/s and the time left are over this phase's recent steps: since the newest line at least
``RATE_WINDOW_S`` (5 min) old, or since the phase started (a resumed phase counts from where it
started), so a pause or a change of load stops showing in them after about five minutes. Nothing
goes to stdout, where tables and records print; ``say`` writes a message line to stderr without
breaking a bar.

``LENGTHBENCH_PROGRESS`` (``auto``, ``bar``, ``lines``, ``off``) overrides the choice;
``configure(mode=..., prefix=...)`` does the same for this process (a sweep's worker: lines, tagged).
"""

from __future__ import annotations

import collections
import math
import os
import sys
import threading
import time
from typing import Any, Callable, Final, Iterable, Iterator, Optional, TextIO

__all__ = ["Progress", "say", "configure", "duration", "INTERVAL_S", "MAX_SILENCE_S", "RATE_WINDOW_S", "MODES"]

INTERVAL_S: Final = 30.0  # lines at most this often after updates
MAX_SILENCE_S: Final = 60.0  # and at least this often while a phase runs (the watchdog)
RATE_WINDOW_S: Final = 300.0  # samples/s and the time left: over at least the last five minutes
MODES: Final = ("auto", "bar", "lines", "off")
_settings: dict[str, Any] = {"mode": None, "prefix": ""}


def configure(mode: Optional[str] = None, prefix: Optional[str] = None) -> None:
    """This process's progress mode (one of ``MODES``; None: ``$LENGTHBENCH_PROGRESS``, else auto)
    and a ``prefix`` for every line (e.g. ``[3/6 ori s1] ``)."""
    if mode is not None and mode not in MODES:
        raise ValueError(f"progress mode {mode!r}: choose one of {', '.join(MODES)}")
    _settings["mode"] = mode
    if prefix is not None:
        _settings["prefix"] = prefix


def say(message: str) -> None:
    """``message`` as a line on stderr, above any progress bar."""
    from tqdm import tqdm

    tqdm.write(f"{_settings['prefix']}{message}", file=sys.stderr)
    sys.stderr.flush()


def duration(seconds: float) -> str:
    """``45s``, ``3m05s``, ``2h07m``."""
    seconds = max(0, int(round(seconds)))
    if seconds < 60:
        return f"{seconds}s"
    if seconds < 3600:
        return f"{seconds // 60}m{seconds % 60:02d}s"
    return f"{seconds // 3600}h{seconds % 3600 // 60:02d}m"


def duration_words(seconds: Optional[float]) -> str:
    """A duration for tables and listings, at the precision a reader compares rows by: ``45 s`` /
    ``12 min`` / ``2.7 h`` (``-`` for an unknown one). ``duration`` is the clock-style form of
    progress lines."""
    if seconds is None:
        return "-"
    if seconds < 90:
        return f"{seconds:.0f} s"
    return f"{seconds / 60:.0f} min" if seconds < 90 * 60 else f"{seconds / 3600:.1f} h"


def _plural(unit: str, count: int = 2) -> str:
    if count == 1:
        return unit
    return unit + ("es" if unit.endswith(("s", "x", "ch", "sh")) else "s")


def _mode(stream: TextIO, requested: Optional[str], enabled: bool, bar: bool) -> str:
    if not enabled:
        return "off"
    from_env = not (requested or _settings["mode"])
    mode = requested or _settings["mode"] or os.environ.get("LENGTHBENCH_PROGRESS", "auto").strip().lower() or "auto"
    if mode not in MODES:
        if from_env and not _settings.get("warned"):  # once per process: a typo in the variable should not pass unseen
            _settings["warned"] = True
            print(f"warning: LENGTHBENCH_PROGRESS={mode}: not one of {', '.join(MODES)}; using auto", file=sys.stderr)
        mode = "auto"
    if mode == "auto":
        isatty = getattr(stream, "isatty", None)
        mode = "bar" if isatty is not None and isatty() else "lines"
    return "off" if mode == "bar" and not bar else mode


class Progress:
    """The progress of one phase (see the module docstring).

    Args:
        phase: what runs, e.g. ``train main`` or ``eval val``.
        total: the phase's steps (0 or less: unknown).
        unit: what a step is (``step``, ``batch``, ``scene``).
        detail: shown after the phase (``epoch 2/5``); ``segment`` changes it.
        initial: steps already done (a resumed stage).
        enabled: False: nothing at all (ranks other than 0).
        bar: False: no bar on a terminal (the caller draws its own), lines elsewhere.
        announce: a line when the phase starts (else the first one after ``interval``).
        stream: where to write (default stderr); ``clock``: seconds, monotonic (tests pass a fake).
        mode: force ``bar``, ``lines`` or ``off`` (default: ``configure``, ``$LENGTHBENCH_PROGRESS``,
            else a bar on a terminal and lines elsewhere).
        watchdog: run the background thread that keeps a silent phase saying it is alive
            (tests call ``poll`` themselves).
        interval, max_silence: the cadence of lines (default ``INTERVAL_S``, ``MAX_SILENCE_S``).
    """

    def __init__(self, phase: str, total: int, *, unit: str = "step", detail: str = "", initial: int = 0,
                 enabled: bool = True, bar: bool = True, announce: bool = True, stream: Optional[TextIO] = None,
                 clock: Callable[[], float] = time.monotonic, mode: Optional[str] = None, watchdog: bool = True,
                 interval: Optional[float] = None, max_silence: Optional[float] = None) -> None:
        self.phase, self.total, self.unit, self.detail = phase, int(total), unit, detail
        self.done = self.initial = int(initial)
        self.samples = 0
        self.stream = stream if stream is not None else sys.stderr
        self.clock = clock
        self.interval = INTERVAL_S if interval is None else float(interval)
        self.max_silence = MAX_SILENCE_S if max_silence is None else float(max_silence)
        self.mode = _mode(self.stream, mode, enabled, bar)
        self.started = self.last_line = clock()
        # (time, steps done, samples) at the phase's start and at each line: the rate's base
        self._marks: collections.deque = collections.deque([(self.started, self.done, 0)])
        self.lines = 0
        self._announced = False
        self._sums: dict[str, float] = {}
        self._counts: dict[str, int] = {}
        self._lock = threading.Lock()
        self._bar = None
        self._stop = threading.Event()
        self._thread: Optional[threading.Thread] = None
        if self.mode == "bar":
            self._open_bar(self.total, self.initial)
        elif self.mode == "lines":
            if announce:
                what = f"{self.total} {_plural(unit, self.total)}" if self.total > 0 else "started"
                self._write(f"{self._head()}: {what}" + (f", from {self.initial}" if self.initial else ""))
                self._announced = True
        if self.mode != "off" and watchdog:
            self._thread = threading.Thread(target=self._watch, name=f"progress {phase}", daemon=True)
            self._thread.start()

    # ------------------------------------------------------------------ use
    def update(self, n: int = 1, *, samples: int = 0, **values: float) -> None:
        """``n`` more steps (``samples`` samples in them); ``values`` (e.g. ``loss``) are averaged
        into the next line or the bar's postfix."""
        if self.mode == "off":
            return
        with self._lock:
            self.done += n
            self.samples += samples
            for key, value in values.items():
                value = float(value)
                if math.isfinite(value):
                    self._sums[key] = self._sums.get(key, 0.0) + value
                    self._counts[key] = self._counts.get(key, 0) + 1
            if self._bar is not None:
                self._bar.set_postfix_str(self._values_text(reset=False), refresh=False)
                self._bar.update(n)
            elif self.clock() - self.last_line >= self.interval:
                self._write(self._status())

    def segment(self, detail: str, total: Optional[int] = None, initial: int = 0) -> None:
        """A part of the phase (an epoch): ``detail`` names it; on a terminal a fresh bar of ``total``
        steps from ``initial``; in lines the phase's own counts go on (``total`` unused)."""
        with self._lock:
            self.detail = detail
            if self._bar is not None:
                self._sums, self._counts = {}, {}
                self._bar.close()
                self._open_bar(self.total if total is None else int(total), initial)

    def poll(self) -> None:
        """What the watchdog does every few seconds: a line when the phase has been silent for
        ``max_silence`` (lines), a redraw of the bar's clock (terminal)."""
        with self._lock:
            if self._bar is not None:
                self._bar.refresh()
            elif self.mode == "lines" and self.clock() - self.last_line >= self.max_silence:
                self._write(self._status())

    def close(self, stopped: bool = False) -> None:
        """End the phase: the bar goes; in lines, a last line when the phase said anything (``stopped``:
        it ended by an error or an interrupt, not done)."""
        self._stop.set()
        if self._thread is not None and self._thread is not threading.current_thread():
            self._thread.join(timeout=5)
            self._thread = None
        with self._lock:
            if self._bar is not None:
                self._bar.close()
                self._bar = None
            elif self.mode == "lines" and self._said_enough_for_an_end(stopped):
                took = duration(self.clock() - self.started)
                unit = _plural(self.unit, self.total if self.total > 0 else self.done)
                counts = f"{self.done}/{self.total} {unit}" if self.total > 0 else f"{self.done} {unit}"
                self._write(f"{self._head()}: {'stopped at' if stopped else 'done,'} {counts} "
                            f"{'after' if stopped else 'in'} {took}")
            self.mode = "off"

    def iterate(self, iterable: Iterable, samples: Callable[[Any], int] = lambda item: 0) -> Iterator:
        """Each item of ``iterable``, one step each (``samples(item)`` samples); closes at the end."""
        try:
            for item in iterable:
                yield item
                self.update(1, samples=samples(item))
        finally:
            self.close()

    def __enter__(self) -> "Progress":
        return self

    def __exit__(self, exc_type: object, *exc: object) -> None:
        self.close(stopped=exc_type is not None)

    # ------------------------------------------------------------------ internals
    def _said_enough_for_an_end(self, stopped: bool) -> bool:
        """An end line after a phase that reported its progress or took at least ``interval``, or
        that was stopped after saying anything; a quick phase's start line stands alone."""
        if stopped:
            return self.lines > 0
        return self.lines > int(self._announced) or self.clock() - self.started >= self.interval

    def _open_bar(self, total: int, initial: int) -> None:
        from tqdm import tqdm

        desc = " ".join(p for p in (self.phase, self.detail) if p)
        self._bar = tqdm(total=total if total > 0 else None, initial=initial, desc=desc, unit=self.unit,
                         leave=False, dynamic_ncols=True, file=self.stream)

    def _head(self) -> str:
        return f"[{self.phase}]" + (f" {self.detail}" if self.detail else "")

    def _values_text(self, reset: bool) -> str:
        parts = [f"{key} {self._sums[key] / self._counts[key]:.4f}" for key in self._sums]
        since, _, samples_then = self._rate_base()
        elapsed = self.clock() - since
        if self.samples > samples_then and elapsed > 0:
            parts.append(f"{(self.samples - samples_then) / elapsed:.1f} samples/s")
        if reset:
            self._sums, self._counts = {}, {}
        return ", ".join(parts)

    def _status(self) -> str:
        if self.total > 0:
            counts = f"{self.unit} {self.done}/{self.total} ({100 * self.done / self.total:.0f}%)"
        else:
            counts = f"{self.unit} {self.done}"
        parts = [f"{self._head()}{',' if self.detail else ''} {counts}"]
        values = self._values_text(reset=True)
        if values:
            parts.append(values)
        since, done_then, _ = self._rate_base()
        elapsed, steps = self.clock() - since, self.done - done_then
        if self.total > 0 and steps > 0 and elapsed > 0:
            parts.append(f"{duration((self.total - self.done) * elapsed / steps)} left")
        elif self.done - self.initial <= 0:
            parts.append(f"{duration(self.clock() - self.started)} in, no {self.unit} finished yet")
        self._marks.append((self.clock(), self.done, self.samples))
        return ", ".join(parts)

    def _rate_base(self) -> tuple[float, int, int]:
        """(time, steps, samples) the rate is measured from: the newest mark at least
        ``RATE_WINDOW_S`` old, else the phase's start."""
        now = self.clock()
        while len(self._marks) > 1 and now - self._marks[1][0] >= RATE_WINDOW_S:
            self._marks.popleft()
        return self._marks[0]

    def _write(self, line: str) -> None:
        self.stream.write(f"{_settings['prefix']}{line}\n")
        self.stream.flush()
        self.last_line = self.clock()
        self.lines += 1

    def _watch(self) -> None:
        wait = max(0.5, min(5.0, self.max_silence / 4))
        while not self._stop.wait(wait):
            try:
                self.poll()
            except Exception:  # a closed stream at exit: the watchdog must never raise into anything
                return
