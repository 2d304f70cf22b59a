"""Every option of `tnctl control` either changes the episode or is refused, in every controller and estimator
combination: none is silently ignored.

Each option gets a value other than its default (`VALUES`); an option that cannot change an episode (outputs, live
viewing, a served plant) is listed in `NOT_EPISODE` with where its effect is tested. The test fails on any option in
neither, so a new option must be classified. For every combination, an option's run must end in one of:
- a one-line refusal naming the option (`ConfigError`, exit 2 on the command line);
- an episode that differs from the combination's own run without it (trajectory, torques, estimates or what the
  metrics report).
"""

import numpy as np
import pytest
from conftest import LIVE_OPTIONS

from tnctl.cli import build_parser
from tnctl.cli.control import settings_from_args
from tnctl.experiments.closed_loop import run_control
from tnctl.sim.errors import ConfigError

#: The combinations: controller and estimator.
COMBOS = {
    "lqr": ["--controller", "lqr"],
    "mpc-analytic": ["--controller", "mpc-analytic"],
    "mpc true state": ["--estimator", "none"],
    "mpc + ukf": [],
    "mpc + ekf": ["--estimator", "ekf"],
    "mpc + jukf": ["--estimator", "jukf"],
    "acrobot mpc + jukf": ["--mechanism", "acrobot", "--estimator", "jukf"],  # its rigid-body model: physical adaptation
}
#: Short episodes from the default start: the options act from the first steps.
COMMON = ["--duration", "0.2"]
#: A value other than the default for every option that shapes an episode; "{model}" is a changed copy of the net.
VALUES: dict[str, list[str]] = {
    "--controller": ["lqr"],
    "--estimator": ["ekf"],
    "--estimator-noise": ["0.05"],
    "--model": ["{model}"],
    "--init": ["theta1=0.12,theta2=-0.1"],
    "--target": ["theta1=0.05,theta2=0"],
    "--duration": ["0.15"],
    "--mechanism": ["acrobot"],
    "--params": ["changed"],
    "--set": ["body/link2/mass=0.3"],
    "--meas-noise": ["0.01"],
    "--torque-noise": ["0.5"],
    "--delay": ["0.002"],
    "--plant-set": ["body/link2/mass=0.3"],
    "--seed": ["7", "--meas-noise", "0.01"],  # the seed draws the noise: with noise on, it must change the run
    "--realtime": [],
    "--switch-at": ["0.05", "--switch-params", "changed"],
    "--switch-params": ["changed", "--switch-at", "0.05"],
    "--switch-set": ["body/link2/mass=0.4", "--switch-at", "0.05"],
    "--adapt": ["biases"],
    "--psi-q": ["1e-4"],
    "--psi-p0": ["1e-2"],
    "--phys-q": ["1e-3"],
    "--phys-p0": ["0.5"],
    "--horizon": ["8"],
    "--q": ["100,10,1,1"],
    "--r": ["3,3"],
    "--r-rate": ["1,1"],
    "--no-terminal": [],
    "--iterations": ["2"],
    "--state-bound": ["elbow=-0.2:-0.09"],
    "--no-state-constraints": [],
    "--du-max": ["0.05"],
    "--swing-time": ["4"],  # refused here: every combination balances
}
#: Options that cannot change an episode, and where what they do is tested.
NOT_EPISODE = {
    "--help": "argparse",
    "--out": "the arrays written (test_control_cli)",
    "--rrd": "the recording written (test_recording)",
    "--json": "the metrics written (test_control_cli)",
    "--plant": "a served plant (test_remote)",
    "--estimator-config": "a tuned file (test_tune_estimator: it changes the run; refused without an estimator)",
    **LIVE_OPTIONS,
    "--task": "the swing-up: it starts hanging and plays a plan first (test_swingup; a plan costs 10-20 s per combination)",
}


def is_timing(metric: str) -> bool:
    """A metric that measures the wall clock or the CPU, not the episode."""
    return "_ms" in metric or metric.startswith("timing") or "wall" in metric


def control_options() -> set[str]:
    parser = build_parser("control")
    sub = next(a for a in parser._actions if a.__class__.__name__ == "_SubParsersAction").choices["control"]
    return {a.option_strings[-1] for a in sub._actions if a.option_strings}


def test_every_option_is_classified():
    options = control_options()
    assert options - VALUES.keys() - NOT_EPISODE.keys() == set(), "classify these options in VALUES or NOT_EPISODE"
    assert (VALUES.keys() | NOT_EPISODE.keys()) - options == set(), "options that no longer exist"


def fingerprint(argv: list[str]) -> tuple:
    """What an episode is: its arrays and the metrics that are not timings (`ConfigError` if it is refused)."""
    settings = settings_from_args(build_parser("control").parse_args(["control", *argv]))
    result = run_control(settings)
    ep, met = result.episode, result.metrics
    arrays = [ep.time, ep.true_state, ep.measurement, ep.torque, np.asarray(result.trace.estimate)]
    kept = {k: v for k, v in met.items() if not is_timing(k) and k not in ("settings", "realtime")}
    return (*(np.asarray(a).tobytes() for a in arrays), repr(sorted(kept.items())), met.get("realtime") is None)


@pytest.mark.slow
@pytest.mark.parametrize("combo", list(COMBOS))
def test_every_option_changes_the_episode_or_is_refused(combo, changed_model):
    base = [*COMBOS[combo], *COMMON]
    reference = fingerprint(base)
    silent, unnamed = [], []
    for option, value in VALUES.items():
        if option in COMBOS[combo]:
            continue  # the combination's own option, already given
        argv = [*base, option, *[v.replace("{model}", changed_model) for v in value]]
        try:
            if fingerprint(argv) == reference:
                silent.append(option)
        except ConfigError as err:
            if option not in str(err) and option.lstrip("-") not in str(err):
                unnamed.append(f"{option}: {err}")
    assert not silent, f"with {combo}, these options change nothing and are not refused: {silent}"
    assert not unnamed, f"with {combo}, refused without naming the option: {unnamed}"
