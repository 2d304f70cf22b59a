"""A served plant under a client that stalls: does every episode still end normally, and what do the counts say?

    .venv/bin/python tools/bench_remote_stalls.py [--episodes 20] [--duration 10] [--stalls 5] [--stall-ms 15,150]

For each episode (seed i) a `tnctl plant serve --params changed --seed i` process serves one session, and this
process runs the adaptive MPC of `tnctl control --estimator jukf` against it, sleeping before it answers at
`--stalls` random steps, each sleep drawn in `--stall-ms` (longer than the 10 ms period: a client preempted on a
loaded machine; `StallingController`). Then the same episode without stalls, over the socket and in one process
(`--params changed`): outcome, final error and cost must be equal to the last digit where the served run had no
timeout. Prints a line per episode (outcome, the server's timeouts and late commands, the observations the client
skipped), the totals, and one JSON line.
"""

from __future__ import annotations  # noqa: I001 (tnctl goes first)

import tnctl  # noqa: F401  first: it caps numpy's OpenBLAS threads before numpy loads, as for the CLI

import argparse
import json
import subprocess
import sys
import time
from collections.abc import Iterator
from contextlib import contextmanager
from typing import Any

import numpy as np

from sim.conventions import CONTROL_PERIOD


class StallingController:
    """A controller that sleeps before answering at chosen steps, then answers as `inner` would; everything else
    (`trace`, `actuated`, ...) is `inner`'s.

    Args:
        inner: the controller (`tnctl.experiments.closed_loop.build_controller`'s).
        stalls: step -> seconds to sleep before answering its observation.
    """

    def __init__(self, inner: Any, stalls: dict[int, float]) -> None:
        self.inner, self.stalls = inner, dict(stalls)

    def __getattr__(self, name: str) -> Any:
        return getattr(self.inner, name)

    def reset(self) -> None:
        self.inner.reset()

    def __call__(self, t: float, y: np.ndarray, x: np.ndarray) -> np.ndarray:
        pause = self.stalls.get(round(t / CONTROL_PERIOD))
        if pause:
            time.sleep(pause)
        return self.inner(t, y, x)


def random_stalls(rng: np.random.Generator, steps: int, count: int, lo_ms: float, hi_ms: float) -> dict[int, float]:
    """`count` stalls at distinct random steps in `[1, steps)`, each `lo_ms`-`hi_ms` long (uniform), as seconds."""
    at = rng.choice(np.arange(1, steps), size=count, replace=False)
    return {int(k): float(rng.uniform(lo_ms, hi_ms)) / 1e3 for k in sorted(at)}


@contextmanager
def server(extra: list[str]) -> Iterator[str]:
    """A `tnctl plant serve` process for one session; yields its URL."""
    proc = subprocess.Popen([sys.executable, "-m", "tnctl", "plant", "serve", "--port", "0", *extra], stdout=subprocess.PIPE, text=True)
    try:
        assert proc.stdout is not None
        line = proc.stdout.readline()
        if " on tcp://" not in line:
            raise SystemExit(f"bench_remote_stalls: the server did not start: {line!r}")
        yield line.split(" on ")[1].split(",")[0]
        proc.wait(timeout=30)
    finally:
        proc.kill()


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--episodes", type=int, default=20)
    p.add_argument("--duration", type=float, default=10.0)
    p.add_argument("--stalls", type=int, default=5, help="stalls per episode (default 5)")
    p.add_argument("--stall-ms", default="15,150", help="shortest,longest stall, ms (default 15,150)")
    args = p.parse_args()
    lo_ms, hi_ms = (float(v) for v in args.stall_ms.split(","))
    import torch

    from sim.errors import ConfigError
    from tnctl.experiments.closed_loop import ControlSettings, build_controller, run_control

    torch.set_num_threads(1)
    steps = round(args.duration / CONTROL_PERIOD)
    rows = []
    for seed in range(args.episodes):
        stalls = random_stalls(np.random.default_rng(seed), steps, args.stalls, lo_ms, hi_ms)
        row: dict[str, Any] = {"seed": seed, "stalls_ms": {k: round(v * 1e3, 1) for k, v in stalls.items()}}
        with server(["--params", "changed", "--seed", str(seed)]) as url:
            settings = ControlSettings(estimator="jukf", duration=args.duration, plant=url)
            ctrl, target = build_controller(settings, settings.design_plant())
            try:
                m = run_control(settings, controller=(StallingController(ctrl, stalls), target)).metrics
            except ConfigError as err:  # the episode did not end normally: what the command would say in one line
                row |= {"ended": False, "error": str(err)}
            else:
                summary = m["remote"]["server"]
                row |= {"ended": True, "success": m["success"], "failure": m["failure_reason"], "skipped": m["remote"]["skipped"],
                        "timeouts": summary["counts"]["timeouts"], "late": summary["counts"]["late"],
                        "reply_ms_p99": summary["reply_ms"]["p99"]}  # fmt: skip
        with server(["--params", "changed", "--seed", str(seed)]) as url:
            clean = run_control(ControlSettings(estimator="jukf", duration=args.duration, plant=url)).metrics
        local = run_control(ControlSettings(params="changed", estimator="jukf", duration=args.duration, seed=seed)).metrics
        clean_counts = clean["remote"]["server"]["counts"]
        row |= {
            "clean_timeouts": clean_counts["timeouts"], "clean_skipped": clean["remote"]["skipped"],
            "clean_success": clean["success"], "local_success": local["success"],
            "identical": all(clean[k] == local[k] for k in ("success", "final_error", "cost")),
        }  # fmt: skip
        rows.append(row)
        if row["ended"]:
            outcome = "success" if row["success"] else f"FAILED: {row['failure']}"
            said = f"{outcome}; {row['timeouts']} timeouts, {row['late']} late, {row['skipped']} skipped"
        else:
            said = f"DID NOT END: {row['error']}"
        same = "identical" if row["identical"] else f"differs ({row['clean_timeouts']} timeouts)"
        print(f"  seed {seed}: {len(stalls)} stalls: {said}; without stalls, socket vs one process: {same}", flush=True)
    ended = [r for r in rows if r["ended"]]
    total = {
        "episodes": len(rows),
        "ended_normally": len(ended),
        "success_stalled": sum(r["success"] for r in ended),
        "timeouts": sum(r["timeouts"] for r in ended),
        "late": sum(r["late"] for r in ended),
        "skipped": sum(r["skipped"] for r in ended),
        "reply_ms_p99_max": max((r["reply_ms_p99"] for r in ended), default=None),
        "success_clean_socket": sum(r["clean_success"] for r in rows),
        "success_local": sum(r["local_success"] for r in rows),
        "clean_without_timeouts": sum(r["clean_timeouts"] == 0 for r in rows),
        "identical": sum(r["identical"] for r in rows),
        "identical_without_timeouts": sum(r["identical"] for r in rows if r["clean_timeouts"] == 0),
    }
    print(
        f"stalled: {total['ended_normally']}/{total['episodes']} ended normally, {total['success_stalled']} succeeded; "
        f"{total['timeouts']} timeouts, {total['late']} late, {total['skipped']} skipped in all; without stalls: "
        f"{total['success_clean_socket']} / {total['success_local']} succeeded over the socket / in one process, identical in "
        f"{total['identical']} ({total['identical_without_timeouts']} of the {total['clean_without_timeouts']} without a timeout)"
    )
    print(json.dumps({"duration_s": args.duration, "stalls": args.stalls, "stall_ms": [lo_ms, hi_ms], "total": total, "episodes": rows}))


if __name__ == "__main__":
    main()
