"""`tnctl control` end to end: outputs, the recording read back against docs/recordings.md, bad input."""

import json

import numpy as np
import pytest
import torch
from conftest import run_cli
from rrd_helpers import (
    blueprint_views,
    documented_entity_paths,
    recording_name,
    recording_properties,
    rrd_entities,
    rrd_rows,
    rrd_scalars,
    rrd_text_log,
    rrd_views,
    unshown,
)

from tnctl.cli.argv import control_argv
from tnctl.models.checkpoint import save_model
from tnctl.models.tustin import TustinConfig, TustinNet
from tnctl.sim.errors import ConfigError
from tnctl.sim.model import build
from tnctl.viz.control import control_blueprint


@pytest.mark.slow
def test_control_writes_arrays_recording_and_metrics(tmp_path, capsys):
    rrd, npz, js = tmp_path / "c.rrd", tmp_path / "c.npz", tmp_path / "c.json"
    argv = ["control", "--controller", "mpc-analytic", "--duration", "1.5", "--seed", "4", "--rrd", rrd, "--out", npz, "--json", js]
    code, out, err = run_cli(argv, capsys)
    assert code == 0, err
    assert "success (mpc-analytic)" in out and f"rerun {rrd}" in out
    arrays = np.load(npz)
    assert arrays["time"].shape == (151,) and arrays["true_state"].shape == (151, 4)
    assert arrays["measurement"].shape == (151, 2) and arrays["torque"].shape == (150, 2)
    np.testing.assert_array_equal(arrays["estimate"], arrays["true_state"][:-1])  # full state: the estimate is the truth
    m = json.loads(js.read_text())
    for key in (
        "success",
        "settle_time_s",
        "final_error",
        "cost",
        "torque_saturation_fraction",
        "fallbacks",
        "step_ms_median",
        "step_ms_p95",
    ):
        assert key in m, key
    assert m["success"] and m["settings"]["controller"] == "mpc-analytic" and m["settings"]["seed"] == 4
    assert m["settings"]["mpc"]["horizon"] == 5 and set(m["final_error"]) == {"shoulder", "elbow"}

    rows = rrd_rows(rrd)
    expected = documented_entity_paths("control")
    assert len(expected) >= 20
    for path in expected:
        assert rows.get(path) == 150, f"docs/recordings.md lists {path}: {rows.get(path)} rows in the recording"
    for path in documented_entity_paths("simulate") + documented_entity_paths("target"):
        assert path in rows, path

    # named after the file, with its settings and outcome; every series in a view of the file's own blueprint
    assert recording_name(rrd) == "c"
    props = recording_properties(rrd)
    assert props["run"] == {"command": "control", "params": "nominal"}
    assert props["settings"]["controller"] == "mpc-analytic" and props["settings"]["seed"] == "4"
    assert props["settings"]["mpc.horizon"] == "5" and props["settings"]["target.elbow"] == "0.0"
    assert props["outcome"]["success"] == "true" and float(props["outcome"]["settle_time_s"]) == m["settle_time_s"]
    assert "model" not in props  # the analytic model has no weights
    assert sorted(rrd_views(rrd), key=repr) == sorted(blueprint_views(control_blueprint(build().mechanism, adaptation=False)), key=repr)
    assert unshown(rrd) == []
    for path in ("/target/shoulder", "/target/elbow", "/limits/shoulder_max", "/mpc/iterations", "/mpc/qp_iterations", "/mpc/fallback"):
        assert path in rows, path
    assert set(rrd_scalars(rrd, "/target/shoulder")[1]) == {0.0}
    events = rrd_text_log(rrd)
    assert [e[1] for e in events] == [f"settled: within tolerance from {m['settle_time_s']:.2f} s on", "success"]
    assert events[-1][0] == 1.5 and events[0][0] == m["settle_time_s"]


def test_an_adaptive_run_records_its_model_the_adaptation_and_a_switch(tmp_path, capsys):
    rrd, js = tmp_path / "adaptive.rrd", tmp_path / "a.json"
    argv = ["control", "--estimator", "jukf", "--duration", "1", "--switch-at", "0.5", "--switch-params", "changed",
            "--target", "theta1=0.1", "--rrd", rrd, "--json", js]  # fmt: skip
    code, _, err = run_cli(argv, capsys)
    m = json.loads(js.read_text())
    assert code in (0, 1), err
    assert recording_name(rrd) == "adaptive"
    props = recording_properties(rrd)
    assert props["settings"]["estimator"] == "jukf" and props["settings"]["switches"] == '[[0.5, "changed", []]]'
    assert props["model"]["weights_sha256"] == m["model"]["weights_sha256"] and props["model"]["path"].endswith("tn_nominal")
    assert set(documented_entity_paths("control-jukf")) <= set(rrd_entities(rrd)) and unshown(rrd) == []
    assert set(rrd_scalars(rrd, "/target/shoulder")[1]) == {0.1}
    events = rrd_text_log(rrd)
    assert (0.5, "switch: plant switched to changed", "WARN") in events
    last = "success" if m["success"] else "failed"
    assert events[-1][0] == 1.0 and events[-1][1].startswith(last)
    if not m["success"] and m.get("failure_reason"):
        assert events[-1][1] == f"failed: {m['failure_reason']}"


@pytest.fixture(scope="module")
def three_dof_model(tmp_path_factory):
    path = tmp_path_factory.mktemp("models") / "tn3"
    save_model(TustinNet(TustinConfig(n_dof=3, torque_scale=(1.0, 1.0, 1.0))).to(torch.float64), path, {"note": "test"})
    return path


@pytest.mark.parametrize(
    ("argv", "needle"),
    [
        (["--horizon", "0"], "--horizon must be an integer >= 1"),
        (["--q", "10,-1,1,1"], "--q weights must be finite and >= 0"),
        (["--r-rate", "0.1"], "--r-rate '0.1': expected 2 comma-separated numbers"),
        (["--r", "a,b"], "expected comma-separated numbers"),
        # (m1 lc1 + m2 l1 + m2 lc2) g sin(1.5) = 0.2 * 9.81 * 0.99749 = 1.9571, m2 lc2 g sin(1.5) = 0.4893
        (["--target", "theta1=1.5"], "unreachable: holding it needs torques [-1.9571, -0.4893] N m"),
        (["--target", "theta1=0.5,omega1=1"], "positions only"),
        (["--controller", "pid"], "valid: mpc, mpc-analytic, lqr"),
        (["--estimator", "pf"], "valid: ukf, ekf, jukf, none"),
        (["--model", "/nonexistent/model"], "does not exist"),
        (["--duration", "0"], "duration must be > 0"),
        (["--state-bound", "wrist=-1:1"], "unknown joint 'wrist'; valid joints: shoulder, elbow"),
        (["--state-bound", "elbow=0.2:-0.2"], "lo 0.2 > hi -0.2"),
        (["--state-bound", "elbow=-0.5"], "expected JOINT=lo:hi"),
        (["--state-bound", "elbow=-0.5:nan"], "no NaN"),
        (["--state-bound", "elbow=-0.5:0.5,elbow=:1"], "joint 'elbow' given twice"),
        # the paper's start has theta2 = -0.1
        (["--state-bound", "elbow=-0.05:0.05"], "[-0.05, 0.05] excludes the start (--init): elbow=-0.1"),
        (
            ["--init", "shoulder=0.1", "--target", "shoulder=0.2", "--state-bound", "shoulder=:0.15"],
            "excludes the target (--target): shoulder=0.2",
        ),
        (["--state-bound", "elbow=-1:1", "--no-state-constraints"], "contradict"),
        (["--controller", "lqr", "--du-max", "0.1"], "--controller lqr has no constraints"),
        (["--du-max", "-0.1"], "--du-max '-0.1': torque steps must be >= 0 (N m, or N on a slide)"),
        (["--du-max", "0.1,0.1,0.1"], "expected 1 or 2"),
    ],
)
def test_bad_input_is_one_line_and_writes_nothing(tmp_path, capsys, argv, needle):
    out = tmp_path / "keep.json"
    out.write_text("old")
    code, _, err = run_cli(["control", "--json", out, *argv], capsys)
    assert code == 2, err
    lines = err.strip().splitlines()
    assert len(lines) == 1 and needle in lines[0] and "Traceback" not in err, err
    assert out.read_text() == "old"


@pytest.mark.slow
def test_a_state_bound_and_a_slew_limit_hold_on_the_plant(tmp_path, capsys):
    # From shoulder 0.3 rad the MPC swings the elbow to 0.018 rad; bounded to 0.01 it keeps it there on MuJoCo's
    # plant too (its design model is not exact: a violation of 1e-9 rad measured), with the torque steps limited.
    base = ["control", "--controller", "mpc-analytic", "--init", "shoulder=0.3", "--duration", "2", "--meas-noise", "0"]
    free_npz, free_js, npz, js = tmp_path / "f.npz", tmp_path / "f.json", tmp_path / "b.npz", tmp_path / "b.json"
    code, _, err = run_cli([*base, "--out", free_npz, "--json", free_js], capsys)
    assert code == 0, err
    free = json.loads(free_js.read_text())
    assert np.abs(np.load(free_npz)["true_state"][:, 1]).max() > 0.015
    assert free["max_constraint_violation"] == 0.0 and free["constraint_active_fraction"] == 0.0
    code, _, err = run_cli([*base, "--state-bound", "elbow=-0.01:0.01", "--du-max", "0.3", "--out", npz, "--json", js], capsys)
    assert code == 0, err
    m, arrays = json.loads(js.read_text()), np.load(npz)
    assert np.abs(arrays["true_state"][:, 1]).max() <= 0.01 + 1e-6
    assert m["max_constraint_violation"] <= 1e-6 and 0.02 < m["constraint_active_fraction"] < 1.0 and m["fallbacks"] == 0
    steps = np.abs(np.diff(np.vstack([np.zeros(2), arrays["torque"]]), axis=0))
    assert steps.max() <= 0.3 + 1e-12 and steps.max() >= 0.3 - 1e-9
    assert m["settings"]["mpc"]["du_max"] == [0.3, 0.3] and m["settings"]["mpc"]["state_hi"][1] == 0.01


def test_the_state_bounds_round_trip_through_the_settings_argv():
    from tnctl.cli.app import build_parser
    from tnctl.cli.control import settings_from_args

    argv = ["--controller", "mpc-analytic", "--init", "shoulder=0.3", "--state-bound", "elbow=-0.01:", "--du-max", "0.3,0.5"]
    parser = build_parser()
    settings = settings_from_args(parser.parse_args(["control", *argv]))
    assert settings.mpc.state_lo == (-np.inf, -0.01) and settings.mpc.state_hi == (np.inf, np.inf)
    again = settings_from_args(parser.parse_args(["control", *control_argv(settings)]))
    assert again == settings and "--state-bound" in control_argv(settings)

    # A range the MJCF declares is a state bound by default; --no-state-constraints and JOINT=: drop it.
    limited = ["control", "--controller", "mpc-analytic", "--set", "joint/elbow/range=-0.2 0.2", "--set", "joint/elbow/limited=true"]
    declared = settings_from_args(parser.parse_args(limited))
    assert declared.mpc.state_lo == (-np.inf, -0.2) and declared.mpc.state_hi == (np.inf, 0.2)
    for off in (["--no-state-constraints"], ["--state-bound", "elbow=:"]):
        dropped = settings_from_args(parser.parse_args([*limited, *off]))
        assert dropped.mpc.state_lo is None and dropped.mpc.state_hi is None
        assert "--no-state-constraints" in control_argv(dropped)
    with pytest.raises(ConfigError, match=r"the MJCF's range \[-0.2, 0.2\] excludes the target \(--target\): elbow=0.3"):
        settings_from_args(parser.parse_args([*limited, "--target", "elbow=0.3"]))


def test_a_model_with_the_wrong_dof_is_refused(three_dof_model, capsys):
    code, _, err = run_cli(["control", "--model", three_dof_model, "--duration", "1"], capsys)
    assert code == 2 and len(err.strip().splitlines()) == 1 and "3 DOF" in err, err


def test_unwritable_output_is_refused_before_running(tmp_path, capsys):
    blocker = tmp_path / "f"
    blocker.write_text("x")
    code, out, err = run_cli(["control", "--controller", "lqr", "--rrd", blocker / "c.rrd"], capsys)
    assert code == 2 and "cannot create folder" in err and "success" not in out
