"""Refusing up front what cannot work: sizes that cannot fit in memory (with the limit), and output folders
that hold earlier results (without `--force`)."""

from __future__ import annotations

import math
import os
from pathlib import Path

from sim.errors import ConfigError
from tnctl.cli.options import positive


def memory_budget() -> int:
    """Bytes a run may plan to hold: half of the memory the system reports available (all of it is not ours)."""
    try:
        for line in Path("/proc/meminfo").read_text().splitlines():
            if line.startswith("MemAvailable:"):
                return int(line.split()[1]) * 1024 // 2
    except (OSError, ValueError, IndexError):
        pass
    try:
        return os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE") // 2
    except (ValueError, OSError, AttributeError):
        return 4 << 30


def check_fits(count: float, bytes_each: int, what: str, unit: str) -> int:
    """Refuse (one line, with the limit) a size whose arrays cannot fit in memory; returns `count` as an int.

    Args:
        count: how many `unit`s the run would hold (control steps, episodes, ...).
        bytes_each: what one of them costs, bytes (the command's own estimate, generous).
        what: the option, e.g. "--duration 1e9".
        unit: what is counted, e.g. "control steps".
    """
    limit = memory_budget() // bytes_each
    if not math.isfinite(count) or count > limit:
        need = count * bytes_each if math.isfinite(count) else math.inf
        raise ConfigError(
            f"{what} needs {count:.3g} {unit} (about {_bytes(need)}); this machine holds at most {limit:.3g} ({_bytes(limit * bytes_each)})"
        )
    return int(count)


def _bytes(n: float) -> str:
    for unit in ("B", "KiB", "MiB", "GiB", "TiB", "PiB"):
        if n < 1024 or unit == "PiB":
            return f"{n:.3g} {unit}"
        n /= 1024
    return f"{n:.3g} EiB"


def check_duration(duration: float, dt: float, bytes_per_step: int, what: str = "--duration") -> int:
    """A duration > 0 whose control steps fit in memory; returns the number of steps."""
    positive(what, duration)
    if round(duration / dt) < 1:
        raise ConfigError(f"{what} {duration:g} s is shorter than one control period ({dt:g} s)")
    return check_fits(round(duration / dt), bytes_per_step, f"{what} {duration:g}", "control steps")
