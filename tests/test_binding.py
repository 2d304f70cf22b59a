"""The declared options (`tnctl.cli.binding`): each table parses what it prints, for every field it binds."""

from __future__ import annotations

from dataclasses import replace
from types import SimpleNamespace

import pytest

from tnctl.cli import build_parser, collect, control, estimate, evaluate
from tnctl.cli.argv import control_argv
from tnctl.cli.binding import Option, argv_of, field_flags, flag_of
from tnctl.control.mpc_config import MPCConfig
from tnctl.experiments.control_settings import ControlSettings
from tnctl.experiments.prediction import PredictionSettings
from tnctl.learning.collect_config import CollectConfig
from tnctl.sim.errors import ConfigError

#: A collection with every bound field away from its default (and valid together).
CHANGED_COLLECT = CollectConfig(
    n_open_loop=7, n_lqr=5, n_lqr_target=3, duration=9.5, train_seconds=4.25, meas_noise=0.003, lqr_torque_noise=0.7, lqr_r=2.5,
    open_loop_angle=1.5, open_loop_pump=0.25, lqr_init_angle=0.05, lqr_init_speed=0.2, hold=(0.2, 0.4), release=(1.5, 3.5),
    slide_fraction=0.25, fall_angle=0.5,
)  # fmt: skip


def test_collect_parses_back_every_field_it_prints():
    argv = argv_of(CHANGED_COLLECT, collect.OPTIONS, CollectConfig())
    assert len(argv) == 2 * len(collect.OPTIONS)  # every bound field differs, so each option is printed
    args = build_parser("collect").parse_args(["collect", "--out", "d", *argv])
    assert collect.config_from_args(args) == CHANGED_COLLECT
    assert collect.config_from_args(build_parser("collect").parse_args(["collect", "--out", "d"])) == CollectConfig()


def test_collects_options_bind_the_fields_a_user_sets():
    """A new `CollectConfig` field is either an option or named here as internal: the table cannot silently miss one."""
    internal = {"dt", "target_tip_max", "target_theta1_max", "target_torque_margin", "max_redraws", "slide_omega"}
    bound = {opt.field for opt in collect.OPTIONS}
    assert bound | internal == set(CollectConfig.__dataclass_fields__) and not bound & internal


def test_evaluate_parses_back_every_field_it_prints():
    want = PredictionSettings(data="d", model="m", stride=7, long_seconds=2.5, split=3.0)
    options = (evaluate.MODEL, *evaluate.OPTIONS)
    argv = argv_of(want, options, PredictionSettings(data="d"))
    assert len(argv) == 2 * len(options)
    assert evaluate.settings_from_args(build_parser("evaluate").parse_args(["evaluate", "--data", "d", "--json", "j", *argv])) == want


def test_controls_declared_options_parse_back():
    base = ControlSettings()
    mpc = MPCConfig.for_mechanism(2, 2, horizon=7, iterations=3, terminal=False, q=base.mpc.q, r=base.mpc.r)
    want = ControlSettings(estimator="ekf", duration=4.5, seed=4, realtime=True, task="swingup", mpc=mpc)
    argv = argv_of(want, control.OPTIONS, base) + argv_of(want.mpc, control.MPC_OPTIONS, base.mpc)
    assert argv == ["--estimator", "ekf", "--realtime", "--task", "swingup", "--horizon", "7", "--no-terminal", "--iterations", "3"]
    got = control.settings_from_args(build_parser("control").parse_args(["control", *argv, "--duration", "4.5", "--seed", "4"]))
    assert got == want
    printed = control_argv(want)  # the whole command line, the declared options among the rest
    assert set(argv) <= set(printed) and control.settings_from_args(build_parser("control").parse_args(["control", *printed])) == want


def test_the_plants_options_parse_back_on_every_command_that_has_them():
    from tnctl.cli.options import NOISE_OPTIONS, PLANT_OPTIONS, model_spec, plant_spec
    from tnctl.sim.model import PlantSpec

    want = PlantSpec(mechanism="acrobot", params="heavy", sets=("joint/shoulder/damping=0.2", "body/link2/mass=0.5"),
                     meas_noise=0.004, torque_noise=0.3, delay=0.002)  # fmt: skip
    argv = argv_of(want, (*PLANT_OPTIONS, *NOISE_OPTIONS), PlantSpec())
    assert argv.count("--set") == 2 and len(argv) == 2 * (len(PLANT_OPTIONS) + len(NOISE_OPTIONS) + 1)
    for command in (["control"], ["estimate"], ["simulate"], ["plant", "serve", "--port", "0"]):
        assert plant_spec(build_parser(command[0]).parse_args([*command, *argv])) == want, command
    without_noise = argv_of(want, PLANT_OPTIONS, PlantSpec())
    for command in (["params", "show"], ["collect", "--out", "d"]):  # the plant's file alone
        assert model_spec(build_parser(command[0]).parse_args([*command, *without_noise])) == PlantSpec(
            mechanism="acrobot", params="heavy", sets=want.sets
        ), command


def test_estimate_parses_back_every_field_it_prints():
    from tnctl.cli.argv import estimate_argv
    from tnctl.experiments.estimation import EstimationSettings

    d = EstimationSettings()
    adaptive = {"scenario": "free-fall", "estimators": ("ukf", "jukf"), "init_estimate": "zero", "alpha": 0.5, "beta": 1.5,
                "kappa": 1.0, "q_theta": 2e-6, "q_omega": 3e-4, "p0_theta": 0.02, "p0_omega": 0.3, "adapt": "biases",
                "psi_q": 1e-7, "psi_p0": 1e-3, "skip": 0.25, "conv_tol": 0.2}  # fmt: skip
    design = {"dynamics": "analytic", "model_params": "changed", "sigma_points": "julier", "kappa": 2.0}  # the fields left
    assert set(adaptive) | set(design) == {opt.field for opt in estimate.OPTIONS}
    for changed in (adaptive, design):
        want = replace(d, **changed, duration=2.0, seed=5, init=(0.05, -0.05, 0.0, 0.0))
        argv = estimate_argv(want)
        assert argv_of(want, estimate.OPTIONS, d) == argv[-2 * len(changed) :]  # every declared field printed
        assert estimate.settings_from_args(build_parser("estimate").parse_args(["estimate", *argv])) == want


def test_train_takes_each_declared_option_over_its_preset():
    from tnctl.cli import train
    from tnctl.learning.train_config import PRESETS, TrainConfig

    values = {"batch": 64, "lr": 1e-3, "hidden": 32, "eval_every": 50, "patience": 3, "val_window": 20, "init": "smooth",
              "smooth_every": 100, "smooth_q_omega": 0.05, "init_fit": 8, "bootstrap_stages": 0, "combine": "geometric",
              "kind_weights": (1.0, 2.0, 0.5), "max_minutes": 30.0, "threads": 1}  # fmt: skip
    assert set(values) == {opt.field for opt in train.OPTIONS}
    argv = argv_of(SimpleNamespace(**values), train.OPTIONS, SimpleNamespace(**dict.fromkeys(values)))
    cfg = train.train_config(build_parser("train").parse_args(["train", "--data", "d", "--out", "m", "--preset", "quick", *argv]))
    assert {name: getattr(cfg, name) for name in values} == values
    untouched = train.train_config(build_parser("train").parse_args(["train", "--data", "d", "--out", "m", "--preset", "quick"]))
    assert untouched == TrainConfig(**PRESETS["quick"])  # nothing given: the preset's values


def test_tune_estimator_parses_back_every_declared_field():
    from tnctl.cli import tune_estimator
    from tnctl.learning.tune_estimator import TuneConfig

    d = TuneConfig()
    values = {
        "estimator": "ekf",
        "loss": "integral",
        "covariance": "diagonal",
        "weighting": "pooled",
        "window": 40,
        "skip": 10,
        "batch": 8,
        "val_windows": 4,
        "iterations": 30,
        "lr": 0.02,
        "eval_every": 5,
        "patience": 2,
        "threads": 1,
        "seed": 3,
    }
    assert set(values) == {opt.field for opt in tune_estimator.OPTIONS}
    want = replace(d, **values, learn=("q", "r"))
    argv = argv_of(want, tune_estimator.OPTIONS, d)
    args = build_parser("tune-estimator").parse_args(["tune-estimator", "--data", "d", "--out", "t.json", "--learn", "q,r", *argv])
    got = tune_estimator.config_from_args(args)
    assert {name: getattr(got, name) for name in values} == {name: getattr(want, name) for name in values}


def test_plant_serve_parses_back_every_declared_server_field():
    from tnctl.cli import plant
    from tnctl.cli.binding import field_values
    from tnctl.sim.plant_server import ServerConfig

    want = ServerConfig(host="0.0.0.0", port=5555, on_timeout="hold", max_missed=7, max_duration=30.0, lockstep=True, true_state=False)
    argv = argv_of(want, plant.SOCKET_OPTIONS, ServerConfig())
    assert len(argv) == 2 * len(plant.SOCKET_OPTIONS) - 2  # the two switches are one word each
    args = build_parser("plant").parse_args(["plant", "serve", *argv])
    assert ServerConfig(**field_values(args, plant.SOCKET_OPTIONS)) == want


def test_robustness_parses_back_every_declared_field():
    from tnctl.cli import robustness
    from tnctl.cli.binding import field_values
    from tnctl.experiments.robustness import RobustnessConfig

    values = {"model_points": 3, "points": 4, "seeds": 2, "duration": 2.5, "seed": 6, "task": "swingup"}
    assert set(values) == {opt.field for opt in robustness.OPTIONS}
    argv = argv_of(SimpleNamespace(**values), robustness.OPTIONS, RobustnessConfig())
    assert len(argv) == 2 * len(values)
    args = build_parser("robustness").parse_args(["robustness", "--out", "r", *argv])
    assert field_values(args, robustness.OPTIONS) == values


def test_controls_adaptation_options_parse_back_for_either_kind_of_model():
    """A Tustin-Net's (`--psi-q`, `--psi-p0`) and a rigid-body model's (`--phys-q`, `--phys-p0`): the printed command line
    carried only the first kind before the options were declared."""
    tustin = ["--estimator", "jukf", "--adapt", "biases", "--psi-q", "1e-07", "--psi-p0", "0.002"]
    rigid = ["--mechanism", "acrobot", "--estimator", "jukf", "--adapt", "mass:link2", "--phys-q", "2e-07", "--phys-p0", "0.01"]
    for argv in (tustin, rigid):
        want = control.settings_from_args(build_parser("control").parse_args(["control", *argv]))
        printed = control_argv(want)
        assert all(word in printed for word in argv[-6:]), printed
        assert control.settings_from_args(build_parser("control").parse_args(["control", *printed])) == want


def test_a_bad_number_list_names_its_option():
    with pytest.raises(ConfigError, match=r"--hold '1,x': expected comma-separated numbers"):
        collect.config_from_args(build_parser("collect").parse_args(["collect", "--out", "d", "--hold", "1,x"]))
    with pytest.raises(ConfigError, match=r"--release '1': expected 2 comma-separated numbers, got 1"):
        collect.config_from_args(build_parser("collect").parse_args(["collect", "--out", "d", "--release", "1"]))


def test_a_table_naming_a_field_its_class_lacks_is_caught():
    with pytest.raises(TypeError, match="CollectConfig has no field n_falls"):
        field_flags((Option("n_falls", "--falls", "falls"),), CollectConfig)
    assert field_flags(collect.OPTIONS, CollectConfig)["CollectConfig.n_open_loop"] == "--open-loop"
    assert flag_of(collect.OPTIONS, "train_seconds") == "--split"
