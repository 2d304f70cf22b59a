"""Where a sweep's episodes run: in this process, a local process pool (forked workers), or Ray tasks.

Each backend maps an episode function over settings (or a batch function over lists of them) and yields (setting,
metrics) pairs as they finish; the engine (`tnctl.experiments.sweep`) writes the rows. Every worker runs torch on one
thread: one episode (or batch) per core.
"""

from __future__ import annotations

import signal
import socket
from collections.abc import Callable, Generator
from concurrent.futures import ProcessPoolExecutor, as_completed
from typing import Any

from tnctl.sim.errors import ConfigError

EpisodeFn = Callable[[dict[str, Any]], dict[str, Any]]
#: What a backend maps over its items: an episode function over settings, or a batch function over lists of them.
TaskFn = Callable[[Any], Any]


def run_local(fn: TaskFn, settings: list[Any], workers: int) -> Generator[tuple[Any, Any], None, None]:
    workers = min(workers, len(settings))  # no idle processes: a pool forks all of its workers at once
    if workers <= 1:
        _worker_init()  # in-process episodes get the same single torch thread as pool workers
        for s in settings:
            yield s, fn(s)
        return
    import multiprocessing as mp

    # fork where the platform has it: workers start instantly with the parent's imports (torch,
    # mujoco) instead of paying seconds of imports each; the parent has run torch single-threaded
    # only (validation), so there is no OpenMP pool for the children to inherit.
    method = "fork" if "fork" in mp.get_all_start_methods() else "spawn"
    pool = ProcessPoolExecutor(max_workers=workers, mp_context=mp.get_context(method), initializer=_pool_worker_init)
    try:
        futures = {pool.submit(fn, s): s for s in settings}
        for fut in as_completed(futures):
            yield futures[fut], fut.result()
    except BaseException:  # Ctrl-C, an error, or the caller stopping early (GeneratorExit)
        _stop(pool)
        raise
    pool.shutdown()


def _stop(pool: ProcessPoolExecutor) -> None:
    """End the pool now: the running episodes are killed (their rows were never written), none is started.

    `shutdown` alone waits for every queued episode to finish: seconds to minutes after a Ctrl-C.
    """
    procs = list((getattr(pool, "_processes", None) or {}).values())  # the executor has no public way to kill its workers
    pool.shutdown(wait=False, cancel_futures=True)
    for proc in procs:
        proc.terminate()
    for proc in procs:
        proc.join(timeout=1.0)


def _worker_init() -> None:
    import torch

    torch.set_num_threads(1)  # one episode per core; small tensors gain nothing from threads


def _pool_worker_init() -> None:
    # A Ctrl-C reaches the whole process group: the parent alone handles it (and ends the workers),
    # so the terminal does not fill with a traceback per worker.
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    _worker_init()


def run_ray(fn: TaskFn, settings: list[Any], workers: int, address: str | None) -> Generator[tuple[Any, Any], None, None]:
    try:
        import ray
    except ImportError:
        raise ConfigError("the ray backend needs Ray: pip install '.[ray]'") from None
    started = False
    if not ray.is_initialized():
        if address and address != "auto":
            check_ray_address(address)
        try:
            if address:
                ray.init(address=address, log_to_driver=False)
            else:
                ray.init(num_cpus=max(1, workers), include_dashboard=False, log_to_driver=False)
        except (ConnectionError, RuntimeError, ValueError) as err:
            raise ConfigError(f"cannot reach Ray at {address!r}: {' '.join(str(err).split())[:200]}") from None
        started = True
    try:
        remote = ray.remote(num_cpus=1)(_ray_task)
        pending = {remote.remote(fn, s): s for s in settings}
        while pending:
            ready, _ = ray.wait(list(pending), num_returns=1)
            for ref in ready:
                yield pending.pop(ref), ray.get(ref)
    finally:
        if started:
            ray.shutdown()


def check_ray_address(address: str, timeout: float = 3.0) -> None:
    """A TCP connect to `[ray://]host:port` first: ray.init itself waits minutes on a dead address."""
    hostport = address.split("://", 1)[-1]
    host, sep, port = hostport.rpartition(":")
    if not sep or not port.isdigit():
        raise ConfigError(f"Ray address {address!r} must be host:port (or ray://host:port, or auto)")
    try:
        socket.create_connection((host, int(port)), timeout=timeout).close()
    except OSError as err:
        raise ConfigError(f"cannot reach Ray at {address!r}: {err.strerror or err}") from None


def _ray_task(fn: TaskFn, setting: Any) -> Any:
    _worker_init()
    return fn(setting)
