"""Progress lines of long commands: how far, how fast, how long so far and how long still.

One helper for ``jaxflow calibrate`` (optimiser steps), ``jaxflow profile`` (grid points) and
``jaxflow figures`` (figures). The time left is the mean time per unit of work done so far times
the units still to do; it is ``at most`` when the total is only an upper bound (an optimiser that
may converge before its last step) and unknown until a unit has been timed that is like the
others (``warmup``: the first one compiles, so it is left out of the rate).
"""

from __future__ import annotations

import sys
import time


def wanted(args):
    """Whether a command prints progress lines: never with --quiet; with --progress always;
    otherwise only when stderr is a terminal (a log file or a pipe keeps the fit's own lines)."""
    if getattr(args, "quiet", False):
        return False
    return bool(getattr(args, "progress", False)) or sys.stderr.isatty()


def _duration(seconds):
    if seconds < 10:
        return f"{seconds:.1f} s"
    return f"{seconds:.0f} s" if seconds < 600 else f"{seconds / 60:.0f} min"


class Progress:
    """Timing of ``total`` units of work named ``unit`` (e.g. "step").

    bound: the total is an upper bound (the time left is stated as "at most"); warmup: the first
    unit is not like the others (it compiles) and is left out of the rate; clock: seconds.
    """

    def __init__(self, total, unit, *, bound=False, warmup=False, clock=time.perf_counter):
        self.total, self.unit, self.bound, self.warmup = int(total), unit, bound, warmup
        self.clock = clock
        self.start = clock()
        self.done = 0
        self.first_done_at = self.first_done = None

    def tick(self, done=None, total=None):
        """Record that ``done`` units (default: one more) are finished, of ``total`` (default:
        unchanged); return the timing text: "elapsed E s, R s/unit, about T s left" (or "at most
        about", or "time left unknown"). The rate counts only the units finished since this
        object was made (a resumed run's earlier steps took no time here)."""
        self.done = self.done + 1 if done is None else int(done)
        self.total = self.total if total is None else int(total)
        now = self.clock()
        if self.first_done_at is None:
            self.first_done_at, self.first_done = now, self.done
        elapsed = now - self.start
        if self.warmup:  # the rate of the units after the first
            timed, span = self.done - self.first_done, now - self.first_done_at
        else:
            timed, span = self.done - self.first_done + 1, elapsed
        text = f"elapsed {_duration(elapsed)}"
        left = self.total - self.done
        if timed < 1:
            return (f"{text}, nothing left" if left <= 0 else
                    f"{text}, time left unknown until a second {self.unit} is timed")
        rate = span / timed
        how = "at most about" if self.bound else "about"
        return (f"{text}, {rate:.3g} s/{self.unit}, "
                + ("nothing left" if left <= 0 else f"{how} {_duration(rate * left)} left"))

    def line(self, prefix, detail="", done=None):
        """``prefix: unit k of N[: detail]; timing`` ("of at most N" when N is an upper bound)."""
        timing = self.tick(done)
        of = "of at most" if self.bound else "of"
        return (f"{prefix}: {self.unit} {self.done} {of} {self.total}"
                + (f": {detail}" if detail else "") + f"; {timing}")
