"""`tnctl plant serve`: a MuJoCo plant behind a TCP socket at wall-clock pace, for `tnctl control --plant tcp://HOST:PORT`
(the protocol: docs/remote.md)."""

from __future__ import annotations

import argparse
import math

from tnctl.cli.binding import Option, add_options, field_flags, field_values
from tnctl.cli.commands import COMMANDS
from tnctl.cli.options import TypedName, add_plant_args, add_seed_arg, model_spec, name_fields, parse_init, plant_config, plant_spec
from tnctl.cli.signals import interruption, stop_signals
from tnctl.cli.switches import switches_from_args
from tnctl.sim.conventions import CONTROL_PERIOD
from tnctl.sim.errors import ConfigError
from tnctl.sim.io import atomic_save_npz, atomic_write_json, check_writable
from tnctl.sim.model import build
from tnctl.sim.plant_server import PlantServer, ServerConfig, Session, describe
from tnctl.sim.remote import SAFE_ACTIONS

#: `--lockstep`'s default timeout, s: long enough for any controller's step on a busy machine.
LOCKSTEP_TIMEOUT = 1.0


#: The server's options that set one `ServerConfig` field each (`tnctl.cli.binding`; `--timeout-ms` is its `timeout` in
#: ms, parsed below), in the order of `--help` around `--timeout-ms`.
SOCKET_OPTIONS = (
    Option("port", "--port", "TCP port to listen on (0: any free one, printed at start)", "int", required=True),
    Option("host", "--host", "address to listen on (default {default}: this machine only; 0.0.0.0 opens it to the network)", "str"),
    Option("on_timeout", "--on-timeout", f"safe action for a late, missing or non-finite torque: {' or '.join(SAFE_ACTIONS)} (zero "
           "torque, or hold the last applied one; default {default})", "str"),
    Option("lockstep", "--lockstep", "do not pace: each period waits for its torque (up to --timeout-ms), so the episode runs as fast "
           "or as slowly as the client answers and equals the in-process one on any machine (a simulated plant only)", "on"),
    Option("true_state", "--no-true-state", "send NaN for the true state, as a hardware driver without a state sensor would: tnctl "
           "control then judges the run on its estimate (default: the simulation's true state)", "off"),
    Option("max_missed", "--max-missed", "end a session after K periods in a row without a valid torque (a stalled client; default "
           "{default})", "int", "K"),
    Option("max_duration", "--max-duration", "the longest episode a client may ask for, s (default {default})", metavar="S"),
)  # fmt: skip


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("plant", help=COMMANDS["plant"])
    psub = p.add_subparsers(dest="action", required=True, metavar="ACTION")
    s = psub.add_parser(
        "serve",
        help="run a MuJoCo plant at real time behind a socket, one episode per client (tnctl control --plant tcp://HOST:PORT)",
    )
    d = ServerConfig()
    # fmt: off
    net = s.add_argument_group("socket")
    add_options(net, SOCKET_OPTIONS[:3], d)
    net.add_argument("--timeout-ms", type=float, default=None, metavar="MS",
                     help=f"how long after an observation its torque may arrive, ms (default {d.timeout * 1e3:g}, "
                     f"below the {CONTROL_PERIOD * 1e3:g} ms period; {LOCKSTEP_TIMEOUT * 1e3:g} with --lockstep)")
    add_options(net, SOCKET_OPTIONS[3:], d)
    net.add_argument("--sessions", type=int, default=1, metavar="N",
                     help="episodes to serve before exiting, one client at a time (0: until interrupted; default 1)")
    # fmt: on
    add_plant_args(s)
    s.add_argument(
        "--init", default=None, metavar="JOINT=..,JOINT.vel=..",
        help="the state every episode starts from (default: the mechanism's start, the paper's on the double pendulum)",
    )  # fmt: skip
    add_seed_arg(s)
    sw = s.add_argument_group("mid-episode plant change (the client is not told)")
    sw.add_argument("--switch-at", type=float, default=None, metavar="S", help="time of the switch in every episode, s")
    sw.add_argument(
        "--switch-params", default=None, metavar="NAME|PATH", action=TypedName, help="parameter set the plant switches to (e.g. changed)"
    )
    sw.add_argument("--switch-set", action="append", default=[], metavar="KIND/NAME/ATTR=VALUE", help="override applied at the switch")
    out = s.add_argument_group("outputs")
    out.add_argument("--json", metavar="FILE", help="the sessions' summaries (outcome, counts, reply times, pacing), rewritten after each")
    out.add_argument(
        "--out",
        metavar="FILE.npz",
        help="the last completed episode's arrays (or the one Ctrl-C stopped, up to there): time, true_state, measurement, torque, "
        "commanded",
    )
    name_fields(s, field_flags(SOCKET_OPTIONS, ServerConfig) | {"ServerConfig.timeout": "--timeout-ms",
                    "PlantSpec.switches.params": "--switch-params", "PlantSpec.switches.sets": "--switch-set",
                    "PlantSpec.switches": "--switch-at"})  # fmt: skip
    s.set_defaults(func=run_serve)


def run_serve(args: argparse.Namespace) -> int:
    if args.sessions < 0:
        raise ConfigError(f"--sessions must be >= 0 (0: until interrupted), got {args.sessions}")
    for what, suffix in (("json", ".json"), ("out", ".npz")):
        if getattr(args, what):
            check_writable(getattr(args, what), f"--{what}", suffix)
    model = build(model_spec(args))
    plant_config(args, model)  # the noises and the delay: refused now, not at the first client
    spec = plant_spec(args, switches_from_args(args, math.inf))
    x0 = parse_init(args.init, model.mechanism)
    if args.timeout_ms is not None and not (0 < args.timeout_ms < (math.inf if args.lockstep else CONTROL_PERIOD * 1e3)):
        within = "> 0 ms" if args.lockstep else f"in (0, {CONTROL_PERIOD * 1e3:g}) ms (the physics step must fit in the period)"
        raise ConfigError(f"--timeout-ms must be {within}, got {args.timeout_ms:g}")
    timeout = args.timeout_ms / 1e3 if args.timeout_ms is not None else LOCKSTEP_TIMEOUT if args.lockstep else ServerConfig.timeout
    config = ServerConfig(timeout=timeout, **field_values(args, SOCKET_OPTIONS))
    server = PlantServer.from_spec(spec, x0, config, seed=args.seed)  # every session's noise from the same seed
    summaries: list[dict] = []

    def report(session: Session) -> None:
        summaries.append(session.summary())
        if session.outcome.startswith("refused"):  # no session: the server waits for the next client
            print(f"client {session.client} {session.outcome}", flush=True)
        else:
            done = sum(not s["outcome"].startswith("refused") for s in summaries)
            print(f"session {done} ({session.client}): {describe(session.summary())}", flush=True)
        if args.json:
            atomic_write_json(args.json, {"url": server.url, "mechanism": model.mechanism.name, "sessions": summaries})
        if args.out and session.arrays:
            atomic_save_npz(args.out, **session.arrays)

    what = f"{model.mechanism.name} ({spec.params}{''.join(' ' + s for s in spec.sets)})"
    what += ", lockstep" if args.lockstep else ""
    what += ", no true state" if not args.true_state else ""
    many = "until interrupted" if args.sessions == 0 else f"{args.sessions} session{'s' * (args.sessions > 1)}"
    print(f"serving {what} on {server.url}, {many}; a client: tnctl control --plant {server.url}", flush=True)
    stopped_by: list[int] = []

    def stop(signum: int) -> None:
        """Ctrl-C or SIGTERM: the session in progress ends at its next period and is reported; between sessions, at once."""
        stopped_by.append(signum)
        if not server.stop():
            raise interruption(signum)

    try:
        with stop_signals(stop):
            server.serve(args.sessions, on_session=report)
    finally:
        server.close()
    if stopped_by:
        raise interruption(stopped_by[0])
    return 0
