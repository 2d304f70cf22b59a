"""A served plant under a client that stalls: does every episode still end normally, and what do the counts say?

    .venv/bin/python tools/bench_remote_stalls.py [--episodes 20] [--duration 10] [--stalls 5] [--stall-ms 15,150]
        [--controller mpc] [--estimator jukf]

For each episode (seed i) a `tnctl plant serve --params changed --seed i` process serves one session, and this
process runs the adaptive MPC of `tnctl control --estimator jukf` (or `--controller`, `--estimator`) against it,
sleeping before it answers at `--stalls` random steps, each sleep drawn in `--stall-ms` (longer than the 10 ms
period: a client preempted on a loaded machine; `StallingController`). Then the same episode without stalls, over
the socket paced and `--lockstep`, and in one process (`--params changed`; the client is designed for them too):
outcome, final error and cost are equal to the last digit where the served run had no timeout (lockstep: always). Prints a line per episode
(whether it ended normally, its outcome, the server's timeouts and late commands, the observations the client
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

from tnctl.sim.conventions import CONTROL_PERIOD
from tnctl.sim.model import PlantSpec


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


def served(seed: int, opts: dict[str, Any], stalls: dict[int, float], lockstep: bool = False) -> dict[str, Any]:
    """One episode over the socket against `tnctl plant serve --params changed --seed seed` (`--lockstep`: unpaced), the
    client stalling at `stalls`: whether it ended normally, its outcome and the counts of its JSON (`remote`)."""
    from tnctl.experiments.closed_loop import build_controller, run_control
    from tnctl.experiments.control_settings import ControlSettings
    from tnctl.sim.errors import ConfigError

    with server(["--params", "changed", "--seed", str(seed), *(["--lockstep"] if lockstep else [])]) as url:
        settings = ControlSettings(plant_url=url, plant=PlantSpec("changed"), **opts)
        ctrl, target = build_controller(settings, settings.design_plant())
        try:
            m = run_control(settings, controller=(StallingController(ctrl, stalls), target)).metrics
        except ConfigError as err:  # the episode did not end normally: what the command says in one line, exit 2
            return {"ended": False, "error": str(err)}
    summary = m["remote"]["server"]
    return {"ended": True, "success": m["success"], "failure": m["failure_reason"], "skipped": m["remote"]["skipped"],
            "timeouts": summary["counts"]["timeouts"], "late": summary["counts"]["late"],
            "reply_ms_p99": summary["reply_ms"].get("p99"), "result": {k: m[k] for k in ("success", "final_error", "cost")}}  # fmt: skip


def said(r: dict[str, Any]) -> str:
    if not r["ended"]:
        return f"DID NOT END: {r['error']}"
    outcome = "success" if r["success"] else f"FAILED: {r['failure']}"
    return f"{outcome}; {r['timeouts']} timeouts, {r['late']} late, {r['skipped']} skipped"


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--episodes", type=int, default=20)
    p.add_argument("--duration", type=float, default=10.0)
    p.add_argument("--stalls", type=int, default=5, help="stalls per episode (default 5)")
    p.add_argument("--stall-ms", default="15,150", help="shortest,longest stall, ms (default 15,150)")
    p.add_argument("--controller", default="mpc", help="the client's controller (default mpc)")
    p.add_argument("--estimator", default="jukf", help="its estimator (default jukf: the adaptive MPC)")
    args = p.parse_args()
    lo_ms, hi_ms = (float(v) for v in args.stall_ms.split(","))
    import torch

    from tnctl.experiments.closed_loop import run_control
    from tnctl.experiments.control_settings import ControlSettings

    torch.set_num_threads(1)
    # The client designed for the served parameters, as the in-process run is (the jUKF's TN-MPC uses no design model,
    # the LQR's gain does): the same episode either way.
    opts = {"controller": args.controller, "estimator": args.estimator, "duration": args.duration}
    steps = round(args.duration / CONTROL_PERIOD)
    rows = []
    for seed in range(args.episodes):
        stalls = random_stalls(np.random.default_rng(seed), steps, args.stalls, lo_ms, hi_ms)
        stalled, paced, lockstep = served(seed, opts, stalls), served(seed, opts, {}), served(seed, opts, {}, lockstep=True)
        local = run_control(ControlSettings(seed=seed, plant=PlantSpec("changed"), **opts)).metrics  # type: ignore[arg-type]
        here = {k: local[k] for k in ("success", "final_error", "cost")}
        row = {"seed": seed, "stalls_ms": {k: round(v * 1e3, 1) for k, v in stalls.items()}, "stalled": stalled,
               "paced": paced, "lockstep": lockstep, "local": here}  # fmt: skip
        for r in (paced, lockstep):
            r["identical"] = r["ended"] and r["result"] == here
        rows.append(row)
        print(f"  seed {seed}, {len(stalls)} stalls: {said(stalled)} | without stalls: {said(paced)}, "
              f"{'identical' if paced['identical'] else 'not identical'} to one process; lockstep "
              f"{'identical' if lockstep['identical'] else 'NOT identical: ' + said(lockstep)}", flush=True)  # fmt: skip
    total: dict[str, Any] = {"episodes": len(rows), "success_local": sum(r["local"]["success"] for r in rows)}
    for mode in ("stalled", "paced", "lockstep"):
        ended = [r[mode] for r in rows if r[mode]["ended"]]
        total[mode] = {
            "ended_normally": len(ended), "success": sum(r["success"] for r in ended), "timeouts": sum(r["timeouts"] for r in ended),
            "late": sum(r["late"] for r in ended), "skipped": sum(r["skipped"] for r in ended),
            "reply_ms_p99_max": max((r["reply_ms_p99"] for r in ended if r["reply_ms_p99"] is not None), default=None),
            "without_timeouts": sum(r["timeouts"] == 0 for r in ended),
            "identical_to_one_process": sum(bool(r.get("identical")) for r in ended),
        }  # fmt: skip
    for mode in ("stalled", "paced", "lockstep"):
        t = total[mode]
        print(f"{mode}: {t['ended_normally']}/{len(rows)} ended normally, {t['success']} succeeded; {t['timeouts']} timeouts, "
              f"{t['late']} late, {t['skipped']} skipped in all; reply p99 {t['reply_ms_p99_max'] or 0:.1f} ms at most"
              + ("" if mode == "stalled" else f"; identical to one process in {t['identical_to_one_process']} "
                 f"({t['without_timeouts']} without a timeout)"))  # fmt: skip
    print(f"in one process: {total['success_local']}/{len(rows)} succeeded")
    head = {"stalls": args.stalls, "stall_ms": [lo_ms, hi_ms], **opts}
    print(json.dumps({**head, "total": total, "episodes": rows}))


if __name__ == "__main__":
    main()
