"""`tnctl robustness`: the score is a reproducible function of the command; it reads the success fractions."""

import json
from pathlib import Path

import numpy as np
import pytest
from conftest import lqr_steady_angles, run_cli

ARGS = ["--controllers", "lqr", "--criteria", "mass2,torque_noise", "--points", "3", "--duration", "2", "--workers", "1"]


@pytest.mark.slow
def test_same_command_same_table(tmp_path, capsys):
    a, b = tmp_path / "a", tmp_path / "b"
    assert run_cli(["robustness", "--out", a, *ARGS], capsys)[0] == 0
    assert run_cli(["robustness", "--out", b, *ARGS], capsys)[0] == 0
    assert (a / "score.txt").read_text() == (b / "score.txt").read_text()
    result = json.loads((a / "score.json").read_text())
    lqr = result["controllers"]["lqr"]
    # LQR holds every tested mass; the largest torque noise (0.3 N m std) shakes it out of the 0.1 rad/s band
    assert lqr["criteria"]["mass2"]["success"] == [1.0, 1.0, 1.0]
    assert lqr["criteria"]["torque_noise"]["values"] == [0.0, 0.15, 0.3]
    assert lqr["criteria"]["torque_noise"]["success"][0] == 1.0 and lqr["criteria"]["torque_noise"]["success"][-1] == 0.0
    expected = (lqr["criteria"]["mass2"]["fraction"] + lqr["criteria"]["torque_noise"]["fraction"]) / 2
    assert lqr["score"] == pytest.approx(expected)
    assert (a / "mass2.png").stat().st_size > 1000
    assert "no episode succeeded" not in run_cli(["robustness", "--out", a, *ARGS], capsys)[1]  # resumed: all rows there


def test_a_table_where_no_episode_succeeded_says_what_success_asks_for(tmp_path, capsys):
    argv = ["--controllers", "lqr", "--criteria", "delay", "--points", "2", "--duration", "1.1", "--workers", "1"]
    code, out, err = run_cli(["robustness", "--out", tmp_path / "r", *argv], capsys)
    assert code == 0, err
    assert json.loads((tmp_path / "r" / "score.json").read_text())["controllers"]["lqr"]["score"] == 0.0
    assert "note: no episode succeeded: success is inside the band for the last 1 s of the --duration 1.1 s episode" in out


@pytest.mark.slow
def test_extra_criteria_are_reported_beside_the_score_not_in_it(tmp_path, capsys):
    argv = ["--controllers", "lqr", "--criteria", "torque_noise", "--extra", "--points", "3", "--duration", "2", "--workers", "1"]
    code, out, err = run_cli(["robustness", "--out", tmp_path / "r", *argv], capsys)
    assert code == 0, err
    result = json.loads((tmp_path / "r" / "score.json").read_text())
    lqr = result["controllers"]["lqr"]
    assert result["scored_criteria"] == ["torque_noise"]
    assert lqr["criteria"]["mass2_wide"]["values"] == [0.15, 0.375, 0.6]
    assert lqr["score"] == lqr["criteria"]["torque_noise"]["fraction"]
    assert "mass2_wide*" in out and "not in the score" in out and (tmp_path / "r" / "mass2_wide.png").exists()


@pytest.mark.slow
def test_model_criteria_change_the_plant_alone_so_a_set_point_shows_the_mismatch(tmp_path, capsys):
    """Every controller is designed for the nominal plant: at the paper's set point the LQR succeeds on
    exactly the masses where the analytic model puts its resting angles within the 0.05 rad band."""
    argv = ["--controllers", "lqr", "--criteria", "mass2", "--points", "3", "--duration", "4", "--workers", "1"]
    code, _, err = run_cli(["robustness", "--out", tmp_path / "r", *argv, "--target", "theta1=0.7,theta2=-1.4"], capsys)
    assert code == 0, err
    result = json.loads((tmp_path / "r" / "score.json").read_text())
    assert result["config"]["target"] == [0.7, -1.4]
    mass2 = result["controllers"]["lqr"]["criteria"]["mass2"]
    target = np.array([0.7, -1.4])
    expected = [float(np.abs(lqr_steady_angles(m, target) - target).max() <= 0.05) for m in mass2["values"]]
    assert mass2["success"] == expected and 0.0 in expected and 1.0 in expected


@pytest.mark.slow
def test_model_percent_scales_one_parameter_on_the_plant_and_counts_the_balanced_share(tmp_path, capsys):
    """The Model [%] set at the paper's set point: each factor on link 2's mass is a plant with that mass, so the
    nominal LQR succeeds exactly where the analytic model puts its resting angles in the band; Model [%] is the
    share of all the set's episodes that did (a damping that changes no resting angle holds everywhere)."""
    argv = ["--controllers", "lqr", "--criteria", "none", "--model-set", "body/link2/mass,joint/shoulder/damping", "--model-points", "3",
            "--model-spread", "50", "--duration", "4", "--workers", "1", "--target", "theta1=0.7,theta2=-1.4"]  # fmt: skip
    code, out, err = run_cli(["robustness", "--out", tmp_path / "r", *argv], capsys)
    assert code == 0, err
    result = json.loads((tmp_path / "r" / "score.json").read_text())
    lqr = result["controllers"]["lqr"]
    mass = lqr["criteria"]["model:body/link2/mass"]
    assert mass["values"] == [0.5, 1.0, 1.5] and lqr["score"] is None
    target = np.array([0.7, -1.4])
    expected = [float(np.abs(lqr_steady_angles(0.2 * f, target) - target).max() <= 0.05) for f in mass["values"]]
    assert mass["success"] == expected and 0.0 in expected and 1.0 in expected
    assert lqr["criteria"]["model:joint/shoulder/damping"]["success"] == [1.0, 1.0, 1.0]
    assert lqr["model_percent"] == pytest.approx(100 * (sum(expected) + 3) / 6)
    assert "Model [%]" in out and "body/link2/mass" in out and "(fails x" in out
    assert (tmp_path / "r" / "model.png").stat().st_size > 1000


@pytest.mark.parametrize(
    ("argv", "needle"),
    [
        (
            ["--model-set", "body/link9/mass"],
            "--model-set body/link9/mass: double_pendulum has no such parameter; its parameters: body/link1/mass",
        ),
        (["--model-set", "joint/elbow/armature"], "--model-set joint/elbow/armature: its value is 0"),
        (["--model-set", "all", "--model-spread", "100"], "--model-spread must be a percentage in (0, 100)"),
        (["--model-set", "all", "--model-points", "1"], "--model-points must be an integer >= 2"),
        (["--criteria", "none"], "one scored criterion (mass2, damping1, com1, meas_noise, torque_noise, delay) or --model-set"),
        (["--controllers", "pid"], "unknown controller 'pid'"),
        (["--criteria", "wind"], "unknown criterion 'wind'"),
        (["--points", "1"], "--points must be >= 2"),
        (["--criteria", "mass2_wide"], "at least one controller and one scored criterion"),
        (["--target", "theta1=1.5"], "is unreachable"),
        (["--target", "omega1=1"], "positions only"),
    ],
)
def test_bad_input(tmp_path, capsys, argv, needle):
    code, _, err = run_cli(["robustness", "--out", tmp_path / "r", *argv], capsys)
    assert code == 2 and needle in err and len(err.strip().splitlines()) == 1
    assert not (tmp_path / "r").exists()


def test_model_names_the_learned_model_of_the_learned_controllers_only():
    from tnctl.experiments.robustness import RobustnessConfig
    from tnctl.experiments.sweep_control import stamp_models

    model = str(Path(__file__).resolve().parent.parent / "assets" / "models" / "rigid_acrobot")
    cfg = RobustnessConfig(controllers=("tn-mpc-ukf", "lqr"), criteria=("mass2",), points=2, learned_model=model)
    settings = cfg.settings()
    assert {s["label"]: s.get("model") for s in settings} == {"tn-mpc-ukf": model, "lqr": None}
    stamped = {s["label"]: s.get("model_sha256") for s in stamp_models(settings)}
    shipped = {
        s["label"]: s.get("model_sha256")
        for s in stamp_models(RobustnessConfig(controllers=("tn-mpc-ukf",), criteria=("mass2",), points=2).settings())
    }
    assert stamped["tn-mpc-ukf"] != shipped["tn-mpc-ukf"]  # another model: other episode ids, not the shipped one's rows


def test_a_delay_grid_of_any_size_is_whole_physics_timesteps():
    from tnctl.experiments.robustness import CRITERIA

    delay = next(c for c in CRITERIA if c.name == "delay")
    assert delay.values(5) == [0.0, 0.008, 0.015, 0.022, 0.03]  # 7.5 ms and 22.5 ms would not be whole timesteps
    assert delay.values(11) == [round(0.003 * k, 3) for k in range(11)]
