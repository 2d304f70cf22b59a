"""What several commands share: the parser, option groups declared once, the text forms of states and
number lists, and the naming of config fields after the options that set them.

Kept as one module: each part is a few lines several commands share; split per command they would be copied.
"""

from __future__ import annotations

import argparse
import os
import re
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np

from tnctl.cli.binding import Option, add_options, field_flags, field_values
from tnctl.sim.conventions import PAPER_START, STATE_FIELDS
from tnctl.sim.errors import ConfigError
from tnctl.sim.io import check_writable
from tnctl.sim.mechanism import Mechanism
from tnctl.sim.model import DEFAULT_MEAS_NOISE, DEFAULT_MECHANISM, PlantModel, PlantSpec, build, shipped_mechanisms, shipped_name
from tnctl.sim.overrides import ASSETS, PARAMS_DIR, check_unambiguous, names_a_path
from tnctl.sim.plant import PlantConfig, check_initial_state


class Parser(argparse.ArgumentParser):
    """argparse, except that an option value may start with a minus: `--q -1,10,1,1`, `--lr -1e-3`.

    argparse takes any argument that starts with `-` and does not look like a plain negative number
    for an option, so a list or an exponent with a leading minus never reached the command's own
    check. No tnctl option starts with a digit, so nothing else is lost.
    """

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self._negative_number_matcher = re.compile(r"^-(\.?\d|inf$|nan$)", re.IGNORECASE)


class TypedName(argparse._StoreAction):
    """A NAME|PATH option (`--mechanism`, `--params`, ...) that notes it was typed (`args.typed_names`): a shipped
    name typed with a file of that name in the working folder is ambiguous (`check_typed_names`); a default is not."""

    def __call__(
        self, parser: argparse.ArgumentParser, namespace: argparse.Namespace, values: Any, option_string: str | None = None
    ) -> None:
        setattr(namespace, self.dest, values)
        namespace.typed_names = {**(getattr(namespace, "typed_names", None) or {}), self.dest: option_string or self.dest}


#: The parameter-set options (`TypedName`), of the mechanism `--mechanism` names.
PARAMS_OPTIONS = ("params", "switch_params", "model_params")


def check_typed_names(args: argparse.Namespace) -> None:
    """Refuse (one line) a shipped mechanism or parameter-set name typed while a file of that name is in the working
    folder: `./NAME` names the file (`tnctl.sim.overrides.check_unambiguous`)."""
    typed: dict[str, str] = getattr(args, "typed_names", None) or {}
    mechanism = getattr(args, "mechanism", DEFAULT_MECHANISM)
    for dest, option in typed.items():
        value = getattr(args, dest)
        if dest == "mechanism" and not names_a_path(value, shipped_mechanisms()) and (ASSETS / f"{value}.xml").is_file():
            check_unambiguous(value, ASSETS / f"{value}.xml", option)
        elif dest in PARAMS_OPTIONS and value and shipped_name(mechanism) is not None:
            path = PARAMS_DIR / str(shipped_name(mechanism)) / f"{value}.xml"
            if path.is_file() and not names_a_path(value, {value}):  # typed as a name: no folder part, no .xml
                check_unambiguous(value, path, option)


def name_fields(p: argparse._ActionsContainer, fields: dict[str, str]) -> None:
    """Declare which option feeds which config field (`{"PlantConfig.meas_noise_std": "--meas-noise"}`),
    so that an error a config raises names the option the user typed (`tnctl.cli.main`)."""
    p.set_defaults(field_flags={**(p.get_default("field_flags") or {}), **fields})


def flag_message(message: str, field_flags: dict[str, str]) -> str:
    """`message` with each config field it names replaced by its option, the field kept in brackets (a Python
    name such as `MPCConfig.horizon` or `overwrite=True`; words such as "viewer URL" are replaced alone)."""
    named = []
    for field_name, flag in sorted(field_flags.items(), key=lambda kv: -len(kv[0])):
        pattern = rf"(?<![\w.]){re.escape(field_name)}(?!\w)"  # whole names (a key may end in a quote)
        if re.search(pattern, message):
            message = re.sub(pattern, flag, message)
            named += [field_name] if " " not in field_name else []
    return f"{message} ({', '.join(named)})" if named else message


def parse_state(text: str, what: str = "--init", mechanism: Mechanism | None = None, typed: dict[int, str] | None = None) -> np.ndarray:
    """`JOINT=0.1,JOINT.vel=0` (named fields, any order; unnamed ones 0) into the state `[q..., v...]`.

    The names are the mechanism's (`Mechanism.aliases`: joint names, `JOINT.vel`, `theta<i>`, `omega<i>`);
    without a mechanism, the double pendulum's `theta1, theta2, omega1, omega2`. `typed`, if given, receives
    the name each given entry was typed as (errors about it then use the user's word).
    """
    aliases = mechanism.aliases if mechanism is not None else {name: i for i, name in enumerate(STATE_FIELDS)}
    fields = mechanism.state_fields if mechanism is not None else STATE_FIELDS
    x = np.zeros(len(fields))
    if not text.strip():
        return x
    seen: dict[int, str] = {}
    for part in text.split(","):
        name, sep, val = part.partition("=")
        name = name.strip()
        if not sep:
            raise ConfigError(f"{what} {text!r}: expected NAME=VALUE pairs, e.g. {fields[0]}=0.1,{fields[-1]}=0")
        if name not in aliases:
            raise ConfigError(f"{what} {text!r}: unknown field {name!r}; valid fields: {', '.join(fields)} (or theta<i>, omega<i>)")
        idx = aliases[name]
        if idx in seen:
            raise ConfigError(f"{what} {text!r}: field {name!r} given twice" + (f" (as {seen[idx]!r})" if seen[idx] != name else ""))
        try:
            value = float(val)
        except ValueError:
            raise ConfigError(f"{what} {text!r}: {name}={val.strip()!r} is not a number") from None
        if not np.isfinite(value):
            raise ConfigError(f"{what} {text!r}: {name} must be finite")
        x[idx] = value
        seen[idx] = name
    if typed is not None:
        typed.update(seen)
    return x


# -- option groups ------------------------------------------------------------------------------------
#: The plant's options, one per `PlantSpec` field (`tnctl.cli.binding`): the file and its overrides, then the noises and
#: the delay (`add_plant_args(noise=True)`).
MECHANISM = Option(
    "mechanism", "--mechanism", f"the mechanism: a shipped one ({', '.join(shipped_mechanisms())}) or an MJCF file (default: "
    f"{DEFAULT_MECHANISM})", "str", "NAME|PATH", action=TypedName,
)  # fmt: skip
PLANT_OPTIONS = (
    MECHANISM,
    Option("params", "--params", "parameter set: a shipped one by name (an unknown name lists the mechanism's) or an XML file "
           "(default: nominal)", "str", "NAME|PATH", action=TypedName),
    Option("sets", "--set", "override one attribute after the parameter set, e.g. joint/shoulder/damping=0.01, "
           "body/link2/mass=0.3, actuator/elbow/ctrlrange='-1 1' (repeatable, applied in order)", "append", "KIND/NAME/ATTR=VALUE"),
)  # fmt: skip
NOISE_OPTIONS = (
    Option("meas_noise", "--meas-noise", "std of the position measurement noise, rad or m (default: what the file's <jointpos> "
           f"sensors declare, else {DEFAULT_MEAS_NOISE} rad)", metavar="RAD"),
    Option("torque_noise", "--torque-noise", "std of noise added to the commanded torque (default {default})", metavar="NM"),
    Option("delay", "--delay", "actuation delay, s, whole 1 ms physics steps (default {default})", metavar="S"),
)  # fmt: skip


#: Options that several commands' settings have a field for (`tnctl.cli.binding`): the episode's length, the seed, the
#: estimator-config file.
DURATION = Option("duration", "--duration", "episode length in s (default {default})", metavar="S")
SEED = Option("seed", "--seed", "seed of every random draw of the run (default {default})", "int")
ESTIMATOR_FILE = Option(
    "estimator_config_file", "--estimator-config", "estimator values learned by `tnctl tune-estimator` (its noises and sigma "
    "points replace the defaults and the options that set them; refused if tuned on another mechanism or model)", "str", "FILE.json",
)  # fmt: skip


def add_mechanism_arg(g: argparse._ActionsContainer) -> None:
    add_options(g, (MECHANISM,), PlantSpec())


def add_plant_args(p: argparse.ArgumentParser, noise: bool = True) -> None:
    g = p.add_argument_group("plant")
    add_options(g, PLANT_OPTIONS, PlantSpec())
    name_fields(p, field_flags(PLANT_OPTIONS[1:], PlantSpec))
    if noise:
        add_options(g, NOISE_OPTIONS, PlantSpec())
        name_fields(p, {**field_flags((MECHANISM, *NOISE_OPTIONS), PlantSpec), "PlantConfig.meas_noise_std": "--meas-noise",
                        "PlantConfig.torque_noise_std": "--torque-noise", "PlantConfig.delay": "--delay"})  # fmt: skip


def add_episode_args(p: argparse.ArgumentParser, init_note: str = "", target: str | None = None) -> None:
    """`--init`, `--duration` and (with a help text) `--target`: the episode every plant-building command runs."""
    p.add_argument(
        "--init", default=None, metavar="JOINT=..,JOINT.vel=..",
        help="initial state by joint name (or theta1=..,omega1=..); unnamed fields are 0 (default: the mechanism's start: "
        f"the paper's theta1=0.1,theta2=-0.1 on the double pendulum{init_note})",
    )  # fmt: skip
    if target is not None:
        p.add_argument("--target", default="", metavar="JOINT=..", help=target)
    add_options(p, (DURATION,), argparse.Namespace(duration=5.0))


#: What `--model` defaults to, in its help.
SHIPPED_MODEL = "the mechanism's shipped model; the double pendulum's is the Tustin-Net tn_nominal"


def model_option(what: str = "Tustin-Net folder", default: str = SHIPPED_MODEL) -> Option:
    """`--model MODELDIR`, a settings' `model` field (None: `default`, said in words), with the command's own help."""
    return Option("model", "--model", f"{what} (default: {default})", "str", "MODELDIR")


def add_model_arg(p: argparse.ArgumentParser, what: str = "Tustin-Net folder", default: str = SHIPPED_MODEL) -> None:
    add_model_option(p, model_option(what, default))


def add_model_option(p: argparse.ArgumentParser, option: Option) -> None:
    """Add a `model_option` (None when not given), and name it in the library's `model=DIR` errors."""
    add_options(p, (option,), argparse.Namespace(model=None))
    name_fields(p, {"model=DIR": "--model DIR"})


def add_estimator_config_arg(p: argparse._ActionsContainer) -> None:
    """`--estimator-config FILE`: tuned noises and sigma points from `tnctl tune-estimator` (docs/estimation.md)."""
    add_options(p, (ESTIMATOR_FILE,), argparse.Namespace(estimator_config_file=None))
    name_fields(p, {"estimator config file": "--estimator-config"})


def add_output_args(p: argparse.ArgumentParser, *, rrd: str, json: str, npz: str | None = None, plots: str | None = None) -> None:
    """The output files a run writes, each with what it holds: `--rrd`, `--json`, and `--out FILE.npz`, `--plots DIR`."""
    g = p.add_argument_group("outputs")
    if npz is not None:
        g.add_argument("--out", metavar="FILE.npz", help=npz)
    g.add_argument("--rrd", metavar="FILE.rrd", help=f"{rrd} (view with: rerun FILE.rrd)")
    g.add_argument("--json", metavar="FILE", help=json)
    if plots is not None:
        g.add_argument("--plots", metavar="DIR", help=plots)


#: How tnctl reads rerun's script flags (`rerun.script_add_args`): help texts for what each does here.
LIVE_HELP = {
    "headless": "start no viewer: the default (tnctl is headless; --spawn starts one)",
    "connect": "stream the run, as it goes, to a rerun viewer or gRPC server at --url (default: rerun's rerun+http://127.0.0.1:9876/proxy)",
    "serve": "serve the run, as it goes, over gRPC from this process, with a web viewer (not opened; the line on stderr names its "
    "page); after the run and its report it keeps serving until Ctrl-C or SIGTERM (exit code: the run's)",
    "url": "the viewer's gRPC URL for --connect (implies it): rerun+http://HOST:PORT/proxy",
    "save": "the same as --rrd FILE: the recording, complete, written atomically at the end",
    "stdout": "refused: tnctl prints its report on stdout (save with --save FILE, stream with --connect)",
}


#: rerun's script flags (`rerun.script_add_args`: names, dests, kinds; tests/test_live.py keeps them equal to the
#: installed rerun's) with their metavars, written out so that parsing a command does not import rerun (0.8 s): the
#: commands that record import it when they do.
RERUN_SCRIPT_FLAGS = {
    "--headless": "store_true", "--connect": "store_true", "--serve": "store_true", "--url": "URL", "--save": "FILE.rrd",
    "--stdout": "store_true",
}  # fmt: skip


#: What differs for a command of several runs (`tnctl experiment`, `tnctl.cli.live.live_streams`).
LIVE_HELP_RUNS = {
    "serve": "refused: this command runs several runs (one server each); stream them with --connect",
    "save": "refused: each run's recording goes into --out",
}


def add_live_args(p: argparse.ArgumentParser, runs: bool = False) -> None:
    """rerun's script flags (`RERUN_SCRIPT_FLAGS`, the installed rerun's `script_add_args`), `--spawn`,
    `--on-no-viewer` and `--live-every`: viewing a run live (docs/recordings.md, "Live viewing"; `tnctl.cli.live`);
    `runs`: for a command of several runs, each streamed as its own recording."""
    g = p.add_argument_group("live viewing (rerun's script flags; docs/recordings.md)")
    helps = {**LIVE_HELP, **(LIVE_HELP_RUNS if runs else {})}
    for flag, kind in RERUN_SCRIPT_FLAGS.items():
        dest = flag.removeprefix("--")
        if kind == "store_true":
            g.add_argument(flag, action="store_true", help=helps[dest])
        else:
            g.add_argument(flag, type=str, default=None, metavar=kind, help=helps[dest])
    g.add_argument("--spawn", action="store_true", help="start a native rerun viewer and stream the run to it as it goes (opt-in)")
    g.add_argument(
        "--on-no-viewer", default="continue", metavar="continue|stop",
        help="nothing listening at --url before the run: continue (one line, the run goes on and saves its files; default) "
        "or stop (one line, exit 2, nothing written)",
    )  # fmt: skip
    g.add_argument(
        "--live-every", type=int, default=10, metavar="STEPS",
        help="each entity streamed every STEPS control steps (default 10: every 100 ms of simulated time)",
    )  # fmt: skip
    name_fields(
        p,
        {"LiveConfig.every": "--live-every", "LiveConfig.url": "--url", "LiveConfig.mode 'spawn'": "--spawn",
         "LiveConfig.mode 'serve'": "--serve", "viewer URL": "--url"},
    )  # fmt: skip


#: `--batch`'s default: episodes run in lockstep per worker task (docs/benchmarks.md, "Batches").
DEFAULT_BATCH = 32


def add_parallel_args(p: argparse.ArgumentParser) -> None:
    """Where a table's episodes run: `--workers`, `--batch`, `--backend`, `--address`."""
    p.add_argument("--workers", type=int, default=os.cpu_count() or 1, help="parallel episodes (default: all cores)")
    p.add_argument(
        "--batch", type=int, default=DEFAULT_BATCH, metavar="N",
        help=f"episodes each worker runs in lockstep, their estimators and MPCs stepped together (default {DEFAULT_BATCH}; "
        "1: one at a time). The rows are the same; they and the progress come as each batch ends",
    )  # fmt: skip
    p.add_argument("--backend", default="local", help="local (process pool, default) or ray")
    p.add_argument("--address", default=None, help="Ray cluster address for --backend ray (default: start a local Ray)")


def check_outputs(args: argparse.Namespace) -> None:
    """Refuse, before any work, output files that cannot be written, whose names say another format, or that
    two options name (one would overwrite the other). `--save FILE` (rerun's flag) is `--rrd FILE`."""
    save = getattr(args, "save", None)
    if save:
        rrd = getattr(args, "rrd", None)
        if rrd and os.path.realpath(rrd) != os.path.realpath(save):
            raise ConfigError(f"--save {save!r} and --rrd {rrd!r}: both name the recording; give one")
        args.rrd = save
    seen: dict[str, str] = {}
    given = ((what, suffix, getattr(args, what, None)) for what, suffix in (("out", ".npz"), ("rrd", ".rrd"), ("json", ".json")))
    outputs: list[tuple[str, str, str]] = [(w, s, str(path)) for w, s, path in given if path and not isinstance(path, bool)]
    for what, _, path in outputs:  # first: a name given twice is the mistake to report, not its suffix
        key = os.path.realpath(path)
        if key in seen and (Path(key).is_file() or not Path(key).exists()):  # two devices (/dev/null) may share
            raise ConfigError(f"--{what} and {seen[key]} name the same file {str(path)!r}; give each output its own")
        seen[key] = f"--{what}"
    for what, suffix, path in outputs:
        check_writable(path, f"--{what}", suffix)


def add_seed_arg(p: argparse.ArgumentParser) -> None:
    add_options(p, (SEED,), argparse.Namespace(seed=0))


def add_force_arg(p: argparse.ArgumentParser, what: str) -> None:
    p.add_argument("--force", action="store_true", help=f"replace an existing {what} (without it, an existing one is refused)")
    name_fields(p, {"overwrite=True": "--force"})


def resolve_meas_noise(args: argparse.Namespace, mechanism: Mechanism | None = None) -> None:
    """Fill a `--meas-noise` left at its default (None): the noise the mechanism's `<jointpos>` sensors declare
    (`Mechanism.sensor_noise`, after the parameter set and `--set`s), else `DEFAULT_MEAS_NOISE`. Every command
    that reads `args.meas_noise` calls it first; pass the `mechanism` it has already built, if any."""
    if getattr(args, "meas_noise", 0.0) is not None:
        return
    if mechanism is None and hasattr(args, "params"):
        mechanism = args_mechanism(args)
    declared = mechanism.sensor_noise if mechanism is not None else None
    args.meas_noise = DEFAULT_MEAS_NOISE if declared is None else declared


def model_spec(args: argparse.Namespace) -> PlantSpec:
    """The plant the options name, without its running options (`--params`, `--set`, `--mechanism`)."""
    return PlantSpec(**{"mechanism": DEFAULT_MECHANISM, **field_values(args, PLANT_OPTIONS, missing_ok=True)})


def plant_spec(args: argparse.Namespace, switches: tuple[tuple[float, str, tuple[str, ...]], ...] = ()) -> PlantSpec:
    """The whole plant the options name: `model_spec`'s, with `--meas-noise` (as given: None is the file's sensors),
    `--torque-noise`, `--delay` and `switches`."""
    return replace(model_spec(args), switches=switches, **field_values(args, NOISE_OPTIONS))


def plant_of(args: argparse.Namespace) -> PlantModel:
    """The compiled plant the command's plant options describe (the file, parameter set and `--set`s checked)."""
    return build(model_spec(args))


def args_mechanism(args: argparse.Namespace) -> Mechanism:
    """The mechanism the command's plant options describe (built once: the file, parameter set and `--set`s checked)."""
    return plant_of(args).mechanism


def plant_config(args: argparse.Namespace, plant: PlantModel | None = None) -> PlantConfig:
    """The plant's noise and delay options; with the compiled `plant`, its `--delay` checked against its timestep
    (a whole number of physics steps whose pipeline fits in memory) before any work."""
    resolve_meas_noise(args, plant.mechanism if plant is not None else None)
    config = PlantConfig(meas_noise_std=args.meas_noise, torque_noise_std=args.torque_noise, delay=args.delay)
    if plant is not None:
        config.delay_substeps(plant.model.opt.timestep)
    return config


def parse_init(text: str | None, mechanism: Mechanism | None = None) -> np.ndarray:
    """`--init JOINT=..,JOINT.vel=..` (None: the mechanism's start), refused (one line) where no episode can start."""
    typed: dict[int, str] = {}
    if text is None:
        x = np.asarray(mechanism.start if mechanism is not None else PAPER_START, dtype=float)
    else:
        x = parse_state(text, "--init", mechanism, typed)
    fields = list(mechanism.state_fields if mechanism is not None else STATE_FIELDS)
    for i, name in typed.items():
        fields[i] = name
    return check_initial_state(x, PlantConfig().max_speed, "--init", tuple(fields), mechanism.ranges if mechanism is not None else None)


def parse_target(text: str, mechanism: Mechanism | None = None) -> tuple[float, ...]:
    """`--target JOINT=..` (default all zeros, upright): positions only, since targets are held at rest."""
    target = parse_state(text, "--target", mechanism)
    n = len(target) // 2
    if np.any(target[n:] != 0):
        names = mechanism.joint_names if mechanism is not None else STATE_FIELDS[:2]
        raise ConfigError(f"--target names positions only ({', '.join(names)}): targets are held at rest")
    return tuple(float(v) for v in target[:n])


def positive(name: str, value: float) -> float:
    if not np.isfinite(value) or value <= 0:
        raise ConfigError(f"{name} must be > 0, got {value}")
    return value


def parse_state_bounds(texts: list[str], mechanism: Mechanism) -> dict[int, tuple[float, float]]:
    """`--state-bound JOINT=lo:hi` (repeatable, each may hold several comma-separated) into `{joint index: (lo, hi)}`.

    JOINT is a joint name (or `theta<i>`); an empty `lo` or `hi` is no bound on that side (`elbow=:0.5`, and
    `elbow=:` none at all, e.g. to drop a range the MJCF declares). Refused with one line: an unknown joint
    (the valid ones named), a value that is no number or NaN, `lo > hi`, a joint given twice.
    """
    n = mechanism.n
    names = mechanism.joint_names
    positions = {name: i for name, i in mechanism.aliases.items() if i < n}
    out: dict[int, tuple[float, float]] = {}
    for text in texts:
        for part in text.split(","):
            name, sep, rng = (s.strip() for s in part.partition("="))
            lo_s, colon, hi_s = (s.strip() for s in rng.partition(":"))
            if not sep or not colon:
                raise ConfigError(f"--state-bound {part.strip()!r}: expected JOINT=lo:hi (a side may be empty), e.g. {names[-1]}=-0.5:0.5")
            if name not in positions:
                raise ConfigError(f"--state-bound {part.strip()!r}: unknown joint {name!r}; valid joints: {', '.join(names)}")
            try:
                lo, hi = (float(lo_s) if lo_s else -np.inf), (float(hi_s) if hi_s else np.inf)
            except ValueError:
                raise ConfigError(f"--state-bound {part.strip()!r}: {rng!r} is not lo:hi in numbers") from None
            if np.isnan(lo) or np.isnan(hi) or lo == np.inf or hi == -np.inf:
                raise ConfigError(f"--state-bound {part.strip()!r}: bounds must be numbers (lo < inf, hi > -inf, no NaN)")
            if lo > hi:
                raise ConfigError(f"--state-bound {part.strip()!r}: lo {lo:g} > hi {hi:g}")
            idx = positions[name]
            if idx in out:
                raise ConfigError(f"--state-bound: joint {names[idx]!r} given twice")
            out[idx] = (lo, hi)
    return out
