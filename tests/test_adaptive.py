"""The adaptive TN-MPC (jUKF) in the closed loop, plant switches, and `tnctl experiment paper --quick`."""

import json
import re

import pytest
from conftest import assert_pair, run_cli
from rrd_helpers import recording_name, recording_properties, rrd_rows, rrd_text_log, unshown

from tnctl.experiments.closed_loop import run_control
from tnctl.experiments.control_settings import ControlSettings
from tnctl.experiments.paper import DEMO_FIGURES, PAPER_FIGURES
from tnctl.sim.model import PlantSpec


@pytest.mark.slow
def test_psi_stays_finite_and_bounded_over_an_episode_and_adaptation_keeps_the_nominal_plant():
    """10 s of closed loop (1000 updates; the head over 6000 and 10000 updates: tests/test_jukf.py)."""
    adaptive = run_control(ControlSettings(estimator="jukf", duration=10.0)).metrics
    assert adaptive["success"] and adaptive["psi"]["finite"] and adaptive["psi"]["n"] == 202
    # the head moved (it adapts) but stayed near the trained one: |psi| <= 1, drift norm <= 0.1 (measured 0.21, 0.0003;
    # over 30 s 0.21, 0.0005)
    assert 0 < adaptive["psi"]["change_norm_max"] < 0.1 and adaptive["psi"]["max_abs"] < 1.0
    fixed = run_control(ControlSettings(estimator="ukf", duration=10.0)).metrics
    assert adaptive["cost"] <= 1.05 * fixed["cost"]


@pytest.mark.slow
def test_adaptation_removes_the_tracking_offset_on_the_changed_plant():
    common = dict(plant=PlantSpec("changed"), target=(0.7, -1.4), duration=8.0)
    fixed = run_control(ControlSettings(estimator="ukf", **common)).metrics
    adaptive = run_control(ControlSettings(estimator="jukf", **common)).metrics
    assert adaptive["success"] and max(abs(v) for v in adaptive["steady_offset"].values()) <= 0.02
    assert max(abs(v) for v in fixed["steady_offset"].values()) > 0.05  # the offset the paper describes
    assert max(abs(v) for v in fixed["estimate_bias"].values()) > 5 * max(abs(v) for v in adaptive["estimate_bias"].values())


@pytest.mark.slow
def test_biases_only_adaptation_adapts_two_numbers(tmp_path, capsys):
    js = tmp_path / "m.json"
    code, _, err = run_cli(["control", "--estimator", "jukf", "--adapt", "biases", "--duration", "2", "--json", js], capsys)
    assert code == 0, err
    m = json.loads(js.read_text())
    assert m["psi"]["n"] == 2 and m["settings"]["estimator_config"]["adapt"] == "biases"


@pytest.mark.slow
def test_mid_episode_switch_is_applied_and_survived_with_adaptation(tmp_path, capsys):
    js, rrd = tmp_path / "m.json", tmp_path / "m.rrd"
    argv = [
        "control",
        "--estimator",
        "jukf",
        "--duration",
        "4",
        "--switch-at",
        "2",
        "--switch-params",
        "changed",
        "--json",
        js,
        "--rrd",
        rrd,
    ]
    code, _, err = run_cli(argv, capsys)
    assert code == 0, err
    m = json.loads(js.read_text())
    assert m["success"]
    assert rrd_rows(rrd)["/adaptation/psi_change_norm"] == 400
    assert m["events"][0]["time"] == pytest.approx(2.0) and "changed" in m["events"][0]["event"]
    assert m["settings"]["switches"] == [[2.0, "changed", []]]


@pytest.mark.parametrize(
    ("argv", "needle"),
    [
        (["--switch-at", "6", "--switch-params", "changed"], "outside the episode"),
        (["--switch-at", "1"], "needs --switch-params"),
        (["--switch-params", "changed"], "need --switch-at"),
        (["--switch-at", "1", "--switch-params", "lighter"], "--switch-params: unknown parameter set 'lighter'"),
        (["--params", "lighter"], "--params: unknown parameter set 'lighter'"),
        (["--switch-at", "1", "--switch-set", "mass"], "--switch-set 'mass': expected KIND/NAME/ATTR=VALUE"),
        (["--switch-at", "1", "--switch-set", "body/cart/mass=2"], "--switch-set: no body named 'cart'"),
        (["--set", "body/cart/mass=2"], "--set: no body named 'cart'"),
        (["--switch-at", "1", "--switch-set", "joint/shoulder/stiffness=5"], "jnt_stiffness cannot change in a running simulation"),
        (["--estimator", "jukf", "--adapt", "bias:knee"], "knee"),
        (["--estimator", "jukf", "--adapt", "weight:shoulder:500"], "500"),
        (["--adapt", "biases"], "configure --estimator jukf"),
        (["--estimator", "kalman"], "valid: ukf, ekf, jukf, none"),
    ],
)
def test_bad_adaptation_and_switch_input(tmp_path, capsys, argv, needle):
    out = tmp_path / "m.json"
    code, _, err = run_cli(["control", "--duration", "5", "--json", out, *argv], capsys)
    assert code == 2 and len(err.strip().splitlines()) == 1 and needle in err, err
    assert not out.exists()


@pytest.mark.slow
def test_experiment_paper_quick_writes_every_section_figure_recording_and_a_truthful_report(tmp_path, capsys):
    out = tmp_path / "paper"
    code, _text, err = run_cli(["experiment", "paper", "--quick", "--out", out], capsys)
    assert code == 0, err
    m = json.loads((out / "metrics.json").read_text())
    sections = ("prediction", "estimation", "estimation_transient", "nominal", "changed_fixed", "changed_adaptive", "tracking_fixed")
    for section in (*sections, "tracking_adaptive"):
        assert section in m, section
    for key in ("closed_loop_rmse_5", "closed_loop_rmse_50", "free_fall_rmse_100", "free_fall_final_error"):
        assert key in m["prediction"]
    assert {"ukf", "ekf"} <= set(m["estimation"])
    for name in ("nominal", "changed_fixed", "changed_adaptive", "tracking_fixed", "tracking_adaptive", "switch_adaptive"):
        for key in ("success", "settle_time_s", "final_error", "cost", "torque_saturation_fraction", "fallbacks", "step_ms_median"):
            assert key in m[name], (name, key)
        assert (out / name / f"{name}.rrd").stat().st_size > 0 and (out / name / f"{name}.png").stat().st_size > 1000
    assert (out / "prediction" / "prediction.rrd").exists() and (out / "estimation" / "estimation.rrd").exists()
    assert list((out / "prediction").glob("*.png")) and list((out / "estimation").glob("*.png"))
    for name in PAPER_FIGURES:  # every figure, PNG and PDF; the comparisons overlay fixed and adaptive
        assert_pair(out / name)
    for name in ("nominal", "changed_fixed", "changed_adaptive", "tracking_adaptive", "switch_adaptive"):
        rrd = out / name / f"{name}.rrd"
        assert recording_name(rrd) == name and unshown(rrd) == [], name
        props = recording_properties(rrd)
        assert props["settings"]["estimator"] == ("jukf" if "adaptive" in name else "ukf")
        assert props["model"]["weights_sha256"] == m[name]["model"]["weights_sha256"]
    assert any(text.startswith("switch: ") for _, text, _ in rrd_text_log(out / "switch_adaptive" / "switch_adaptive.rrd"))
    # even shortened: adaptation holds the tracking target and survives the switch; the fixed model keeps an offset
    assert m["tracking_adaptive"]["success"] and m["switch_adaptive"]["success"]
    assert max(abs(v) for v in m["tracking_fixed"]["steady_offset"].values()) > 0.02
    # the report states the measured numbers, not others
    report = (out / "report.md").read_text()
    assert f"{m['nominal']['cost']:.4g}" in report and f"{m['estimation']['ukf']['rmse_omega']:.4g}" in report
    # a quick run's figures are not the reference ones: no claim is marked as holding or not
    claims = re.findall(r"^\| [^|]+ \| [^|]+ \| ([^|]+) \|$", report, flags=re.M)[2:]  # the claims table, after its header and rule
    assert len(claims) >= 10 and set(claims) == {"quick run, not the reference"}, claims
    assert "comparison_tracking.pdf" in report


def test_a_switch_without_a_parameter_set_keeps_the_plants_own_overrides():
    """`--set m2=0.25 --plant-set c2=0.05 --switch-at 0.5 --switch-set c1=0.01`: after the switch the plant has all three."""
    from tnctl.cli import build_parser
    from tnctl.cli.control import settings_from_args

    argv = ["control", "--controller", "lqr", "--set", "body/link2/mass=0.25", "--plant-set", "joint/elbow/damping=0.05"]
    argv += ["--duration", "1", "--switch-at", "0.5", "--switch-set", "joint/shoulder/damping=0.01"]
    params = run_control(settings_from_args(build_parser("control").parse_args(argv))).plant.params
    assert params.link2.mass == pytest.approx(0.25) and params.link2.damping == pytest.approx(0.05)
    assert params.link1.damping == pytest.approx(0.01)


@pytest.mark.slow
def test_experiment_demo_names_its_recordings_and_overlays_fixed_and_adaptive(quick_demo):
    base, code, text, err = quick_demo
    out = base / "runs" / "demo"
    assert code == 0, err
    assert f"{out / 'comparison.pdf'}" in text
    for name in DEMO_FIGURES:
        assert_pair(out / name)
    m = json.loads((out / "metrics.json").read_text())
    for name, estimator in (("fixed", "ukf"), ("adaptive", "jukf")):
        rrd = out / name / f"{name}.rrd"
        assert recording_name(rrd) == name and unshown(rrd) == []
        props = recording_properties(rrd)
        assert props["settings"]["estimator"] == estimator and props["settings"]["params"] == "changed"
        assert props["settings"]["target.shoulder"] == "0.7" and props["outcome"]["success"] == json.dumps(m[name]["success"])
        events = [text for _, text, _ in rrd_text_log(rrd)]
        assert events[-1] == ("success" if m[name]["success"] else f"failed: {m[name].get('failure_reason', '')}".rstrip(": "))
        if m[name]["settle_time_s"] is not None:
            assert events[0].startswith("settled: ")
    assert m["adaptive"]["success"] and not m["fixed"]["success"]  # what the demo shows
    swing, rrd = m["swingup"], out / "swingup" / "swingup.rrd"
    assert swing["success"] and swing["settings"]["task"] == "swingup" and swing["swingup"]["swingup_time_s"] is not None
    assert recording_name(rrd) == "swingup" and unshown(rrd) == []  # the plan and the energy are in the viewer's layout
    assert "acrobot swung up from hanging" in text and "rerun " + str(rrd) in text
