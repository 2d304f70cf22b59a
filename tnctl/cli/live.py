"""The live view a command's flags ask for (`options.add_live_args`): checked, opened before the run, closed after it
(docs/recordings.md, "Live viewing")."""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path
from typing import TYPE_CHECKING

from tnctl.sim.errors import ConfigError

if TYPE_CHECKING:
    from collections.abc import Callable

    from tnctl.viz.live import LiveStream
    from tnctl.viz.live_config import LiveConfig

_MODES = ("connect", "serve", "spawn")
#: What a viewer that is not there does (`--on-no-viewer`): the run goes on without it, or stops before it starts.
ON_NO_VIEWER = ("continue", "stop")


def live_config(args: argparse.Namespace) -> LiveConfig | None:
    """The live view of the flags (None: none, the default). Refused with one line: `--stdout` (tnctl's report is
    on stdout), an unknown `--on-no-viewer`, `--spawn` with `--headless`, two ways at once, `--url` with `--serve`
    or `--spawn`, a bad URL."""
    from tnctl.viz.live_config import LiveConfig

    if args.on_no_viewer not in ON_NO_VIEWER:
        raise ConfigError(f"--on-no-viewer {args.on_no_viewer!r}: valid: {', '.join(ON_NO_VIEWER)}")
    if args.live_every < 1:  # also without a live view: a bad value is a mistake whether or not it is used
        raise ConfigError(f"--live-every must be a whole number of control steps >= 1, got {args.live_every}")
    if getattr(args, "stdout", False):
        raise ConfigError("--stdout: tnctl prints its report on stdout; save with --save FILE, stream with --connect, --serve or --spawn")
    if args.spawn and args.headless:
        raise ConfigError("--spawn starts a viewer, --headless (the default) starts none; give one")
    modes = [m for m in _MODES if getattr(args, m)]
    if args.url is not None and not modes:
        modes = ["connect"]  # --url names a viewer to connect to
    if len(modes) > 1:
        raise ConfigError(f"{' and '.join('--' + m for m in modes)}: one way to view live at a time; give one")
    if not modes:
        return None
    return LiveConfig(mode=modes[0], url=args.url, every=args.live_every)


def _problem(cfg: LiveConfig) -> str | None:
    """Why no viewer will take the stream, checked with a TCP connect (rerun's client would buffer silently); None: fine."""
    from tnctl.viz.live_config import viewer_address, viewer_listening

    if cfg.mode == "connect" and not viewer_listening(cfg.target):
        host, port = viewer_address(cfg.target)
        return f"no rerun viewer at {cfg.target} (nothing accepts connections at {host}:{port})"
    return None


def _start(cfg: LiveConfig, name: str) -> tuple[LiveStream | None, str | None]:
    from tnctl.viz.live import LiveStream, one_line

    try:
        return LiveStream(cfg, name=name), None
    except Exception as err:  # rerun's own errors (a port in use, no viewer to spawn) are RuntimeErrors without a type of their own
        return None, f"cannot start the live view (--{cfg.mode}): {one_line(err)}"


def _absent(args: argparse.Namespace, problem: str) -> None:
    """The one line of a viewer that is not there: a `ConfigError` with `--on-no-viewer stop`, else said on stderr."""
    if args.on_no_viewer == "stop":
        raise ConfigError(f"{problem}; stopped before the run (--on-no-viewer stop), nothing written")
    print(f"tnctl: {problem}; the run goes on without a live view (--on-no-viewer stop: stop instead)", file=sys.stderr)


def open_live(args: argparse.Namespace, command: str) -> LiveStream | None:
    """The live stream of the flags, ready before the run (None: none asked for, or no viewer and `--on-no-viewer
    continue`). A viewer that is not there is said in one line; with `--on-no-viewer stop` that line is a
    `ConfigError` (exit 2, nothing written)."""
    cfg = live_config(args)
    if cfg is None:
        return None
    name = Path(args.rrd).stem if getattr(args, "rrd", None) else command
    problem = _problem(cfg)
    live = None
    if problem is None:
        live, problem = _start(cfg, name)
    if live is None:
        _absent(args, problem or "no live view")
        return None
    if cfg.mode == "serve":
        print(f"tnctl: serving the run live at {live.where} (open it with: rerun {live.where}; in a browser: {live.web})", file=sys.stderr)
    return live


def live_streams(args: argparse.Namespace) -> Callable[[str], LiveStream | None] | None:
    """For a command of several runs (`tnctl experiment`): the viewer checked once, then one live stream per run,
    named after it (None: no live view). `--serve` (one server per run) and `--save` (the runs' files go into
    `--out`) are refused with one line."""
    cfg = live_config(args)
    if getattr(args, "save", None):
        raise ConfigError("--save: this command writes each run's recording into --out")
    if cfg is None:
        return None
    if cfg.mode == "serve":
        raise ConfigError("--serve serves one run; this command runs several: stream them with --connect (or --spawn)")
    problem = _problem(cfg)
    if problem is not None:
        _absent(args, problem)
        return None

    def start(name: str) -> LiveStream | None:
        live, why = _start(cfg, name)
        if why:
            print(f"tnctl: {why}; {name} runs without a live view", file=sys.stderr)
        return live

    return start


def close_live(live: LiveStream | None) -> None:
    """After the run's outputs and report (flushed here: a process stopped while serving keeps it): with `--serve`,
    keep serving until Ctrl-C or SIGTERM (as rerun's `script_teardown`); then wait at most the flush timeout for the
    viewer to take the rest, and say in one line if it did not."""
    sys.stdout.flush()
    if live is None:
        return
    if live.config.mode == "serve":
        try:  # the line inside: a signal that follows it at once ends the serving, not the command
            print(f"tnctl: the run is done; still serving it at {live.where}: Ctrl-C to stop", file=sys.stderr, flush=True)
            while True:
                time.sleep(1.0)
        except KeyboardInterrupt:  # also SIGTERM within `tnctl.cli.signals.stop_signals`: the end of serving, no failure
            pass
    note = live.close()
    if note:
        print(f"tnctl: {note}; the files written are complete", file=sys.stderr)
