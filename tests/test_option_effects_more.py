"""Every option of `tnctl train`, `tnctl evaluate`, `tnctl tune-estimator`, `tnctl sweep`, `tnctl robustness`,
`tnctl plant serve`, `tnctl params` (show, export, check) and `tnctl experiment` either changes the run or is refused,
in every combination that matters: none is silently ignored. `tnctl control` has its own (tests/test_option_effects.py),
`simulate`, `estimate` and `collect` theirs (tests/test_option_effects_commands.py); this file is written the same way.

The combinations:
- train: a Tustin-Net with each start-state rule (fit, the default; smooth; profile; ls on the next-state MLP; fine-tuned
  `--from` a trained one), the LSTM, the ESN, the residual model and the rigid-body identification;
- evaluate: the shipped Tustin-Net (by default), a trained LSTM, an identified rigid-body model;
- tune-estimator: the UKF (its default items), the EKF, the jUKF, the UKF learning its sigma points alone, the integral
  loss pooled over the windows of the closed-loop episode kinds;
- sweep: LQR episodes over a seed axis, MPC + UKF episodes over an init axis, a sample of a grid of LQR episodes;
- robustness: the LQR and the Tustin-Net MPC with the UKF on one criterion, the LQR on the Model [%] set alone;
- params: each subcommand on the double pendulum and on the cart (a slide);
- plant serve: the double pendulum and the acrobot. What is compared is the server's configuration as the command builds it
  (the plant with its noises, delay and switches, the start, the seed, the socket settings, the sessions): a served session
  runs at wall-clock pace or in lockstep with a client, which test_remote runs;
- experiment: paper and demo. What is compared is what the command hands their runs (the experiments' settings): even
  `--quick`, they take minutes (test_adaptive runs them).
Where one combination's runs are slow (the residual model, the Tustin-Net MPC's robustness, the EKF's and the jUKF's
tuning), it runs the options whose handling differs there (`*_ONLY`, with why); the others act there as in a faster one.

Each option gets a value other than its default (`*_VALUES`; "{data}", "{model}", ... are files the module's fixture
makes); an option that cannot change a run (where its outputs go, how fast it runs, where it listens) is listed in
`*_NOT_RUN` with where its effect is tested. The test fails on any option of the command's parser in neither, so a new
option must be classified. For every combination, an option's run must end in one of:
- a one-line refusal naming the option (`ConfigError`, its fields named after the options as the command line does:
  `tnctl.cli.options.flag_message`; exit 2 on the command line);
- a run that differs from the combination's own run without it, in the files it writes (a model's weights and its
  predictions, the metrics, an estimator-config file's values and record, a table's metric cells, a score), what it
  prints, or its exit status, compared with numpy or as bytes: not the settings they echo, nor wall-clock timings.
A combination's own option is tested with the other value too (the last one given counts), unless it is the same value.
What is left as it is, silent on purpose, is listed (`*_KNOWN`, with why) and must stay silent: the list shrinks when one
is dealt with. The runs are in-process (the command's own `run` after the CLI's parsing) and tiny: a dataset of 7 episodes
of 2 s, trainings of 5 iterations, tunings of 3, episodes of 0.2 s (1.1 s where success is scored).
"""

from __future__ import annotations

import argparse
import contextlib
import io
import itertools
import json
from collections.abc import Callable
from pathlib import Path
from unittest import mock

import numpy as np
import pytest
import torch
from conftest import LIVE_OPTIONS

from tnctl.cli import build_parser
from tnctl.cli.options import check_typed_names, flag_message
from tnctl.models.checkpoint import load_model, save_model, shipped_model
from tnctl.sim.errors import ConfigError

#: Where the options that cannot change a run are tested: the outputs and live viewing (commands that stream runs).
LIVE = LIVE_OPTIONS
#: Where a table's episodes run (sweep, robustness).
PARALLEL = {
    "--workers": "how many episodes run at once: test_sweep (two workers give the same rows)",
    "--batch": "how many episodes step in lockstep: test_sweep (--batch 1 and 3 give the same rows)",
    "--backend": "where the episodes run: test_sweep (Ray gives the same rows)",
    "--address": "the Ray cluster (test_sweep; refused without --backend ray: test_no_silent_options)",
}


# -- the machinery -------------------------------------------------------------------------------------------------
def subparser(command: list[str]) -> argparse.ArgumentParser:
    """The parser of `command` (`["params", "show"]`: the subcommand's)."""
    parser: argparse.ArgumentParser = build_parser(command[0])
    for word in command:
        parser = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction)).choices[word]
    return parser


def options_of(command: list[str]) -> set[str]:
    return {a.option_strings[-1] for a in subparser(command)._actions if a.option_strings}


def is_timing(key: str) -> bool:
    """A figure that measures the wall clock or the CPU, not the run."""
    return "_ms" in key or key.startswith("timing") or "wall" in key or key == "seconds"


def kept(value: object, echoed: tuple[str, ...] = (), anywhere: tuple[str, ...] = ()) -> object:
    """`value` (nested dicts and lists) without the keys that echo the settings (`echoed` at the top, `anywhere` at any
    depth) and the timings."""
    if isinstance(value, dict):
        skip = (*echoed, *anywhere)
        return {k: kept(v, (), anywhere) for k, v in sorted(value.items()) if k not in skip and not is_timing(str(k))}
    if isinstance(value, list | tuple):
        return [kept(v, (), anywhere) for v in value]
    return value


def told(value: object, echoed: tuple[str, ...] = (), anywhere: tuple[str, ...] = ()) -> str:
    """What a report says (`kept`), as a string: NaN compares equal to itself."""
    return repr(kept(value, echoed, anywhere))


def same(a: tuple, b: tuple) -> bool:
    """Two runs' fingerprints (arrays, then what they report) are equal, to the last digit."""
    arrays_a, arrays_b = a[:-1], b[:-1]
    if len(arrays_a) != len(arrays_b):
        return False
    shapes = all(np.shape(x) == np.shape(y) for x, y in zip(arrays_a, arrays_b, strict=True))
    return shapes and all(np.array_equal(x, y, equal_nan=True) for x, y in zip(arrays_a, arrays_b, strict=True)) and a[-1] == b[-1]


class Runs:
    """Runs a command's argv in-process, each in a fresh folder `{tmp}`, with the module's files (`{data}`, ...)."""

    def __init__(self, root: Path, files: dict[str, str]) -> None:
        self.root, self.files, self.count = root, files, itertools.count()

    def argv(self, argv: list[str]) -> tuple[list[str], Path]:
        tmp = self.root / f"run{next(self.count)}"
        tmp.mkdir()
        names = {**self.files, "tmp": str(tmp)}
        return [a.format(**names) if "{" in a else a for a in argv], tmp

    def fingerprint(self, command: list[str], run: Callable[[argparse.Namespace, Path, str], tuple], argv: list[str]) -> tuple:
        """The run's fingerprint (`run(args, tmp, stdout)`); a refusal is re-raised as the command line shows it."""
        full, tmp = self.argv([*command, *argv])
        args = build_parser(command[0]).parse_args(full)
        out = io.StringIO()
        try:
            if getattr(args, "seed", 0) < 0:
                raise ConfigError(f"--seed must be an integer >= 0, got {args.seed}")
            check_typed_names(args)
            with contextlib.redirect_stdout(out):
                code = args.func(args)
            return run(args, tmp, f"exit {code}\n{out.getvalue()}")
        except ConfigError as err:
            raise ConfigError(flag_message(str(err), getattr(args, "field_flags", None) or {})) from err


def gives(argv: list[str], option: str, value: list[str]) -> bool:
    """Whether `argv` gives `option` this very `value`."""
    return any(argv[i : i + 1 + len(value)] == [option, *value] for i, a in enumerate(argv) if a == option)


def check_every_option(
    runs: Runs, command: list[str], run: Callable, combo: list[str], values: dict[str, list[str]], known: dict[str, str] | None = None,
    only: tuple[str, ...] | None = None, skip: tuple[str, ...] = (),
) -> None:  # fmt: skip
    """Every option of `values` (of `only`, if given; but those of `skip`) changes `combo`'s run or is refused naming it;
    those of `known` (left as they are, with the reason) must still change nothing, so that the list shrinks when one
    is dealt with."""
    reference = runs.fingerprint(command, run, combo)
    silent, unnamed = [], []
    for option, value in values.items():
        if gives(combo, option, value) or (only is not None and option not in only) or option in skip:
            continue  # the combination's own option and value, or one it leaves to the others
        try:
            if same(runs.fingerprint(command, run, [*combo, option, *value]), reference):
                silent.append(option)
        except ConfigError as err:
            lines = str(err).strip().splitlines()
            if len(lines) != 1 or (option not in lines[0] and option.lstrip("-") not in lines[0]):
                unnamed.append(f"{option}: {err}")
    name = " ".join(command)
    known = known or {}
    assert set(silent) - known.keys() == set(), f"{name} {' '.join(combo)}: these options change nothing and are not refused: {silent}"
    assert not unnamed, f"{name} {' '.join(combo)}: refused without naming the option in one line: {unnamed}"
    assert known.keys() - set(silent) == set(), f"{name} {' '.join(combo)}: no longer silent, drop them from the known ones"


def refused(runs: Runs, command: list[str], run: Callable, argv: list[str], option: str) -> None:
    """`argv` is refused with one line naming `option`."""
    with pytest.raises(ConfigError) as err:
        runs.fingerprint(command, run, argv)
    assert len(str(err.value).splitlines()) == 1 and option in str(err.value), err.value


# -- the module's files --------------------------------------------------------------------------------------------
#: The dataset every learning command reads: all three episode kinds, 0.8 s of training split and 1.2 s of validation
#: (enough for evaluate's 100-step free-fall windows), slow LQR episodes enough for the rigid-body identification.
DATA = ["--open-loop", "2", "--lqr", "4", "--lqr-target", "1", "--duration", "2", "--split", "0.8"]
#: A tiny training: 5 iterations over two stages, a score every iteration; a learning rate high enough that some score
#: does not improve (so that `--patience 1` ends a stage).
TINY = ["--stages", "3:3,4:2", "--batch", "4", "--hidden", "4", "--val-window", "5", "--eval-every", "1", "--lr", "0.1"]


def cli(argv: list[str]) -> None:
    args = build_parser(argv[0]).parse_args(argv)
    with contextlib.redirect_stdout(io.StringIO()):
        assert args.func(args) == 0


@pytest.fixture(scope="module")
def runs(tmp_path_factory) -> Runs:
    root = tmp_path_factory.mktemp("option_effects")
    files = {"data": str(root / "data"), "data2": str(root / "data2"), "lqr_data": str(root / "lqr_data")}
    cli(["collect", "--out", files["data"], *DATA])
    cli(["collect", "--out", files["data2"], *DATA, "--seed", "1"])  # another dataset
    cli(["collect", "--out", files["lqr_data"], *DATA[2:], "--open-loop", "0"])  # no open-loop episode
    for name, extra in (("tn", []), ("lstm", ["--arch", "lstm"])):
        files[name] = str(root / name)
        cli(["train", "--data", files["data"], "--out", files[name], *TINY, *extra])
    files["dp_file"] = str(root / "dp.xml")  # the double pendulum's kinematics, other masses (which identification ignores)
    cli(["params", "export", "--params", "changed", "--out", files["dp_file"]])
    files["rigid"] = str(root / "rigid")
    cli(["train", "--data", files["data"], "--out", files["rigid"], "--structure", "rigid"])
    net = load_model(shipped_model("nominal"))  # the shipped net with its head scaled: another model, as a retrained one
    with torch.no_grad():
        net.head.weight.mul_(1.01)
    files["changed"] = str(root / "changed")
    save_model(net, files["changed"])
    files["tuned"] = str(root / "tuned.json")  # an estimator-config file of the shipped net
    cli(["tune-estimator", "--data", files["data"], "--out", files["tuned"], "--window", "20", "--skip", "5", "--batch", "2",
         "--val-windows", "2", "--iterations", "2", "--eval-every", "1"])  # fmt: skip
    return Runs(root, files)


# -- tnctl train -----------------------------------------------------------------------------------------------------
TRAIN = ["train"]
TRAIN_COMBOS = {
    "tn, fit": [*TINY],
    "tn, smooth": [*TINY, "--init", "smooth", "--stages", "3:3,4:3"],  # smoothed at iteration 3 (and 5 if every 2)
    "tn, profile": [*TINY, "--init", "profile"],
    "mlp, ls": [*TINY, "--arch", "mlp", "--init", "ls"],
    "tn from tn": [*TINY, "--from", "{tn}"],
    "lstm": [*TINY, "--arch", "lstm"],
    # Its readout is solved in closed form; the schedule is the others' (as one may give it to every architecture), but
    # for the learning rate, which it refuses. A reservoir of 4 (or 12) units gives no finite validation loss here.
    "esn": ["--val-window", "5", "--arch", "esn", "--hidden", "20"],
    "residual": [*TINY, "--structure", "residual", "--batch", "2"],  # a batch of 2: some score does not improve
    "rigid": ["--structure", "rigid"],
}
TRAIN_VALUES: dict[str, list[str]] = {
    "--data": ["{data2}"],
    "--structure": ["rigid"],  # refused where a net's schedule is given; each structure is a combination
    "--arch": ["lstm"],
    "--preset": ["refine"],
    "--stages": ["3:3"],
    "--batch": ["5"],
    "--lr": ["0.05"],
    "--hidden": ["8"],
    "--eval-every": ["2"],
    "--patience": ["1"],
    "--val-window": ["6"],
    "--init": ["paper"],
    "--smooth-every": ["2"],
    "--smooth-q-omega": ["0.1"],
    "--init-fit": ["5"],
    "--bootstrap-stages": ["0"],
    "--fit-grad": [],
    "--combine": ["geometric"],
    "--kind-weights": ["3,1,1"],
    "--split": ["0.9"],  # more training samples: fewer would leave the rigid-body identification too few slow ones
    "--max-minutes": ["1e-9"],  # stops at the first score
    "--mechanism": ["{dp_file}"],
    "--smoothing-window": ["9"],
    "--max-speed": ["5"],
    "--scheme": ["trapezoid"],
    "--substeps": ["2"],
    "--seed": ["7"],
    "--from": ["{tn}"],
    "--resume": [],  # no checkpoint to continue here: refused where one is read; resuming itself: test_training
}
#: The combinations whose run is slow (seconds): the options whose handling differs there. The residual model trains a
#: Tustin-Net on the same loop as "tn, fit" (whose options act on it as there): its own are identification's, the
#: structure's and the start states' (which it fits through its rigid-body model).
TRAIN_ONLY = {
    "residual": ("--data", "--structure", "--arch", "--hidden", "--init", "--init-fit", "--fit-grad", "--split", "--mechanism",
                 "--smoothing-window", "--max-speed", "--scheme", "--substeps", "--seed", "--from", "--patience"),
}  # fmt: skip
#: Options a combination leaves to the others, with the reason. `--arch lstm` from the ESN's combination, which takes no
#: schedule, would train an LSTM on the default one (9500 iterations: 3 of the suite's minutes); every other combination
#: runs `--arch` on a tiny schedule.
TRAIN_SKIP = {"esn": ("--arch",)}
TRAIN_NOT_RUN = {
    "--help": "argparse",
    "--out": "the model folder written (test_training)",
    "--checkpoint": "where the resumable state goes (test_training: resuming reproduces the uninterrupted run)",
    "--rrd": "the training curve written (test_training)",
    "--force": "replacing a model folder and a checkpoint (test_training)",
    "--threads": "how many CPU threads torch uses: the speed (its bound: test_promises)",
}


def train_run(args: argparse.Namespace, tmp: Path, stdout: str) -> tuple:
    """The model written: its weights, its predictions on the validation windows, what its config.json reports of the
    training (not the settings it echoes)."""
    from safetensors.numpy import load_file

    from tnctl.learning.data import Dataset
    from tnctl.learning.evaluation import EvalConfig, window_errors
    from tnctl.learning.train_config import TrainConfig
    from tnctl.models.checkpoint import load_any

    out = Path(args.out)
    weights = load_file(str(out / "weights.safetensors"))
    model, config = load_any(out)
    ds = Dataset.load(args.data)
    predicted = [window_errors(model, ds, kind, 20, EvalConfig(stride=7), "true").numpy() for kind in ("lqr", "open_loop")]
    # The settings, the structure, where the kinematics and the base model came from, identification's settings: echoes.
    echoed = (*TrainConfig.__dataclass_fields__, "structure", "kinematics_from", "from")
    training = told(config["training"], echoed, anywhere=("config", "kinematics_from"))
    return (*(weights[k] for k in sorted(weights)), *predicted, training + told(config["model_config"]))


def test_every_option_is_classified_train():
    check_classified(TRAIN, TRAIN_VALUES, TRAIN_NOT_RUN)


def check_classified(command: list[str], values: dict, not_run: dict) -> None:
    options = options_of(command)
    name = " ".join(command)
    assert options - values.keys() - not_run.keys() == set(), f"classify these options of {name} in its VALUES or NOT_RUN"
    assert (values.keys() | not_run.keys()) - options == set(), f"options that {name} no longer has"
    assert values.keys() & not_run.keys() == set(), "an option in both"


@pytest.mark.slow
@pytest.mark.parametrize("combo", list(TRAIN_COMBOS))
def test_every_train_option_changes_the_model_or_is_refused(combo, runs):
    argv = ["--data", "{data}", "--out", "{tmp}/m", *TRAIN_COMBOS[combo]]
    check_every_option(runs, TRAIN, train_run, argv, TRAIN_VALUES, None, TRAIN_ONLY.get(combo), TRAIN_SKIP.get(combo, ()))


# -- tnctl evaluate --------------------------------------------------------------------------------------------------
EVALUATE = ["evaluate"]
#: The combinations: a state model (the shipped net, by default), a recurrent one, a rigid-body one. (A dataset without
#: open-loop episodes is no combination: evaluate fails on it with a RuntimeError.)
EVALUATE_COMBOS = {
    "shipped tn": [],
    "lstm": ["--model", "{lstm}"],
    "rigid": ["--model", "{rigid}"],
}
EVALUATE_COMMON = ["--data", "{data}", "--json", "{tmp}/e.json", "--long-seconds", "2"]
EVALUATE_VALUES: dict[str, list[str]] = {
    "--model": ["{tn}"],
    "--data": ["{data2}"],
    "--stride": ["7"],
    "--long-seconds": ["3"],
    "--split": ["0.6"],
    "--check": [],  # the exit status: the shipped net misses bounds on so short a dataset
}
EVALUATE_NOT_RUN = {
    "--help": "argparse",
    "--json": "the metrics written (test_evaluate_cli); what this test compares",
    "--rrd": "the recording written (test_evaluate_cli)",
    "--plots": "the figures written (test_evaluate_cli)",
}
#: The metrics that echo the options (the model's and the data's identity, the settings) rather than measure.
EVALUATE_ECHOED = ("model", "data", "config", "eval_config", "bounds")


def evaluate_run(args: argparse.Namespace, tmp: Path, stdout: str) -> tuple:
    """The metrics written, and the exit status."""
    metrics = json.loads(Path(args.json).read_text())
    return (told(metrics, EVALUATE_ECHOED) + stdout.splitlines()[0],)


# -- tnctl tune-estimator --------------------------------------------------------------------------------------------
TUNE = ["tune-estimator"]
#: The combinations: each estimator with its default items, the UKF's sigma points alone, and the integral loss pooled
#: over the closed-loop episodes' windows.
TUNE_COMBOS = {
    "ukf": [],
    "ekf": ["--estimator", "ekf"],
    "jukf": ["--estimator", "jukf"],
    "ukf sigma alone": ["--learn", "sigma", "--lr", "5"],  # so large a step that some score does not improve
    "integral, pooled, closed-loop kinds": ["--loss", "integral", "--weighting", "pooled", "--kinds", "lqr,lqr_target"],
}
#: Three iterations, scored after each, of a step large enough that some score does not improve (so that `--patience 1`
#: stops early).
TUNE_COMMON = ["--data", "{data}", "--out", "{tmp}/f.json", "--window", "20", "--skip", "5", "--batch", "2", "--val-windows", "2",
               "--iterations", "3", "--eval-every", "1", "--lr", "0.5"]  # fmt: skip
TUNE_VALUES: dict[str, list[str]] = {
    "--data": ["{data2}"],
    "--model": ["{changed}"],
    "--estimator": ["ekf"],
    "--learn": ["r"],
    "--loss": ["both"],
    "--covariance": ["diagonal"],
    "--weighting": ["pooled"],
    "--kinds": ["open_loop,lqr"],
    "--kind-weights": ["lqr=3"],
    "--window": ["25"],
    "--skip": ["3"],
    "--batch": ["3"],
    "--val-windows": ["3"],
    "--iterations": ["2"],
    "--lr": ["0.2"],
    "--eval-every": ["2"],
    "--patience": ["1"],
    "--seed": ["7"],
    "--resume": [],  # no checkpoint to continue here: refused; resuming itself: test_tune_estimator
}
#: The EKF and the jUKF run the UKF's loop (windows, schedule, loss: "ukf" runs those options): their own are what each
#: filter learns and runs on.
TUNE_ONLY = {e: ("--data", "--model", "--estimator", "--learn", "--covariance", "--seed") for e in ("ekf", "jukf")}
TUNE_NOT_RUN = {
    "--help": "argparse",
    "--out": "the estimator-config file written (test_tune_estimator); what this test compares",
    "--checkpoint": "where the resumable state goes (test_tune_estimator: resuming)",
    "--threads": "how many CPU threads torch uses: the speed",
}


def tune_run(args: argparse.Namespace, tmp: Path, stdout: str) -> tuple:
    """The estimator-config file's values, and what its record says of the tuning (not the settings it echoes)."""
    record = json.loads(Path(args.out).read_text())
    values = [np.asarray(v, dtype=float) for _, v in sorted(record["values"].items()) if v is not None]
    echoed = ("model", "dataset", "learned", "loss", "estimator", "values")
    return (*values, told(record, echoed, anywhere=("config",)))


# -- tnctl sweep -----------------------------------------------------------------------------------------------------
SWEEP = ["sweep"]
#: The combinations: LQR episodes over a seed axis, MPC + UKF episodes (the sweep's default) over an init axis, a sample.
SWEEP_COMBOS = {
    "lqr over seeds": ["--grid", "controller=lqr", "--grid", "seed=0,1"],
    "mpc + ukf over init": ["--grid", "init.theta1=0.1,0.12"],
    "lqr, a sample": ["--grid", "controller=lqr", "--grid", "init.theta1=0.08:0.12:8", "--sample", "2"],  # seeds 0 and 7 draw
    # the same 2 of 3 to 7 settings
}
SWEEP_COMMON = ["--out", "{tmp}/s.csv", "--grid", "duration=0.2", "--workers", "1"]
SWEEP_VALUES: dict[str, list[str]] = {
    "--grid": ["torque_noise=0.3"],  # one more axis
    "--sample": ["1"],
    "--seed": ["7"],
    "--estimator-config": ["{tuned}"],
}
SWEEP_NOT_RUN = {"--help": "argparse", "--out": "the table written (test_sweep); what this test compares", **PARALLEL}


def table_rows(path: Path, metrics: list[str]) -> list[tuple]:
    """A table's metric cells, a row each, in sorted order (the order episodes finish in is no result)."""
    from tnctl.experiments.sweep import read_rows

    return sorted(tuple(row[m] for m in metrics) for row in read_rows(path))


def sweep_run(args: argparse.Namespace, tmp: Path, stdout: str) -> tuple:
    """The table's metrics, a row per episode (not the settings they echo)."""
    from tnctl.experiments.sweep_control import METRICS

    with open(args.out) as f:
        header = f.readline().strip().split(",")
    metrics = [c for c in header if c in METRICS or c.startswith("final_error.")]
    return (repr(table_rows(Path(args.out), metrics)),)


# -- tnctl robustness ------------------------------------------------------------------------------------------------
ROBUSTNESS = ["robustness"]
#: The combinations: the LQR and the Tustin-Net MPC with the UKF on one criterion, the LQR on the Model [%] set alone.
ROBUSTNESS_COMBOS = {
    "lqr": ["--controllers", "lqr", "--criteria", "mass2", "--points", "2"],
    "tn-mpc-ukf": ["--controllers", "tn-mpc-ukf", "--criteria", "mass2", "--points", "2"],
    "lqr, Model [%]": ["--controllers", "lqr", "--criteria", "none", "--model-set", "body/link2/mass", "--model-points", "2"],
}
ROBUSTNESS_COMMON = ["--out", "{tmp}/r", "--duration", "1.1", "--workers", "1"]
#: The Tustin-Net MPC's episodes are slow (a second a run): the options whose handling differs for a learned controller
#: with an estimator (what it predicts with, what its estimator reads, the random draws it reads); the grids' options act
#: on every controller alike (the LQR's combinations run them).
ROBUSTNESS_ONLY = {"tn-mpc-ukf": ("--controllers", "--duration", "--target", "--seed", "--seeds", "--model", "--estimator-config",
                                  "--mechanism")}  # fmt: skip
ROBUSTNESS_VALUES: dict[str, list[str]] = {
    "--controllers": ["lqr"],
    "--criteria": ["damping1"],
    "--model-set": ["joint/shoulder/damping", "--model-points", "2"],  # 2 points, not 21 (alone, --model-points is refused)
    "--model-spread": ["10"],
    "--model-points": ["3"],
    "--extra": [],
    "--points": ["3"],
    "--seeds": ["2"],
    "--duration": ["1.2"],
    "--target": ["theta1=0.05,theta2=0"],
    "--seed": ["7"],  # the seed draws the measurement noise (on by default)
    "--model": ["{changed}"],
    "--estimator-config": ["{tuned}"],
    "--mechanism": ["acrobot"],
}
ROBUSTNESS_NOT_RUN = {
    "--help": "argparse",
    "--out": "the folder written (test_robustness); what this test compares",
    "--task": "the swing-up: it starts hanging and plans first (test_swingup: a robustness table's swing-up rows)",
    **PARALLEL,
}


def robustness_run(args: argparse.Namespace, tmp: Path, stdout: str) -> tuple:
    """The score (not the settings it echoes) and the table's metrics, a row per episode."""
    from tnctl.experiments.sweep_control import METRICS

    out = Path(args.out)
    score = json.loads((out / "score.json").read_text())
    with open(out / "rows.csv") as f:
        header = f.readline().strip().split(",")
    metrics = [c for c in header if c in METRICS or c.startswith("final_error.")]
    return (told(score, ("config",)) + repr(table_rows(out / "rows.csv", metrics)),)


@pytest.mark.parametrize(
    ("command", "values", "not_run"),
    [
        (EVALUATE, EVALUATE_VALUES, EVALUATE_NOT_RUN),
        (TUNE, TUNE_VALUES, TUNE_NOT_RUN),
        (SWEEP, SWEEP_VALUES, SWEEP_NOT_RUN),
        (ROBUSTNESS, ROBUSTNESS_VALUES, ROBUSTNESS_NOT_RUN),
    ],
    ids=["evaluate", "tune-estimator", "sweep", "robustness"],
)
def test_every_option_is_classified(command, values, not_run):
    check_classified(command, values, not_run)


@pytest.mark.slow
@pytest.mark.parametrize("combo", list(EVALUATE_COMBOS))
def test_every_evaluate_option_changes_the_metrics_or_is_refused(combo, runs):
    check_every_option(runs, EVALUATE, evaluate_run, [*EVALUATE_COMMON, *EVALUATE_COMBOS[combo]], EVALUATE_VALUES)


@pytest.mark.slow
@pytest.mark.parametrize("combo", list(TUNE_COMBOS))
def test_every_tune_estimator_option_changes_the_file_or_is_refused(combo, runs):
    check_every_option(runs, TUNE, tune_run, [*TUNE_COMMON, *TUNE_COMBOS[combo]], TUNE_VALUES, only=TUNE_ONLY.get(combo))


@pytest.mark.slow
@pytest.mark.parametrize("combo", list(SWEEP_COMBOS))
def test_every_sweep_option_changes_the_table_or_is_refused(combo, runs):
    check_every_option(runs, SWEEP, sweep_run, [*SWEEP_COMMON, *SWEEP_COMBOS[combo]], SWEEP_VALUES)


@pytest.mark.slow
@pytest.mark.parametrize("combo", list(ROBUSTNESS_COMBOS))
def test_every_robustness_option_changes_the_score_or_is_refused(combo, runs):
    with mock.patch("tnctl.cli.robustness.plot"), mock.patch("tnctl.cli.robustness.plot_model"):
        argv = [*ROBUSTNESS_COMMON, *ROBUSTNESS_COMBOS[combo]]
        check_every_option(runs, ROBUSTNESS, robustness_run, argv, ROBUSTNESS_VALUES, only=ROBUSTNESS_ONLY.get(combo))


# -- tnctl params ----------------------------------------------------------------------------------------------------
#: Each subcommand on the double pendulum and on the cart (a slide joint); `export` also writes the merged file.
PARAMS_COMBOS = {"double pendulum": [], "cart": ["--mechanism", "cart_double_pendulum"]}
PARAMS_PLANT: dict[str, list[str]] = {"--mechanism": ["acrobot"], "--params": ["changed"], "--set": ["joint/shoulder/damping=0.3"]}
PARAMS_VALUES: dict[str, dict[str, list[str]]] = {
    "show": {**PARAMS_PLANT, "--json": []},  # what it prints: a table or JSON
    "export": dict(PARAMS_PLANT),
    "check": {**PARAMS_PLANT, "--samples": ["20"], "--seed": ["7"]},  # the seed draws the states: another worst error
}
PARAMS_COMMON = {"show": [], "export": ["--out", "{tmp}/p.xml"], "check": ["--samples", "10"]}
PARAMS_NOT_RUN = {
    "show": {"--help": "argparse"},
    "export": {"--help": "argparse", "--out": "the file written (test_mechanisms); what this test compares"},
    "check": {"--help": "argparse"},
}


def params_run(args: argparse.Namespace, tmp: Path, stdout: str) -> tuple:
    """What `show` and `check` print; the file `export` writes (it prints only where)."""
    return (Path(args.out).read_bytes() if args.action == "export" else stdout,)


# -- tnctl plant serve -----------------------------------------------------------------------------------------------
SERVE = ["plant", "serve"]
#: The server's configuration: the plant it serves (noises, delay, switches), the start, the seed, its socket settings and
#: how many sessions it serves. A served session is not run here (it runs at wall-clock pace or in lockstep with a client:
#: test_remote runs them); what a server does with its configuration is test_remote's.
SERVE_COMBOS = {"double pendulum": [], "acrobot": ["--mechanism", "acrobot"]}
SERVE_COMMON = ["--port", "0"]
SERVE_VALUES: dict[str, list[str]] = {
    "--on-timeout": ["hold"],
    "--timeout-ms": ["5"],
    "--lockstep": [],
    "--no-true-state": [],
    "--max-missed": ["3"],
    "--max-duration": ["10"],
    "--sessions": ["2"],
    "--mechanism": ["acrobot"],
    "--params": ["changed"],
    "--set": ["body/link2/mass=0.3"],
    "--meas-noise": ["0.01"],
    "--torque-noise": ["0.5"],
    "--delay": ["0.002"],
    "--init": ["theta1=0.12,theta2=-0.1"],
    "--seed": ["7"],
    "--switch-at": ["0.05", "--switch-params", "changed"],  # alone, each switch option is refused
    "--switch-params": ["changed", "--switch-at", "0.05"],
    "--switch-set": ["body/link2/mass=0.4", "--switch-at", "0.05"],
}
SERVE_NOT_RUN = {
    "--help": "argparse",
    "--port": "where it listens (test_remote: an address in use is refused)",
    "--host": "where it listens (test_remote)",
    "--json": "the sessions' summaries written after each (test_remote)",
    "--out": "the last episode's arrays written after each session (test_remote)",
}


class Served:
    """`PlantServer` as `tnctl plant serve` builds it (the real one, on a free port: its checks), and what it was given;
    `serve` serves nothing."""

    given: tuple = ()

    def __init__(self, server: object) -> None:
        self.server = server

    @classmethod
    def from_spec(cls, spec: object, x0: np.ndarray, config: object, seed: int = 0) -> Served:
        from tnctl.sim.plant_server import PlantServer

        Served.given = (np.asarray(x0), repr((spec, config, seed)))
        return cls(PlantServer.from_spec(spec, x0, config, seed))

    @property
    def url(self) -> str:
        return self.server.url  # type: ignore[attr-defined]

    def serve(self, sessions: int, on_session: Callable) -> list:
        Served.given = (*Served.given[:-1], f"{Served.given[-1]} sessions={sessions}")
        return []

    def stop(self) -> bool:
        return True

    def close(self) -> None:
        self.server.close()  # type: ignore[attr-defined]


def serve_run(args: argparse.Namespace, tmp: Path, stdout: str) -> tuple:
    """The server's configuration as `tnctl plant serve` gives it."""
    return Served.given


# -- tnctl experiment ------------------------------------------------------------------------------------------------
EXPERIMENT = ["experiment"]
#: Each experiment (paper, demo). Its runs take minutes even `--quick` (test_adaptive runs both): what is compared here is
#: what the command hands them, the experiments' settings (`tnctl.experiments.paper.experiments`, `demo_experiments`).
EXPERIMENT_COMBOS = {"paper": ["paper"], "demo": ["demo"]}
EXPERIMENT_COMMON = ["--out", "{tmp}/x"]
EXPERIMENT_VALUES: dict[str, list[str]] = {"--quick": [], "--seed": ["7"]}
EXPERIMENT_NOT_RUN = {
    "--help": "argparse",
    "--out": "the folder written (test_adaptive)",
    "--force": "replacing an output folder (test_promises)",
    "--verbose": "each command and its output on stderr",
    **LIVE,
}


def experiment_run(args: argparse.Namespace, tmp: Path, stdout: str) -> tuple:
    return (repr(Planned.given),)


class Planned:
    """`run_paper` and `run_demo`, recording the experiments they would run instead of running them."""

    given: object = None

    @staticmethod
    def paper(out: object, quick: bool = False, seed: int = 0, **_: object) -> dict:
        from tnctl.experiments.paper import experiments

        Planned.given = experiments(quick, seed)
        return {}

    @staticmethod
    def demo(out: object, seed: int = 0, duration: float = 10.0, **_: object) -> tuple[dict, str]:
        from tnctl.experiments.paper import demo_experiments

        Planned.given = demo_experiments(seed, duration)
        return {}, ""


@pytest.mark.parametrize("action", list(PARAMS_VALUES))
def test_every_option_is_classified_params(action):
    check_classified(["params", action], PARAMS_VALUES[action], PARAMS_NOT_RUN[action])


@pytest.mark.parametrize(
    ("command", "values", "not_run"),
    [(SERVE, SERVE_VALUES, SERVE_NOT_RUN), (EXPERIMENT, EXPERIMENT_VALUES, EXPERIMENT_NOT_RUN)],
    ids=["plant serve", "experiment"],
)
def test_every_option_is_classified_serve_experiment(command, values, not_run):
    check_classified(command, values, not_run)


@pytest.mark.slow
@pytest.mark.parametrize("combo", list(PARAMS_COMBOS))
@pytest.mark.parametrize("action", list(PARAMS_VALUES))
def test_every_params_option_changes_what_it_gives_or_is_refused(action, combo, runs):
    argv = [*PARAMS_COMMON[action], *PARAMS_COMBOS[combo]]
    check_every_option(runs, ["params", action], params_run, argv, PARAMS_VALUES[action])


@pytest.mark.slow
@pytest.mark.parametrize("combo", list(SERVE_COMBOS))
def test_every_plant_serve_option_changes_the_server_or_is_refused(combo, runs):
    with mock.patch("tnctl.cli.plant.PlantServer", Served):
        check_every_option(runs, SERVE, serve_run, [*SERVE_COMMON, *SERVE_COMBOS[combo]], SERVE_VALUES)


@pytest.mark.slow
@pytest.mark.parametrize("combo", list(EXPERIMENT_COMBOS))
def test_every_experiment_option_changes_its_experiments_or_is_refused(combo, runs):
    paper = mock.patch("tnctl.experiments.paper.run_paper", Planned.paper)
    with paper, mock.patch("tnctl.experiments.paper.run_demo", Planned.demo), mock.patch("tnctl.experiments.paper.claims", list):
        check_every_option(runs, EXPERIMENT, experiment_run, [*EXPERIMENT_COMBOS[combo], *EXPERIMENT_COMMON], EXPERIMENT_VALUES)


#: Values where the option would do nothing, refused naming it: the edges of the matrices' values, and their refusals
#: again (the matrices are slow; these are not).
EDGES = [
    (TRAIN, train_run, ["--data", "{data}", "--out", "{tmp}/m", *TINY, "--preset", "quick"], "--preset"),  # --stages is all it sets
    (TRAIN, train_run, ["--data", "{data}", "--out", "{tmp}/m", *TINY, "--stages", "3:3", "--fit-grad"], "--fit-grad"),  # bootstrap
    (TRAIN, train_run, ["--data", "{data}", "--out", "{tmp}/m", *TINY, "--init", "smooth", "--stages", "3:3", "--smooth-every", "2"],
     "--smooth-every"),
    (TRAIN, train_run, ["--data", "{lqr_data}", "--out", "{tmp}/m", *TINY, "--kind-weights", "3,1,1"], "--kind-weights"),
    (TRAIN, train_run, ["--data", "{data}", "--out", "{tmp}/m", *TRAIN_COMBOS["esn"], "--resume"], "--resume"),  # the ESN has no checkpoint
    (TRAIN, train_run, ["--data", "{data}", "--out", "{tmp}/m", "--structure", "rigid", "--max-minutes", "0"], "--max-minutes"),
    (TRAIN, train_run, ["--data", "{data}", "--out", "{tmp}/m", "--structure", "rigid", "--seed", "3"], "--seed"),
    (TUNE, tune_run, [*TUNE_COMMON, "--kinds", "lqr", "--kind-weights", "open_loop=3"], "--kind-weights"),
    (TUNE, tune_run, [*TUNE_COMMON, "--data", "{lqr_data}", "--kind-weights", "open_loop=3"], "--kind-weights"),
    (TUNE, tune_run, [*TUNE_COMMON, "--learn", "sigma,p0", "--estimator", "ekf"], "--estimator"),
    (TUNE, tune_run, [*TUNE_COMMON, "--learn", "sigma", "--covariance", "diagonal"], "--covariance"),
    (SWEEP, sweep_run, [*SWEEP_COMMON, "--grid", "controller=lqr", "--grid", "init.theta1=0.1,0.12", "--sample", "2"], "--sample"),
    (SWEEP, sweep_run, [*SWEEP_COMMON, "--grid", "controller=lqr", "--seed", "3"], "--seed"),  # the LQR reads the true state
    (SWEEP, sweep_run, [*SWEEP_COMMON, "--grid", "controller=mpc-analytic", "--estimator-config", "{tuned}"], "--estimator-config"),
    (ROBUSTNESS, robustness_run, [*ROBUSTNESS_COMMON, *ROBUSTNESS_COMBOS["lqr"][:2], "--criteria", "mass2,mass2_wide", "--extra"],
     "--extra"),
    (ROBUSTNESS, robustness_run, [*ROBUSTNESS_COMMON, *ROBUSTNESS_COMBOS["lqr"], "--model-spread", "10"], "--model-spread"),
    (ROBUSTNESS, robustness_run, [*ROBUSTNESS_COMMON, *ROBUSTNESS_COMBOS["lqr"], "--model", "{changed}"], "--model"),
    (ROBUSTNESS, robustness_run, [*ROBUSTNESS_COMMON, *ROBUSTNESS_COMBOS["lqr, Model [%]"], "--points", "3"], "--points"),
    (ROBUSTNESS, robustness_run, [*ROBUSTNESS_COMMON, *ROBUSTNESS_COMBOS["lqr"], "--seeds", "2"], "--seeds"),
]  # fmt: skip


@pytest.mark.parametrize(("command", "run", "argv", "option"), EDGES, ids=[f"{c[0]} {o} {i}" for i, (c, _, _, o) in enumerate(EDGES)])
def test_a_value_that_would_do_nothing_is_refused(command, run, argv, option, runs):
    refused(runs, command, run, argv, option)


def test_fit_grad_reaches_the_training(runs):
    """`--fit-grad` was parsed and never given to `TrainConfig`: the model it trains is another one, the option recorded."""
    argv = ["--data", "{data}", "--out", "{tmp}/m", *TINY]
    assert not same(runs.fingerprint(TRAIN, train_run, [*argv, "--fit-grad"]), runs.fingerprint(TRAIN, train_run, argv))
    full, _ = runs.argv([*TRAIN, *argv, "--fit-grad"])
    from tnctl.cli.train import train_config

    assert train_config(build_parser("train").parse_args(full)).fit_grad
