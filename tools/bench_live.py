"""What live viewing costs a closed-loop run: step time and wall time with and without `--connect`.

    .venv/bin/python tools/bench_live.py [--duration 10] [--runs 3] [--every 10] [--realtime]

Starts a rerun gRPC server on a free loopback port (the `rerun` binary of the rerun-sdk, `--save` into a
temporary file: a viewer that takes everything), then runs, alternately, `--runs` episodes without a live
view and `--runs` streamed into the server, for each loop (the TN-MPC with the UKF on the nominal plant, with
the jUKF on the changed one). Prints per loop and case the medians over the runs of the control step's time
(median and p95 of `timing/step`: the controller's timed step), the episode's wall time (`run_control`), the
wall time until the recording is written and the viewer has it all (`write_outputs` + `close`), and for the
live case the wall time of the sending at a step that sends (off the timed step); with `--realtime`, the
deadline misses (summed over the runs) and the live view's deferred turns. One JSON line at the end.
"""

from __future__ import annotations  # noqa: I001 (tnctl goes first)

import tnctl  # noqa: F401  first: it caps numpy's OpenBLAS threads before numpy loads, as for the CLI

import argparse
import json
import socket
import statistics
import subprocess
import tempfile
import time
from pathlib import Path
from tnctl.sim.model import PlantSpec

LOOPS = {"ukf": {"estimator": "ukf"}, "jukf": {"estimator": "jukf", "plant": PlantSpec("changed")}}


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--duration", type=float, default=10.0)
    p.add_argument("--runs", type=int, default=3)
    p.add_argument("--every", type=int, default=10, help="control steps per batch streamed (tnctl's --live-every)")
    p.add_argument("--realtime", action="store_true", help="paced episodes (--realtime): deadline misses with and without")
    args = p.parse_args()
    import rerun_cli
    import torch

    from tnctl.experiments.closed_loop import run_control, write_outputs
    from tnctl.experiments.control_settings import ControlSettings
    from tnctl.viz.live import LiveStream
    from tnctl.viz.live_config import LiveConfig, viewer_listening

    torch.set_num_threads(1)
    port = _free_port()
    url = f"rerun+http://127.0.0.1:{port}/proxy"
    with tempfile.TemporaryDirectory() as tmp:
        server = subprocess.Popen(
            [str(Path(rerun_cli.__file__).parent / "rerun"), "--bind", "127.0.0.1", "--port", str(port), "--save", f"{tmp}/received.rrd"],
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
        )
        try:
            deadline = time.monotonic() + 20
            while not viewer_listening(url, 0.2):
                if server.poll() is not None or time.monotonic() > deadline:
                    raise SystemExit("bench_live: the rerun server did not start")
                time.sleep(0.05)
            out: dict[str, dict] = {}
            for name, opts in LOOPS.items():
                rows: dict[str, list[dict]] = {"off": [], "live": []}
                for run in range(args.runs):
                    for case in ("off", "live"):
                        live = LiveStream(LiveConfig(url=url, every=args.every), name=f"{name}_{run}") if case == "live" else None
                        settings = ControlSettings(duration=args.duration, seed=run, realtime=args.realtime, **opts)
                        t0 = time.perf_counter()
                        result = run_control(settings, live=live)
                        t1 = time.perf_counter()
                        write_outputs(result, rrd=f"{tmp}/{case}.rrd", live=live)
                        note = live.close() if live is not None else None
                        t2 = time.perf_counter()
                        if note:
                            raise SystemExit(f"bench_live: {note}")
                        met = result.metrics
                        row = {
                            "step_ms_median": met["step_ms_median"],
                            "step_ms_p95": met["step_ms_p95"],
                            "episode_s": t1 - t0,
                            "total_s": t2 - t0,
                            "success": met["success"],
                        }
                        if args.realtime:
                            row["deadline_misses"] = met["realtime"]["deadline_misses"]
                        if live is not None:
                            for key in ("send_ms_median", "send_ms_max", "deferred"):
                                row[key] = met["live"][key]
                        rows[case].append(row)
                out[name] = {}
                for case, rs in rows.items():
                    med = {k: statistics.median(float(r[k]) for r in rs) for k in rs[0] if k != "success"}
                    med["successes"] = sum(r["success"] for r in rs)
                    if args.realtime:
                        med["deadline_misses_total"] = sum(r["deadline_misses"] for r in rs)
                    out[name][case] = med
                    extra = (
                        f", sending {med['send_ms_median']:.2f} ms median / {med['send_ms_max']:.1f} ms max at a step that sends "
                        f"(each entity every {args.every} steps)"
                        if case == "live"
                        else ""
                    )
                    misses = f", misses {med['deadline_misses_total']:g} in {args.runs} runs" if args.realtime else ""
                    print(
                        f"{name} {case:4}: step {med['step_ms_median']:.3f} ms median / {med['step_ms_p95']:.3f} ms p95, "
                        f"episode {med['episode_s']:.2f} s, with the recording written {med['total_s']:.2f} s{misses}{extra}; "
                        f"{med['successes']} of {args.runs} succeed (medians of {args.runs} runs, {args.duration:g} s episodes)"
                    )
        finally:
            server.kill()
            server.wait(timeout=10)
    print(json.dumps({"duration_s": args.duration, "runs": args.runs, "every": args.every, "realtime": args.realtime, "loops": out}))


if __name__ == "__main__":
    main()
