"""Refusing up front what cannot work: sizes that cannot fit in memory (with the limit; `tnctl.sim.limits`), thread
and worker counts the machine cannot give, and output folders that hold earlier results (without `--force`)."""

from __future__ import annotations

import os

from tnctl.cli.options import positive
from tnctl.sim.errors import ConfigError
from tnctl.sim.limits import check_fits, check_steps, memory_budget

__all__ = ["check_duration", "check_fits", "check_threads", "check_workers", "memory_budget"]

#: What one parallel episode's worker process costs besides the parent it was forked from (its own MuJoCo data,
#: episode arrays, torch tensors and allocator arenas), bytes, generously.
BYTES_PER_WORKER = 128 << 20


def check_duration(duration: float, dt: float, bytes_per_step: int, what: str = "--duration") -> int:
    """A duration > 0 whose control steps fit in memory; returns the number of steps."""
    positive(what, duration)
    if round(duration / dt) < 1:
        raise ConfigError(f"{what} {duration:g} s is shorter than one control period ({dt:g} s)")
    return check_steps(duration, dt, bytes_per_step, what)


def check_threads(threads: int, what: str = "--threads") -> int:
    """A thread count from 1 to the machine's CPUs: more only wait for each other (and torch refuses absurd ones)."""
    cpus = os.cpu_count() or 1
    if not 1 <= threads <= cpus:
        raise ConfigError(f"{what} must be from 1 to {cpus} (this machine's CPUs), got {threads}")
    return threads


#: What one episode of a lockstep batch holds until its batch ends, bytes, generously: its plant (compiled model and
#: MuJoCo data) and controller, and per control step its trace (the MPC's plan, prediction and cost) and arrays.
#: Measured (tools/bench_batch.py --what memory, TN-MPC + UKF): 0.92 MiB per episode before it runs, 1.27 MiB after
#: 500 steps; a jUKF episode holds more (its 206 x 206 covariance, and 206 estimate entries per step in its trace).
BYTES_PER_BATCHED_EPISODE = 2 << 20
BYTES_PER_BATCHED_STEP = 4 << 10


def check_batch(batch: int, workers: int, episodes: int, steps: int) -> int:
    """`--batch` >= 1 whose episodes of at most `steps` control steps, on every worker at once, fit in memory (at most
    the run's `episodes` are held)."""
    if batch < 1:
        raise ConfigError(f"--batch must be >= 1, got {batch}")
    held = min(batch * workers, episodes)
    check_fits(held, BYTES_PER_BATCHED_EPISODE + steps * BYTES_PER_BATCHED_STEP,
               f"--batch {batch} x --workers {workers} ({held} of {episodes} episodes at once)", "episodes held at once")  # fmt: skip
    return batch


def check_workers(workers: int, backend: str, address: str | None, what: str = "--workers") -> int:
    """`--workers` >= 1 whose processes fit in memory, where they run on this machine (the local pool, or a local Ray)."""
    if workers < 1:
        raise ConfigError(f"{what} must be >= 1, got {workers}")
    if address is not None and backend != "ray":
        raise ConfigError(f"--address {address} is a Ray cluster's: it needs --backend ray (the {backend} backend runs here)")
    if backend == "local" or address is None:
        check_fits(workers, BYTES_PER_WORKER, f"{what} {workers}", "worker processes")
    return workers
