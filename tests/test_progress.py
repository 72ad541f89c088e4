"""Progress lines (jaxflow/_progress.py): unit k of N, rate, elapsed, time left; printed by
calibrate and figures with --progress, not when stderr is not a terminal, never with --quiet."""

import json
import pathlib
import re

import pytest

from jaxflow import _progress
from jaxflow._progress import Progress
from jaxflow.cli import main

ROOT = pathlib.Path(__file__).resolve().parents[1]


class Clock:
    """A clock the test moves: the timings below are exact, not measured."""

    def __init__(self):
        self.now = 0.0

    def __call__(self):
        return self.now


def test_rate_elapsed_and_time_left_from_the_units_done():
    clock = Clock()
    timing = Progress(4, "figure", clock=clock)
    clock.now = 3.0
    assert timing.line("jaxflow figures", "figure05") == (
        "jaxflow figures: figure 1 of 4: figure05; elapsed 3.0 s, 3 s/figure, about 9.0 s left")
    clock.now = 10.0  # a slower second one: the mean of both, 5 s, times the two left
    assert timing.tick() == "elapsed 10 s, 5 s/figure, about 10 s left"
    clock.now = 12.0
    timing.tick()
    clock.now = 14.0
    assert timing.tick() == "elapsed 14 s, 3.5 s/figure, nothing left"


def test_an_upper_bound_and_a_compiling_first_unit():
    clock = Clock()
    timing = Progress(40, "step", bound=True, warmup=True, clock=clock)
    clock.now = 30.0  # the first step compiles: no rate from it
    assert timing.line("p") == ("p: step 1 of at most 40; elapsed 30 s, time left unknown until "
                                "a second step is timed")
    clock.now = 32.0
    assert timing.tick() == "elapsed 32 s, 2 s/step, at most about 76 s left"
    # a later start lowers the bound (the first converged early): the total follows
    clock.now = 34.0
    assert timing.tick(done=3, total=10) == "elapsed 34 s, 2 s/step, at most about 14 s left"


def test_a_resumed_run_times_only_its_own_steps():
    clock = Clock()
    timing = Progress(20, "step", bound=True, warmup=True, clock=clock)
    clock.now = 5.0
    timing.tick(done=11)  # steps 1-10 ran in another process
    clock.now = 6.0
    assert timing.tick(done=12) == "elapsed 6.0 s, 1 s/step, at most about 8.0 s left"


def test_long_durations_in_minutes():
    clock = Clock()
    timing = Progress(100, "point", clock=clock)
    clock.now = 60.0
    assert timing.tick() == "elapsed 60 s, 60 s/point, about 99 min left"


def test_who_prints(monkeypatch):
    class Args:
        quiet = False
        progress = False

    args = Args()
    monkeypatch.setattr(_progress.sys.stderr, "isatty", lambda: False, raising=False)
    assert not _progress.wanted(args)
    args.progress = True
    assert _progress.wanted(args)
    args.quiet = True  # --quiet silences all
    assert not _progress.wanted(args)
    args.quiet, args.progress = False, False
    monkeypatch.setattr(_progress.sys.stderr, "isatty", lambda: True, raising=False)
    assert _progress.wanted(args)


FIGURE_LINE = re.compile(r"^jaxflow figures: figure 1 of 1: table1 in [\d.]+ s; elapsed [\d.]+ s"
                         r", [\d.e+-]+ s/figure, nothing left$")


@pytest.mark.parametrize("flags, shown", [(["--progress"], True), ([], False),
                                          (["--progress", "--quiet"], False)])
def test_figures_progress_lines(tmp_path, monkeypatch, capsys, flags, shown):
    from jaxflow import figures

    monkeypatch.setattr(figures, "ALL", {"table1": lambda out: figures.table_1(out, nz=20)})
    assert main(["figures", "--out", str(tmp_path / "f"), "--only", "table1", *flags]) == 0
    err = capsys.readouterr().err.splitlines()  # captured: not a terminal
    lines = [line for line in err if line.startswith("jaxflow figures: figure ")]
    assert len(lines) == (1 if shown else 0), err
    if shown:
        assert FIGURE_LINE.match(lines[0]), lines[0]


TABLE1 = f"""[campaign]
dataset = "{ROOT / 'data' / 'lusso2017'}"
nz = 10
[parameters]
nu = {{ initial = 5e-5, bounds = [1e-6, 2e-4] }}
delta_deg = {{ initial = 26.0, bounds = [24.5, 30.0] }}
[optimizer]
steps = 3
"""
STEP_TIMING = re.compile(r"\[step (\d+) of at most 3; elapsed [\d.]+ s, (time left unknown until "
                         r"a second step is timed|[\d.e+-]+ s/step, (at most about [\d.]+ s|"
                         r"nothing) left)\]$")


@pytest.mark.parametrize("flags, shown", [(["--progress"], True), ([], False)])
def test_calibrate_progress_on_each_step_line(tmp_path, capsys, flags, shown):
    campaign = tmp_path / "c.toml"
    campaign.write_text(TABLE1)
    assert main(["calibrate", str(campaign), "--json", str(tmp_path / "r.json"), *flags]) == 0
    err = capsys.readouterr().err.splitlines()
    steps = [line for line in err if line.startswith("step ")]
    record = json.loads((tmp_path / "r.json").read_text())
    assert len(steps) == record["steps"] >= 1  # the fit's own line per step, always
    timed = [STEP_TIMING.search(line) for line in steps]
    if shown:
        assert all(timed), steps
        assert [int(m.group(1)) for m in timed] == list(range(1, len(steps) + 1))
        assert "unknown" in timed[0].group(2)  # the first step compiles: no rate yet
    else:
        assert not any(timed) and not any("elapsed" in line for line in steps), steps
