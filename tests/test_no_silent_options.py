"""An option that would do nothing in the combination given is refused with one line naming it (exit 2)."""

import pytest
from conftest import run_cli

CASES = [
    (["estimate", "--estimators", "ukf", "--adapt", "biases", "--duration", "1"], "--adapt"),
    (["estimate", "--estimators", "ukf,ekf", "--psi-q", "1e-9", "--duration", "1"], "--psi-q"),
    (["estimate", "--estimators", "ekf", "--psi-p0", "1e-7", "--duration", "1"], "--psi-p0"),
    (["simulate", "--controller", "zero", "--target", "theta1=0.1,theta2=0", "--duration", "0.1"], "--target"),
    (["simulate", "--controller", "random", "--target", "theta1=0.1,theta2=0", "--duration", "0.1"], "--target"),
    (["sweep", "--grid", "estimator=ukf", "--out", "{tmp}/s.csv", "--address", "127.0.0.1:6379"], "--address"),
    (["robustness", "--out", "{tmp}/r", "--address", "127.0.0.1:6379"], "--address"),
    (["control", "--lockstep"], "--lockstep"),
]


@pytest.mark.parametrize(("argv", "option"), CASES, ids=[f"{c[0][0]} {c[1]}" for c in CASES])
def test_an_option_that_does_nothing_is_refused(argv, option, tmp_path, capsys):
    code, out, err = run_cli([a.replace("{tmp}", str(tmp_path)) for a in argv], capsys)
    assert code == 2, (out, err)
    lines = err.strip().splitlines()
    assert len(lines) == 1 and option in lines[0], err
    assert not any(tmp_path.iterdir())  # nothing written
