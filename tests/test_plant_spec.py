"""`PlantSpec`, the one plant description every episode's settings nest: its checks, the noise it resolves to, and
its switches reaching the plant of a simulation and an estimation run alike."""

import pytest

from tnctl.experiments.estimation import EstimationSettings, run_estimation
from tnctl.experiments.simulation import SimulationSettings, run_simulation
from tnctl.sim.errors import ConfigError
from tnctl.sim.model import DEFAULT_MEAS_NOISE, PlantSpec, build
from tnctl.sim.plant import PlantConfig


@pytest.mark.parametrize(
    ("kw", "needle"),
    [({"meas_noise": -1.0}, "PlantSpec.meas_noise"), ({"torque_noise": float("nan")}, "PlantSpec.torque_noise"),
     ({"delay": float("inf")}, "PlantSpec.delay"), ({"switches": ((-1.0, "changed", ()),)}, "switch time")],
)  # fmt: skip
def test_a_bad_field_is_one_line_naming_it(kw, needle):
    with pytest.raises(ConfigError, match=needle):
        PlantSpec(**kw)


def test_none_is_the_files_sensors_and_a_given_noise_is_kept():
    cart = PlantSpec(mechanism="cart_double_pendulum")
    declared = build(cart).mechanism.sensor_noise
    assert declared is not None and declared != DEFAULT_MEAS_NOISE  # the cart's file declares its own
    assert cart.resolved_meas_noise() == declared and PlantSpec().resolved_meas_noise() == DEFAULT_MEAS_NOISE
    assert PlantSpec(mechanism="cart_double_pendulum", meas_noise=0.01).resolved_meas_noise() == 0.01
    cfg = PlantConfig.of(PlantSpec(meas_noise=0.003, torque_noise=0.2, delay=0.002))
    assert (cfg.meas_noise_std, cfg.torque_noise_std, cfg.delay) == (0.003, 0.2, 0.002)
    assert PlantSpec(meas_noise=0.003, delay=0.002).model() == PlantSpec()  # what `build` compiles: the model alone


def test_switches_reach_the_plant_of_a_simulation_and_an_estimation():
    spec = PlantSpec(switches=((0.2, "changed", ()),))
    sim = run_simulation(SimulationSettings(controller="zero", duration=0.4, plant=spec))
    est = run_estimation(EstimationSettings(duration=0.4, skip=0.1, estimators=("ukf",), plant=spec))
    for ep in (sim.episode, est.episode):
        assert ep.events and ep.events[0][0] == pytest.approx(0.2) and "changed" in ep.events[0][1], ep.events
    assert sim.summary["settings"]["switches"] == [[0.2, "changed", []]]


def test_collect_in_python_takes_the_files_sensors_as_the_command_does():
    """`collect` with the default `CollectConfig` measures with the noise the file declares (the acrobot's 1e-4), as
    `tnctl collect` does, and records it; a given noise stays."""
    from tnctl.learning.collect_config import CollectConfig
    from tnctl.learning.collection import collect

    acrobot = build(PlantSpec(mechanism="acrobot"))
    few = {"n_open_loop": 2, "n_lqr": 0, "n_lqr_target": 0, "duration": 0.5, "train_seconds": 0.3}
    ds = collect(acrobot, CollectConfig(**few), seed=0)
    assert ds.meta["meas_noise"] == acrobot.mechanism.sensor_noise == 1e-4 and ds.meta["config"]["meas_noise"] == 1e-4
    noisy = collect(acrobot, CollectConfig(**few, meas_noise=0.01), seed=0)
    assert noisy.meta["meas_noise"] == 0.01
