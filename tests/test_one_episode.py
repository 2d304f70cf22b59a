"""One episode, whichever way it is asked for: `tnctl control`, a sweep row, a robustness episode and Python.

The mechanism's defaults (start, target, MPC weights sized to it, the MJCF's joint ranges as state bounds, the
file's sensor noise) are resolved once, by `ControlSettings`: every path must build the same settings and run
the same episode, on every shipped mechanism.
"""

import json

import pytest
from conftest import run_cli

from tnctl.cli import build_parser
from tnctl.cli.argv import control_argv
from tnctl.cli.control import settings_from_args
from tnctl.experiments.control_settings import ControlSettings
from tnctl.experiments.robustness import RobustnessConfig
from tnctl.experiments.sweep_control import control_episode, control_settings
from tnctl.sim.model import PlantSpec, shipped_mechanisms

DURATION = 0.3
CONTROLLERS = ("mpc", "mpc-analytic", "lqr")


def cli_settings(argv: list[str]) -> ControlSettings:
    return settings_from_args(build_parser("control").parse_args(["control", *argv]))


@pytest.mark.parametrize("mechanism", shipped_mechanisms())
def test_the_command_the_sweep_and_python_build_the_same_settings(mechanism):
    for controller in CONTROLLERS:
        python = ControlSettings(plant=PlantSpec(mechanism=mechanism), controller=controller, duration=DURATION)
        sweep = control_settings({"mechanism": mechanism, "controller": controller, "duration": DURATION, "seed": 0})
        command = cli_settings(["--mechanism", mechanism, "--controller", controller, "--duration", str(DURATION)])
        assert python == sweep == command, (mechanism, controller)
        assert cli_settings(control_argv(python)) == python
    bounded = ControlSettings(plant=PlantSpec(mechanism=mechanism))
    ranges = bounded.design_plant().mechanism.ranges
    declared = any(abs(v) != float("inf") for r in ranges for v in r)
    assert (bounded.mpc.state_lo is not None) == declared  # the file's joint ranges bound the MPC where it has some


@pytest.mark.slow
@pytest.mark.parametrize("mechanism", shipped_mechanisms())
def test_a_robustness_episode_is_the_episode_of_its_control_command(mechanism, tmp_path, capsys):
    if mechanism == "cart_double_pendulum":  # robustness's criteria scale pendulum links: the cart's is a sweep setting
        setting = {"mechanism": mechanism, "controller": "mpc-analytic", "torque_noise": 0.1, "duration": 1.5, "seed": 0}
    else:
        table = RobustnessConfig(mechanism=mechanism, controllers=("mpc-analytic",), criteria=("torque_noise",), points=2, duration=1.5)
        setting = table.settings()[-1]  # the noisiest grid point
    settings = control_settings(setting)
    row = control_episode(setting)
    out = tmp_path / "m.json"
    code, _, err = run_cli(["control", *control_argv(settings), "--json", out], capsys)
    assert code in (0, 1), err
    command = json.loads(out.read_text())
    assert cli_settings(control_argv(settings)) == settings
    for key in ("cost", "success", "max_abs_torque"):
        assert command[key] == row[key], key


@pytest.mark.parametrize("estimator", ["ukf", "jukf"])
def test_the_assembly_from_explicit_arguments_is_the_episodes_controller(estimator):
    """`tnctl.control.assembly.assemble` with a model, a mechanism and a target runs the episode `ControlSettings` builds."""
    from tnctl.control.assembly import assemble
    from tnctl.experiments.closed_loop import load_tn, run_control

    settings = ControlSettings(estimator=estimator, duration=DURATION)
    mech = settings.design_plant().mechanism
    built = assemble(load_tn(None), mech, (0.0, 0.0), estimator)
    by_hand = run_control(settings, controller=built).metrics
    assert by_hand["cost"] == run_control(settings).metrics["cost"]


def test_the_measurement_noise_of_control_tells_the_estimator_as_in_estimate():
    """`tnctl control --meas-noise X` sets the estimator's R to X^2 as `tnctl estimate` does; a robustness criterion
    (a sweep setting) raises the plant's noise alone, and its command line says so (`--estimator-noise`)."""
    from tnctl.estimation.config import per_joint
    from tnctl.experiments.closed_loop import build_controller

    def r_of(settings: ControlSettings) -> tuple:
        controller, _ = build_controller(settings, settings.design_plant())
        return controller.estimator.config.R

    told = cli_settings(["--meas-noise", "0.004"])
    assert told.estimator_noise == 0.004 and r_of(told) == per_joint(0.004**2)
    row = control_settings({"meas_noise": 0.004, "duration": 5.0, "seed": 0})
    assert row.estimator_noise is None and r_of(row) == per_joint(0.002**2)
    again = cli_settings(control_argv(row))
    assert again.plant.meas_noise == 0.004 and r_of(again) == r_of(row)
    assert r_of(cli_settings(["--meas-noise", "0"])) == per_joint(0.002**2)  # no noise to tell: the default R
