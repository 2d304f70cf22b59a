"""Every option of `tnctl simulate`, `tnctl estimate` and `tnctl collect` either changes the run or is refused, in every
combination that matters (simulate: each controller, and a release; estimate: each estimator kind, each model the
estimators run on, the free fall, Julier's sigma points, a rigid-body model; collect: each episode kind alone and all
together, a mechanism with a slide): none is silently ignored. `tnctl control` has its own (tests/test_option_effects.py).

Each option gets a value other than its default (`*_VALUES`); an option that cannot change a run (outputs, live
viewing) is listed in `*_NOT_RUN` with where its effect is tested. The test fails on any option of the command's
parser in neither, so a new option must be classified. For every combination, an option's run must end in one of:
- a one-line refusal naming the option (`ConfigError`, its fields named after the options as the command line does:
  `tnctl.cli.options.flag_message`; exit 2 on the command line);
- a run that differs from the combination's own run without it: the episode's arrays (trajectory, measurements,
  torques), the estimators' traces (estimates, covariances, the jUKF's parameters), the dataset's arrays, or what the
  summary, the metrics or the dataset's meta report (not the settings they echo, nor wall-clock timings).
A combination's own option is tested with the other value too (the last one given counts), unless it is the same value.
Runs are in-process and short (0.1-0.2 s of simulated time): the options act from the first steps.
"""

from __future__ import annotations

import argparse
from collections.abc import Callable

import numpy as np
import pytest
from conftest import LIVE_OPTIONS

from tnctl.cli import build_parser
from tnctl.cli.options import flag_message
from tnctl.sim.errors import ConfigError

#: Where the options that cannot change a run are tested: the outputs and live viewing (every command has them).
LIVE = LIVE_OPTIONS

# -- tnctl simulate ---------------------------------------------------------------------------------------------
#: The combinations: each controller, and the LQR released mid-episode.
SIMULATE_COMBOS = {
    "lqr": [],
    "zero": ["--controller", "zero"],
    "random": ["--controller", "random"],
    "lqr released": ["--release-at", "0.1"],
}
SIMULATE_COMMON = ["--duration", "0.2"]
SIMULATE_VALUES: dict[str, list[str]] = {
    "--controller": ["random"],
    "--init": ["theta1=0.12,theta2=-0.1"],
    "--target": ["theta1=0.05,theta2=0"],
    "--duration": ["0.15"],
    "--release-at": ["0.05"],
    "--mechanism": ["acrobot"],
    "--params": ["changed"],
    "--set": ["body/link2/mass=0.3"],
    "--meas-noise": ["0.01"],
    "--torque-noise": ["0.5"],
    "--delay": ["0.002"],
    "--seed": ["7"],  # the seed draws the measurement noise (on by default) and the random torques
    "--realtime": [],
}
SIMULATE_NOT_RUN = {
    "--help": "argparse",
    "--out": "the arrays written (test_simulate_cli)",
    "--rrd": "the recording written (test_simulate_cli, test_recording)",
    "--json": "the summary written (test_simulate_cli)",
    **LIVE,
}

# -- tnctl estimate ---------------------------------------------------------------------------------------------
#: The combinations: every estimator kind on the Tustin-Net; the UKF (with Julier's sigma points) on the analytic model,
#: the EKF on MuJoCo's in a free fall; the jUKF on a rigid-body model (the acrobot's shipped one: it adapts physical
#: quantities, not a head). The default pair, ukf,ekf, is the first without the jUKF.
ESTIMATE_COMBOS = {
    "ukf,ekf,jukf on tn": ["--estimators", "ukf,ekf,jukf"],
    "ukf julier on analytic": ["--estimators", "ukf", "--dynamics", "analytic", "--sigma-points", "julier"],
    "ekf on mujoco, free fall": ["--estimators", "ekf", "--dynamics", "mujoco", "--scenario", "free-fall"],
    "acrobot jukf on rigid": ["--mechanism", "acrobot", "--estimators", "jukf"],
}
ESTIMATE_COMMON = ["--duration", "0.1", "--skip", "0.05"]
ESTIMATE_VALUES: dict[str, list[str]] = {
    "--scenario": ["free-fall"],
    "--init": ["theta1=0.12,theta2=-0.1"],
    "--duration": ["0.08"],
    "--estimators": ["ukf,ekf"],  # the default
    "--dynamics": ["analytic"],
    "--model": ["{model}"],
    "--model-params": ["changed"],
    "--init-estimate": ["zero"],
    "--mechanism": ["acrobot"],
    "--params": ["changed"],
    "--set": ["body/link2/mass=0.3"],
    "--meas-noise": ["0.01"],
    "--torque-noise": ["0.5"],
    "--delay": ["0.002"],
    "--seed": ["7"],  # the seed draws the measurement noise (on by default)
    "--sigma-points": ["julier"],
    "--alpha": ["0.5"],
    "--beta": ["1"],
    "--kappa": ["1"],
    "--q-theta": ["1e-6"],
    "--q-omega": ["1e-2"],
    "--p0-theta": ["1e-3"],
    "--p0-omega": ["0.5"],
    "--adapt": ["biases"],
    "--psi-q": ["1e-8"],
    "--psi-p0": ["1e-4"],
    "--skip": ["0.02"],
    "--conv-tol": ["1e-3"],  # no velocity error stays below it in so short a run: the convergence time is "never"
}
ESTIMATE_NOT_RUN = {
    "--help": "argparse",
    "--rrd": "the recording written (test_estimate_cli)",
    "--json": "the metrics written (test_estimate_cli)",
    "--plots": "the figures written (test_estimate_cli)",
    "--estimator-config": "a tuned file (test_tune_estimator: it changes the run; refused with another model)",
    **LIVE,
}

# -- tnctl collect ----------------------------------------------------------------------------------------------
#: The combinations: the open-loop and the LQR episodes alone (the LQR ones around upright and around targets share
#: their options) on the double pendulum, every kind on the cart (a slide joint). The LQR episodes start fast, so that
#: a lower `--fall-angle` than the default replaces some.
COLLECT_COMBOS = {
    "open-loop only": ["--open-loop", "1", "--lqr", "0", "--lqr-target", "0"],
    "lqr only": ["--open-loop", "0", "--lqr", "1", "--lqr-target", "0", "--lqr-init-speed", "2"],
    "cart, every kind": ["--mechanism", "cart_double_pendulum", "--open-loop", "1", "--lqr", "1", "--lqr-target", "1",
                         "--lqr-init-speed", "2"],
}  # fmt: skip
COLLECT_COMMON = ["--duration", "0.1", "--split", "0.05"]
COLLECT_VALUES: dict[str, list[str]] = {
    "--open-loop": ["2"],
    "--lqr": ["2"],
    "--lqr-target": ["2"],
    "--duration": ["0.12"],
    "--split": ["0.03"],
    "--meas-noise": ["0.01"],
    "--lqr-torque-noise": ["0.1"],
    "--lqr-r": ["3"],
    "--open-loop-angle": ["1"],
    "--open-loop-pump": ["0.5"],
    "--lqr-init-angle": ["0.05"],
    "--lqr-init-speed": ["1"],
    "--hold": ["0.02,0.05"],
    "--release": ["0.02,0.05"],  # within the episode: the default (2 to 6 s) releases after its end
    "--slide-fraction": ["0.2"],
    "--fall-angle": ["0.2"],
    "--mechanism": ["acrobot"],
    "--params": ["changed"],
    "--set": ["body/link2/mass=0.3"],
    "--seed": ["7"],
}
COLLECT_NOT_RUN = {
    "--help": "argparse",
    "--out": "the dataset folder written (test_collect)",
    "--force": "replacing an existing dataset (test_collect)",
}


def options_of(command: str) -> set[str]:
    parser = build_parser(command)
    sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction)).choices[command]
    return {a.option_strings[-1] for a in sub._actions if a.option_strings}


@pytest.mark.parametrize(
    ("command", "values", "not_run"),
    [
        ("simulate", SIMULATE_VALUES, SIMULATE_NOT_RUN),
        ("estimate", ESTIMATE_VALUES, ESTIMATE_NOT_RUN),
        ("collect", COLLECT_VALUES, COLLECT_NOT_RUN),
    ],
    ids=["simulate", "estimate", "collect"],
)
def test_every_option_is_classified(command, values, not_run):
    options = options_of(command)
    assert options - values.keys() - not_run.keys() == set(), f"classify these options of {command} in its VALUES or NOT_RUN"
    assert (values.keys() | not_run.keys()) - options == set(), f"options that {command} no longer has"
    assert values.keys() & not_run.keys() == set(), "an option in both"


def is_timing(key: str) -> bool:
    """A metric that measures the wall clock or the CPU, not the run."""
    return "_ms" in key or key.startswith("timing") or "wall" in key


def reported(d: dict, echoed: tuple[str, ...]) -> str:
    """What a summary or metrics dict reports, nested, without the keys that echo the settings and the timings (a
    string: NaN compares equal to itself)."""
    kept = {k: reported(v, ()) if isinstance(v, dict) else v for k, v in d.items() if k not in echoed and not is_timing(k)}
    return repr(sorted(kept.items()))


def same(a: tuple, b: tuple) -> bool:
    """Two runs' fingerprints (arrays, then what they report) are equal, to the last digit."""
    arrays_a, arrays_b = a[:-1], b[:-1]
    if len(arrays_a) != len(arrays_b):
        return False
    return all(np.array_equal(x, y, equal_nan=True) for x, y in zip(arrays_a, arrays_b, strict=True)) and a[-1] == b[-1]


def simulate_run(args: argparse.Namespace) -> tuple:
    from tnctl.cli.simulate import settings_from_args
    from tnctl.experiments.simulation import run_simulation

    result = run_simulation(settings_from_args(args))
    # The events echo the settings (a release) or follow the arrays (a divergence); "realtime" is the pacing's timings:
    # that it is there is what --realtime reports.
    told = reported(result.summary, ("settings", "realtime", "events")) + f" paced={'realtime' in result.summary}"
    return (*result.episode.arrays().values(), told)


def estimate_run(args: argparse.Namespace) -> tuple:
    from tnctl.cli.estimate import settings_from_args
    from tnctl.experiments.estimation import run_estimation

    result = run_estimation(settings_from_args(args))
    traces = [np.asarray(a) for t in result.traces for a in (t.estimate, t.std, t.cov, t.extra)]
    told = reported(result.metrics, ("settings",)) + f" kinds={[t.kind for t in result.traces]}"
    return (*result.episode.arrays().values(), *traces, told)


def collect_run(args: argparse.Namespace) -> tuple:
    """As `tnctl collect` runs (`tnctl.cli.collect.run`), without writing the dataset."""
    from tnctl.cli.collect import config_from_args, refuse_unused
    from tnctl.cli.options import model_spec
    from tnctl.learning.collection import collect
    from tnctl.sim.model import build

    config = config_from_args(args)
    plant = build(model_spec(args))
    refuse_unused(config, plant.mechanism)
    ds = collect(plant, config, args.seed)
    # The rest of the meta echoes the settings; the split is what training reads of --split.
    told = repr(sorted((k, ds.meta[k]) for k in ("counts", "replaced", "split")))
    return (ds.measurement, ds.torque, ds.true_state, ds.kind, ds.target, ds.release_time, told)


def fingerprint(command: str, run: Callable[[argparse.Namespace], tuple], argv: list[str]) -> tuple:
    """The run's arrays and what it reports; a refusal is re-raised as the command line shows it (fields as options)."""
    out = ["--out", "never-written"] if command == "collect" else []  # required by collect; the test writes nothing
    args = build_parser(command).parse_args([command, *out, *argv])
    try:
        return run(args)
    except ConfigError as err:
        raise ConfigError(flag_message(str(err), getattr(args, "field_flags", None) or {})) from err


def gives(argv: list[str], option: str, value: list[str]) -> bool:
    """Whether `argv` gives `option` this very `value`."""
    return any(argv[i : i + 1 + len(value)] == [option, *value] for i, a in enumerate(argv) if a == option)


def check_every_option(command: str, run: Callable, combo: list[str], common: list[str], values: dict, model: str = "") -> None:
    base = [*combo, *common]
    reference = fingerprint(command, run, base)
    silent, unnamed = [], []
    for option, value in values.items():
        if gives(combo, option, value):
            continue  # the combination's own option and value
        argv = [*base, option, *[v.replace("{model}", model) for v in value]]
        try:
            if same(fingerprint(command, run, argv), reference):
                silent.append(option)
        except ConfigError as err:
            lines = str(err).strip().splitlines()
            if len(lines) != 1 or (option not in lines[0] and option.lstrip("-") not in lines[0]):
                unnamed.append(f"{option}: {err}")
    assert not silent, f"{command} {' '.join(combo)}: these options change nothing and are not refused: {silent}"
    assert not unnamed, f"{command} {' '.join(combo)}: refused without naming the option in one line: {unnamed}"


@pytest.mark.slow
@pytest.mark.parametrize("combo", list(SIMULATE_COMBOS))
def test_every_simulate_option_changes_the_episode_or_is_refused(combo):
    check_every_option("simulate", simulate_run, SIMULATE_COMBOS[combo], SIMULATE_COMMON, SIMULATE_VALUES)


@pytest.mark.slow
@pytest.mark.parametrize("combo", list(ESTIMATE_COMBOS))
def test_every_estimate_option_changes_the_estimates_or_is_refused(combo, changed_model):
    check_every_option("estimate", estimate_run, ESTIMATE_COMBOS[combo], ESTIMATE_COMMON, ESTIMATE_VALUES, changed_model)


@pytest.mark.slow
@pytest.mark.parametrize("combo", list(COLLECT_COMBOS))
def test_every_collect_option_changes_the_dataset_or_is_refused(combo):
    check_every_option("collect", collect_run, COLLECT_COMBOS[combo], COLLECT_COMMON, COLLECT_VALUES)


#: Values where the option would do nothing, refused naming it: edges of the matrix's values, and its refusals again
#: (the matrix is slow; these are not).
EDGES = [
    ("simulate", ["--duration", "0.2", "--release-at", "0.2"], "--release-at"),  # after the last control step (0.19 s)
    ("simulate", ["--duration", "0.2", "--release-at", "0.195"], "--release-at"),
    ("simulate", ["--controller", "zero", "--release-at", "0.1", *SIMULATE_COMMON], "--release-at"),  # nothing to release
    ("simulate", ["--controller", "zero", "--delay", "0.002", *SIMULATE_COMMON], "--delay"),  # no torque to delay
    ("estimate", ["--scenario", "free-fall", "--delay", "0.002", *ESTIMATE_COMMON], "--delay"),
    ("estimate", ["--estimators", "ekf", "--kappa", "1", *ESTIMATE_COMMON], "--kappa"),
    ("estimate", ["--sigma-points", "julier", "--alpha", "0.5", *ESTIMATE_COMMON], "--alpha"),
    ("estimate", ["--mechanism", "acrobot", "--estimators", "jukf", "--psi-q", "1e-8", *ESTIMATE_COMMON], "--psi-q"),
    ("collect", [*COLLECT_COMBOS["lqr only"], "--hold", "0.1,0.2", *COLLECT_COMMON], "--hold"),
    ("collect", [*COLLECT_COMBOS["open-loop only"], "--lqr-r", "3", *COLLECT_COMMON], "--lqr-r"),
    ("collect", [*COLLECT_COMBOS["open-loop only"], "--slide-fraction", "0.2", *COLLECT_COMMON], "--slide-fraction"),
]
RUNS = {"simulate": simulate_run, "estimate": estimate_run, "collect": collect_run}


@pytest.mark.parametrize(("command", "argv", "option"), EDGES, ids=[f"{c} {o} {i}" for i, (c, _, o) in enumerate(EDGES)])
def test_a_value_that_would_do_nothing_is_refused(command, argv, option):
    with pytest.raises(ConfigError) as err:
        fingerprint(command, RUNS[command], argv)
    assert len(str(err.value).splitlines()) == 1 and option in str(err.value), err.value


def test_the_last_control_step_can_still_release():
    """The bound is the last step's time, not one step earlier: the LQR's last torque is then zero."""
    ep_at = fingerprint("simulate", simulate_run, ["--duration", "0.2", "--release-at", "0.19"])
    ep_never = fingerprint("simulate", simulate_run, ["--duration", "0.2"])
    torque_at, torque_never = ep_at[3], ep_never[3]  # time, true_state, measurement, torque, then the summary
    assert np.array_equal(torque_at[:-1], torque_never[:-1]) and np.all(torque_at[-1] == 0) and np.any(torque_never[-1] != 0)
