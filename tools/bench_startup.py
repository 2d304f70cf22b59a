"""Start-up of a command: its wall time, and what its imports cost, against `tnctl params show` (the lightest command).

    .venv/bin/python tools/bench_startup.py [--runs 5]

1. Wall time of whole processes, run in turn (`params show`, `control --duration 0.5`, `control --duration 0.5
   --rrd FILE`), median over `--runs` rounds; the ratio of each to `params show` is taken round by round.
2. The imports of `tnctl control` (`python -X importtime`): the packages that cost most (torch, rerun, mujoco,
   scipy, dm_control), cumulative, median over the rounds; and whether rerun is imported at all.

Prints a table and one JSON line. The machine is shared: quote medians.
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

#: Top-level packages whose cumulative import time is reported.
PACKAGES = ("torch", "rerun", "mujoco", "scipy.linalg", "dm_control.mjcf", "numpy", "tnctl")


def wall(argv: list[str]) -> float:
    t0 = time.perf_counter()
    r = subprocess.run([sys.executable, "-m", "tnctl", *argv], capture_output=True, text=True)
    if r.returncode not in (0, 1):  # 1: a 0.5 s episode is too short for control's success rule, which is no matter here
        sys.exit(f"bench_startup: tnctl {' '.join(argv)} exited {r.returncode}: {r.stderr.strip()[-300:]}")
    return time.perf_counter() - t0


def import_times(argv: list[str]) -> dict[str, float]:
    """Cumulative import seconds of `PACKAGES` in one run of `argv` (0 for one not imported)."""
    r = subprocess.run([sys.executable, "-X", "importtime", "-m", "tnctl", *argv], capture_output=True, text=True)
    out = dict.fromkeys(PACKAGES, 0.0)
    for line in r.stderr.splitlines():
        if not line.startswith("import time:"):
            continue
        _, cumulative, name = (part.strip() for part in line.removeprefix("import time:").split("|"))
        if name in out and cumulative.isdigit():
            out[name] = max(out[name], int(cumulative) / 1e6)
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=5)
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        commands = {
            "params show": ["params", "show"],
            "control 0.5 s": ["control", "--duration", "0.5"],
            "control 0.5 s --rrd": ["control", "--duration", "0.5", "--rrd", str(Path(tmp) / "c.rrd")],
        }
        walls: dict[str, list[float]] = {k: [] for k in commands}
        imports: list[dict[str, float]] = []
        wall(["params", "show"])  # warm the file cache
        for _ in range(args.runs):
            for name, argv in commands.items():
                walls[name].append(wall(argv))
            imports.append(import_times(commands["control 0.5 s"]))
    base = walls["params show"]
    print(f"{'command':<22} {'wall s (median)':>16} {'/ params show':>14}")
    result: dict[str, object] = {"runs": args.runs}
    for name, ts in walls.items():
        ratio = statistics.median(t / b for t, b in zip(ts, base, strict=True))
        print(f"{name:<22} {statistics.median(ts):>16.2f} {ratio:>14.2f}")
        key = name.replace(" ", "_").replace(".", "").replace("-", "")
        result[key] = {"wall_s": round(statistics.median(ts), 3), "ratio": round(ratio, 3)}
    print("\nimports of `tnctl control --duration 0.5`, cumulative s (median):")
    med = {p: statistics.median(i[p] for i in imports) for p in PACKAGES}
    for p, v in med.items():
        print(f"  {p:<16} {v:6.2f}")
    result["imports_s"] = {p: round(v, 3) for p, v in med.items()}
    result["rerun_imported"] = any(i["rerun"] > 0 for i in imports)
    print(json.dumps(result))


if __name__ == "__main__":
    main()
