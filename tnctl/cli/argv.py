"""The command lines that give a settings object: the other direction of each command's parsing.

Each function names the options of one command (`tnctl control`, `estimate`, `evaluate`, `collect`) and leaves the
defaults out, so that parsing its result gives the same settings back (tests/test_layout.py and
tests/test_one_episode.py check the round trip). The option names live here, in the CLI, beside the parsers; the
library's settings know none of them. `experiment_argv` is what `tnctl experiment` records for each run.
"""

from __future__ import annotations

import math
from dataclasses import asdict, replace
from pathlib import Path

from tnctl.cli.binding import argv_of
from tnctl.cli.collect import OPTIONS as COLLECT_OPTIONS
from tnctl.cli.control import ADAPT_OPTIONS
from tnctl.cli.control import BY_FIELD as OWN
from tnctl.cli.control import MPC_BY_FIELD as MPC
from tnctl.cli.estimate import OPTIONS as ESTIMATE_OPTIONS
from tnctl.cli.evaluate import MODEL as EVALUATE_MODEL
from tnctl.cli.evaluate import OPTIONS as EVALUATE_OPTIONS
from tnctl.cli.options import DURATION, ESTIMATOR_FILE, NOISE_OPTIONS, PLANT_OPTIONS, SEED
from tnctl.control.mpc_config import MPCConfig
from tnctl.experiments.control_settings import ControlSettings, design_mechanism, with_estimator_file
from tnctl.experiments.estimation import EstimationSettings
from tnctl.experiments.paper import DatasetRun, Experiment
from tnctl.experiments.prediction import PredictionSettings
from tnctl.learning.collect_config import CollectConfig
from tnctl.sim.conventions import format_number, format_state, index_fields
from tnctl.sim.model import PlantSpec


def _bound(v: float) -> str:
    """A bound as `--state-bound` writes it: empty when infinite (no bound on that side)."""
    return format_number(v) if math.isfinite(v) else ""


def control_argv(settings: ControlSettings) -> list[str]:
    """The `tnctl control` options that give `settings` (defaults left out).

    Raises:
        ValueError: a setting the command line cannot express (an MPC or estimator option without an option of
            its own, more than one switch).
    """
    s = settings
    base, plant = ControlSettings(), s.plant
    d = ControlSettings(plant=plant.model(), controller=s.controller)  # its defaults
    out: list[str] = []
    out += argv_of(plant, PLANT_OPTIONS[:2], base.plant)  # --mechanism, --params
    out += argv_of(s, (OWN["controller"], OWN["estimator"]), base)
    out += argv_of(s, (OWN["model"], OWN["plant_url"]), base)
    out += argv_of(plant, PLANT_OPTIONS[2:], base.plant) + argv_of(s, (OWN["plant_sets"],), base)
    n = len(s.target)
    fields = design_mechanism(plant.mechanism, plant.params, plant.sets).state_fields  # named by its joints
    if s.init != d.init:
        out += ["--init", format_state(s.init, fields)]
    if s.target != (0.0,) * n:
        out += ["--target", format_state(s.target, fields[:n])]
    out += argv_of(s, (DURATION, SEED), d)
    out += argv_of(plant, NOISE_OPTIONS[1:], d.plant)  # --torque-noise, --delay
    # The command line's default noise is the mechanism's declared one (`Mechanism.sensor_noise`), as here.
    noise = plant.meas_noise
    said_noise = noise is not None and noise != plant.resolved_meas_noise(default=True)
    if noise is not None and said_noise:
        out += ["--meas-noise", format_number(noise)]
    estimates = s.controller == "mpc" and s.estimator != "none"
    implied = noise if said_noise and noise and estimates else None  # what --meas-noise tells it
    if s.estimator_noise != implied:
        out += ["--estimator-noise", format_number(s.estimator_noise or plant.resolved_meas_noise(default=True))]
    m, dm = s.mpc, d.mpc
    out += argv_of(m, (MPC["horizon"], MPC["iterations"]), dm)
    for name in ("q", "r", "r_rate"):
        if getattr(m, name) != getattr(dm, name):
            out += [f"--{name.replace('_', '-')}", ",".join(map(format_number, getattr(m, name)))]
    out += argv_of(m, (MPC["terminal"],), dm) + argv_of(s, (OWN["realtime"],), base)
    out += _constraint_argv(m, fields[:n], d.mpc)
    said = {"horizon", "iterations", "q", "r", "r_rate", "terminal", "state_lo", "state_hi", "du_max"}
    rest = {k for k in asdict(m) if asdict(m)[k] != asdict(dm)[k]} - said
    de_cfg = d.estimator_config
    if s.estimator_config_file is not None:
        out += ["--estimator-config", s.estimator_config_file]
        de_cfg = with_estimator_file(de_cfg, s.estimator_config_file)
    e, de = asdict(s.estimator_config), asdict(de_cfg)
    out += argv_of(s.estimator_config, ADAPT_OPTIONS, de_cfg)
    rest |= {f"estimator_config.{k}" for k in e if e[k] != de[k] and k not in {opt.field for opt in ADAPT_OPTIONS}}
    if s.analytic_substeps != d.analytic_substeps:
        rest.add("analytic_substeps")
    if len(plant.switches) > 1:
        rest.add("switches (more than one)")
    if s.task != base.task:
        out += argv_of(s, (OWN["task"],), base)
        ds = ControlSettings(plant=plant.model(), controller=s.controller, task=s.task).swingup  # the mechanism's
        if s.swingup.seconds != ds.seconds:
            out += ["--swing-time", format_number(s.swingup.length)]
        if replace(s.swingup, seconds=ds.seconds) != ds:
            rest.add("swingup (other than its seconds)")
    if rest:
        raise ValueError(f"no tnctl control option for {', '.join(sorted(rest))}")
    for t, params, sets in plant.switches:
        out += ["--switch-at", format_number(t), "--switch-params", params or "nominal", *[x for v in sets for x in ("--switch-set", v)]]
    return out


def _constraint_argv(m: MPCConfig, joints: tuple[str, ...], default: MPCConfig) -> list[str]:
    """Bounds other than the mechanism's (`default`): `--state-bound` for every joint, or `--no-state-constraints`
    where the settings have none but the mechanism declares ranges; and `--du-max`."""
    out: list[str] = []
    if (m.state_lo, m.state_hi) == (default.state_lo, default.state_hi):
        pass
    elif m.state_lo is not None or m.state_hi is not None:
        lo = m.state_lo or (-math.inf,) * len(joints)
        hi = m.state_hi or (math.inf,) * len(joints)
        out += ["--state-bound", ",".join(f"{j}={_bound(a)}:{_bound(b)}" for j, a, b in zip(joints, lo, hi, strict=True))]
    else:
        out.append("--no-state-constraints")
    if m.du_max is not None:
        out += ["--du-max", ",".join(map(format_number, m.du_max))]
    return out


def estimate_argv(settings: EstimationSettings) -> list[str]:
    """The `tnctl estimate` options that give `settings` (defaults left out)."""
    if settings.plant.switches:
        raise ValueError("no tnctl estimate option for plant.switches")
    s, d = settings, EstimationSettings()
    out = argv_of(s.plant, (*PLANT_OPTIONS, *NOISE_OPTIONS), PlantSpec())
    out += ["--init", format_state(s.init, index_fields(len(s.init) // 2))] if s.init != d.init else []
    out += ["--model", str(s.model)] if s.model is not None else []
    out += argv_of(s, (DURATION, SEED, ESTIMATOR_FILE), d)
    return out + argv_of(s, ESTIMATE_OPTIONS, d)


def evaluate_argv(settings: PredictionSettings) -> list[str]:
    """The `tnctl evaluate` options that give `settings` (defaults left out; `--data` first)."""
    options = (EVALUATE_MODEL, *EVALUATE_OPTIONS)
    return ["--data", str(settings.data), *argv_of(settings, options, PredictionSettings(data=settings.data))]


def collect_argv(run: DatasetRun) -> list[str]:
    """The `tnctl collect` options that give this dataset (defaults left out)."""
    return ["--seed", str(run.seed), *argv_of(run.config, COLLECT_OPTIONS, CollectConfig())]


def experiment_argv(exp: Experiment, folder: Path, dataset: Path) -> list[str]:
    """The command line that reproduces one of `tnctl experiment`'s runs from the shell, its outputs under `folder`."""
    s = exp.settings
    if isinstance(s, DatasetRun):
        return ["collect", *collect_argv(s), "--out", str(dataset), "--force"]
    if isinstance(s, PredictionSettings):
        opts = evaluate_argv(replace(s, data=str(dataset)))
        return ["evaluate", *opts, "--json", str(folder / "metrics.json"), "--rrd", str(folder / f"{exp.name}.rrd"), "--plots", str(folder)]
    outputs = ["--json", str(folder / "metrics.json"), "--rrd", str(folder / f"{exp.name}.rrd")]
    if isinstance(s, EstimationSettings):
        return ["estimate", *estimate_argv(s), *outputs, "--plots", str(folder)]
    return ["control", *control_argv(s), *outputs, "--out", str(folder / f"{exp.name}.npz")]
