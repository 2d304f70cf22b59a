"""The plant server: a MuJoCo plant behind a socket at wall-clock pace (`tnctl plant serve`, docs/remote.md).

Each session (one client, one episode): handshake -> `run_episode` on the MuJoCo plant with a
`_Link` as its controller, paced by `tnctl.sim.pacing.Pacer`. At the start of period k the link sends the
observation k and waits for the command k until `timeout` after it; a command that is late, missing,
non-finite or for another step is replaced by the safe action (zero torque, or the last applied one) and
counted. Every torque is clipped to the actuator limits (the plant saturates it too) before it reaches
MuJoCo: nothing a client sends can apply more. The simulated plant applies the torque over the period
that began when the observation was sent (what the in-process loop does); a hardware driver behind the
same protocol applies it when it arrives.

Kept as one module: the link, the session and the server share one session's state and clock; the client is
`tnctl.sim.plant_client`.
"""

from __future__ import annotations

import contextlib
import json
import math
import select
import socket
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from tnctl.sim.conventions import CONTROL_PERIOD
from tnctl.sim.episode import Switch, run_episode
from tnctl.sim.errors import ConfigError
from tnctl.sim.limits import check_steps
from tnctl.sim.model import PlantSpec, build
from tnctl.sim.pacing import Pacer
from tnctl.sim.plant import DIVERGED, OK, Plant, PlantConfig
from tnctl.sim.protocol import (
    ABORTED,
    END,
    RUNNING,
    CommandParser,
    ProtocolError,
    encode_observation,
    hello_line,
    parse_hello,
)
from tnctl.sim.protocol import DIVERGED as OBS_DIVERGED
from tnctl.sim.remote import DEFAULT_HOST, HANDSHAKE_TIMEOUT, SAFE_ACTIONS, close_link, mechanism_hello, mechanism_mismatch, read_line
from tnctl.sim.switch import check_switch

# -- the server ----------------------------------------------------------------------------------------------
#: What one control step of a session costs to keep (the episode's arrays, the commanded torques, reply times), bytes,
#: generously: `ServerConfig.max_duration` must fit.
BYTES_PER_STEP = 2048


@dataclass(frozen=True)
class ServerConfig:
    """A plant server's options (`tnctl plant serve`).

    Attributes:
        host, port: where it listens (port 0: any free one; `PlantServer.port` says which).
        on_timeout: the safe action for a late, missing or invalid command: "zero" torque, or "hold" the last applied.
        timeout: how long after sending an observation a command may arrive, s (< the control period: the
            physics step must fit after it).
        max_missed: consecutive periods without a valid command after which the session ends (the client stalled).
        max_duration: the longest episode a client may ask for, s.
        lockstep: no pacing: each period starts when the last one's command came (or its timeout passed), so the
            episode runs as fast, or as slowly, as the client answers; `timeout` may then exceed the period. For
            a simulated plant only (a real one keeps its own time); the episode is the in-process one whatever
            the machine's load.
        true_state: whether observations carry the true state; False: NaN, as a hardware driver without a state
            sensor sends (the handshake says so: a client must then judge the run on its own estimate).
    """

    host: str = DEFAULT_HOST
    port: int = 0
    on_timeout: str = "zero"
    timeout: float = 0.008
    max_missed: int = 50
    max_duration: float = 600.0
    lockstep: bool = False
    true_state: bool = True

    def __post_init__(self) -> None:
        if self.on_timeout not in SAFE_ACTIONS:
            raise ConfigError(f"ServerConfig.on_timeout {self.on_timeout!r} is not one of {', '.join(SAFE_ACTIONS)}")
        if not 0 <= self.port <= 65535:
            raise ConfigError(f"ServerConfig.port must be 0-65535, got {self.port}")
        if not (0 < self.timeout < (math.inf if self.lockstep else CONTROL_PERIOD)):
            within = "> 0 s" if self.lockstep else f"in (0, {CONTROL_PERIOD:g}) s (the physics step must fit in the period)"
            raise ConfigError(f"ServerConfig.timeout must be {within}, got {self.timeout:g}")
        if self.max_missed < 1:
            raise ConfigError(f"ServerConfig.max_missed must be >= 1, got {self.max_missed}")
        if not (self.max_duration > 0 and math.isfinite(self.max_duration)):
            raise ConfigError(f"ServerConfig.max_duration must be > 0 s, got {self.max_duration}")
        check_steps(self.max_duration, CONTROL_PERIOD, BYTES_PER_STEP, "ServerConfig.max_duration")  # a session's arrays


#: How often a session waiting for a command looks whether the server was stopped (`PlantServer.stop`), s.
STOP_POLL = 0.1
#: The outcome of a session the server was stopped in (`PlantServer.stop`: Ctrl-C).
INTERRUPTED = "interrupted: the server was stopped"


class _SessionOver(Exception):
    """The client is gone (disconnected) or stalled: the episode stops where it is.

    Attributes:
        connected: the connection still works (a stalled client): it gets an `ABORTED` observation and the summary.
    """

    def __init__(self, message: str, connected: bool = False) -> None:
        super().__init__(message)
        self.connected = connected


@dataclass
class LinkCounts:
    """What a session's link saw, counted (the session summary's `counts`)."""

    commands: int = 0  #: valid commands applied
    timeouts: int = 0  #: periods with no command for the step by the deadline (safe action)
    invalid: int = 0  #: commands for the step with a non-finite torque (safe action)
    clipped: int = 0  #: commands beyond the torque limits (clipped to them)
    late: int = 0  #: commands for a step already over (discarded)
    wrong_step: int = 0  #: commands for a step not yet observed, or a second one for a step (discarded)
    garbage_bytes: int = 0  #: bytes that were no valid command frame
    bad_frames: int = 0  #: frames with the command magic and a bad checksum


class _Link:
    """The server side of a session as `run_episode`'s controller: sends observation k, returns the torque to apply."""

    def __init__(self, conn: socket.socket, plant: Plant, config: ServerConfig, stop: threading.Event) -> None:
        self.conn, self.plant, self.config, self.stop = conn, plant, config, stop
        m = plant.mechanism.m
        self.parser = CommandParser(m)
        self.counts = LinkCounts()
        self.k = 0
        self.missed_in_row = 0
        self.reply_s: list[float] = []
        self.last_applied = np.zeros(m)  # what this link passed on for the step before (the observation's `applied`)
        self.commanded: list[np.ndarray] = []  # what it passed on at each step (the episode's `commanded`)

    def reset(self) -> None:
        self.k = 0

    def _send(self, data: bytes) -> None:
        try:
            self.conn.sendall(data)
        except OSError as err:
            raise _SessionOver(f"the client went away ({err.strerror or err})") from None

    def observe(self, status: int, t: float, y: np.ndarray, x: np.ndarray) -> None:
        x = x if self.config.true_state else np.full_like(x, np.nan)
        self._send(encode_observation(self.k, status, t, y, x, self.last_applied))

    def __call__(self, t: float, y: np.ndarray, x: np.ndarray) -> np.ndarray:
        k = self.k
        self._stopped()
        sent = time.perf_counter()
        self.observe(RUNNING, t, y, x)
        u = self.last_applied = self._await(k, sent + self.config.timeout)
        self.commanded.append(u)
        self.k += 1
        return u

    def _stopped(self) -> None:
        if self.stop.is_set():
            raise _SessionOver(INTERRUPTED, connected=True)

    def _safe(self) -> np.ndarray:
        return self.plant.saturate(self.last_applied) if self.config.on_timeout == "hold" else np.zeros(self.plant.mechanism.m)

    def _missed(self) -> np.ndarray:
        """No valid command this period: the safe action, or the end of the session after `max_missed` in a row."""
        self.missed_in_row += 1
        if self.missed_in_row >= self.config.max_missed:
            raise _SessionOver(f"the client stalled: no valid command for {self.missed_in_row} periods", connected=True)
        return self._safe()

    def _await(self, k: int, deadline: float) -> np.ndarray:
        c = self.counts
        while True:
            left = deadline - time.perf_counter()
            if left <= 0:
                c.timeouts += 1
                return self._missed()
            ready, _, _ = select.select([self.conn], [], [], min(left, STOP_POLL))
            if not ready:
                self._stopped()
                continue
            try:
                data = self.conn.recv(65536)
            except OSError as err:
                data, why = b"", err.strerror or str(err)
            else:
                why = "disconnected"
            if not data:
                raise _SessionOver(f"the client went away ({why}) at step {k}")
            chosen: np.ndarray | None = None
            for step, u in self.parser.feed(data):
                if step < k:
                    c.late += 1
                elif step > k or chosen is not None:  # not yet observed, or a second one for this step
                    c.wrong_step += 1
                else:
                    chosen = u
            if chosen is None:
                continue
            if not np.all(np.isfinite(chosen)):
                c.invalid += 1
                return self._missed()
            self.missed_in_row = 0
            clipped = self.plant.saturate(chosen)
            c.clipped += int(not np.array_equal(clipped, chosen))
            c.commands += 1
            self.reply_s.append(time.perf_counter() - (deadline - self.config.timeout))
            return clipped


class _Progress:
    """`run_episode`'s `on_step` in a session: where the episode is, to cut it there if the server is stopped."""

    def __init__(self) -> None:
        self.k = 0
        self.rows: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None

    def __call__(self, k: int, xs: np.ndarray, ys: np.ndarray, us: np.ndarray) -> None:
        self.k, self.rows = k, (xs, ys, us)  # the episode's own buffers, kept to be cut once the loop has stopped

    def arrays(self, dt: float, commanded: list[np.ndarray]) -> dict[str, np.ndarray]:
        """The episode up to the last step that ended (empty before the first), as `Episode.arrays` and `commanded`."""
        if self.rows is None:
            return {}
        k, (xs, ys, us) = self.k, self.rows
        return {"time": np.arange(k + 1) * dt, "true_state": xs[: k + 1].copy(), "measurement": ys[: k + 1].copy(),
                "torque": us[:k].copy(), "commanded": np.array(commanded[:k])}  # fmt: skip


@dataclass
class Session:
    """One served episode: what happened and the arrays, for the server's `--json` and `--out`."""

    client: str
    outcome: str  #: "end", "diverged", "refused: ...", or how the client was lost
    steps: int = 0
    counts: LinkCounts = field(default_factory=LinkCounts)
    reply_ms: dict[str, float] = field(default_factory=dict)
    realtime: dict[str, float | int] = field(default_factory=dict)
    arrays: dict[str, np.ndarray] = field(default_factory=dict)

    def summary(self) -> dict[str, Any]:
        """The JSON a session ends with (sent to the client, and written by `--json`)."""
        return {
            "client": self.client,
            "outcome": self.outcome,
            "steps": self.steps,
            "counts": vars(self.counts),
            "reply_ms": self.reply_ms,
            "realtime": self.realtime,
        }


def _stats_ms(seconds: Sequence[float]) -> dict[str, float]:
    if not seconds:
        return {}
    ms = np.asarray(seconds) * 1e3
    return {"median": float(np.median(ms)), "p99": float(np.percentile(ms, 99)), "max": float(ms.max())}


def describe(summary: dict[str, Any]) -> str:
    """One line of a session's summary (`Session.summary`): outcome, steps, bad commands, reply times, misses."""
    c = summary["counts"]
    parts = [summary["outcome"], f"{summary['steps']} steps"]
    bad = {"timeouts": c["timeouts"], "invalid": c["invalid"], "clipped": c["clipped"], "late": c["late"],
           "wrong step": c["wrong_step"], "bad frames": c["bad_frames"], "garbage bytes": c["garbage_bytes"]}  # fmt: skip
    parts.append(", ".join(f"{v} {k}" for k, v in bad.items() if v) or "no bad commands")
    reply = summary.get("reply_ms") or {}
    if reply:
        parts.append(f"reply {reply['median']:.3f} ms median / {reply['p99']:.3f} ms p99")
    if (summary.get("realtime") or {}).get("steps"):
        parts.append(f"{summary['realtime']['deadline_misses']} deadline misses")
    return "; ".join(parts)


class PlantServer:
    """A plant behind a TCP socket: `serve(sessions)` accepts clients one at a time and runs an episode for each.

    Args:
        make_plant: a fresh plant for each session (its noise generator seeded the same way each time).
        x0: the state every episode starts from `(2n,)`.
        switches: mid-episode parameter changes of every episode.
        config: where to listen and how to treat late or bad commands.
    Raises:
        ConfigError: the address cannot be bound (named, with the system's reason).
    """

    def __init__(
        self, make_plant: Callable[[], Plant], x0: np.ndarray, switches: Sequence[Switch] = (), config: ServerConfig | None = None
    ) -> None:
        self.make_plant, self.x0, self.switches = make_plant, np.asarray(x0, float), tuple(switches)
        self.config = config or ServerConfig()
        self.mechanism = make_plant().mechanism
        self.sock = socket.socket(socket.AF_INET6 if ":" in self.config.host else socket.AF_INET, socket.SOCK_STREAM)
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            self.sock.bind((self.config.host, self.config.port))
            self.sock.listen(1)
        except OSError as err:
            self.sock.close()
            raise ConfigError(f"cannot listen on {self.config.host}:{self.config.port}: {err.strerror or err}") from None
        self.port = int(self.sock.getsockname()[1])
        self._stop = threading.Event()
        self._busy = False  # a client is being served (from its connection to its session's report)

    @classmethod
    def from_spec(cls, spec: PlantSpec, x0: np.ndarray, config: ServerConfig | None = None, seed: int = 0) -> PlantServer:
        """A server of the plant `spec` describes (noises, delay and switches too); every session's plant draws its
        noise from `seed`, so that an episode is reproducible whoever connects when."""
        model, plant_config = build(spec.model()), PlantConfig.of(spec)
        switches = [Switch(t, to) for t, to in spec.switch_plants()]
        for sw in switches:  # checked now (built, and one a running simulation can carry out), not at a session's switch time
            check_switch(model.model, sw.spec)
        return cls(lambda: Plant(build(spec.model()), plant_config, np.random.default_rng(seed)), x0, switches, config)

    @property
    def url(self) -> str:
        return f"tcp://{self.config.host}:{self.port}"

    def close(self) -> None:
        self.sock.close()

    @property
    def stopped(self) -> bool:
        """`stop()` was called: `serve` returned, or returns after the session in progress."""
        return self._stop.is_set()

    def stop(self) -> bool:
        """Stop serving (Ctrl-C; safe to call from a signal handler): a session in progress ends at its next period with
        the outcome `INTERRUPTED` (its client told with an aborted observation and the summary, `on_session` called with
        it, its arrays up to there), then `serve` returns. Returns whether a client was being served; if not, `serve`
        is waiting in `accept`, which the caller must break itself (a signal handler raising `KeyboardInterrupt`)."""
        self._stop.set()
        return self._busy

    def serve(self, sessions: int = 1, on_session: Callable[[Session], None] | None = None) -> list[Session]:
        """Serve `sessions` episodes (0: until `stop`); a refused handshake is no session. Returns them."""
        done: list[Session] = []
        while not self._stop.is_set() and (sessions == 0 or sum(not s.outcome.startswith("refused") for s in done) < sessions):
            conn, addr = self.sock.accept()
            self._busy = True
            try:
                client = f"{addr[0]}:{addr[1]}"
                with conn:
                    conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
                    try:
                        session = self._session(conn, client)
                    except Exception as err:  # a server outlives any one session's failure; the session says what it was
                        session = Session(client=client, outcome=f"error: {type(err).__name__}: {err}")
                done.append(session)
                if on_session is not None:
                    on_session(session)
            finally:
                self._busy = False
        return done

    def _session(self, conn: socket.socket, client: str) -> Session:
        mech_hello = mechanism_hello(self.mechanism)
        try:
            line, early = read_line(conn, HANDSHAKE_TIMEOUT, "the client")
            hello = parse_hello(line, "the client")
            problem = mechanism_mismatch(mech_hello, hello)
            if problem is not None:
                raise ProtocolError(f"the client is for another mechanism: {problem}")
            duration = hello.get("duration")
            longest = self.config.max_duration
            if isinstance(duration, bool) or not (isinstance(duration, (int, float)) and CONTROL_PERIOD <= duration <= longest):
                raise ProtocolError(
                    f"the client asks for an episode of {duration!r} s; this plant serves [{CONTROL_PERIOD:g}, {longest:g}] s"
                )
        except (ProtocolError, OSError) as err:
            with contextlib.suppress(OSError):
                conn.sendall(hello_line({"ok": False, "error": str(err)}))
            return Session(client=client, outcome=f"refused: {err}")
        plant = self.make_plant()
        steps = round(float(hello["duration"]) / plant.dt)
        cfg = self.config
        accept = {"ok": True, **mech_hello, "period": plant.dt, "steps": steps, "true_state": cfg.true_state}
        accept |= {"on_timeout": cfg.on_timeout, "timeout_s": cfg.timeout, "lockstep": cfg.lockstep}
        try:
            conn.sendall(hello_line(accept))
        except OSError as err:
            return Session(client=client, outcome=f"the client went away ({err.strerror or err}) during the handshake")
        # A send that cannot go out within this (a client that stopped reading) ends the session instead of blocking it.
        conn.settimeout(HANDSHAKE_TIMEOUT)
        link = _Link(conn, plant, cfg, self._stop)
        link.counts.wrong_step += len(link.parser.feed(early))  # commands before any observation answer nothing
        pacer = None if cfg.lockstep else Pacer(plant.dt, sleep=True)  # the server's own work is tiny: leave the core to the client
        session = Session(client=client, outcome="end")
        connected = True  # whether the client can still be told how the session ended
        progress = _Progress()
        try:
            ep = run_episode(plant, link, self.x0, steps * plant.dt, self.switches, pacer=pacer, on_step=progress)
            link.k = len(ep.time) - 1
            session.outcome = "diverged" if ep.status == DIVERGED else "end"
            link.observe(END if ep.status == OK else OBS_DIVERGED, float(ep.time[-1]), ep.measurement[-1], ep.true_state[-1])
            session.arrays = {**ep.arrays(), "commanded": ep.commanded}
            session.steps = len(ep.torque)
        except _SessionOver as over:
            session.outcome = str(over)
            session.steps = link.k
            connected = over.connected
            if session.outcome == INTERRUPTED:  # what ran is kept (`--out`): the server's user stopped it, not the client
                session.arrays = progress.arrays(plant.dt, link.commanded)
            if connected:  # tell the client why, in the same frame and summary as a normal end
                try:
                    link.observe(ABORTED, link.k * plant.dt, plant.measure(), plant.state)
                except _SessionOver:
                    connected = False
        session.counts = link.counts
        session.counts.garbage_bytes, session.counts.bad_frames = link.parser.garbage_bytes, link.parser.bad_frames
        session.reply_ms = _stats_ms(link.reply_s)
        session.realtime = pacer.summary() if pacer is not None else {}
        if connected:
            with contextlib.suppress(OSError):
                conn.sendall((json.dumps(session.summary(), allow_nan=False) + "\n").encode())
                close_link(conn)
        return session
