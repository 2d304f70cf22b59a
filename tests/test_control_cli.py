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

from sim.model import build
from tnctl.models.checkpoint import save_model
from tnctl.models.tustin import TustinConfig, TustinNet
from tnctl.viz.control import control_blueprint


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


def test_a_model_with_the_wrong_dof_is_refused(three_dof_model, capsys):
    code, _, err = run_cli(["control", "--model", three_dof_model, "--duration", "1"], capsys)
    assert code == 2 and len(err.strip().splitlines()) == 1 and "3 DOF" in err, err


def test_unwritable_output_is_refused_before_running(tmp_path, capsys):
    blocker = tmp_path / "f"
    blocker.write_text("x")
    code, out, err = run_cli(["control", "--controller", "lqr", "--rrd", blocker / "c.rrd"], capsys)
    assert code == 2 and "cannot create folder" in err and "success" not in out
