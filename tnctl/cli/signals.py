"""Stop signals (docs/reliability.md, "Ctrl-C"): Ctrl-C (SIGINT) raises `KeyboardInterrupt`, and within
`stop_signals` SIGTERM raises `Terminated`, a `KeyboardInterrupt`, so that both end a command the same way (its
outputs whole, its report said); `tnctl.cli.app.main` then exits 130 or 143."""

from __future__ import annotations

import argparse
import functools
import signal
import threading
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from types import FrameType


class Terminated(KeyboardInterrupt):
    """SIGTERM, where Ctrl-C would raise `KeyboardInterrupt`: `tnctl: terminated`, exit 143 (128 + 15)."""


def interruption(signum: int) -> KeyboardInterrupt:
    """What a stop signal raises: `Terminated` for SIGTERM, `KeyboardInterrupt` for Ctrl-C."""
    return Terminated() if signum == signal.SIGTERM else KeyboardInterrupt()


def _raise(signum: int) -> None:
    raise interruption(signum)


@contextmanager
def stop_signals(handler: Callable[[int], None] = _raise) -> Iterator[None]:
    """Within: Ctrl-C and SIGTERM call `handler(signum)` (in the main thread, between two bytecodes of whatever runs);
    by default it raises `interruption(signum)`. A signal the process was started ignoring (a background job's
    SIGINT, `nohup`) stays ignored; outside the main thread (no signal reaches it) nothing changes."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return

    def on_signal(signum: int, frame: FrameType | None) -> None:
        handler(signum)

    taken = [sig for sig in (signal.SIGINT, signal.SIGTERM) if signal.getsignal(sig) != signal.SIG_IGN]
    before = {sig: signal.signal(sig, on_signal) for sig in taken}
    try:
        yield
    finally:
        for sig, old in before.items():
            signal.signal(sig, old)


def takes_sigterm(run: Callable[[argparse.Namespace], int]) -> Callable[[argparse.Namespace], int]:
    """A command's `run` within `stop_signals()`: SIGTERM ends it as Ctrl-C does (a live view's `--serve` wait after the
    run included: its report is out, its exit code the run's)."""

    @functools.wraps(run)
    def wrapped(args: argparse.Namespace) -> int:
        with stop_signals():
            return run(args)

    return wrapped
