"""Sizes that cannot fit are refused before any work: the memory a run may plan to hold, and the check of a
size against it (one line naming the size, what it needs and the limit; docs/reliability.md).

Every library config that sizes an array (a delay's pipeline, an episode's steps, a network's weights, a
batch) checks it here where it is built, naming its field; the CLI names the option instead.
"""

from __future__ import annotations

import math
import os
import resource
from pathlib import Path

from tnctl.sim.errors import ConfigError


def _available() -> int:
    """Bytes the system reports available (MemAvailable), or a guess where it reports nothing."""
    try:
        for line in Path("/proc/meminfo").read_text().splitlines():
            if line.startswith("MemAvailable:"):
                return int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        pass
    try:
        return os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")
    except (ValueError, OSError, AttributeError):
        return 8 << 30


def _address_space_left() -> float:
    """Bytes this process may still map under its address-space limit (`ulimit -v`); inf without one."""
    soft, _ = resource.getrlimit(resource.RLIMIT_AS)
    if soft == resource.RLIM_INFINITY:
        return math.inf
    try:
        used = int(Path("/proc/self/statm").read_text().split()[0]) * os.sysconf("SC_PAGE_SIZE")
    except (OSError, ValueError, IndexError):
        used = 0
    return max(soft - used, 0)


def memory_budget() -> int:
    """Bytes a run may plan to hold: half of the memory the system reports available (all of it is not ours),
    or of what the process's address-space limit leaves, whichever is less."""
    return int(min(_available(), _address_space_left()) // 2)


def check_fits(count: float, bytes_each: float, what: str, unit: str) -> int:
    """Refuse (one line, with the limit) a size whose arrays cannot fit in memory; returns `count` as an int.

    Args:
        count: how many `unit`s the run would hold (control steps, episodes, weights, ...).
        bytes_each: what one of them costs, bytes (the caller's own estimate, generous).
        what: the size as typed or as the config field it is, e.g. "--duration 1e9", "PlantConfig.delay 1e+09 s".
        unit: what is counted, e.g. "control steps".
    """
    limit = int(memory_budget() // bytes_each)
    if not math.isfinite(count) or count > limit:
        need = count * bytes_each if math.isfinite(count) else math.inf
        raise ConfigError(
            f"{what} needs {count:.3g} {unit} (about {format_bytes(need)}); this machine holds at most {limit:.3g} "
            f"({format_bytes(limit * bytes_each)})"
        )
    return int(count)


def check_steps(duration: float, dt: float, bytes_per_step: float, what: str) -> int:
    """The control steps of `duration` s at period `dt`, refused (one line) if their arrays cannot fit; `what` names
    the duration (the option or field)."""
    steps = duration / dt if math.isfinite(duration) else math.inf
    return check_fits(round(steps) if math.isfinite(steps) else steps, bytes_per_step, f"{what} {duration:g}", "control steps")


def format_bytes(n: float) -> str:
    """`1.5e9` -> "1.4 GiB"."""
    for unit in ("B", "KiB", "MiB", "GiB", "TiB", "PiB"):
        if n < 1024 or unit == "PiB":
            return f"{n:.3g} {unit}"
        n /= 1024
    return f"{n:.3g} EiB"
