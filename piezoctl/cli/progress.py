"""Progress of long commands on stderr: a rich bar on a terminal, log lines otherwise.

Every long command (``compare``'s runs and report, ``report``, ``tune``,
``identify``, ``calibrate``) takes a :class:`Progress` as its
``progress(done, total)`` callback.  On a terminal it draws a rich bar with
the elapsed time and an ETA; in a log (not a terminal) it prints a line at
the start, every ``every_s`` seconds and at the end, with the ETA from the
rate so far.  ``--quiet`` passes :func:`make_progress`'s ``None`` instead.
stdout is left to the command's results.
"""

from __future__ import annotations

import sys
import time
from collections.abc import Callable
from typing import Any

import typer


class Progress:
    """A ``progress(done, total)`` callback for one phase of a command.

    Parameters
    ----------
    label : str
        What is being done (``compare``, ``report``), the first word of each line.
    unit : str
        What is counted (``runs``, ``figures``, ``evaluations``).
    every_s : float
        Seconds between log lines when stderr is not a terminal.
    clock : callable
        Monotonic clock, s (tests pass a virtual one).
    terminal : bool, optional
        Draw a rich bar; default: whether stderr is a terminal.
    """

    def __init__(self, label: str, unit: str, every_s: float = 2.0, clock: Callable[[], float] = time.monotonic,
                 terminal: bool | None = None) -> None:
        self.label, self.unit, self.every_s, self.clock = label, unit, every_s, clock
        self.terminal = sys.stderr.isatty() if terminal is None else terminal
        self.bar: Any = None
        self.task: Any = None
        self.started = False
        self.t0 = self.last = clock()

    def __call__(self, done: int, total: int | None) -> None:
        now = self.clock()
        if done == 0 or not self.started:
            self._start(total, now)
            if done == 0:
                return
        if self.bar is not None:
            self.bar.update(self.task, completed=done, total=total)
        elif now - self.last >= self.every_s or done == total:
            self.last = now
            typer.echo(self.line(done, total, now), err=True)

    def line(self, done: int, total: int | None, now: float) -> str:
        """One log line: count, percentage, elapsed and ETA (from the rate so far)."""
        elapsed = now - self.t0
        if not total:
            return f"{self.label}: {done} {self.unit}, {elapsed:.1f} s elapsed"
        eta = elapsed / done * (total - done) if done else float("nan")
        return (f"{self.label}: {done}/{total} {self.unit} ({100 * done / total:.0f} %), {elapsed:.1f} s elapsed, "
                f"ETA {eta:.1f} s")

    def _start(self, total: int | None, now: float) -> None:
        self.stop()
        self.started = True
        self.t0 = self.last = now
        if self.terminal:
            from rich.console import Console
            from rich.progress import (
                BarColumn,
                MofNCompleteColumn,
                TextColumn,
                TimeElapsedColumn,
                TimeRemainingColumn,
            )
            from rich.progress import Progress as RichProgress

            self.bar = RichProgress(TextColumn(self.label), BarColumn(), MofNCompleteColumn(), TextColumn(self.unit),
                                    TimeElapsedColumn(), TextColumn("ETA"), TimeRemainingColumn(),
                                    console=Console(stderr=True), transient=True)
            self.bar.start()
            self.task = self.bar.add_task(self.unit, total=total)
        else:
            what = f"{total} {self.unit}" if total else self.unit
            typer.echo(f"{self.label}: {what} to do", err=True)

    def stop(self) -> None:
        """Remove the bar (a no-op for log lines); safe to call twice."""
        if self.bar is not None:
            self.bar.stop()
            self.bar = None


def make_progress(label: str, unit: str, quiet: bool) -> Progress | None:
    """A :class:`Progress`, or None under ``--quiet``."""
    return None if quiet else Progress(label, unit)


def report_pool():
    """``make_pool`` for :func:`piezoctl.report.write_report`: forked workers, one per core, or None.

    Where processes cannot be forked (their figures are closures over data
    already loaded), the figures are drawn in this process.
    """
    import multiprocessing as mp
    import os

    if "fork" not in mp.get_all_start_methods() or (os.cpu_count() or 1) < 2:
        return None
    from piezoctl.batch.executors import ProcessExecutor

    return lambda: ProcessExecutor(warm=False)
