"""`tnctl simulate` end to end: the outputs, the recording read back with rerun's reader, bad input."""

import json
import subprocess
import sys

import numpy as np
import pytest
from conftest import run_cli
from rerun.chunk import RrdReader
from rrd_helpers import documented_entity_paths, rrd_rows


def test_simulate_writes_recording_arrays_and_summary(tmp_path, capsys):
    rrd, npz, js = tmp_path / "ep.rrd", tmp_path / "ep.npz", tmp_path / "ep.json"
    code, out, err = run_cli(
        [
            "simulate",
            "--controller",
            "lqr",
            "--duration",
            "2",
            "--release-at",
            "1",
            "--seed",
            "3",
            "--rrd",
            rrd,
            "--out",
            npz,
            "--json",
            js,
        ],
        capsys,
    )
    assert code == 0, err
    assert f"rerun {rrd}" in out
    arrays = np.load(npz)
    assert arrays["time"].shape == (201,) and arrays["true_state"].shape == (201, 4)
    assert arrays["measurement"].shape == (201, 2) and arrays["torque"].shape == (200, 2)
    assert np.all(arrays["torque"][100:] == 0)  # released at 1 s
    summary = json.loads(js.read_text())
    assert summary["status"] == "ok" and summary["steps"] == 200
    assert summary["settings"]["seed"] == 3 and summary["events"][0]["time"] == 1.0

    rows = rrd_rows(rrd)
    expected = documented_entity_paths("simulate") + documented_entity_paths("target")  # the LQR holds a set point
    assert len(expected) >= 15
    for path in expected:
        assert path in rows, f"docs/recordings.md lists {path}, recording lacks it"
        per_step = 200 if "/torque/" in path or "/limits/" in path else 201  # torques and their limits live on the 200 intervals
        assert rows[path] == per_step, path
    assert rows["/events"] == 1  # the release
    # the recorded values are the episode's
    chunk = next(c for c in RrdReader(str(rrd)).store().stream().to_chunks() if c.entity_path == "/state/shoulder" and not c.is_static)
    values = np.concatenate(chunk.to_record_batch().column("Scalars:scalars").to_numpy(zero_copy_only=False)).astype(float)
    np.testing.assert_allclose(values, arrays["true_state"][:, 0])


def test_same_seed_same_episode(tmp_path, capsys):
    outs = []
    for name in ("a", "b"):
        path = tmp_path / f"{name}.npz"
        assert run_cli(["simulate", "--controller", "random", "--duration", "1", "--seed", "5", "--out", path], capsys)[0] == 0
        outs.append(np.load(path))
    assert np.array_equal(outs[0]["measurement"], outs[1]["measurement"])
    assert np.array_equal(outs[0]["torque"], outs[1]["torque"])


@pytest.mark.parametrize(
    ("argv", "needle"),
    [
        (["--init", "theta1=0.1,theta3=2"], "unknown field 'theta3'"),
        (["--init", "theta1"], "NAME=VALUE"),
        (["--init", "theta1=abc"], "not a number"),
        (["--controller", "pid"], "valid: zero, lqr, random"),
        (["--duration", "-1"], "--duration must be > 0"),
        (["--target", "theta1=1.5"], "unreachable"),
        (["--set", "body/link2/mass=-1"], "mass must be > 0"),
    ],
)
def test_bad_input_is_one_line_and_writes_nothing(tmp_path, capsys, argv, needle):
    out = tmp_path / "keep.npz"
    out.write_bytes(b"old")
    code, _, err = run_cli(["simulate", "--out", out, *argv], capsys)
    assert code == 2
    lines = err.strip().splitlines()
    assert len(lines) == 1 and needle in lines[0] and "Traceback" not in err
    assert out.read_bytes() == b"old"


def test_unwritable_output_is_refused_before_running(tmp_path, capsys):
    blocker = tmp_path / "f"
    blocker.write_text("x")
    code, out, err = run_cli(["simulate", "--rrd", blocker / "ep.rrd"], capsys)
    assert code == 2 and "cannot create folder" in err and "wrote" not in out


@pytest.mark.slow
def test_the_lqr_on_the_double_pendulum_simulates_without_torch(tmp_path, capsys):
    """`tnctl simulate --controller lqr` on the Lagrangian design model needs no torch: with its import refused, the
    command runs and writes the same summary as in this process (torch is most of a command's start)."""
    argv = ["simulate", "--controller", "lqr", "--duration", "0.3"]
    code = (
        "import sys; sys.modules['torch'] = None; from tnctl.cli import main;"
        f"sys.exit(main({[*argv, '--json', str(tmp_path / 'bare.json')]!r}))"
    )
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    assert run_cli([*argv, "--json", tmp_path / "here.json"], capsys)[0] == 0
    assert json.loads((tmp_path / "bare.json").read_text()) == json.loads((tmp_path / "here.json").read_text())
