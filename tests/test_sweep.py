"""`tnctl sweep`: resumable rows, kill and resume, backends agree, bad input."""

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from conftest import lqr_steady_angles, run_cli

from tnctl.experiments.sweep import RowTable, SweepSpec, columns_for, episode_id, parse_axis, read_rows

ROOT = Path(__file__).resolve().parent.parent
# LQR episodes: real plant, fast (about 0.1 s each).
GRID = ["--grid", "controller=lqr", "--grid", "duration=2", "--grid", "set:body/link2/mass=0.15:0.35:6", "--grid", "init.theta1=0.05,0.1"]


def by_id(rows):
    return {r["episode_id"]: r for r in rows}


def test_grid_axis_syntax():
    assert parse_axis("set:body/link2/mass=0.15:0.35:5") == ("set:body/link2/mass", [0.15, 0.2, 0.25, 0.3, 0.35])
    assert parse_axis("controller=lqr,mpc") == ("controller", ["lqr", "mpc"])
    assert parse_axis("seed=1,2") == ("seed", [1, 2])


def test_seeds_do_not_depend_on_order_or_backend():
    a = SweepSpec(axes=(("controller", ("lqr",)), ("meas_noise", (0.0, 0.01))), seed=3)
    b = SweepSpec(axes=(("meas_noise", (0.01, 0.0)), ("controller", ("lqr",))), seed=3)
    assert sorted(episode_id(s) for s in a.settings()) == sorted(episode_id(s) for s in b.settings())
    assert {s["seed"] for s in a.settings()} == {s["seed"] for s in b.settings()}
    assert len({s["seed"] for s in a.settings()}) == 2


@pytest.mark.slow
def test_sweep_rows_and_rerun_runs_nothing(tmp_path, capsys):
    out = tmp_path / "rows.csv"
    code, text, err = run_cli(["sweep", "--out", out, "--workers", "1", *GRID], capsys)
    assert code == 0, err
    rows = read_rows(out)
    assert len(rows) == 12 and len(by_id(rows)) == 12
    assert all(r["success"] == "True" for r in rows)  # LQR holds all of these
    masses = sorted({float(r["set:body/link2/mass"]) for r in rows})
    assert masses == [0.15, 0.19, 0.23, 0.27, 0.31, 0.35]
    code, text, _ = run_cli(["sweep", "--out", out, "--workers", "1", *GRID], capsys)
    assert code == 0 and "ran 0 episodes" in text
    assert read_rows(out) == rows


def test_a_table_resumed_after_the_model_changed_runs_its_episodes_again(tmp_path, capsys, monkeypatch):
    import torch

    import tnctl.models.checkpoint as ckpt

    out = tmp_path / "rows.csv"
    grid = ["--grid", "controller=lqr", "--grid", "duration=1.5", "--grid", "init.theta1=0.05,0.1"]
    assert run_cli(["sweep", "--out", out, "--workers", "1", *grid], capsys)[0] == 0
    other = ckpt.load_model()
    with torch.no_grad():
        other.head.bias += 1e-3
    monkeypatch.setattr(ckpt, "DEFAULT_MODEL_DIR", ckpt.save_model(other, tmp_path / "other_tn", {}))
    code, text, _ = run_cli(["sweep", "--out", out, "--workers", "1", *grid], capsys)
    assert code == 0 and "ran 2 episodes" in text
    rows = read_rows(out)
    assert len(rows) == 4 and len({r["model_sha256"] for r in rows}) == 2


@pytest.mark.slow
def test_two_workers_give_the_same_rows(tmp_path, capsys):
    one, two = tmp_path / "one.csv", tmp_path / "two.csv"
    assert run_cli(["sweep", "--out", one, "--workers", "1", *GRID], capsys)[0] == 0
    assert run_cli(["sweep", "--out", two, "--workers", "2", *GRID], capsys)[0] == 0
    assert by_id(read_rows(one)) == by_id(read_rows(two))


@pytest.mark.slow
def test_batched_rows_equal_one_at_a_time(tmp_path, capsys):
    """Lockstep batches (`--batch`) of the Tustin-Net's MPC with the UKF and on the true state, on two
    workers, give the rows `--batch 1` gives, cell for cell."""
    grid = ["--grid", "controller=mpc", "--grid", "estimator=ukf,none", "--grid", "duration=1", "--grid", "seed=0,1,2,3,4,5"]
    one, three = tmp_path / "one.csv", tmp_path / "three.csv"
    assert run_cli(["sweep", "--out", one, "--workers", "1", "--batch", "1", *grid], capsys)[0] == 0
    assert run_cli(["sweep", "--out", three, "--workers", "2", "--batch", "3", *grid], capsys)[0] == 0
    rows = read_rows(one)
    assert len(rows) == 12 and by_id(rows) == by_id(read_rows(three))


@pytest.mark.slow
def test_killed_sweep_resumes_without_duplicates_or_gaps(tmp_path, capsys):
    out = tmp_path / "rows.csv"
    ref = tmp_path / "ref.csv"
    assert run_cli(["sweep", "--out", ref, "--workers", "1", *GRID], capsys)[0] == 0
    cmd = [sys.executable, "-m", "tnctl", "sweep", "--out", str(out), "--workers", "1", "--batch", "2", *GRID]  # rows by twos
    proc = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
    deadline = time.time() + 120
    while time.time() < deadline and (not out.exists() or out.read_text().count("\n") < 4):
        time.sleep(0.05)
    os.killpg(proc.pid, signal.SIGKILL)
    proc.wait()
    partial = read_rows(out)
    assert 3 <= len(partial) < 12, "the kill must land mid-sweep"
    with open(out, "a") as f:
        f.write("deadbeef,lqr,2.0,12")  # and a torn line, as a kill inside a write would leave
    code, text, _ = run_cli(["sweep", "--out", out, "--workers", "2", *GRID], capsys)
    assert code == 0 and f"ran {12 - len(partial)} episodes" in text
    rows = read_rows(out)
    assert len(rows) == 12 and by_id(rows) == by_id(read_rows(ref))


def test_importing_tnctl_keeps_numpy_on_one_thread():
    """numpy's OpenBLAS helper threads spin on the other core and slow parallel episodes (tools/bench_sweep.py,
    docs/benchmarks.md). A matmul large enough for
    OpenBLAS to go parallel must leave the process with the one thread it started with."""
    if len(os.sched_getaffinity(0)) < 2:
        pytest.skip("one CPU: OpenBLAS starts no helper threads, so the cap cannot be told from its absence")
    code = "import {}numpy as np, os; a = np.random.rand(400, 400); [a @ a for _ in range(5)]; print(len(os.listdir('/proc/self/task')))"
    env = {k: v for k, v in os.environ.items() if k not in ("OPENBLAS_NUM_THREADS", "GOTO_NUM_THREADS", "OMP_NUM_THREADS")}

    def threads(prefix: str) -> int:
        return int(subprocess.run([sys.executable, "-c", code.format(prefix)], capture_output=True, text=True, env=env, check=True).stdout)

    assert threads("") > 1  # without tnctl, OpenBLAS does start helpers here: the check below can fail
    assert threads("tnctl, ") == 1


@pytest.mark.slow
def test_ray_backend_gives_the_same_rows(tmp_path, capsys):
    pytest.importorskip("ray", reason="Ray is not installed (pip install '.[ray]'): the Ray backend is untested here")
    local, ray_out = tmp_path / "local.csv", tmp_path / "ray.csv"
    grid = ["--grid", "controller=lqr", "--grid", "duration=0.5", "--grid", "meas_noise=0,0.01"]
    assert run_cli(["sweep", "--out", local, "--workers", "1", *grid], capsys)[0] == 0
    code, _, err = run_cli(["sweep", "--out", ray_out, "--workers", "2", "--backend", "ray", *grid], capsys)
    assert code == 0, err
    assert by_id(read_rows(local)) == by_id(read_rows(ray_out))


def test_a_plant_axis_changes_the_plant_alone_and_a_set_axis_both(tmp_path, capsys):
    """At a set point off equilibrium, an LQR designed for the nominal plant rests where the analytic
    model says it must on the heavier plant (`plant:`), and on target when it is told of the change (`set:`)."""
    target = np.array([0.7, -1.4])
    fixed = ["--grid", "controller=lqr", "--grid", "duration=4", "--grid", "meas_noise=0", "--grid", "target.theta1=0.7"]
    fixed += ["--grid", "target.theta2=-1.4"]
    finals = {}
    for prefix in ("plant", "set"):
        out = tmp_path / f"{prefix}.csv"
        code, _, err = run_cli(["sweep", "--out", out, "--workers", "1", *fixed, "--grid", f"{prefix}:body/link2/mass=0.3"], capsys)
        assert code == 0, err
        (row,) = read_rows(out)
        finals[prefix] = np.array([float(row["final_error.shoulder"]), float(row["final_error.elbow"])])
    predicted = lqr_steady_angles(0.3, target) - target
    assert np.abs(predicted).max() > 0.05  # off by more than the success band: the test can tell the two apart
    np.testing.assert_allclose(finals["plant"], predicted, atol=2e-3)
    assert np.abs(finals["set"]).max() < 2e-3


@pytest.mark.parametrize(
    ("argv", "needle"),
    [
        (["--grid", "mass=0.1,0.2"], "unknown grid axis 'mass'"),
        (["--grid", "plant:body/link9/mass=0.1"], "a set:/plant: axis: no body named 'link9'"),
        (["--grid", "target.theta1=1.5"], "is unreachable"),
        # reachable for the analytic model, not within the limits for the Tustin-Net: refused before any row
        (["--grid", "controller=lqr,mpc", "--grid", "target.theta1=1.2", "--grid", "target.theta2=-1.0"], "is unreachable"),
        (["--grid", "controller="], "empty grid"),
        (["--grid", "meas_noise=0:0.01:0"], "empty grid"),
        ([], "the sweep is empty"),
        (["--grid", "controller=pid"], "unknown controller 'pid'"),
        (["--grid", "set:body/link9/mass=0.1"], "a set:/plant: axis: no body named 'link9'"),
        (["--grid", "scale:body/link9/mass=0.1"], "no body 'link9'; its bodies: link1, link2"),
        (["--grid", "controller=lqr", "--backend", "ray", "--address", "127.0.0.1:1"], "cannot reach Ray"),
        (["--grid", "controller=lqr", "--backend", "slurm"], "valid: local, ray"),
        (["--grid", "controller=lqr", "--batch", "0"], "--batch must be >= 1"),
    ],
)
def test_bad_input_is_one_line_and_writes_nothing(tmp_path, capsys, argv, needle):
    out = tmp_path / "rows.csv"
    code, _, err = run_cli(["sweep", "--out", out, *argv], capsys)
    assert code == 2 and len(err.strip().splitlines()) == 1 and needle in err, err
    assert not out.exists()


def test_a_batch_is_refused_only_where_its_episodes_cannot_fit():
    """The memory check counts the episodes held at once: batch x workers, but never more than the run has."""
    from tnctl.cli.guards import check_batch
    from tnctl.sim.errors import ConfigError

    assert check_batch(10**9, 2, 6, 500) == 10**9  # six episodes fit, however large the batch
    with pytest.raises(ConfigError, match=r"--batch 1000000000 x --workers 2 \(1000000000 of 1000000000 episodes at once\)"):
        check_batch(10**9, 2, 10**9, 500)
    with pytest.raises(ConfigError, match=r"--batch 32 x --workers 2 \(64 of 64 episodes at once\)"):
        check_batch(32, 2, 64, 10**9)  # a trace of 1e9 steps each does not fit


def test_existing_table_with_other_columns_is_refused(tmp_path):
    out = tmp_path / "rows.csv"
    spec = SweepSpec(axes=(("controller", ("lqr",)),))
    RowTable(out, columns_for(spec)).append({"episode_id": "x", "controller": "lqr", "seed": 1})
    other = SweepSpec(axes=(("controller", ("lqr",)), ("meas_noise", (0.0,))))
    with pytest.raises(ValueError, match=r"written by another run \(only in this run: meas_noise\); resume it with the same options"):
        RowTable(out, columns_for(other))


@pytest.mark.slow
def test_final_error_columns_name_every_joint_of_every_mechanism_and_hold_its_error(tmp_path, capsys):
    """A cart row carries the error of all three of its joints (the table once kept the first two, by index), under
    the joint names of the file; the final error of `control --json` is the same numbers."""
    out, js = tmp_path / "cart.csv", tmp_path / "cart.json"
    grid = ["--grid", "mechanism=cart_double_pendulum", "--grid", "controller=lqr", "--grid", "duration=1", "--grid", "seed=3"]
    code, _, err = run_cli(["sweep", "--out", out, "--workers", "1", *grid], capsys)
    assert code == 0, err
    (row,) = read_rows(out)
    columns = [c for c in row if c.startswith("final_error")]
    assert columns == ["final_error.cart", "final_error.hinge1", "final_error.hinge2"]
    argv = ["control", "--mechanism", "cart_double_pendulum", "--controller", "lqr", "--duration", "1", "--seed", "3", "--json", js]
    run_cli(argv, capsys)
    final = json.loads(js.read_text())["final_error"]
    assert [float(row[f"final_error.{j}"]) for j in ("cart", "hinge1", "hinge2")] == [final[j] for j in ("cart", "hinge1", "hinge2")]


@pytest.mark.parametrize(("episodes", "size", "workers"), [(66, 32, 2), (64, 32, 2), (5, 32, 2), (7, 2, 1), (1, 32, 4)])
def test_batches_split_each_key_evenly_within_the_size(episodes, size, workers):
    """Every episode once, in order, one key per batch, none longer than `--batch`, and a key's batches within one
    episode of each other (no tail of two beside two of 32)."""
    from tnctl.experiments.sweep import Batching, batches

    todo = [{"i": i, "kind": i % 2} for i in range(episodes)]
    got = batches(todo, Batching(lambda b: b, lambda s: s["kind"], size), workers)
    assert sorted(s["i"] for b in got for s in b) == list(range(episodes))
    for b in got:
        assert len({s["kind"] for s in b}) == 1 and 1 <= len(b) <= size and [s["i"] for s in b] == sorted(s["i"] for s in b)
    for kind in (0, 1):
        lengths = [len(b) for b in got if b[0]["kind"] == kind]
        assert not lengths or max(lengths) - min(lengths) <= 1
