"""The report of ``compare`` and ``simulate``, drawn by a process forked when the command starts.

A report first imports matplotlib and the figure modules (~0.4 s of one core)
and only then draws.  A command that ends with its report would pay that
import after its runs, while the second core sat idle through them.  So
:class:`ReportAhead` forks a process before the command's work starts: it
imports the report's modules while the runs compute, then waits.  When the
command has written its folder, :meth:`ReportAhead.write` hands it the
folder; the helper writes the report exactly as ``piezoctl report`` does (its
own pool of forked workers), from the files alone.

Everything the report says comes back through a pipe, one line a message:
its progress, the page written or why there is none.  The command's process
prints them, so stdout, stderr and ``--quiet`` behave as for an in-process
report.  The helper exits when the command's process goes away (the pipe
closes) or is killed (it watches its parent, as pool workers do).  Where
processes cannot be forked, the report is written in this process.
"""

from __future__ import annotations

import contextlib
import json
import os
import sys
from pathlib import Path

import typer

from piezoctl.cli.progress import make_progress
from piezoctl.cli.report import warn_no_report, write_report_or_warn


class ReportAhead:
    """A forked process that prepares a run folder's report while the command computes it.

    Use as a context manager around the command's work; call :meth:`write` once its
    folder is complete.  Leaving the block without :meth:`write` (an error,
    Ctrl-C) stops the helper.

    Parameters
    ----------
    quiet : bool
        No progress and no "wrote" line (``--quiet``, ``--json``); a failure still warns.
    """

    def __init__(self, quiet: bool) -> None:
        self.quiet = quiet
        self.pid: int | None = None
        self._go = self._back = -1

    def __enter__(self) -> ReportAhead:
        if _can_fork():
            go_r, go_w = os.pipe()
            back_r, back_w = os.pipe()
            pid = os.fork()
            if pid == 0:  # the helper: never returns
                os.close(go_w)
                os.close(back_r)
                _helper(go_r, back_w)
            os.close(go_r)
            os.close(back_w)
            self.pid, self._go, self._back = pid, go_w, back_r
        return self

    def __exit__(self, *exc) -> None:
        self._stop()

    def write(self, folder: Path) -> None:
        """Write ``folder``'s report (in the helper when there is one) and print what it says.

        Ctrl-C while it is drawn ends the command with exit code 130 and one
        line: the folder's data is kept, and ``piezoctl report`` writes the report.
        """
        try:
            self._write(folder)
        except KeyboardInterrupt:
            typer.echo(f"interrupted: {folder} is kept; `piezoctl report {folder}` writes its report", err=True)
            raise typer.Exit(code=130) from None

    def _write(self, folder: Path) -> None:
        if self.pid is None:
            write_report_or_warn(folder, quiet=self.quiet)
            return
        progress = make_progress("report", "figures", self.quiet)
        try:
            os.write(self._go, (json.dumps(str(folder)) + "\n").encode())
            os.close(self._go)
            self._go = -1
            with os.fdopen(self._back, "r", encoding="utf-8") as back:
                self._back = -1
                said = False
                for line in back:
                    said = self._show(line, progress, folder) or said
            if not said:
                warn_no_report(folder, f"its process ended without one; `piezoctl report {folder}` writes it")
        finally:
            if progress is not None:
                progress.stop()
            self._reap()

    def _show(self, line: str, progress, folder: Path) -> bool:
        """Act on one message of the helper; True for its final word (the page or why not)."""
        kind, _, rest = line.rstrip("\n").partition(" ")
        if kind == "progress" and progress is not None:
            done, total = (int(v) for v in rest.split())
            progress(done, total)
            return False
        if kind == "wrote":
            if progress is not None:
                progress.stop()
            if not self.quiet:
                typer.echo(f"wrote {json.loads(rest)}")
            return True
        if kind == "failed":
            if progress is not None:
                progress.stop()
            warn_no_report(folder, json.loads(rest))
            return True
        return False

    def _stop(self) -> None:
        """Close the pipes (the helper then exits) and reap it."""
        for attr in ("_go", "_back"):
            fd = getattr(self, attr)
            if fd >= 0:
                with contextlib.suppress(OSError):
                    os.close(fd)
                setattr(self, attr, -1)
        self._reap()

    def _reap(self) -> None:
        if self.pid is not None:
            pid, self.pid = self.pid, None
            with contextlib.suppress(ChildProcessError):
                os.waitpid(pid, 0)


def _can_fork() -> bool:
    import multiprocessing as mp

    return hasattr(os, "fork") and "fork" in mp.get_all_start_methods() and (os.cpu_count() or 1) >= 2


def _helper(go: int, back: int) -> None:
    """The forked helper: import the report, wait for the folder, write its report, say how it went."""
    code = 0
    try:
        from piezoctl.batch.executors import _watch_parent

        _watch_parent(os.getppid())
        with contextlib.suppress(Exception):  # an import that fails fails again below, with its message
            import piezoctl.report.build  # noqa: F401  (matplotlib and the figure modules, while the runs compute)
        with os.fdopen(go, "r", encoding="utf-8") as f:
            line = f.readline()
        if line:  # empty: the compare ended without a folder to report on
            code = _write(Path(json.loads(line)), back)
    except KeyboardInterrupt:
        code = 130
    except BaseException:  # noqa: BLE001  (a helper must never run on into the compare's code)
        code = 1
    finally:
        with contextlib.suppress(Exception):
            sys.stdout.flush()
            sys.stderr.flush()
        os._exit(code)


def _write(folder: Path, back: int) -> int:
    """Write the report of ``folder``, sending progress and the outcome down ``back``."""
    from piezoctl.cli.progress import report_pool
    from piezoctl.errors import PiezoctlError
    from piezoctl.report import write_report

    def send(text: str) -> None:
        os.write(back, (text + "\n").encode())

    try:
        page = write_report(folder, make_pool=report_pool(), progress=lambda d, t: send(f"progress {d} {t}"))
    except PiezoctlError as exc:
        send("failed " + json.dumps(str(exc)))
        return 1
    except Exception as exc:  # noqa: BLE001  (a bug: said in one line, the compare's data is kept)
        send("failed " + json.dumps(f"{type(exc).__name__}: {exc}"))
        return 1
    send("wrote " + json.dumps(str(page)))
    return 0
