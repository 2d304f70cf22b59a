"""The control step time of this checkout against another, run pair by pair on the same machine.

    git worktree add ../tnctl-base <commit>
    .venv/bin/python tools/compare_step_time.py --base ../tnctl-base [--runs 6]

For each scenario (UKF on the nominal plant, jUKF on the changed one: the TN-MPC's two loops; and the
acrobot's MPC on its true model) and each seed, one 5 s `tnctl control` episode from the paper's start on the base checkout, then one on
this one, alternating, both with this checkout's `.venv`. Prints the medians of the episodes' median
step times (`step_ms_median`), their ratio, and one JSON line.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
SCENARIOS = {
    "ukf": ["--estimator", "ukf"],
    "jukf": ["--estimator", "jukf", "--params", "changed"],
    "acrobot": ["--mechanism", "acrobot", "--controller", "mpc-analytic"],  # it ships no Tustin-Net: the MPC on its true model
}


def step_ms(root: Path, args: list[str], seed: int) -> float:
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "m.json"
        cmd = [sys.executable, "-m", "tnctl", "control", *args, "--duration", "5", "--seed", str(seed), "--json", str(out)]
        subprocess.run(cmd, cwd=root, env={**os.environ, "PYTHONPATH": str(root)}, capture_output=True, check=False)
        return float(json.loads(out.read_text())["step_ms_median"])


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--base", required=True, help="a checkout of the commit to compare against")
    p.add_argument("--runs", type=int, default=6, help="paired episodes per scenario (default 6)")
    args = p.parse_args()
    base = Path(args.base).resolve()
    out: dict[str, dict[str, float | list[float]]] = {}
    for name, argv in SCENARIOS.items():
        pairs = [(step_ms(base, argv, k), step_ms(ROOT, argv, k)) for k in range(args.runs)]
        b, n = statistics.median(x for x, _ in pairs), statistics.median(y for _, y in pairs)
        print(f"{name}: base {b:.3f} ms, this {n:.3f} ms, this/base {n / b:.3f} (medians of {args.runs} paired episodes)")
        out[name] = {"base_ms": b, "this_ms": n, "ratio": n / b, "pairs": [list(pr) for pr in pairs]}
    print(json.dumps(out))


if __name__ == "__main__":
    main()
