"""Wall-clock pacing of an episode (`--realtime`): one control step per period, and how well the loop kept it.

The schedule is absolute: step k may start at `t0 + k T` (T the control period), so a late step does
not push the ones after it back. `Pacer.wait(k)` waits until then by spinning on the clock (one core
busy): measured on this 2-core VM (`tools/bench_realtime.py`, docs/benchmarks.md), sleeping instead
(`sleep=True`: `time.sleep` until `SPIN_S` before the start, then spin) left the CPU idle long enough
for the step's own work to slow down and spike (p99 4-5 ms instead of 3-4, up to 9 ms), with a few
missed deadlines per thousand steps and up to 3.5 ms of jitter; spinning missed none, with jitter
under 0.1 ms. `Pacer.done(k)` marks the end of the step's work (controller and plant). A step whose
work ends after its period, `t0 + (k + 1) T`, missed its deadline.
"""

from __future__ import annotations

import gc
import time
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field

import numpy as np

#: With `sleep=True`: sleep until this long before a step's start, then spin (`time.sleep` wakes up to ~0.1 ms late).
SPIN_S = 3e-4


@contextmanager
def quiet_collector(active: bool = True) -> Iterator[None]:
    """A paced loop without the cyclic garbage collector's long passes: what is alive at the start is collected once
    and moved out of the collector's sight (`gc.freeze`), given back at the end. A full pass over a swing-up's
    planning objects and torch's stalled one step 170-217 ms (`tnctl control --mechanism acrobot --task swingup
    --realtime`: 33-35 deadline misses in 1000 steps on this VM, against 5 for the balance alone); the loop's own
    garbage is freed by reference counting, and what it leaves in cycles is still collected, young."""
    if not active:
        yield
        return
    gc.collect()
    gc.freeze()
    try:
        yield
    finally:
        gc.unfreeze()


@dataclass
class Pacer:
    """Paces steps to `period` s of wall time and records when each started and finished.

    Attributes:
        period: the control period, s (> 0).
        sleep: sleep through most of the wait instead of spinning (frees the core, costs timing; see above).
        starts, ends: wall times (`time.perf_counter`) of each step's start and of the end of its work, s.
        cpu: each step's CPU time in this thread (`time.thread_time`), s: a step whose wall time is far above
            it was preempted (a shared machine), not slow.
    """

    period: float
    sleep: bool = False
    starts: list[float] = field(default_factory=list)
    ends: list[float] = field(default_factory=list)
    cpu: list[float] = field(default_factory=list)

    def __post_init__(self) -> None:
        if not self.period > 0:
            raise ValueError(f"Pacer.period must be > 0 s, got {self.period}")
        self._t0: float | None = None

    def wait(self, k: int) -> None:
        """Block until step `k` may start (at once for the first, which sets the clock's origin)."""
        now = time.perf_counter()
        if self._t0 is None:
            self._t0 = now
        due = self._t0 + k * self.period
        if self.sleep and due - now > SPIN_S:
            time.sleep(due - now - SPIN_S)
        while time.perf_counter() < due:
            pass
        self.starts.append(time.perf_counter())
        self._cpu0 = time.thread_time()

    def due(self, k: int) -> float | None:
        """The wall time (`time.perf_counter`) step `k` is due to start, s (None before the first step): what work
        between steps (e.g. a live view's feed) has before it makes the next step late."""
        return None if self._t0 is None else self._t0 + k * self.period

    def done(self, k: int) -> None:
        """Step `k`'s work is over."""
        self.ends.append(time.perf_counter())
        self.cpu.append(time.thread_time() - self._cpu0)

    def summary(self) -> dict[str, float | int]:
        """What `--json` reports under `realtime`, in ms where a time.

        `steps`; `deadline_misses` (steps whose work ended after their period); `wall_s` (first start to last
        end); `period_jitter_ms_{median,p99,max}` (|actual period - T| between consecutive starts);
        `start_lateness_ms_max` (how late a step started against its schedule); `slack_ms_{median,min}` (time
        left in the period when the work ended; negative: a miss); `work_ms_{p99,max}` and `work_cpu_ms_max` (the
        step's wall and CPU time); `misses_within_cpu_budget` (misses of steps whose CPU time fit in the period:
        the thread was preempted or a late start left too little of it).
        """
        done = len(self.ends)  # a step whose work never ended (the episode stopped inside it) is not counted
        if not done or self._t0 is None:
            return {"steps": 0, "deadline_misses": 0, "wall_s": 0.0}
        starts, ends, cpu = np.asarray(self.starts[:done]), np.asarray(self.ends), np.asarray(self.cpu)
        k = np.arange(len(starts))
        deadline = self._t0 + (k + 1) * self.period
        slack = deadline - ends
        jitter = np.abs(np.diff(starts) - self.period) if len(starts) > 1 else np.zeros(1)
        return {
            "steps": len(starts),
            "deadline_misses": int((slack < 0).sum()),
            "wall_s": float(ends[-1] - starts[0]),
            "period_jitter_ms_median": float(np.median(jitter) * 1e3),
            "period_jitter_ms_p99": float(np.percentile(jitter, 99) * 1e3),
            "period_jitter_ms_max": float(jitter.max() * 1e3),
            "start_lateness_ms_max": float((starts - (self._t0 + k * self.period)).max() * 1e3),
            "slack_ms_median": float(np.median(slack) * 1e3),
            "slack_ms_min": float(slack.min() * 1e3),
            "work_ms_p99": float(np.percentile(ends - starts, 99) * 1e3),
            "work_ms_max": float((ends - starts).max() * 1e3),
            "work_cpu_ms_max": float(cpu.max() * 1e3),
            "misses_within_cpu_budget": int(((slack < 0) & (cpu < self.period)).sum()),
        }


def describe(summary: dict[str, float | int]) -> str:
    """`Pacer.summary()` as the one line `control --realtime` and `simulate --realtime` print."""
    s = summary
    if not s.get("steps"):
        return "real time: no step ran"
    return (
        f"real time: {s['steps']} steps in {s['wall_s']:.3f} s, {s['deadline_misses']} deadline misses, period jitter "
        f"{s['period_jitter_ms_median']:.3f} ms median / {s['period_jitter_ms_p99']:.3f} p99 / {s['period_jitter_ms_max']:.3f} max, "
        f"slack {s['slack_ms_median']:.3f} ms median / {s['slack_ms_min']:.3f} min"
    )
