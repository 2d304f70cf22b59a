"""`tnctl simulate`: one headless episode (zero, LQR or random torques) into `.rrd`, `.npz`, JSON."""

from __future__ import annotations

import argparse

from tnctl.cli.binding import Option, add_options, field_flags, field_values
from tnctl.cli.commands import COMMANDS
from tnctl.cli.guards import check_duration
from tnctl.cli.live import close_live, open_live
from tnctl.cli.options import (
    DURATION,
    SEED,
    add_episode_args,
    add_live_args,
    add_output_args,
    add_plant_args,
    add_seed_arg,
    check_outputs,
    name_fields,
    parse_init,
    parse_target,
    plant_config,
    plant_of,
    plant_spec,
    resolve_meas_noise,
)
from tnctl.cli.progress import Progress
from tnctl.cli.signals import takes_sigterm
from tnctl.experiments.simulation import SIMPLE_CONTROLLERS, SimulationSettings, run_simulation, write_outputs
from tnctl.sim.conventions import CONTROL_PERIOD
from tnctl.sim.errors import ConfigError
from tnctl.sim.pacing import describe as describe_pacing

#: What one simulated control step costs to keep (the episode's arrays and the recording's copies), bytes, generously.
BYTES_PER_STEP = 2048


#: The options that set one `SimulationSettings` field each (`tnctl.cli.binding`), in the order of `--help`.
OPTIONS = (
    Option("controller", "--controller", f"one of {', '.join(SIMPLE_CONTROLLERS)} (default lqr: full-state LQR on the analytic model)",
           "str"),
    Option("release_at", "--release-at", "switch the controller off at this time: it then falls freely", metavar="S"),
    Option("realtime", "--realtime", f"pace the episode to the control period on the wall clock ({CONTROL_PERIOD * 1e3:g} ms a step); "
           "--json reports deadline misses, period jitter and slack (default: as fast as possible)", "on"),
)  # fmt: skip


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("simulate", help=COMMANDS["simulate"])
    d = SimulationSettings()
    add_options(p, OPTIONS[:1], d)
    add_episode_args(p, target="LQR target positions by joint, e.g. shoulder=0.1 (default upright)")
    add_options(p, OPTIONS[1:2], d)
    add_plant_args(p)
    add_seed_arg(p)
    add_options(p, OPTIONS[2:], d)
    add_output_args(p, rrd="rerun recording", npz="arrays: time, true_state, measurement, torque", json="summary as JSON")
    add_live_args(p)
    name_fields(
        p,
        {
            **field_flags(OPTIONS, SimulationSettings), "SimulationSettings.init": "--init", "SimulationSettings.target": "--target",
        },
    )  # fmt: skip
    p.set_defaults(func=run)


def settings_from_args(args: argparse.Namespace) -> SimulationSettings:
    """The episode the options describe, checked (one-line `ConfigError`) before any work."""
    if args.controller not in SIMPLE_CONTROLLERS:
        raise ConfigError(f"unknown --controller {args.controller!r}; valid: {', '.join(SIMPLE_CONTROLLERS)}")
    check_duration(args.duration, CONTROL_PERIOD, BYTES_PER_STEP)
    plant = plant_of(args)
    mech = plant.mechanism
    resolve_meas_noise(args, mech)
    settings = SimulationSettings(
        init=tuple(parse_init(args.init, mech)), target=parse_target(args.target, mech), plant=plant_spec(args),
        **field_values(args, (*OPTIONS, DURATION, SEED)),
    )  # fmt: skip
    plant_config(args, plant)  # noise and delay options checked before any output is
    return settings


@takes_sigterm
def run(args: argparse.Namespace) -> int:
    settings = settings_from_args(args)
    n = check_duration(settings.duration, CONTROL_PERIOD, BYTES_PER_STEP)
    check_outputs(args)
    live = open_live(args, "simulate")
    with Progress(n, "simulate") as bar:
        result = run_simulation(settings, progress=bar.update, live=live)
    write_outputs(result, rrd=args.rrd, npz=args.out, json=args.json, live=live)
    ep, fs, mech = result.episode, result.summary["final_state"], result.plant.mechanism
    if mech.all_angular:  # one unit for all: the line the hinge mechanisms always printed
        final = " ".join(f"{j}={fs[j]:+.4f}" for j in mech.joint_names) + " rad"
    else:
        final = " ".join(f"{j}={fs[j]:+.4f} {u}" for j, u in zip(mech.joint_names, mech.position_units, strict=True))
    effort = mech.effort_units[0] if len(set(mech.effort_units)) == 1 else "N m or N"
    print(
        f"{ep.status}: {result.summary['duration_s']:.2f} s, final {final}, "
        f"max |u|={max(result.summary['max_abs_torque'].values(), default=0.0):.3f} {effort}"
    )
    for t, event in ep.events:
        if event.startswith("diverged"):
            print(f"  at {t:.2f} s: {event}")
    if "realtime" in result.summary:
        print(describe_pacing(result.summary["realtime"]))
    for path in (args.rrd, args.out, args.json):
        if path:
            print(f"wrote {path}")
    if args.rrd:
        print(f"view with: rerun {args.rrd}")
    close_live(live)  # last: with --serve it waits for Ctrl-C, the report out before it
    return 0 if ep.status == "ok" else 1
