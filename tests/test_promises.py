"""What tnctl promises a careless user, class by class: a blown-up simulation is reported as diverged,
nothing is replaced without `--force`, sizes that cannot fit are refused up front, a write failure at
any time is one line and leaves the old file, option values may start with a minus, errors name the
option typed, results follow the umask, long work reports progress in logs too, Ctrl-C ends a sweep at
once, SIGTERM ends a run as Ctrl-C does, and the smaller promises (wording, extensions, integer axes, return shapes)."""

import json
import os
import re
import resource
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch
from conftest import one_line_error, run_cli

from tnctl.cli.commands import COMMANDS
from tnctl.experiments.control_settings import ControlSettings
from tnctl.learning.training import TrainConfig
from tnctl.learning.tune_estimator import TuneConfig
from tnctl.models.baselines import LSTMConfig
from tnctl.models.checkpoint import DEFAULT_MODEL_DIR, load_model
from tnctl.models.tustin import TustinConfig
from tnctl.sim.dynamics import MujocoDynamics
from tnctl.sim.episode import run_episode
from tnctl.sim.errors import ConfigError
from tnctl.sim.model import PlantSpec, build
from tnctl.sim.overrides import ASSETS
from tnctl.sim.plant import DIVERGED, Plant, PlantConfig
from tnctl.sim.plant_server import ServerConfig

#: A spring no 1 ms RK4 step can integrate: MuJoCo's state blows up in the first physics steps.
STIFF = "joint/shoulder/stiffness=1e12"
TNCTL = [sys.executable, "-m", "tnctl"]


# -- a blown-up simulation is a divergence, never data ------------------------------------------------
class Push:
    """A constant torque (the controller of the divergence tests)."""

    def __init__(self, u):
        self.u = np.asarray(u, dtype=float)

    def reset(self):
        pass

    def __call__(self, t, y, x):
        return self.u


def test_mujoco_blow_up_ends_the_episode_as_diverged_without_the_reset_state():
    # MuJoCo resets a blown-up simulation to the default state and goes on; that state is no data.
    plant = Plant.from_spec(PlantSpec(sets=("joint/elbow/stiffness=2e5",)), PlantConfig(meas_noise_std=0.0))
    ep = run_episode(plant, Push([0.0, 0.0]), np.array([0.1, -0.1, 0.0, 0.0]), 2.0)
    assert ep.status == DIVERGED and any("MuJoCo" in e for _, e in ep.events), ep.events
    assert len(ep.time) < 200 and np.all(np.isfinite(ep.true_state))
    assert not np.allclose(ep.true_state[-1], 0.0)  # the reset state (all zeros) is not the last row
    assert len(ep.torque) == len(ep.time) - 1 == len(ep.measurement) - 1


def test_simulate_reports_a_blow_up_as_diverged_with_exit_1(tmp_path, capsys):
    js, npz = tmp_path / "s.json", tmp_path / "s.npz"
    code, out, _ = run_cli(["simulate", "--set", STIFF, "--controller", "zero", "--json", js, "--out", npz], capsys)
    summary = json.loads(js.read_text())
    assert code == 1 and out.startswith("diverged") and summary["status"] == "diverged"
    assert any("MuJoCo" in e["event"] for e in summary["events"])
    assert not np.any(np.all(np.load(npz)["true_state"] == 0.0, axis=1))  # no reset state in the arrays


@pytest.mark.parametrize(
    ("init", "needle"), [("theta1=1e308", "theta1=1e+308"), ("omega1=1e6", "omega1=1e+06"), ("omega2=-150", "omega2=-150")]
)
def test_absurd_initial_states_are_refused_up_front(tmp_path, capsys, init, needle):
    for command in ("simulate", "control", "estimate"):
        code, _, err = run_cli([command, "--init", init, "--json", tmp_path / "x.json"], capsys)
        one_line_error(code, err, "--init", needle)
        assert not (tmp_path / "x.json").exists()


def test_batched_mujoco_steps_return_nan_for_a_blown_up_row_only():
    dyn = MujocoDynamics(build())
    x = torch.tensor([[0.1, -0.1, 0.0, 0.0], [0.0, 0.0, 1e6, 0.0], [0.2, 0.1, 1.0, -1.0]], dtype=torch.float64)
    out = dyn.step(x, torch.zeros(3, 2, dtype=torch.float64))
    assert torch.isnan(out[1]).all() and torch.isfinite(out[[0, 2]]).all()
    alone = dyn.step(x[[0, 2]], torch.zeros(2, 2, dtype=torch.float64))  # the other rows are what they are alone
    assert torch.equal(out[[0, 2]], alone)


def test_the_dm_env_environment_raises_on_a_blow_up_instead_of_stepping_on():
    from dm_control.rl.control import PhysicsError

    from tnctl.sim.env import make_env

    env = make_env(PlantSpec(sets=(STIFF,)), x0=np.array([0.1, -0.1, 0.0, 0.0]), duration=1.0)
    env.reset()
    with pytest.raises(PhysicsError, match="BADQ"):
        env.step(np.zeros(2))


def test_collect_refuses_a_plant_that_blows_up_and_writes_nothing(tmp_path, capsys):
    argv = ["collect", "--out", tmp_path / "d", "--open-loop", 2, "--lqr", 0, "--lqr-target", 0, "--duration", 1, "--split", 0.5]
    code, _, err = run_cli([*argv, "--set", STIFF], capsys)
    one_line_error(code, err, "blew up in MuJoCo")
    assert not (tmp_path / "d").exists()


def test_a_sweep_row_of_a_blown_up_plant_is_diverged_not_a_success(tmp_path, capsys):
    out = tmp_path / "s.csv"
    grid = ["--grid", "controller=lqr", "--grid", "duration=1.5", "--grid", f"plant:{STIFF.split('=')[0]}=0,1e12"]
    code, _, err = run_cli(["sweep", "--out", out, *grid, "--workers", 1], capsys)
    assert code == 0, err
    rows = {float(r["plant:joint/shoulder/stiffness"]): r for r in __import__("csv").DictReader(out.open())}
    assert rows[0.0]["status"] == "ok" and rows[0.0]["success"] == "True"
    assert rows[1e12]["status"] == "diverged" and rows[1e12]["success"] == "False"


# -- nothing is replaced without --force -------------------------------------------------------------
@pytest.mark.slow
def test_train_and_collect_never_replace_an_existing_folder_without_force(tiny_dataset, tmp_path, capsys):
    _, data = tiny_dataset
    train = ["train", "--data", data, "--stages", "3:4", "--batch", 8, "--hidden", 4, "--val-window", 10, "--eval-every", 2]
    assert run_cli([*train, "--out", tmp_path / "m"], capsys)[0] == 0
    before = (tmp_path / "m" / "weights.safetensors").read_bytes()
    code, _, err = run_cli([*train, "--out", tmp_path / "m", "--seed", 1], capsys)
    one_line_error(code, err, "already exists", "--force")
    assert (tmp_path / "m" / "weights.safetensors").read_bytes() == before
    assert run_cli([*train, "--out", tmp_path / "m", "--seed", 1, "--force"], capsys)[0] == 0
    assert (tmp_path / "m" / "weights.safetensors").read_bytes() != before
    collect = ["collect", "--out", tmp_path / "d", "--open-loop", 1, "--lqr", 0, "--lqr-target", 0, "--duration", 1, "--split", 0.5]
    assert run_cli(collect, capsys)[0] == 0
    meta = (tmp_path / "d" / "meta.json").read_text()
    one_line_error(*run_cli([*collect, "--seed", 3], capsys)[::2], "already exists", "--force")
    assert (tmp_path / "d" / "meta.json").read_text() == meta


def test_the_shipped_model_is_named_when_a_train_would_replace_it(tiny_dataset, capsys):
    _, data = tiny_dataset
    before = (DEFAULT_MODEL_DIR / "weights.safetensors").read_bytes()
    code, _, err = run_cli(["train", "--data", data, "--out", DEFAULT_MODEL_DIR, "--stages", "3:2", "--hidden", 4], capsys)
    one_line_error(code, err, "shipped with tnctl", "--force")
    assert (DEFAULT_MODEL_DIR / "weights.safetensors").read_bytes() == before


def test_an_experiment_folder_with_results_is_not_overwritten_without_force(tmp_path, capsys):
    out = tmp_path / "demo"
    out.mkdir()
    (out / "metrics.json").write_text("{}")
    code, _, err = run_cli(["experiment", "demo", "--quick", "--out", out], capsys)
    one_line_error(code, err, "--force")
    assert (out / "metrics.json").read_text() == "{}"


# -- sizes that cannot fit are refused up front ---------------------------------------------------------
@pytest.mark.parametrize(
    ("argv", "needle"),
    [
        (["simulate", "--duration", "1e9"], "--duration 1e+09 needs"),
        (["control", "--duration", "1e12"], "--duration 1e+12 needs"),
        (["estimate", "--duration", "1e10"], "--duration 1e+10 needs"),
        (["evaluate", "--data", "nowhere", "--json", "x.json", "--long-seconds", "1e12"], "--long-seconds 1e+12 needs"),
        (["collect", "--out", "d", "--open-loop", "1000000000"], "episode steps"),
        (["sweep", "--out", "s.csv", "--grid", "seed=0:100:1000000000"], "at most 1000000 episodes"),
        (["sweep", "--out", "s.csv", "--grid", "seed=0:999:1000", "--grid", "meas_noise=0:1:1000", "--grid", "delay=0:1:10"], "1e+07"),
        (["robustness", "--out", "r", "--points", "100000000"], "a sweep holds at most"),
        (["train", "--data", "nowhere", "--out", "m", "--batch", "1000000000000"], "--batch 1000000000000"),
        (["simulate", "--delay", "1e9"], "--delay 1e+09 s needs 1e+12 delayed physics steps"),
        (["control", "--delay", "1e9"], "--delay 1e+09 s needs"),
        (["estimate", "--delay", "1e9"], "--delay 1e+09 s needs"),
        (["plant", "serve", "--port", "0", "--delay", "1e9"], "--delay 1e+09 s needs"),
        (["plant", "serve", "--port", "0", "--max-duration", "1e12"], "--max-duration 1e+12 needs"),
        (["sweep", "--out", "s.csv", "--grid", "delay=1e9"], "axis delay 1e+09 s needs"),
        (["sweep", "--out", "s.csv", "--grid", "duration=1e12"], "axis duration 1e+12 needs"),
        (["sweep", "--out", "s.csv", "--grid", "seed=1", "--workers", "1000000000000"], "--workers 1000000000000 needs"),
        (["robustness", "--out", "r", "--duration", "1e12"], "--duration 1e+12 needs"),
        (["robustness", "--out", "r", "--workers", "1000000000000"], "--workers 1000000000000 needs"),
        (["train", "--data", "nowhere", "--out", "m", "--hidden", "100000000"], "--hidden 100000000 (tn) needs"),
        (["train", "--data", "nowhere", "--out", "m", "--arch", "esn", "--hidden", "1000000"], "--hidden 1000000 (esn) needs"),
        (["train", "--data", "nowhere", "--out", "m", "--val-window", "1000000000000"], "--val-window 1000000000000 in"),
        (["train", "--data", "nowhere", "--out", "m", "--stages", "3:1000000000000"], "--stages (1000000000000 iterations"),
        (["tune-estimator", "--data", "nowhere", "--out", "t.json", "--batch", "100000000"], "--batch 100000000 windows of --window"),
        (["tune-estimator", "--data", "nowhere", "--out", "t.json", "--val-windows", "100000000"], "--val-windows 100000000 of"),
    ],
)
def test_sizes_that_cannot_fit_are_refused_with_the_limit(tmp_path, capsys, monkeypatch, argv, needle):
    monkeypatch.chdir(tmp_path)
    code, _, err = run_cli(argv, capsys)
    one_line_error(code, err, needle)
    assert not list(tmp_path.iterdir())


def _numeric_options():
    """(command words, option, its type) for every option of every command whose value argparse reads as a number."""
    from tnctl.cli import build_parser

    def walk(parser, words):
        for action in parser._actions:
            if action.__class__.__name__ == "_SubParsersAction":
                for name, sub in action.choices.items():
                    yield from walk(sub, (*words, name))
            elif action.option_strings and action.type in (int, float):
                yield words, action.option_strings[-1], action.type

    yield from walk(build_parser(None), ())


#: A huge value of each kind: argparse's int and float, and what a list option (weights, a grid) is given.
HUGE = {int: "1000000000000", float: "1e12"}
#: Numbers given inside a value (lists, schedules, grid axes): sizes among them too (`--stages W:N`, `--grid delay=`).
HUGE_IN_LISTS = [
    ("train", "--stages", "1000000000000:2"),
    ("train", "--stages", "3:1000000000000"),
    ("train", "--kind-weights", "1e12,1,1"),
    ("control", "--q", "1e12,1e12,1e12,1e12"),
    ("control", "--r", "1e12,1e12"),
    ("control", "--du-max", "1e12"),
    ("collect", "--hold", "1e12,1e12"),
    ("collect", "--release", "1e12,1e12"),
    ("tune-estimator", "--kind-weights", "open_loop=1000000000000"),
]


def _quick_runs(data, fresh):
    """Per command, a run of a few seconds at most: each huge value is tried on top of it (`fresh()`: a new output path)."""
    train = ["--stages", "3:2", "--hidden", 4, "--val-window", 10, "--eval-every", 2]
    tune = ["--window", 20, "--skip", 5, "--batch", 2, "--val-windows", 2, "--iterations", 2, "--eval-every", 1]
    episodes = ["--open-loop", 1, "--lqr", 1, "--lqr-target", 1, "--duration", 1, "--split", 0.5]
    robust = ["--controllers", "lqr", "--criteria", "delay", "--points", 2, "--duration", 1.5, "--workers", 1]
    return {
        ("params", "check"): lambda: ["params", "check", "--samples", "10"],
        ("simulate",): lambda: ["simulate", "--duration", "0.2"],
        ("control",): lambda: ["control", "--estimator", "jukf", "--duration", "0.3"],
        ("estimate",): lambda: ["estimate", "--estimators", "ukf,jukf", "--duration", "0.6"],
        ("collect",): lambda: ["collect", "--out", fresh(), *episodes],
        ("train",): lambda: ["train", "--data", data, "--out", fresh(), *train],
        ("evaluate",): lambda: ["evaluate", "--data", data, "--json", fresh(".json"), "--split", 0.1, "--long-seconds", 1],
        ("tune-estimator",): lambda: ["tune-estimator", "--data", data, "--out", fresh(".json"), *tune],
        ("sweep",): lambda: ["sweep", "--out", fresh(".csv"), "--grid", "controller=lqr", "--grid", "duration=1.5", "--workers", 1],
        ("robustness",): lambda: ["robustness", "--out", fresh(), *robust],
        ("plant", "serve"): lambda: ["plant", "serve", "--port", 0],
        ("experiment",): lambda: ["experiment", "demo", "--quick", "--out", fresh()],
    }


def _huge_value_runs(data, tmp_path):
    """{command words: [argv, ...]}: each numeric option (and number in a list or grid) huge, on a quick run."""
    counter = iter(range(10**6))
    fresh = lambda suffix="": str(tmp_path / f"out{next(counter)}{suffix}")  # noqa: E731
    quick = _quick_runs(data, fresh)
    runs: dict[tuple[str, ...], list[list[str]]] = {}
    for words, option, kind in _numeric_options():
        runs.setdefault(words, []).append([*map(str, quick[words]()), option, HUGE[kind]])
    for command, option, value in HUGE_IN_LISTS:
        runs[(command,)].append([*map(str, quick[(command,)]()), option, value])
    from tnctl.experiments.sweep import FIELDS

    axes = [f"{a}={HUGE[t]}" for a, t in FIELDS.items() if t in (int, float)]
    axes += [f"{a}={HUGE[float]}" for a in ("init.theta1", "init.elbow.vel", "target.shoulder")]  # the state axes are floats
    axes += ["set:body/link2/mass=1e12", "plant:joint/shoulder/damping=1e12", "set:option/timestep=1e12"]
    for axis in axes:
        argv = [*map(str, quick[("sweep",)]()), "--grid", axis]
        if axis.startswith("duration="):
            del argv[argv.index("duration=1.5") - 1 : argv.index("duration=1.5") + 1]
        runs[("sweep",)].append(argv)
    return runs


#: The address space each batch of commands may map (`ulimit -v`): the interpreter with torch, MuJoCo and rerun
#: loaded maps about 2.4 GiB, a run a little more; an allocation of what a huge size asks for fails instead of
#: taking the machine's memory.
ADDRESS_SPACE = 5 << 30


def _limited_address_space() -> None:
    resource.setrlimit(resource.RLIMIT_AS, (ADDRESS_SPACE, ADDRESS_SPACE))


def _run_batch(argvs: list[list[str]], cwd) -> list[dict]:
    """`tests/cli_batch.py` on `argvs` in one subprocess under `ADDRESS_SPACE`: one result per command."""
    jobs = json.dumps([{"argv": argv, "cwd": str(cwd)} for argv in argvs])
    script = Path(__file__).with_name("cli_batch.py")
    r = subprocess.run(
        [sys.executable, str(script), "--timeout", "300"], input=jobs, capture_output=True, text=True, preexec_fn=_limited_address_space,
        env={**os.environ, "PYTHONDONTWRITEBYTECODE": "1"}, timeout=3600,
    )  # fmt: skip
    results = [json.loads(line) for line in r.stdout.splitlines()]
    assert r.returncode == 0 and len(results) == len(argvs), (r.returncode, r.stderr[-3000:])
    return results


@pytest.mark.slow
def test_every_numeric_option_takes_a_huge_value_as_one_line_or_a_run(tiny_dataset, tmp_path):
    """Every numeric option of every command (the parser's, so a new option is covered), each number a list or a
    grid axis takes, huge: refused in one line (exit 2) or a normal run (exit 0 or 1), never a traceback, an
    allocation the address-space limit stops, or a run that goes on and on. The runs share one subprocess (its
    imports take seconds: a second one beside it cost more CPU than the suite's other worker could spare)."""
    _, data = tiny_dataset
    runs = _huge_value_runs(data, tmp_path)
    assert len(runs) == len(COMMANDS) and sum(map(len, runs.values())) > 120  # params: its check; plant: its serve
    results = _run_batch([argv for command in runs.values() for argv in command], tmp_path)
    bad = []
    for r in results:
        lines = [ln for ln in r["err"].splitlines() if ln.strip()]
        what = " ".join(r["argv"][-2:])
        if r["traceback"] or "Traceback" in r["err"] or r["code"] not in (0, 1, 2):
            bad.append(f"{what}: {r['code']} {(r['traceback'] or r['err']).strip().splitlines()[-1:]}")
        elif r["code"] == 2 and not (len(lines) == 1 and lines[0].startswith("tnctl: error:")):
            bad.append(f"{what}: refused in {len(lines)} lines: {lines[:3]}")
        elif r["code"] != 2 and any("error" in ln.lower() or "warning" in ln.lower() for ln in lines):
            bad.append(f"{what}: ran, but said {lines[:3]}")
    assert not bad, "\n".join(bad)


@pytest.mark.parametrize(
    ("make", "field"),
    [
        (lambda: Plant(build(), PlantConfig(delay=1e9)), "PlantConfig.delay 1e+09 s needs"),
        (lambda: TrainConfig(hidden=10**8), "TrainConfig.hidden 100000000"),
        (lambda: TuneConfig(batch=10**8), "TuneConfig.batch 100000000"),
        (lambda: TustinConfig(hidden=10**8), "TustinConfig.hidden 100000000"),
        (lambda: LSTMConfig(hidden=10**8), "LSTMConfig.hidden 100000000"),
        (lambda: ControlSettings(duration=1e12), "ControlSettings.duration"),
        (lambda: ServerConfig(max_duration=1e12), "ServerConfig.max_duration 1e+12"),
    ],
)
def test_configs_refuse_sizes_that_cannot_fit_naming_their_field(make, field):
    with pytest.raises(ConfigError, match=re.escape(field)) as err:
        make()
    assert "this machine holds at most" in str(err.value)


def test_the_memory_budget_heeds_the_address_space_limit():
    code = (
        "import resource; resource.setrlimit(resource.RLIMIT_AS, (1 << 30, 1 << 30)); "
        "from tnctl.sim.limits import memory_budget; print(memory_budget())"
    )
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert r.returncode == 0 and 0 < int(r.stdout) < 1 << 29, (r.stdout, r.stderr)  # half of what 1 GiB leaves


@pytest.mark.parametrize(
    "command", [["train", "--data", "nowhere", "--out", "m"], ["tune-estimator", "--data", "nowhere", "--out", "t.json"]]
)
def test_thread_counts_beyond_the_machine_are_refused(tmp_path, capsys, monkeypatch, command):
    monkeypatch.chdir(tmp_path)
    one_line_error(*run_cli([*command, "--threads", "1000000000000"], capsys)[::2], "--threads must be from 1 to")
    assert not list(tmp_path.iterdir())


# -- a write failure at any time is one line, and the old file stays ------------------------------------
def _limited(max_bytes: int) -> None:
    # A real write failure, for any user (root ignores permissions): files may not grow past `max_bytes`.
    signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
    resource.setrlimit(resource.RLIMIT_FSIZE, (max_bytes, max_bytes))


@pytest.mark.slow
@pytest.mark.parametrize("first", ["--out", "--rrd"])
def test_a_write_failure_mid_run_is_one_line_and_keeps_the_old_files(tmp_path, first):
    npz, js, rrd = tmp_path / "s.npz", tmp_path / "s.json", tmp_path / "s.rrd"
    for path in (npz, js, rrd):
        path.write_text(f"old {path.name}")
    outputs = ["--out", npz, "--json", js] if first == "--out" else ["--rrd", rrd, "--json", js]
    env = {**os.environ, "PYTHONDONTWRITEBYTECODE": "1"}
    r = subprocess.run(
        [*TNCTL, "simulate", *outputs], preexec_fn=lambda: _limited(4096), capture_output=True, text=True, env=env, timeout=120
    )
    line = one_line_error(r.returncode, r.stderr, str(npz if first == "--out" else rrd), "cannot write")
    assert "too large" in line.lower()
    for path in (npz, js, rrd):
        assert path.read_text() == f"old {path.name}"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["s.json", "s.npz", "s.rrd"]  # no temp file left beside them


# -- option values may start with a minus ---------------------------------------------------------------
def _value_options():
    """(command words, option string, its parser) for every option of every command that takes one value."""
    from tnctl.cli import build_parser

    def walk(parser, words):
        for action in parser._actions:
            if action.__class__.__name__ == "_SubParsersAction":
                for name, sub in action.choices.items():
                    yield from walk(sub, [*words, name])
            elif action.option_strings and action.nargs is None and action.const is None and action.dest not in ("help",):
                yield words, action.option_strings[-1], parser

    yield from walk(build_parser(None), [])


def test_every_value_option_accepts_a_leading_minus(capsys):
    from tnctl.cli import build_parser

    parser = build_parser(None)
    checked = 0
    for words, option, sub in _value_options():
        required = [a for a in sub._actions if a.required and a.option_strings and a.option_strings[-1] != option]
        positional = [a for a in sub._actions if not a.option_strings and a.nargs is None]
        action = next(a for a in sub._actions if option in a.option_strings)
        value = "-1" if action.type in (int, float) else "-1,2"  # a number, or a list of them
        filled = [x for a in required for x in (a.option_strings[-1], "1" if a.type in (int, float) else "x")]
        argv = [*words, *(["paper"] if positional else []), *filled, option, value]
        try:
            args = parser.parse_args(argv)
        except SystemExit:
            pytest.fail(f"tnctl {' '.join(argv)}: {capsys.readouterr().err.strip().splitlines()[-1]}")
        expected = action.type(value) if action.type in (int, float) else value
        assert getattr(args, action.dest) in (expected, [expected]), (argv, getattr(args, action.dest))
        checked += 1
    assert checked > 80  # every command's options were seen


@pytest.mark.parametrize("value", ["-1e-3", "-.5", "-inf", "-3"])
def test_negative_numbers_of_any_form_parse(value):
    from tnctl.cli import build_parser

    assert build_parser("simulate").parse_args(["simulate", "--meas-noise", value]).meas_noise == float(value)


# -- errors name the option the user typed ----------------------------------------------------------------
@pytest.mark.parametrize(
    ("argv", "flag"),
    [
        (["estimate", "--meas-noise", "-1"], "--meas-noise"),
        (["estimate", "--alpha", "-1"], "--alpha"),
        (["estimate", "--psi-p0", "0"], "--psi-p0"),
        (["simulate", "--torque-noise", "-1"], "--torque-noise"),
        (["simulate", "--delay", "-0.01"], "--delay"),
        (["control", "--r=0,0"], "--r"),
        (["control", "--q", "-1,10,1,1"], "--q"),
        (["control", "--r-rate", "-1,0"], "--r-rate"),
        (["control", "--horizon", "0"], "--horizon"),
        (["control", "--iterations", "0"], "--iterations"),
        (["control", "--duration", "-1"], "--duration"),
        (["control", "--estimator", "jukf", "--psi-q", "-1"], "--psi-q"),
        (["control", "--estimator", "jukf", "--adapt", "bogus"], "--adapt"),
        (["collect", "--out", "d", "--open-loop", "-1"], "--open-loop"),
        (["collect", "--out", "d", "--lqr-torque-noise", "-1"], "--lqr-torque-noise"),
        (["collect", "--out", "d", "--fall-angle", "0"], "--fall-angle"),
        (["collect", "--out", "d", "--release", "3,1"], "--release"),
        (["train", "--data", "x", "--out", "m", "--batch", "0"], "--batch"),
        (["train", "--data", "x", "--out", "m", "--lr", "-1"], "--lr"),
        (["train", "--data", "x", "--out", "m", "--eval-every", "0"], "--eval-every"),
        (["train", "--data", "x", "--out", "m", "--kind-weights", "0,0,0"], "--kind-weights"),
        (["evaluate", "--data", "x", "--json", "e.json", "--stride", "0"], "--stride"),
        (["sweep", "--out", "s.csv", "--grid", "seed=1", "--sample", "-1"], "--sample"),
        (["robustness", "--out", "r", "--points", "1"], "--points"),
    ],
)
def test_errors_name_the_option_typed(tmp_path, capsys, monkeypatch, argv, flag):
    monkeypatch.chdir(tmp_path)
    line = one_line_error(*run_cli(argv, capsys)[::2], flag)
    head = line.split(" (")[0]
    assert not re.search(r"\b\w+(Config|Settings|Points)\.\w+", head), line  # an internal name only in brackets after the option


# -- results follow the umask -----------------------------------------------------------------------------
@pytest.mark.slow
def test_output_files_follow_the_umask(tiny_dataset, tmp_path, capsys):
    _, data = tiny_dataset
    old = os.umask(0o022)
    try:
        runs = [
            ["simulate", "--duration", "0.2", "--out", tmp_path / "s.npz", "--json", tmp_path / "s.json"],
            ["control", "--controller", "lqr", "--duration", "0.2", "--out", tmp_path / "c.npz", "--json", tmp_path / "c.json"],
            ["params", "export", "-o", tmp_path / "p.xml"],
            ["collect", "--out", tmp_path / "d", "--open-loop", 1, "--lqr", 0, "--lqr-target", 0, "--duration", 1, "--split", 0.5],
            ["train", "--data", data, "--out", tmp_path / "m", "--stages", "3:2", "--hidden", 4, "--val-window", 10, "--eval-every", 2],
            [
                "evaluate",
                "--model",
                tmp_path / "m",
                "--data",
                data,
                "--json",
                tmp_path / "e.json",
                "--plots",
                tmp_path / "plots",
                "--split",
                0.1,
            ],
            ["estimate", "--dynamics", "analytic", "--duration", "0.6", "--json", tmp_path / "x.json", "--plots", tmp_path / "plots"],
        ]
        for argv in runs:
            code, _, err = run_cli(argv, capsys)
            assert code in (0, 1), (argv, err)
    finally:
        os.umask(old)
    files = [p for p in tmp_path.rglob("*") if p.is_file() and ".ckpt" not in str(p)]
    assert len(files) >= 14
    for p in files:
        assert p.stat().st_mode & 0o777 == 0o644, (p, oct(p.stat().st_mode))
    for p in (tmp_path / "d", tmp_path / "m", tmp_path / "plots"):
        assert p.stat().st_mode & 0o777 == 0o755, (p, oct(p.stat().st_mode))


# -- long work reports progress in logs too ----------------------------------------------------------------
def test_long_work_prints_progress_lines_when_stderr_is_not_a_terminal(tiny_dataset, tmp_path, capsys, monkeypatch):
    monkeypatch.setenv("TNCTL_PROGRESS_SECONDS", "0")  # a line per update instead of every few seconds
    _, data = tiny_dataset
    code, _, err = run_cli(
        ["train", "--data", data, "--out", tmp_path / "m", "--stages", "3:6", "--hidden", 4, "--eval-every", 3, "--val-window", 10], capsys
    )
    assert code == 0
    assert re.search(r"^train tn: 6/6 iterations \(100%\), \d+ s", err, flags=re.M), err
    argv = ["collect", "--out", tmp_path / "d", "--open-loop", 1, "--lqr", 1, "--lqr-target", 0, "--duration", 1, "--split", 0.5]
    code, _, err = run_cli(argv, capsys)
    assert code == 0 and re.search(r"^collect: \d+/200 episode steps \(\d+%\)", err, flags=re.M), err
    code, _, err = run_cli(["sweep", "--out", tmp_path / "s.csv", "--grid", "controller=lqr", "--grid", "duration=2,2.5"], capsys)
    assert code == 0 and re.search(r"^sweep: 2/2 episodes \(100%\).*success 2/2", err, flags=re.M), err
    argv = ["tune-estimator", "--data", data, "--out", tmp_path / "e.json", "--window", 20, "--skip", 5, "--batch", 2, "--val-windows", 2,
            "--iterations", 2, "--eval-every", 1]  # fmt: skip
    code, _, err = run_cli(argv, capsys)
    assert code == 0 and re.search(r"^tune-estimator \(ukf: q,q_speed,r,disturbance\): 2/2 iterations \(100%\)", err, flags=re.M), err


# -- Ctrl-C ends a sweep at once --------------------------------------------------------------------------
@pytest.mark.slow
def test_ctrl_c_ends_a_parallel_sweep_at_once_with_whole_rows(tmp_path):
    out = tmp_path / "s.csv"
    # one short episode, then long ones (about 10 s each): the interrupt comes while two of them run and one waits
    argv = [*TNCTL, "sweep", "--out", out, "--grid", "controller=mpc", "--grid", "duration=1.5,100,101,102", "--workers", "2"]
    # A job started in the background of a non-interactive shell inherits SIGINT ignored (then Python never
    # turns it into KeyboardInterrupt): give the command the default, as a terminal's Ctrl-C finds it.
    p = subprocess.Popen(argv, stderr=subprocess.PIPE, text=True, preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    deadline = time.monotonic() + 120
    while not (out.exists() and out.read_text().count("\n") >= 2) and time.monotonic() < deadline:
        time.sleep(0.1)
    t0 = time.monotonic()
    p.send_signal(signal.SIGINT)
    _, err = p.communicate(timeout=60)
    waited = time.monotonic() - t0
    assert p.returncode == 130 and "interrupted" in err and "Traceback" not in err, err
    assert waited < 5, f"{waited:.1f} s from Ctrl-C to exit"  # it used to wait for every queued episode (tens of s)
    lines = out.read_text().splitlines()
    assert len(lines) == 2 and out.read_text().endswith("\n")  # the header and the one finished row, whole


# -- the smaller promises ---------------------------------------------------------------------------------
def test_train_reports_the_best_validation_loss_it_kept(tiny_dataset, tmp_path, capsys):
    _, data = tiny_dataset
    code, out, _ = run_cli(
        ["train", "--data", data, "--out", tmp_path / "m", "--stages", "3:10", "--hidden", 4, "--eval-every", 5, "--val-window", 10], capsys
    )
    cfg = json.loads((tmp_path / "m" / "config.json").read_text())["training"]
    best = min(h["val_loss"] for h in cfg["history"])
    assert code == 0 and cfg["best_val_loss"] == best and f"best validation loss {best:.3g}" in out, out


def test_every_estimator_step_returns_the_state(nominal):
    from tnctl.estimation.factory import make_estimator

    tn = load_model()
    for kind in ("ukf", "ekf", "jukf"):
        est = make_estimator(kind, tn)
        est.reset(torch.zeros(4, dtype=torch.float64))
        x = est.step(torch.zeros(2, dtype=torch.float64), torch.tensor([0.01, 0.0], dtype=torch.float64))
        assert x.shape == (4,) and torch.equal(x, est.x[:4]), kind
    assert est.x.shape == (4 + est.m,)


@pytest.mark.slow
def test_evaluate_marks_missed_bounds_and_check_exits_1(tiny_dataset, tmp_path, capsys):
    from tnctl.models.checkpoint import save_model
    from tnctl.models.tustin import TustinConfig, TustinNet

    _, data = tiny_dataset
    save_model(TustinNet(TustinConfig(hidden=4)), tmp_path / "m", {})  # untrained: misses the bounds
    argv = ["evaluate", "--model", tmp_path / "m", "--data", data, "--json", tmp_path / "e.json", "--split", 0.1]
    code, out, _ = run_cli(argv, capsys)
    assert code == 0 and re.search(r"^closed_loop_rmse_5 .* MISS$", out, flags=re.M) and "bounds missed" in out, out
    code, out, _ = run_cli([*argv, "--check"], capsys)
    assert code == 1


def test_integer_axes_refuse_fractions(tmp_path, capsys):
    code, _, err = run_cli(["sweep", "--out", tmp_path / "s.csv", "--grid", "seed=0:5:3"], capsys)
    one_line_error(code, err, "2.5 is not an integer")


@pytest.mark.parametrize(
    "argv",
    [
        ["simulate", "--out", "x.csv"],
        ["simulate", "--rrd", "x.txt"],
        ["control", "--out", "c.json"],
        ["sweep", "--out", "s.npz", "--grid", "seed=1"],
    ],
)
def test_output_names_must_say_their_format(tmp_path, capsys, monkeypatch, argv):
    monkeypatch.chdir(tmp_path)
    one_line_error(*run_cli(argv, capsys)[::2], "name it *.")
    assert not list(tmp_path.iterdir())


@pytest.mark.slow
def test_control_says_which_estimator_and_why_it_failed(tmp_path, capsys):
    js = tmp_path / "c.json"
    code, out, _ = run_cli(["control", "--controller", "lqr", "--target", "theta1=3,theta2=0", "--duration", "2", "--json", js], capsys)
    metrics = json.loads(js.read_text())
    assert code == 1 and out.startswith("FAILED (lqr): inside the band only from") and "last 1 s" in out, out
    assert metrics["failure_reason"].startswith("inside the band only from")
    code, out, _ = run_cli(["control", "--controller", "lqr", "--duration", "0.5"], capsys)
    assert code == 1 and "not longer than the last 1 s" in out
    code, out, _ = run_cli(["control", "--estimator", "jukf", "--duration", "1.5"], capsys)
    assert out.startswith(("success (mpc + jukf)", "FAILED (mpc + jukf)")), out


def test_every_command_is_covered_here():
    assert set(COMMANDS) == {
        "params",
        "simulate",
        "control",
        "estimate",
        "collect",
        "train",
        "evaluate",
        "tune-estimator",
        "sweep",
        "robustness",
        "plant",
        "experiment",
    }


def test_plant_serve_refuses_an_output_it_cannot_write_before_it_listens(tmp_path, capsys):
    """`plant serve` writes its --json after each session: a path it cannot write is refused at the start, not then."""
    (tmp_path / "file").write_text("a file, not a folder")
    for option, name in (("--json", "s.json"), ("--out", "s.npz")):
        code, out, err = run_cli(["plant", "serve", "--port", "0", option, str(tmp_path / "file" / name)], capsys)
        assert code == 2 and option in err and len(err.strip().splitlines()) == 1 and "serving" not in out, err


# -- what a new user's trial found ------------------------------------------------------------------------
@pytest.mark.parametrize(
    "argv",
    [
        ["simulate"],
        ["control"],
        ["estimate"],
        ["collect", "--out", "d"],
        ["robustness", "--out", "r"],
        ["experiment", "demo", "--out", "e"],
    ],
)
def test_a_negative_seed_is_one_line_before_any_work(tmp_path, capsys, monkeypatch, argv):
    monkeypatch.chdir(tmp_path)
    one_line_error(*run_cli([*argv, "--seed", "-1"], capsys)[::2], "--seed must be an integer >= 0")
    assert not list(tmp_path.iterdir())
    code, _, err = run_cli(["sweep", "--out", "s.csv", "--grid", "seed=-1,2"], capsys)
    one_line_error(code, err, "axis seed: -1 must be >= 0")


def test_special_files_are_written_in_place_and_symlinks_kept(tmp_path, capsys):
    real = tmp_path / "real.json"
    (tmp_path / "link.json").symlink_to(real)
    assert run_cli(["simulate", "--duration", "0.2", "--json", tmp_path / "link.json"], capsys)[0] == 0
    assert (tmp_path / "link.json").is_symlink() and json.loads(real.read_text())["status"] == "ok"
    assert run_cli(["simulate", "--duration", "0.2", "--json", "/dev/null"], capsys)[0] == 0
    assert Path("/dev/null").is_char_device()


def test_two_outputs_on_one_file_and_non_finite_values_are_refused(tmp_path, capsys):
    x = tmp_path / "x.npz"
    one_line_error(*run_cli(["simulate", "--out", x, "--json", x], capsys)[::2], "name the same file")
    one_line_error(*run_cli(["params", "show", "--set", "body/link2/mass=inf"], capsys)[::2], "mass must be > 0 kg and finite")
    one_line_error(*run_cli(["simulate", "--meas-noise", "inf"], capsys)[::2], "--meas-noise must be finite")
    one_line_error(*run_cli(["control", "--horizon", "5000"], capsys)[::2], "--horizon must be an integer >= 1 and <= 1000")
    one_line_error(*run_cli(["control", "--duration", "0.001"], capsys)[::2], "shorter than one control period")
    one_line_error(*run_cli(["control", "--controller", "lqr", "--estimator", "jukf"], capsys)[::2], "--estimator 'jukf' applies to")
    assert not list(tmp_path.iterdir())


def test_a_sample_larger_than_the_grid_is_refused(tmp_path, capsys):
    argv = ["sweep", "--out", tmp_path / "s.csv", "--sample", "10", "--grid", "seed=0,1", "--grid", "duration=1.5"]
    one_line_error(*run_cli(argv, capsys)[::2], "--sample 10 is more than the grid's 2 settings")


def test_train_refuses_an_untrained_or_mislabelled_model_and_says_when_patience_ended_it(tiny_dataset, tmp_path, capsys):
    _, data = tiny_dataset
    base = ["train", "--data", data, "--val-window", 10]
    one_line_error(*run_cli([*base, "--out", tmp_path / "a", "--hidden", "0"], capsys)[::2], "--hidden must be >= 1")
    one_line_error(*run_cli([*base, "--out", tmp_path / "b", "--stages", "3:0"], capsys)[::2], "no iteration at all")
    code, out, _ = run_cli([*base, "--out", tmp_path / "c", "--stages", "3:200", "--hidden", 4, "--eval-every", 2, "--patience", 1], capsys)
    cfg = json.loads((tmp_path / "c" / "config.json").read_text())["training"]
    assert code == 0 and cfg["iterations"] < 200 and cfg["stopped_by"] == "patience" and "stopped by patience" in out


def test_params_show_the_compiled_integrator_and_simulate_records_its_delay(tmp_path, capsys):
    code, out, _ = run_cli(["params", "show", "--set", "option/integrator=Euler", "--json"], capsys)
    assert code == 0 and json.loads(out)["integrator"] == "EULER"
    run_cli(["simulate", "--duration", "0.2", "--delay", "0.003", "--json", tmp_path / "s.json"], capsys)
    assert json.loads((tmp_path / "s.json").read_text())["settings"]["delay"] == 0.003


def test_a_blown_up_episode_has_no_cost_to_compare(tmp_path, capsys):
    js = tmp_path / "c.json"
    code, _, _ = run_cli(["control", "--controller", "lqr", "--set", STIFF, "--duration", "2", "--json", js], capsys)
    m = json.loads(js.read_text())
    assert code == 1 and m["status"] == "diverged" and m["cost"] is None and m["failure_reason"].endswith("at 0.01 s"), m


# -- names, files and units of the plant -------------------------------------------------------------------
def _params_json(argv, capsys):
    code, out, err = run_cli(["params", "show", "--json", *argv], capsys)
    assert code == 0, err
    return json.loads(out)


def test_a_path_is_a_file_and_a_shipped_name_beside_a_file_of_that_name_is_ambiguous(tmp_path, capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)
    one_line_error(*run_cli(["params", "show", "--mechanism", "./double_pendulum"], capsys)[::2], "'./double_pendulum': no such file")
    heavy = (ASSETS / "double_pendulum.xml").read_text().replace('mass="0.2"', 'mass="0.5"', 1)
    assert heavy != (ASSETS / "double_pendulum.xml").read_text()
    Path("double_pendulum").write_text(heavy)  # a user's file saved without .xml, named like the shipped one
    Path("mypend").write_text(heavy)
    masses = [b["mass"] for b in _params_json(["--mechanism", "./double_pendulum"], capsys)["bodies"]]
    assert 0.5 in masses and masses == [b["mass"] for b in _params_json(["--mechanism", "mypend"], capsys)["bodies"]]
    assert 0.5 in [b["mass"] for b in _params_json(["--mechanism", "./mypend"], capsys)["bodies"]]
    line = one_line_error(*run_cli(["params", "show", "--mechanism", "double_pendulum"], capsys)[::2], "ambiguous", "./double_pendulum")
    assert str(ASSETS / "double_pendulum.xml") in line and "--mechanism ./double_pendulum for the file" in line
    assert 0.5 not in [b["mass"] for b in _params_json([], capsys)["bodies"]]  # the default is no name typed: the shipped one
    Path("folder").mkdir()
    for name, needle in (("folder", "is a folder"), ("./folder", "is a folder"), ("/dev/null", "is not a regular file")):
        line = one_line_error(*run_cli(["params", "show", "--mechanism", name], capsys)[::2], needle)
        assert "no such file" not in line
    Path("changed").write_text("<mujoco/>")
    one_line_error(*run_cli(["params", "show", "--params", "changed"], capsys)[::2], "--params 'changed' is ambiguous", "./changed")
    argv = ["control", "--controller", "lqr", "--switch-at", "1", "--switch-params", "changed"]
    one_line_error(*run_cli(argv, capsys)[::2], "--switch-params 'changed' is ambiguous")


def _degree_file(tmp_path, compiler: str = "<compiler autolimits") -> Path:
    """The double pendulum with a shoulder range of -90..90 and the given start of its <compiler> element."""
    xml = (ASSETS / "double_pendulum.xml").read_text().replace('<compiler angle="radian" autolimits', compiler)
    xml = xml.replace('<joint name="shoulder"', '<joint name="shoulder" range="-90 90"', 1)
    path = tmp_path / "arm.xml"
    path.write_text(xml)
    return path


def test_a_file_on_the_degree_default_is_shown_in_rad_with_a_note_once(tmp_path, capsys):
    path = _degree_file(tmp_path)
    code, out, err = run_cli(["params", "show", "--mechanism", path], capsys)
    assert code == 0 and re.search(r"^shoulder\s+hinge\s+-1\.571\.\.1\.571\s", out, flags=re.M), out
    note = f'tnctl: note: {path} has no <compiler angle="radian">: MuJoCo reads its joint ranges in degrees'
    assert err.strip().splitlines() == [f"{note} (shoulder: -90..90 deg = -1.571..1.571 rad)"], err
    radian = _degree_file(tmp_path, '<compiler angle="radian" autolimits')
    code, _, err = run_cli(["simulate", "--mechanism", radian, "--duration", "0.2", "--init", "shoulder=0.1"], capsys)
    assert code == 0 and not err.strip(), err  # a file that says its unit gets no note
    (tmp_path / "b").mkdir()  # another file: its note is its own (the note is given once per file)
    path = _degree_file(tmp_path / "b")
    code, _, err = run_cli(["simulate", "--mechanism", path, "--duration", "0.2"], capsys)
    assert code == 0 and err.count("tnctl: note:") == 1, err  # the command builds the plant several times: one note


# -- messages that leak or mislead ------------------------------------------------------------------------
@pytest.mark.parametrize(
    ("override", "code", "needle"),
    [
        ("body/link2/mass=1e30", 2, "no stabilising solution"),
        ("option/gravity=0 0 1e9", 1, ""),
        ("joint/elbow/damping=1e12", 1, ""),
    ],
)
def test_absl_warnings_never_leak_and_the_lqr_names_the_overrides(capfd, caplog, override, code, needle):
    from tnctl.cli import main

    assert main(["simulate", "--set", override, "--duration", "0.2"]) == code
    err = capfd.readouterr().err  # file-descriptor level: a logging handler's output is not missed
    # Under pytest, absl's records go to pytest's own log capture, not to stderr: neither may have any.
    assert not [r.getMessage() for r in caplog.records if r.name == "absl"] and "absl" not in err, err
    if code == 2:
        one_line_error(code, err, needle, f"on the plant with --set {override}")
    else:
        assert not err.strip(), err


@pytest.mark.slow
def test_the_command_line_shows_no_absl_warning():
    r = subprocess.run([*TNCTL, "simulate", "--set", "body/link2/mass=1e30"], capture_output=True, text=True, timeout=120)
    one_line_error(r.returncode, r.stderr, "LQR at target [0.0, 0.0] on the plant with --set body/link2/mass=1e30: no stabilising")


@pytest.mark.slow
def test_an_estimators_warning_is_one_line_of_the_command():
    # Under a 24 ms delay the acrobot's adaptive UKF meets a non-finite estimate and rolls it back (a warning of the
    # library) before the episode diverges: the command says so in one line, not as Python's file, line and source.
    argv = [*TNCTL, "control", "--mechanism", "acrobot", "--estimator", "jukf", "--delay", "0.024", "--duration", "0.6"]
    r = subprocess.run(argv, capture_output=True, text=True, timeout=120)
    assert r.returncode == 1 and "diverged" in r.stdout, (r.stdout, r.stderr)
    assert r.stderr.splitlines() == ["tnctl: warning: jukf: non-finite estimate; rolled back to the previous one"], r.stderr


def test_only_tnctls_warnings_are_shortened_and_only_while_a_command_runs(capsys):
    import warnings

    from tnctl.cli import app, main

    before = warnings.formatwarning
    assert main(["params", "show"]) == 0
    assert warnings.formatwarning is before  # in-process callers (and pytest's summary) keep their format
    assert app._warning_line("x", UserWarning, app.__file__, 3) == "tnctl: warning: x\n"
    assert app._warning_line("x", UserWarning, "/elsewhere/mod.py", 3, "y = 1") == "/elsewhere/mod.py:3: UserWarning: x\n  y = 1\n"


def test_a_collision_names_the_bodies_of_unnamed_geoms(tmp_path, capsys):
    from test_mechanisms import chain_xml

    path = tmp_path / "arm.xml"
    path.write_text(chain_xml(3, [1], seed=0).replace('contype="0" conaffinity="0" ', ""))
    line = one_line_error(*run_cli(["simulate", "--mechanism", path], capsys)[::2], "can collide")
    assert "unnamed" not in line and "#0 (a capsule) of body 'b0'" in line and "of body 'b2'" in line, line


@pytest.mark.parametrize(
    ("argv", "instead"), [(["estimate"], "--dynamics 'analytic'"), (["control"], "--controller 'mpc-analytic' or 'lqr'")]
)
def test_a_file_ships_no_tustin_net_and_the_command_says_what_else_it_offers(tmp_path, capsys, argv, instead):
    path = tmp_path / "pendubot.xml"  # a user's copy, named like a shipped mechanism
    path.write_text((ASSETS / "pendubot.xml").read_text())
    line = one_line_error(*run_cli([*argv, "--mechanism", path, "--duration", "1"], capsys)[::2], instead)
    assert f"--mechanism {path} is a file, and a file ships no model: pass --model DIR" in line and "<none>" not in line, line


# -- files and progress ------------------------------------------------------------------------------------
def test_the_training_checkpoint_follows_the_umask(tiny_dataset, tmp_path, capsys):
    _, data = tiny_dataset
    old = os.umask(0o022)
    try:
        argv = ["train", "--data", data, "--out", tmp_path / "m", "--stages", "3:2", "--hidden", 4, "--val-window", 10, "--eval-every", 2]
        assert run_cli(argv, capsys)[0] == 0
    finally:
        os.umask(old)
    files = sorted((tmp_path / "m.ckpt").iterdir())
    assert [p.name for p in files] == ["state.json", "state.safetensors"]
    assert all(p.stat().st_mode & 0o777 == 0o644 for p in files), [(p.name, oct(p.stat().st_mode)) for p in files]


def _progress_lines(err: str, desc: str) -> list[tuple[int, int, int, str]]:
    """(count, total, percent, the rest) of each progress line of `desc`."""
    found = re.findall(rf"^{re.escape(desc)}: (\d+)/(\d+) [a-z ]+ \((\d+)%\)(.*)$", err, flags=re.M)
    return [(int(n), int(total), int(pct), rest) for n, total, pct, rest in found]


def test_collect_progress_counts_the_dataset_and_mentions_redraws(tmp_path, capsys, monkeypatch):
    monkeypatch.setenv("TNCTL_PROGRESS_SECONDS", "0")
    argv = ["collect", "--out", tmp_path / "d", "--open-loop", 0, "--lqr", 6, "--lqr-target", 0, "--duration", 2, "--split", 1,
            "--lqr-torque-noise", 1.0, "--fall-angle", 0.3]  # fmt: skip
    code, out, err = run_cli(argv, capsys)
    redrawn = int(re.search(r"replaced after falling: (\d+) upright", out).group(1))
    lines = _progress_lines(err, "collect")
    assert code == 0 and redrawn > 0 and lines, (out, err)
    assert all(n <= total == 1200 and pct <= 100 for n, total, pct, _ in lines), err
    assert any("redrawn" in rest for *_, rest in lines) and lines[-1][:3] == (1200, 1200, 100), err
    # the estimate is kept from the second line on (the first has one data point: the pace starts at its unit)
    assert all("left" in rest for n, total, _, rest in lines[1:] if 0 < n < total), err


def test_the_time_left_is_the_pace_since_the_first_unit_weighed_by_each_units_cost(monkeypatch, capsys):
    """A first unit after 8 s of set-up (a swing-up's plan) gave "about 7956 s left" for a 9 s run: the pace now
    starts at the first unit; and a training's later, longer windows cost more per iteration (`cost`)."""
    import types

    import tnctl.cli.progress as progress

    now = [0.0]
    monkeypatch.setattr(progress, "time", types.SimpleNamespace(monotonic=lambda: now[0]))
    monkeypatch.setenv("TNCTL_PROGRESS_SECONDS", "0")

    def line(bar: progress.Progress, at: float, n: int) -> str:
        now[0] = at
        bar.update(n)
        return capsys.readouterr().err.strip()

    bar = progress.Progress(100, "control")
    assert line(bar, 8.0, 1) == "control: 1/100 steps (1%), 8 s"  # one data point: no estimate
    assert line(bar, 9.0, 9) == "control: 10/100 steps (10%), 9 s, about 10 s left"  # 9 steps a second; 81 from the start
    now[0] = 0.0
    bar = progress.Progress(4, "train tn", "iteration", cost=[1, 1, 10, 10])
    line(bar, 1.0, 1)
    assert line(bar, 2.0, 1) == "train tn: 2/4 iterations (50%), 2 s, about 20 s left"  # 1 s per unit of cost
    now[0] = 0.0
    bar = progress.Progress(100, "train tn", "iteration")
    line(bar, 1.0, 1)
    bar.start_at(50)  # a resumed checkpoint's units are not this run's pace
    line(bar, 2.0, 1)
    assert line(bar, 3.0, 10) == "train tn: 61/100 iterations (61%), 3 s, about 4 s left"
    with pytest.raises(ValueError, match="3 entries for 4 units"):
        progress.Progress(4, "x", cost=[1, 1, 1])


def test_a_resumed_training_counts_on_from_its_checkpoint(tiny_dataset, tmp_path, capsys, monkeypatch):
    monkeypatch.setenv("TNCTL_PROGRESS_SECONDS", "0")
    _, data = tiny_dataset
    argv = ["train", "--data", data, "--out", tmp_path / "m", "--hidden", 4, "--val-window", 10, "--eval-every", 2]
    assert run_cli([*argv, "--stages", "3:4"], capsys)[0] == 0
    code, _, err = run_cli([*argv, "--stages", "3:8", "--resume", "--force"], capsys)
    counts = [n for n, *_ in _progress_lines(err, "train tn")]
    assert code == 0 and counts and counts[0] > 4 and counts[-1] == 8, err


def test_a_json_output_must_say_its_format(tmp_path, capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)
    one_line_error(*run_cli(["evaluate", "--data", "x", "--json", "e.csv"], capsys)[::2], "--json 'e.csv'", "name it *.json")
    one_line_error(*run_cli(["simulate", "--json", "s.txt"], capsys)[::2], "--json 's.txt'", "name it *.json")
    assert not list(tmp_path.iterdir())


# -- options -----------------------------------------------------------------------------------------------
def test_an_option_of_another_command_is_named_with_its_command(capsys):
    line = one_line_error(*run_cli(["control", "--lockstep"], capsys)[::2], "--lockstep is an option of 'tnctl plant serve'")
    assert "not of 'tnctl control'" in line
    one_line_error(*run_cli(["simulate", "--port", "5"], capsys)[::2], "--port is an option of 'tnctl plant serve'")


def test_an_unknown_option_gets_its_own_commands_usage(capsys):
    from tnctl.cli import main

    with pytest.raises(SystemExit) as stop:
        main(["plant", "serve", "--port", "0", "--no-such-option"])
    err = capsys.readouterr().err
    assert stop.value.code == 2 and err.startswith("usage: tnctl plant serve"), err
    assert err.strip().splitlines()[-1] == "tnctl plant serve: error: unrecognized arguments: --no-such-option", err


@pytest.mark.slow
def test_sigterm_ends_a_run_as_ctrl_c_does(tmp_path):
    """SIGTERM mid-run (a service manager's stop): `tnctl: terminated`, exit 143, no traceback, nothing written."""
    out = tmp_path / "r.json"
    argv = [*TNCTL, "control", "--duration", "60", "--json", out]
    p = subprocess.Popen(argv, stderr=subprocess.PIPE, text=True, env={**os.environ, "TNCTL_PROGRESS_SECONDS": "0"})
    assert p.stderr is not None
    for line in iter(p.stderr.readline, ""):
        if line.startswith("control ("):  # a progress line: the episode is running
            break
    p.send_signal(signal.SIGTERM)
    _, err = p.communicate(timeout=60)
    assert p.returncode == 143 and err.strip().splitlines()[-1] == "tnctl: terminated" and "Traceback" not in err, err[-500:]
    assert not out.exists()
