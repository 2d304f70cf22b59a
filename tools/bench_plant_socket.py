"""A plant over the socket (`tnctl plant serve` + `tnctl control --plant`) against the same loop in one process.

    .venv/bin/python tools/bench_plant_socket.py [--duration 20] [--runs 1]

For each scenario the served plant runs in its own process (`tnctl plant serve`, one session), the controller
in this one; the same episode then runs in this process alone. Scenarios: `regulation` (the TN-MPC with the
UKF from the paper's start to upright), `tracking` (the adaptive TN-MPC, jUKF, to theta1=0.7, theta2=-1.4,
the plant switching to the changed parameter set at 4 s), and `round_trip` (a client that answers every
observation at once with zero torque: the transport's own reply time). Prints per scenario the outcome both
ways, the final errors, the server's reply times (observation sent -> torque received: the client's step
plus the transport), its counts of timeouts and deadline misses, and one JSON line.
"""

from __future__ import annotations  # noqa: I001 (tnctl goes first)

import tnctl  # noqa: F401  first: it caps numpy's OpenBLAS threads before numpy loads, as for the CLI

import argparse
import json
import socket
import statistics
import subprocess
import sys
from contextlib import contextmanager
from collections.abc import Iterator

SCENARIOS = {
    "regulation": ({}, []),
    "tracking": ({"estimator": "jukf", "target": (0.7, -1.4)}, ["--switch-at", "4", "--switch-params", "changed"]),
}


@contextmanager
def server(extra: list[str]) -> Iterator[str]:
    """A `tnctl plant serve` process for one session; yields its URL."""
    proc = subprocess.Popen([sys.executable, "-m", "tnctl", "plant", "serve", "--port", "0", *extra], stdout=subprocess.PIPE, text=True)
    try:
        assert proc.stdout is not None
        line = proc.stdout.readline()
        if " on tcp://" not in line:
            raise SystemExit(f"bench_plant_socket: the server did not start: {line!r}")
        yield line.split(" on ")[1].split(",")[0]
        proc.wait(timeout=30)
    finally:
        proc.kill()


def round_trip(url: str, duration: float) -> dict:
    """A client answering zeros at once: the server's summary (its reply times are the transport's)."""
    import numpy as np

    from tnctl.sim.model import PlantSpec, build
    from tnctl.sim.protocol import RUNNING, decode_observation, encode_command, hello_line, obs_size
    from tnctl.sim.remote import mechanism_hello, parse_url

    mech = build(PlantSpec()).mechanism
    sock = socket.create_connection(parse_url(url), timeout=5)
    sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
    sock.sendall(hello_line({**mechanism_hello(mech), "duration": duration}))
    buf, size, zero = b"", obs_size(mech.n, mech.m), np.zeros(mech.m)
    while b"\n" not in buf:
        buf += sock.recv(4096)
    buf = buf.partition(b"\n")[2]
    while True:
        while len(buf) < size:
            buf += sock.recv(65536)
        obs = decode_observation(buf[:size], mech.n, mech.m)
        buf = buf[size:]
        if obs.status != RUNNING:
            break
        sock.sendall(encode_command(obs.step, zero))
    while b"\n" not in buf:
        buf += sock.recv(65536)
    sock.close()
    return json.loads(buf.partition(b"\n")[0])


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--duration", type=float, default=20.0)
    p.add_argument("--runs", type=int, default=1)
    p.add_argument("--only", action="append", default=[], choices=list(SCENARIOS), help="run only these scenarios (repeatable)")
    args = p.parse_args()
    import torch

    from tnctl.experiments.closed_loop import run_control
    from tnctl.experiments.control_settings import ControlSettings
    from tnctl.sim.model import PlantSpec

    torch.set_num_threads(1)
    out: dict[str, dict] = {}
    for name, (opts, serve_args) in SCENARIOS.items():
        if args.only and name not in args.only:
            continue
        rows = []
        for seed in range(args.runs):
            with server([*serve_args, "--seed", str(seed)]) as url:
                remote = run_control(ControlSettings(duration=args.duration, seed=seed, plant_url=url, **opts)).metrics  # type: ignore[arg-type]
            switches = ((4.0, "changed", ()),) if serve_args else ()
            local = run_control(ControlSettings(duration=args.duration, seed=seed, plant=PlantSpec(switches=switches), **opts)).metrics  # type: ignore[arg-type]
            s = remote["remote"]["server"]
            worst = max(abs(remote["final_error"][j] - e) / max(abs(e), 1e-12) for j, e in local["final_error"].items())
            rows.append({
                "success_remote": remote["success"], "success_local": local["success"],
                "same_outcome": remote["success"] == local["success"],
                "final_error_remote": remote["final_error"], "final_error_local": local["final_error"],
                "final_error_rel_diff_max": worst, "cost_remote": remote["cost"], "cost_local": local["cost"],
                "reply_ms_median": s["reply_ms"]["median"], "reply_ms_p99": s["reply_ms"]["p99"], "reply_ms_max": s["reply_ms"]["max"],
                "step_ms_median": remote["step_ms_median"], "timeouts": s["counts"]["timeouts"],
                "deadline_misses": s["realtime"]["deadline_misses"], "wall_s": s["realtime"]["wall_s"],
                "failure_remote": remote["failure_reason"], "failure_local": local["failure_reason"],
            })  # fmt: skip
            r = rows[-1]
            there = "success" if r["success_remote"] else f"FAILED: {r['failure_remote']}"
            here = "success" if r["success_local"] else f"FAILED: {r['failure_local']}"
            print(f"  {name} seed {seed}: over the socket {there}, {r['timeouts']} timeouts; in process {here}")
        med = {
            k: statistics.median(r[k] for r in rows)
            for k in rows[0]
            if isinstance(rows[0][k], float | int) and not isinstance(rows[0][k], bool)
        }
        med |= {k: sum(r[k] for r in rows) for k in ("success_remote", "success_local", "same_outcome", "timeouts", "deadline_misses")}
        med["final_error_remote"], med["final_error_local"] = rows[0]["final_error_remote"], rows[0]["final_error_local"]
        med["per_seed"] = [{k: r[k] for k in ("success_remote", "success_local", "timeouts", "final_error_rel_diff_max")} for r in rows]
        out[name] = med
        print(f"{name}: success {med['success_remote']}/{args.runs} over the socket, {med['success_local']}/{args.runs} in process; "
              f"final error differs by {100 * med['final_error_rel_diff_max']:.2f}% at most; reply {med['reply_ms_median']:.3f} ms "
              f"median / {med['reply_ms_p99']:.3f} p99 / {med['reply_ms_max']:.3f} max (client step {med['step_ms_median']:.3f} ms); "
              f"{med['timeouts']} timeouts, {med['deadline_misses']} server deadline misses; wall {med['wall_s']:.3f} s")  # fmt: skip
    rows = []
    for _ in range(args.runs):
        with server([]) as url:
            rows.append(round_trip(url, args.duration))
    rt = {k: statistics.median(r["reply_ms"][k] for r in rows) for k in ("median", "p99", "max")}
    rt["timeouts"] = sum(r["counts"]["timeouts"] for r in rows)
    out["round_trip"] = rt
    print(f"round_trip: reply {rt['median']:.3f} ms median / {rt['p99']:.3f} p99 / {rt['max']:.3f} max, {rt['timeouts']} timeouts")
    print(json.dumps({"duration_s": args.duration, "runs": args.runs, "scenarios": out}))


if __name__ == "__main__":
    main()
