"""`tnctl robustness`: the score is a reproducible function of the command; it reads the success fractions."""

import json

import numpy as np
import pytest
from conftest import lqr_steady_angles, run_cli

ARGS = ["--controllers", "lqr", "--criteria", "mass2,torque_noise", "--points", "3", "--duration", "2", "--workers", "1"]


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


@pytest.mark.parametrize(
    ("argv", "needle"),
    [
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
