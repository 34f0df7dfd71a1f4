"""Progress of long commands: log lines with an ETA off a terminal, silence under --quiet (a virtual clock)."""

from __future__ import annotations

import pytest
from test_report_helpers import tracking_results, write_compare_folder
from typer.testing import CliRunner

from piezoctl.cli import app
from piezoctl.cli.progress import Progress
from piezoctl.cli.tune import counted_map


class Clock:
    def __init__(self) -> None:
        self.t = 100.0

    def __call__(self) -> float:
        return self.t


def test_log_lines_every_few_seconds_with_the_eta(capsys):
    clock = Clock()
    p = Progress("compare", "runs", every_s=2.0, clock=clock, terminal=False)
    p(0, 4)
    clock.t += 0.5
    p(1, 4)  # too soon for a line
    clock.t += 9.5
    p(2, 4)  # 10 s for 2 of 4: 10 s to go
    clock.t += 10.0
    p(4, 4)
    err = capsys.readouterr().err.splitlines()
    assert err == ["compare: 4 runs to do",
                   "compare: 2/4 runs (50 %), 10.0 s elapsed, ETA 10.0 s",
                   "compare: 4/4 runs (100 %), 20.0 s elapsed, ETA 0.0 s"]


def test_tune_progress_counts_generations_and_estimates_the_total():
    seen = []
    mapped = counted_map(lambda fn, it: [fn(x) for x in it], lambda d, n: seen.append((d, n)), budget=60)
    assert mapped(lambda x: x * 2, range(25)) == [2 * x for x in range(25)]
    mapped(lambda x: x, range(25))
    assert seen == [(0, 60), (25, 50), (50, 50)]  # 60 // 25 - 1 = 1 generation after the first
    plain = object()
    assert counted_map(plain, None, 60) is plain  # --quiet: the map itself


@pytest.fixture(scope="module")
def small_folder(tmp_path_factory, paper_cfg, paper_cal):
    res = tracking_results(paper_cfg, paper_cal.hysteresis, ("observer", "proposed"), (30.0,), 0.2)
    return write_compare_folder(tmp_path_factory.mktemp("prog") / "run", paper_cfg, paper_cal, res)


def test_report_shows_progress_and_quiet_silences_it(small_folder):
    runner = CliRunner()
    r = runner.invoke(app, ["report", str(small_folder)])
    assert r.exit_code == 0, r.output
    assert "report: " in r.stderr and "figures to do" in r.stderr and "ETA 0.0 s" in r.stderr
    r = runner.invoke(app, ["report", str(small_folder), "--quiet"])
    assert r.exit_code == 0 and r.stderr == "" and r.stdout.strip() == str(small_folder / "report.html")
