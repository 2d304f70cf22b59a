"""Progress of long work on stderr: a bar on a terminal, a line every few seconds in a log."""

from __future__ import annotations

import os
import sys
import time
from collections.abc import Sequence
from itertools import accumulate
from types import TracebackType
from typing import Any

from tqdm import tqdm

#: Seconds between progress lines when stderr is not a terminal (a log file, CI); `TNCTL_PROGRESS_SECONDS` overrides.
PROGRESS_SECONDS = 5.0


class Progress:
    """Progress of long work on stderr: a tqdm bar on a terminal, else a line every few seconds.

    In a log the bar would be invisible (tqdm stays silent off a terminal) and the run silent for
    minutes; a line per `PROGRESS_SECONDS` says how far it is, how long it has run and about how
    long it has left. `note` prints a line at once (the start of a stage).

    The time left is the pace since the first unit of this run was done, not since the start: what comes before it
    (a swing-up's plan, a batch's set-up, 8 s for a pendubot's) would otherwise make the first line's estimate
    thousands of seconds. Without a second data point there is no estimate.

    Args:
        total: units of work in all.
        desc: what is running ("train tn", "sweep", ...).
        unit: what a unit is ("step", "episode", ...).
        cost: the relative cost of each unit (`total` of them; default: all alike), e.g. a training iteration's
            window length: the time left is then estimated in cost, not in units.
    """

    def __init__(self, total: int, desc: str, unit: str = "step", cost: Sequence[float] | None = None) -> None:
        self.total, self.desc, self.unit = max(int(total), 0), desc, unit
        if cost is not None and len(cost) != self.total:
            raise ValueError(f"Progress.cost has {len(cost)} entries for {self.total} units")
        #: Work done after n units, `self._work[n]` (n = 0 .. total).
        self._work = [0.0, *accumulate(float(c) for c in cost)] if cost is not None else None
        self._first: tuple[float, int] | None = None  # (time, count) when this run's first unit was done
        self.n = 0
        self.postfix: dict[str, str] = {}
        self._tty = sys.stderr.isatty()
        self._bar = tqdm(total=self.total, desc=desc, unit=unit, file=sys.stderr, leave=False, dynamic_ncols=True) if self._tty else None
        try:
            self._every = float(os.environ.get("TNCTL_PROGRESS_SECONDS", PROGRESS_SECONDS))
        except ValueError:  # a bad setting of a display knob is no reason to stop a run
            self._every = PROGRESS_SECONDS
        self._t0 = self._last = time.monotonic()
        self._said: tuple[int, dict[str, str]] = (-1, {})

    def __enter__(self) -> Progress:
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None) -> None:
        if self._bar is not None:
            self._bar.close()
        elif exc_type is None and self._last > self._t0 and self._said != (self.n, self.postfix):
            self._line()  # a log that had progress lines gets the last one too

    def update(self, n: int = 1) -> None:
        self.n += n
        if self._first is None and n > 0:
            self._first = (time.monotonic(), self.n)
        if self._bar is not None:
            self._bar.update(n)
        elif time.monotonic() - self._last >= self._every:
            self._line()

    def start_at(self, n: int) -> None:
        """Count `n` units as done before this run (a resumed checkpoint's): the count goes on from there, and the
        time left is estimated from the work done in this run only."""
        self.n = n
        self._first = None  # the pace counts this run's units only
        if self._bar is not None:
            self._bar.initial = self._bar.n = self._bar.last_print_n = n  # tqdm's rate then counts this run's work only
            self._bar.refresh()

    def set_postfix(self, values: dict[str, Any], refresh: bool = False) -> None:
        self.postfix = {k: str(v) for k, v in values.items()}
        if self._bar is not None:
            self._bar.set_postfix(self.postfix, refresh=refresh)

    def note(self, text: str) -> None:
        """One line now (a stage starting), on a terminal above the bar."""
        if self._bar is not None:
            self._bar.write(f"{self.desc}: {text}", file=sys.stderr)
        else:
            print(f"{self.desc}: {text}", file=sys.stderr, flush=True)
            self._last = max(self._last, self._t0 + 1e-9)  # the log has lines of this run: end it with a last one

    def _line(self) -> None:
        now = time.monotonic()
        self._last = now
        elapsed = now - self._t0
        frac = self.n / self.total if self.total else 1.0
        left = ""
        if self._first is not None and 0 < frac < 1 and self.n > self._first[1] and now > self._first[0]:
            t1, n1 = self._first
            work = self._work or range(self.total + 1)  # the units themselves when all cost alike
            if work[self.n] > work[n1]:
                pace = (now - t1) / (work[self.n] - work[n1])
                left = f", about {pace * (work[self.total] - work[self.n]):.0f} s left"
        self._said = (self.n, dict(self.postfix))
        extra = "".join(f", {k} {v}" for k, v in self.postfix.items())
        print(
            f"{self.desc}: {self.n}/{self.total} {self.unit}s ({100 * frac:.0f}%), {elapsed:.0f} s{left}{extra}",
            file=sys.stderr,
            flush=True,
        )
