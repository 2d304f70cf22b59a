"""The control step from Python (`run_control`) against `tnctl control`, alternating in one run.

    .venv/bin/python tools/bench_python_api.py [--runs 5] [--duration 3]

Each run: one `tnctl control` episode in a subprocess, then the same episode from Python in this process, which
keeps torch's default thread count (the library scopes its own policy: `tnctl.threads`), for the UKF on the
nominal plant and the jUKF on the changed one. Prints the medians of the episodes' median step times, the ratio
Python / CLI, and one JSON line.
"""

from __future__ import annotations  # noqa: I001 (tnctl goes first)

import tnctl  # noqa: F401  first: it caps numpy's OpenBLAS threads before numpy loads, as for the CLI

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

SCENARIOS = {"ukf": {"estimator": "ukf"}, "jukf": {"estimator": "jukf", "params": "changed"}}  # tnctl control options


def cli_step(kw: dict[str, str], duration: float, seed: int) -> float:
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "m.json"
        args = [f"--{k}={v}" for k, v in kw.items()]
        cmd = [sys.executable, "-m", "tnctl", "control", *args, "--duration", str(duration), "--seed", str(seed), "--json", str(out)]
        subprocess.run(cmd, env=os.environ, capture_output=True, check=True)
        return float(json.loads(out.read_text())["step_ms_median"])


def python_step(kw: dict[str, str], duration: float, seed: int) -> float:
    from tnctl.experiments.closed_loop import run_control
    from tnctl.experiments.control_settings import ControlSettings
    from tnctl.sim.model import PlantSpec

    rest = {k: v for k, v in kw.items() if k != "params"}
    settings = ControlSettings(duration=duration, seed=seed, plant=PlantSpec(kw.get("params", "nominal")), **rest)
    return float(run_control(settings).metrics["step_ms_median"])


def main() -> None:
    import torch

    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--runs", type=int, default=5)
    p.add_argument("--duration", type=float, default=3.0)
    args = p.parse_args()
    threads = torch.get_num_threads()
    times = {(name, where): [] for name in SCENARIOS for where in ("cli", "python")}
    for run in range(args.runs):
        for name, kw in SCENARIOS.items():
            times[name, "cli"].append(cli_step(kw, args.duration, seed=run))
            times[name, "python"].append(python_step(kw, args.duration, seed=run))
    assert torch.get_num_threads() == threads, "the library left torch's thread count changed"
    print(f"control step, median over {args.runs} runs of each episode's median (torch threads in this process: {threads})")
    print(f"{'scenario':10s} {'cli ms':>8s} {'python ms':>10s} {'python/cli':>11s}")
    result = {}
    for name in SCENARIOS:
        cli, py = statistics.median(times[name, "cli"]), statistics.median(times[name, "python"])
        result[name] = {"cli_ms": round(cli, 4), "python_ms": round(py, 4), "ratio": round(py / cli, 3)}
        print(f"{name:10s} {cli:8.3f} {py:10.3f} {py / cli:11.3f}")
    print(json.dumps({"bench": "python_api", "runs": args.runs, "duration": args.duration, "torch_threads": threads, **result}))


if __name__ == "__main__":
    main()
