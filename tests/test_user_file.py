"""A user's file through `make model MECHANISM=PATH` and `control`, with no code: a pendubot of other dimensions than
the shipped one (`tools/example_files.py`), its rigid-body model identified from the default recipe's data, balanced
from 10 random starts by the MPC with the UKF from measured positions."""

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "tools"))

import example_files  # noqa: E402
import region_of_attraction  # noqa: E402

#: 22 of the recipe's 450 episodes (the figures in docs/control.md use all of them; 65 gave the same 10/10): the suite's
#: minutes.
SMALLER = "--open-loop 10 --lqr 8 --lqr-target 4"


@pytest.mark.slow
def test_make_model_on_a_users_pendubot_balances_it(tmp_path):
    pendubot, _ = example_files.write(tmp_path / "files")
    bin_dir = Path(sys.executable).parent
    env = {**os.environ, "MECHANISM": str(pendubot), "DATA": str(tmp_path / "data"), "OUT": str(tmp_path / "model"),
           "TNCTL": str(bin_dir / "tnctl"), "PYTHON": sys.executable, "MUJOCO_GL": "egl",
           "COLLECT_EXTRA": SMALLER}  # fmt: skip
    run = subprocess.run(["bash", str(ROOT / "tools" / "train_default.sh")], env=env, capture_output=True, text=True, timeout=1800)
    assert run.returncode == 0, run.stderr[-2000:]
    config = json.loads((tmp_path / "model" / "config.json").read_text())
    assert config["arch"] == "rigid" and config["mechanism"]["name"] == "my_pendubot"
    # The under-actuated recipe: its closed-loop episodes start within 0.02 rad of upright (the acrobot's).
    meta = json.loads((tmp_path / "data" / "meta.json").read_text())
    assert meta["config"]["lqr_init_angle"] == 0.02
    model = str(tmp_path / "model")
    jobs = [("mpc", "ukf", str(pendubot), "nominal", model, region_of_attraction.start(2, 0.05, k), k, 5.0, 0.02) for k in range(10)]
    results = region_of_attraction.episodes(jobs)  # one lockstep batch
    assert [r["success"] for r in results] == [True] * 10, [r["reason"] for r in results]
