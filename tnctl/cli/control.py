"""`tnctl control`: one closed-loop episode (TN-MPC + estimator, or a reference) into `.npz`, `.rrd`, JSON."""

from __future__ import annotations

import argparse
import dataclasses

import numpy as np

from tnctl.cli.binding import Option, add_options, field_flags, field_values, parse_floats
from tnctl.cli.commands import COMMANDS
from tnctl.cli.guards import check_duration
from tnctl.cli.live import close_live, open_live
from tnctl.cli.options import (
    DURATION,
    ESTIMATOR_FILE,
    SEED,
    TypedName,
    add_episode_args,
    add_estimator_config_arg,
    add_live_args,
    add_model_option,
    add_output_args,
    add_plant_args,
    add_seed_arg,
    check_outputs,
    model_option,
    name_fields,
    parse_init,
    parse_state_bounds,
    parse_target,
    plant_config,
    plant_of,
)
from tnctl.cli.progress import Progress
from tnctl.cli.signals import takes_sigterm
from tnctl.cli.switches import switches_from_args
from tnctl.control.assembly import ESTIMATORS, closed_loop_estimator_config
from tnctl.control.mpc_config import MPCConfig
from tnctl.control.swingup import DEFAULT_SECONDS, TASKS, SwingUpConfig, hanging
from tnctl.estimation.config import EstimatorConfig
from tnctl.experiments.closed_loop import run_control, write_outputs
from tnctl.experiments.control_settings import BYTES_PER_STEP, LOOP_CONTROLLERS, ControlSettings, with_estimator_file
from tnctl.sim.conventions import CONTROL_PERIOD
from tnctl.sim.errors import ConfigError
from tnctl.sim.mechanism import Mechanism
from tnctl.sim.model import PlantSpec
from tnctl.sim.pacing import describe as describe_pacing
from tnctl.sim.plant_server import describe as describe_session

_DEFAULT_MPC = MPCConfig()

#: The options that set one `ControlSettings` field each (`tnctl.cli.binding`); the others (the start and target by
#: joint name, the noises, the weights sized to the mechanism, the switch, the bounds) are parsed below.
OPTIONS = (
    Option("controller", "--controller", "mpc (Tustin-Net MPC on the estimator's state, default), mpc-analytic (the same MPC on "
           "the design model, full state) or lqr (full-state LQR on the design model; the design model is the analytic one on the "
           "double pendulum, MuJoCo's equations on other mechanisms)", "str"),
    Option("estimator", "--estimator", "state estimator of --controller mpc: ukf (default), ekf, jukf (adaptive UKF adapting the "
           "TN's last layer: the adaptive MPC), or none (the true state)", "str"),
    Option("realtime", "--realtime", f"pace the loop to the control period on the wall clock ({CONTROL_PERIOD * 1e3:g} ms a step); "
           "--json reports deadline misses, period jitter and slack (default: as fast as possible)", "on"),
    Option("plant_url", "--plant", "run on a plant served in another process (tnctl plant serve; docs/remote.md) instead of one in "
           "this process; its start, noise and switches are the server's (default: in this process)", "str", "tcp://HOST:PORT"),
    Option("task", "--task", "balance (hold the target from --init, default) or swingup (from hanging at rest unless --init: an "
           "iLQR plan on the controller's model, tracked on the estimate, then the MPC balances)", "str"),
    model_option("model folder for --controller mpc: a Tustin-Net, rigid-body or residual one"),
    Option("plant_sets", "--plant-set", "override of the plant alone, after the --set ones: the controller is designed without it "
           "(repeatable)", "append", "KIND/NAME/ATTR=VALUE"),
)  # fmt: skip
#: The MPC's options that set one `MPCConfig` field each (its weights are sized to the mechanism: parsed below).
MPC_OPTIONS = (
    Option("horizon", "--horizon", "prediction horizon in steps (default {default})", "int"),
    Option("terminal", "--no-terminal", "weight the last predicted state with Q instead of the Riccati P", "off"),
    Option("iterations", "--iterations", "Gauss-Newton iterations per step (default {default})", "int"),
)
#: The adaptation's options, one `EstimatorConfig` field each (None: not given, the estimator's own value stays).
ADAPT_OPTIONS = (
    Option("adapt", "--adapt", "what to adapt: on a Tustin-Net its head parameters, all (default), biases, weights, bias:elbow, "
           "weight:shoulder:0-9, ...; on a rigid-body model physical quantities, all (default: every one not 0), mass:link2, "
           "com:link2, inertia:link1, damping:shoulder, armature:elbow, frictionloss:elbow, or a quantity alone for every body or "
           "joint (mass, damping, ...)", "str"),
    Option("psi_Q", "--psi-q", "random-walk variance of psi per step (a Tustin-Net's)", metavar="VAR"),
    Option("psi_P0", "--psi-p0", "initial variance of psi (a Tustin-Net's)", metavar="VAR"),
    Option("phys_Q", "--phys-q", "random-walk variance per step of each adapted quantity's log-factor (a rigid-body model's; default "
           "1e-07)", metavar="VAR"),
    Option("phys_P0", "--phys-p0", "initial variance of each log-factor (a rigid-body model's; default 0.04, a 20%% spread)",
           metavar="VAR"),
)  # fmt: skip
BY_FIELD = {opt.field: opt for opt in OPTIONS}
MPC_BY_FIELD = {opt.field: opt for opt in MPC_OPTIONS}


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("control", help=COMMANDS["control"])
    defaults = ControlSettings.__dataclass_fields__  # the class's own defaults (an instance would resolve the mechanism's)
    own = argparse.Namespace(**{name: defaults[name].default for name in BY_FIELD})
    add_options(p, (BY_FIELD["controller"], BY_FIELD["estimator"]), own)
    # fmt: off
    p.add_argument("--estimator-noise", type=float, default=None, metavar="STD",
                   help="the measurement noise std the estimator's R assumes, rad or m (default: --meas-noise when given and > 0, "
                   "else the file's sensors, else 0.002)")
    add_model_option(p, BY_FIELD["model"])
    add_episode_args(p, "; the estimator starts from zero", target="target positions by joint, held at rest (default upright)")
    add_plant_args(p)
    add_options(p, (BY_FIELD["plant_sets"],), own)
    add_seed_arg(p)
    add_options(p, (BY_FIELD["realtime"], BY_FIELD["plant_url"]), own)
    sw = p.add_argument_group("mid-episode plant change (the controller is not told)")
    sw.add_argument("--switch-at", type=float, default=None, metavar="S", help="time of the switch, s (inside the episode)")
    sw.add_argument("--switch-params", default=None, metavar="NAME|PATH", action=TypedName,
                    help="parameter set the plant switches to (e.g. changed)")
    sw.add_argument("--switch-set", action="append", default=[], metavar="KIND/NAME/ATTR=VALUE",
                    help="override applied at the switch, on top of the plant's own overrides unless --switch-params is given (repeatable)")
    add_estimator_config_arg(p)
    su = p.add_argument_group("swing-up (docs/control.md, \"Swing-up\")")
    add_options(su, (BY_FIELD["task"],), own)
    su.add_argument("--swing-time", type=float, default=None, metavar="S",
                    help=f"length of the swing-up plan, s (default: the file's swingup_seconds, else {DEFAULT_SECONDS:g}; the plan must "
                    "reach the target within it)")
    ad = p.add_argument_group("adaptation (--estimator jukf)")
    add_options(ad, ADAPT_OPTIONS, None)  # None: the estimator's own, or the file's
    m = p.add_argument_group("MPC (--q and --r weigh the LQR too)")
    add_options(m, (MPC_BY_FIELD["horizon"],), _DEFAULT_MPC)
    m.add_argument("--q", default=None, metavar="Q1,..,Q2n",
                   help="state weights, positions then velocities (default: the file's control_q, else 10 per position, 1 per "
                   "velocity: 10,10,1,1 on the double pendulum)")
    m.add_argument("--r", default=None, metavar="R1,..,Rm",
                   help="effort weights on u - u_ss, one per actuator (default: the file's control_r, else 1 each; the cart's 1e-4)")
    m.add_argument("--r-rate", default=None, metavar="S1,..,Sm", help="torque increment weights, one per actuator (default 0 each)")
    add_options(m, (MPC_BY_FIELD["terminal"], MPC_BY_FIELD["iterations"]), _DEFAULT_MPC)
    c = p.add_argument_group("MPC constraints (besides the torque limits; not for --controller lqr)")
    c.add_argument("--state-bound", dest="state_bounds", action="append", default=[], metavar="JOINT=lo:hi",
                   help="soft bound on a joint's predicted position (rad, or m on a slide), either side may be empty: elbow=-0.5:0.5, "
                   "shoulder=:1; JOINT=: drops one; repeatable or comma-separated (default: the ranges the MJCF declares)")
    c.add_argument("--no-state-constraints", action="store_true",
                   help="no state bounds at all, not even the ranges the MJCF declares")
    c.add_argument("--du-max", default=None, metavar="D[,D...]",
                   help="largest torque change per control step, N m (N on a slide): one for all actuators or one each (default: none)")
    # fmt: on
    add_output_args(
        p,
        npz="arrays: time, true_state, estimate, measurement, torque",
        rrd="rerun recording with estimates and MPC predictions",
        json="metrics and settings as JSON",
    )  # fmt: skip
    add_live_args(p)
    declared = field_flags((*OPTIONS, DURATION, SEED, ESTIMATOR_FILE), ControlSettings) | field_flags(MPC_OPTIONS, MPCConfig)
    name_fields(p, declared | field_flags(ADAPT_OPTIONS, EstimatorConfig))
    name_fields(
        p,
        {
            "MPCConfig.q": "--q", "MPCConfig.r_rate": "--r-rate", "MPCConfig.r": "--r", "LQRConfig.q": "--q", "LQRConfig.r": "--r",
            "ControlSettings.init": "--init", "ControlSettings.target": "--target", "ControlSettings.estimator_noise": "--estimator-noise",
            "MPCConfig.du_max": "--du-max", "MPCConfig.state_lo": "--state-bound", "MPCConfig.state_hi": "--state-bound",
            "MPCConfig.terminal=False": "--no-terminal", "PlantSpec.switches": "--switch-at",
            "PlantSpec.switches.params": "--switch-params", "PlantSpec.switches.sets": "--switch-set",
            "SwingUpConfig.seconds": "--swing-time", "ControlSettings.swingup": "--swing-time",
        },
    )  # fmt: skip
    p.set_defaults(func=run)


def settings_from_args(args: argparse.Namespace) -> ControlSettings:
    if args.controller not in LOOP_CONTROLLERS:
        raise ConfigError(f"unknown --controller {args.controller!r}; valid: {', '.join(LOOP_CONTROLLERS)}")
    if args.estimator not in ESTIMATORS:
        raise ConfigError(f"unknown --estimator {args.estimator!r}; valid: {', '.join(ESTIMATORS)}")
    if args.plant_url is not None:
        given_options = (("--init", args.init is not None), ("--meas-noise", args.meas_noise is not None), ("--seed", args.seed != 0))
        for option, given in given_options:
            if given:
                raise ConfigError(f"{option} is the served plant's: give it to tnctl plant serve, not with --plant")
    _check_lqr_options(args)
    plant = plant_of(args)
    mech = plant.mechanism
    given_noise = args.meas_noise  # None: the mechanism's sensors, resolved by the settings as by the command line
    plant_config(args, plant)  # the noise and delay options, checked before any work
    n, m = mech.n, mech.m
    q_default, r_default = mech.weights()  # the file's, else 10 per position, 1 per velocity and actuator
    q = parse_floats(args.q, "--q", 2 * n) if args.q is not None else q_default
    r = parse_floats(args.r, "--r", m) if args.r is not None else r_default
    r_rate = parse_floats(args.r_rate, "--r-rate", m) if args.r_rate is not None else (0.0,) * m
    if args.task not in TASKS:
        raise ConfigError(f"unknown --task {args.task!r}; valid: {', '.join(TASKS)}")
    if args.swing_time is not None and args.task != "swingup":
        raise ConfigError("--swing-time is the length of --task swingup's plan; this run balances")
    swing = SwingUpConfig() if args.swing_time is None else SwingUpConfig(seconds=args.swing_time)
    x0 = hanging(mech.n, mech.angular) if args.task == "swingup" and args.init is None else parse_init(args.init, mech)
    target = parse_target(args.target, mech)
    state_lo, state_hi = state_bounds_from_args(args, mech, x0, target)
    du_max = du_max_from_args(args, m)
    mpc = MPCConfig(q=q, r=r, r_rate=r_rate, state_lo=state_lo, state_hi=state_hi, du_max=du_max, **field_values(args, MPC_OPTIONS))
    est_cfg = with_estimator_file(closed_loop_estimator_config(), args.estimator_config_file)
    estimates = args.controller == "mpc" and args.estimator != "none"
    if args.estimator_noise is not None and not estimates:
        raise ConfigError("--estimator-noise tells the estimator of --controller mpc (not --estimator none) the noise")
    told = given_noise if estimates and given_noise else None  # --meas-noise tells the estimator too, as in estimate
    estimator_noise = args.estimator_noise if args.estimator_noise is not None else told
    adapt = {k: v for k, v in field_values(args, ADAPT_OPTIONS).items() if v is not None}
    if adapt and args.estimator != "jukf":
        raise ConfigError("--adapt, --psi-q, --psi-p0, --phys-q and --phys-p0 configure --estimator jukf")
    if adapt and args.controller == "mpc":
        _check_adaptation_options(args, mech)
    if adapt:
        est_cfg = dataclasses.replace(est_cfg, **adapt)
    spec = PlantSpec(
        params=args.params, sets=tuple(args.sets), mechanism=args.mechanism, meas_noise=given_noise, torque_noise=args.torque_noise,
        delay=args.delay, switches=switches_from_args(args),
    )  # fmt: skip
    return ControlSettings(
        plant=spec, init=tuple(x0), target=target,
        estimator_noise=estimator_noise, mpc=mpc, estimator_config=est_cfg, swingup=swing,
        **field_values(args, (*OPTIONS, DURATION, SEED, ESTIMATOR_FILE)),
    )  # fmt: skip


#: The MPC's options that the LQR has no use for (its `--q` and `--r` are the LQR's too), with their defaults.
_MPC_ONLY = (("--horizon", "horizon", _DEFAULT_MPC.horizon), ("--iterations", "iterations", _DEFAULT_MPC.iterations),
             ("--r-rate", "r_rate", None), ("--no-terminal", "terminal", True))  # fmt: skip


def _check_lqr_options(args: argparse.Namespace) -> None:
    """Refuse the MPC's own options with `--controller lqr`, which would ignore them."""
    if args.controller != "lqr":
        return
    given = [option for option, dest, default in _MPC_ONLY if getattr(args, dest) != default]
    if given:
        raise ConfigError(f"{', '.join(given)} configure the MPC; --controller lqr has a gain, no horizon (give --controller mpc)")


def _check_adaptation_options(args: argparse.Namespace, mech: Mechanism) -> None:
    """Refuse the adaptation options of the other kind of model: `--psi-q`/`--psi-p0` adapt a Tustin-Net's head,
    `--phys-q`/`--phys-p0` a rigid-body model's physical quantities; the model that runs has one or the other."""
    from tnctl.experiments.closed_loop import default_model
    from tnctl.models.checkpoint import read_config

    path = args.model if args.model is not None else default_model(mech, args.mechanism)
    rigid = read_config(path).get("arch") == "rigid"
    wrong = [opt.flag for opt in ADAPT_OPTIONS[1:] if getattr(args, opt.field) is not None and opt.field.startswith("phys") != rigid]
    if wrong:
        kind = "a rigid-body model (adapt it with --phys-q, --phys-p0)" if rigid else "a Tustin-Net (adapt it with --psi-q, --psi-p0)"
        raise ConfigError(f"{', '.join(wrong)}: the model {path} is {kind}")


def state_bounds_from_args(
    args: argparse.Namespace, mech: Mechanism, x0: np.ndarray, target: tuple[float, ...]
) -> tuple[tuple[float, ...] | None, tuple[float, ...] | None]:
    """The MPC's position bounds `(lo (n,), hi (n,))` (None, None: none): the MJCF's joint ranges, then
    `--state-bound` on top; none with `--no-state-constraints` or for the LQR. Refused with one line: a bound
    that excludes the start (`--init`) or the target, `--state-bound` with `--no-state-constraints` or the LQR."""
    given = parse_state_bounds(args.state_bounds, mech)
    if args.state_bounds and args.no_state_constraints:
        raise ConfigError("--state-bound and --no-state-constraints contradict each other; give one")
    if args.controller == "lqr":
        if args.state_bounds or args.du_max is not None or args.no_state_constraints:
            named = [o for o, v in (("--state-bound", args.state_bounds), ("--du-max", args.du_max is not None),
                                    ("--no-state-constraints", args.no_state_constraints)) if v]  # fmt: skip
            raise ConfigError(f"{', '.join(named)}: --controller lqr has no constraints but the torque limits")
        return None, None
    lo = np.array([r[0] for r in mech.ranges], dtype=float)
    hi = np.array([r[1] for r in mech.ranges], dtype=float)
    if args.no_state_constraints:
        if not (np.isfinite(lo).any() or np.isfinite(hi).any()):
            raise ConfigError(f"--no-state-constraints: {mech.name} declares no joint ranges, so there are no state bounds to drop")
        return None, None
    origin = ["the MJCF's range"] * mech.n
    for i, (a, b) in given.items():
        lo[i], hi[i], origin[i] = a, b, f"--state-bound {mech.joint_names[i]}={_bound(a)}:{_bound(b)}"
    for i, name in enumerate(mech.joint_names):
        for what, value in (("the start (--init)", x0[i]), ("the target (--target)", target[i])):
            if not lo[i] <= value <= hi[i]:
                raise ConfigError(f"{origin[i]} [{lo[i]:g}, {hi[i]:g}] excludes {what}: {name}={value:g}")
    if not (np.isfinite(lo).any() or np.isfinite(hi).any()):
        return None, None
    return tuple(lo.tolist()), tuple(hi.tolist())


def _bound(v: float) -> str:
    return "" if not np.isfinite(v) else f"{v:g}"


def du_max_from_args(args: argparse.Namespace, m: int) -> tuple[float, ...] | None:
    """`--du-max D` (all actuators) or `D1,..,Dm`, each >= 0 (inf: none), N m per step; None without it."""
    if args.du_max is None:
        return None
    vals = parse_floats(args.du_max, "--du-max")
    if len(vals) not in (1, m):
        want = "1 number" if m == 1 else f"1 or {m} (one per actuator) comma-separated numbers"
        raise ConfigError(f"--du-max {args.du_max!r}: expected {want}, got {len(vals)}")
    if not all(v >= 0 for v in vals):  # also NaN
        raise ConfigError(f"--du-max {args.du_max!r}: torque steps must be >= 0 (N m, or N on a slide)")
    return vals * m if len(vals) == 1 else vals


@takes_sigterm
def run(args: argparse.Namespace) -> int:
    settings = settings_from_args(args)
    n = check_duration(settings.duration, CONTROL_PERIOD, BYTES_PER_STEP)
    check_outputs(args)
    live = open_live(args, "control")
    label = settings.label()
    with Progress(n, f"control ({label})") as bar:
        result = run_control(settings, progress=bar.update, live=live)
    write_outputs(result, npz=args.out, rrd=args.rrd, json=args.json, live=live)
    met = result.metrics
    mech = result.plant.mechanism
    units = dict(zip(mech.joint_names, mech.position_units, strict=True))
    final = " ".join(f"{j}={v:+.4f}" + ("" if all(mech.angular) else f" {units.get(j, '')}") for j, v in met["final_error"].items())
    final += " rad" if all(mech.angular) else ""
    head = "success" if met["success"] else "FAILED"
    judged = ", judged on its estimate: the plant reports no true state" if met["scored_on"] == "estimate" else ""
    why = f"settled {met['settle_time_s']:.2f} s" if met["success"] else met["failure_reason"]
    if "swingup" in met:
        sw = met["swingup"]
        reached = f"in the band first at {sw['swingup_time_s']:.2f} s" if sw["swingup_time_s"] is not None else "never in the band"
        why = f"swing-up {reached} (plan {sw['plan_s']:g} s, planned in {sw['planning_wall_s']:.1f} s), {why}"
    print(
        f"{head} ({label}{judged}): {why}; final error {final}, cost {_cost(met['cost'])}, "
        f"saturated {100 * met['torque_saturation_fraction']:.1f}% of steps, fallbacks {met['fallbacks']}, "
        f"step {met['step_ms_median']:.3f} ms median / {met['step_ms_p95']:.3f} ms p95"
    )
    for path in (args.out, args.rrd, args.json):
        if path:
            print(f"wrote {path}")
    if met["realtime"] is not None:
        print(describe_pacing(met["realtime"]))
    if met["remote"] is not None:
        remote = met["remote"]
        said = describe_session(remote["server"]) if remote["server"] is not None else "no session summary"
        print(f"plant at {remote['url']}: {said}; {remote['skipped']} stale observations skipped")
    if args.rrd:
        print(f"view with: rerun {args.rrd}")
    close_live(live)  # last: with --serve it waits for Ctrl-C, the report out before it
    return 0 if met["success"] else 1


def _cost(cost: float | None) -> str:
    return "n/a (diverged)" if cost is None else f"{cost:.3f}"
