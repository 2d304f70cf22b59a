"""Swing-up (`tnctl.control.swingup`, `tnctl control --task swingup`): the lead plays the plan's tracking torques and
hands over to the MPC when the plan ends; the estimator's speed noise is raised for the swing only; the acrobot swings
up from hanging on its identified model with the UKF from measured positions; an unreachable task is one line."""

import json
from dataclasses import replace

import numpy as np
import pytest
import torch
from conftest import one_line_error, run_cli
from rrd_helpers import documented_entity_paths, rrd_entities, rrd_scalars, rrd_text_log, unshown
from test_ilqr import Pendulum

from tnctl.cli.app import build_parser
from tnctl.cli.argv import control_argv
from tnctl.cli.control import settings_from_args
from tnctl.control.assembly import closed_loop_estimator_config
from tnctl.control.controllers import FullStateMPC
from tnctl.control.mpc import MPC
from tnctl.control.mpc_config import MPCConfig
from tnctl.control.swingup import SwingUpConfig, attach, hanging
from tnctl.control.targets import Target
from tnctl.estimation.ukf import UKF
from tnctl.experiments.control_settings import ControlSettings
from tnctl.experiments.sweep import flatten_metrics
from tnctl.experiments.sweep_control import SWINGUP_METRICS
from tnctl.sim.errors import ConfigError
from tnctl.sim.model import PlantSpec
from tnctl.sim.plant import OK

#: The pendulum of test_ilqr with half the torque it needs to hold itself level: it must swing.
LIMIT = 0.5 * Pendulum.m * Pendulum.g * Pendulum.length


def test_the_lead_plays_the_plan_then_the_mpc_holds_upright():
    model = Pendulum()
    target = Target(theta=np.zeros(1), x=np.zeros(2), u=np.zeros(1), residual=0.0)
    ctrl = FullStateMPC(MPC(model, np.array([-LIMIT]), np.array([LIMIT]), target, MPCConfig.for_mechanism(1, 1)))
    config = SwingUpConfig(seconds=2.0, iterations=300, qf_speed=100.0)
    x0 = np.array([np.pi, 0.0])

    def energy(x: np.ndarray) -> float:  # the point mass's, zero at the pivot's height
        return 0.5 * model.m * model.length**2 * x[1] ** 2 + model.m * model.g * model.length * np.cos(x[0])

    plan = attach(ctrl, x0, np.array([-LIMIT]), np.array([LIMIT]), config, energy, [0])
    x, us = x0.copy(), []
    with torch.inference_mode():
        for k in range(400):
            u = ctrl(k * model.dt, x[:1], x)
            if k < plan.steps:
                np.testing.assert_array_equal(u, plan.torque(k, x))  # the plan's tracking torque, not the MPC's
            us.append(u)
            x = model.step(torch.from_numpy(x[None]), torch.from_numpy(np.asarray(u)[None])).numpy()[0]
    assert ctrl.lead is not None and ctrl.lead.handover == pytest.approx(plan.steps * model.dt)
    assert np.abs(np.asarray(us)).max() <= LIMIT
    assert abs(np.angle(np.exp(1j * x[0]))) < 1e-3 and abs(x[1]) < 1e-2  # held upright by the MPC after the hand-over
    sols = ctrl.trace.solutions
    assert len(sols) == 400 and sols[0].iterations == 0 and sols[-1].iterations > 0  # the swing's records, then the MPC's
    assert sols[0].plan.shape == (ctrl.mpc.horizon, 1) and sols[0].predicted.shape == (ctrl.mpc.horizon + 1, 2)


def test_the_estimators_speed_noise_is_raised_for_the_swing_and_dropped_after():
    model = Pendulum()
    own = UKF(model, closed_loop_estimator_config())
    raised = UKF(model, replace(closed_loop_estimator_config(), q_speed=0.01))
    x = torch.tensor([0.3, 4.0], dtype=torch.float64)
    assert not torch.equal(own.process_noise(x), raised.process_noise(x))
    own.set_q_speed(0.01)
    torch.testing.assert_close(own.process_noise(x), raised.process_noise(x), rtol=0, atol=0)
    own.set_q_speed(0.0)
    torch.testing.assert_close(own.process_noise(x), own.Q, rtol=0, atol=0)


def test_hanging_is_the_first_hinge_down():
    np.testing.assert_array_equal(hanging(2, (True, True)), [np.pi, 0, 0, 0])
    np.testing.assert_array_equal(hanging(3, (False, True, True)), [0, np.pi, 0, 0, 0, 0])  # the cart stays at 0


def _settings(*argv: str) -> ControlSettings:
    return settings_from_args(build_parser("control").parse_args(["control", *argv]))


def test_the_command_line_round_trips_a_swingup():
    s = _settings("--mechanism", "acrobot", "--task", "swingup", "--swing-time", "4")
    assert s.task == "swingup" and s.swingup.seconds == 4.0 and s.init == (np.pi, 0.0, 0.0, 0.0)
    assert _settings("--mechanism", "acrobot", "--task", "swingup").swingup.seconds == 2.0  # the file's swingup_seconds
    pendubot = _settings("--mechanism", "pendubot", "--task", "swingup")
    assert (pendubot.swingup.seconds, pendubot.swingup.v_max) == (3.0, 20.0) and _settings(*control_argv(pendubot)) == pendubot
    assert _settings(*control_argv(s)) == s
    assert ControlSettings(plant=PlantSpec(mechanism="acrobot"), task="swingup").init == s.init  # Python starts it hanging too


@pytest.mark.parametrize(
    ("argv", "needle"),
    [
        (["--task", "spin"], "unknown --task 'spin'; valid: balance, swingup"),
        (["--swing-time", "4"], "--swing-time is the length of --task swingup's plan"),
        (["--task", "swingup", "--controller", "lqr"], "--task 'swingup' plans on the MPC's model"),
        (["--task", "swingup", "--swing-time", "0"], "--swing-time must hold at least two control periods"),
        # a plan as long as the episode leaves no balance; a huge one would have been allocated before anything else
        (["--task", "swingup", "--swing-time", "5"], "--swing-time 5 s is not shorter than --duration 5 s"),
        (["--task", "swingup", "--swing-time", "1e9", "--duration", "10"], "--swing-time 1e+09 s is not shorter than --duration 10 s"),
    ],
)
def test_bad_swingup_options_are_one_line(capsys, argv, needle):
    code, _, err = run_cli(["control", "--mechanism", "acrobot", *argv], capsys)
    one_line_error(code, err, needle)


def test_a_swing_the_limits_cannot_make_in_time_is_one_line_and_writes_nothing(tmp_path, capsys):
    out = tmp_path / "m.json"
    code, _, err = run_cli(["control", "--mechanism", "acrobot", "--task", "swingup", "--swing-time", "0.3", "--json", out], capsys)
    one_line_error(code, err, "found no motion to the target within the torque limits in 0.3 s", "--swing-time")
    assert not out.exists()


@pytest.mark.slow
def test_the_acrobot_swings_up_from_hanging_on_its_learned_model_with_the_ukf(tmp_path, capsys):
    out, rrd = tmp_path / "m.json", tmp_path / "s.rrd"
    argv = ["control", "--mechanism", "acrobot", "--task", "swingup", "--duration", "8", "--json", out, "--rrd", rrd]
    code, stdout, err = run_cli(argv, capsys)
    met = json.loads(out.read_text())
    assert code == 0 and met["success"], (stdout, err)
    sw = met["swingup"]
    assert met["settings"]["init"] == {"shoulder": np.pi, "elbow": 0.0, "shoulder.vel": 0.0, "elbow.vel": 0.0}
    assert sw["handover_s"] == pytest.approx(2.0) and sw["plan_converged"]  # the file's 2 s plan
    assert 2.0 <= sw["swingup_time_s"] < 8.0 and max(sw["max_speed"].values()) > 5.0  # it swung, it did not drift up
    assert met["status"] == OK and f"swing-up in the band first at {sw['swingup_time_s']:.2f} s" in stdout
    flat = flatten_metrics(met)  # what a sweep's table keeps of it: the swing-up's columns are cells of its JSON
    assert all(isinstance(flat[k], float) for k in SWINGUP_METRICS)
    # The recording: the plan beside the run, the energy against the target's, the phases as events.
    t_plan, shoulder = rrd_scalars(rrd, "/plan/shoulder")
    assert len(t_plan) == 201 and shoulder[0] == pytest.approx(np.pi) and abs(np.angle(np.exp(1j * shoulder[-1]))) < 0.1
    _, energy = rrd_scalars(rrd, "/energy/plant")
    _, target = rrd_scalars(rrd, "/energy/target")
    assert energy[0] < 0 < target[0] and abs(energy[-1] - target[0]) < 0.05 * target[0]  # hanging below, held at the top
    assert set(documented_entity_paths("control-swingup")) <= set(rrd_entities(rrd)) and unshown(rrd) == []  # docs/recordings.md
    events = [text for _, text, _ in rrd_text_log(rrd)]
    assert any(e.startswith("swing:") for e in events) and any(e.startswith("balance:") for e in events), events


def test_mechanical_energy_is_the_lagrangian_models():
    from tnctl.sim.analytic import LagrangianModel, PhysicalParams
    from tnctl.sim.energy import mechanical_energy
    from tnctl.sim.model import build

    plant = build(PlantSpec())
    analytic = LagrangianModel(PhysicalParams.from_model(plant.model))
    x = np.random.default_rng(0).uniform(-3, 3, (20, 4))
    x[0] = hanging(2, (True, True))
    mine = mechanical_energy(plant.model, plant.mechanism, x)
    np.testing.assert_allclose(mine - mine[0], analytic.energy(x) - analytic.energy(x[0]), rtol=1e-9, atol=1e-9)


def test_a_sweep_row_of_the_swingup_is_the_commands_episode():
    from tnctl.experiments.sweep_control import control_settings

    row = control_settings({"mechanism": "acrobot", "task": "swingup", "duration": 10.0, "seed": 3})
    assert row == _settings("--mechanism", "acrobot", "--task", "swingup", "--duration", "10", "--seed", "3")


def test_a_table_in_which_an_episode_swings_up_has_the_swingups_columns():
    from tnctl.experiments.sweep_control import metric_columns

    balance = metric_columns([{"mechanism": "acrobot"}])
    assert not set(SWINGUP_METRICS) & set(balance)
    assert metric_columns([{"mechanism": "acrobot"}, {"mechanism": "acrobot", "task": "swingup"}]) == [*balance, *SWINGUP_METRICS]


def test_a_robustness_table_of_the_swingup_runs_the_commands_episodes():
    from tnctl.experiments.robustness import RobustnessConfig
    from tnctl.experiments.sweep_control import control_settings

    config = RobustnessConfig(mechanism="acrobot", task="swingup", controllers=("tn-mpc-ukf",), criteria=("meas_noise",), points=2)
    rows = config.settings()
    assert [r["task"] for r in rows] == ["swingup", "swingup"]
    first = control_settings(rows[0])
    assert first.task == "swingup" and first.init == (np.pi, 0.0, 0.0, 0.0) and first.swingup.seconds == 2.0
    with pytest.raises(ConfigError, match=r"RobustnessConfig\.controllers without lqr"):
        RobustnessConfig(mechanism="acrobot", task="swingup", controllers=("lqr",))
