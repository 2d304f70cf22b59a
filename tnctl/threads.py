"""The torch thread policy, scoped: what a closed-loop episode, an estimation run or a training run uses.

A control step works on tensors of a few dozen entries: a second intra-op thread only adds synchronisation
(and spins on a busy machine; docs/benchmarks.md). The library functions that run episodes (`run_control`,
`run_estimation`, the sweep's workers, the paper report) therefore run torch on one thread inside
`torch_threads(1)`, and give the caller's setting back when they return, so that Python gets the step times of
the `tnctl` commands without changing the process for anything else it does. Training and estimator tuning take
their thread count from their configs the same way.
"""

from __future__ import annotations

import functools
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from typing import ParamSpec, TypeVar

P = ParamSpec("P")
R = TypeVar("R")

#: Intra-op threads for closed-loop episodes and estimation runs.
EPISODE_THREADS = 1


@contextmanager
def torch_threads(n: int = EPISODE_THREADS) -> Iterator[None]:
    """Run the block with torch on `n` intra-op threads (>= 1), and restore the caller's count after it."""
    import torch  # here: a module that only decorates (the sweep's) need not load torch when it is imported

    before = torch.get_num_threads()
    if n != before:
        torch.set_num_threads(n)
    try:
        yield
    finally:
        if torch.get_num_threads() != before:
            torch.set_num_threads(before)


def on_one_thread(fn: Callable[P, R]) -> Callable[P, R]:
    """Decorate a library function that runs episodes: its body runs inside `torch_threads(EPISODE_THREADS)`."""

    @functools.wraps(fn)
    def wrapper(*args: P.args, **kwargs: P.kwargs) -> R:
        with torch_threads(EPISODE_THREADS):
            return fn(*args, **kwargs)

    return wrapper
