"""Live viewing: a run's recording sent to a rerun viewer while the run goes on (docs/recordings.md, "Live viewing").

A `LiveStream` is a second `rerun.RecordingStream` beside the in-memory one of `tnctl.viz.recording.Recording`,
with the same application id and recording id, connected to a viewer (`connect`: a viewer or gRPC server at a
URL; `serve`: a gRPC server of this process, with a web viewer; `spawn`: a native viewer started for it).
During the episode a feed (`EpisodeFeed`, `ControlFeed`) is the episode loop's per-step hook
(`sim.episode.run_episode(on_step=...)`): every `every` control steps it sends the rows the run has so far for
the main entities, as columns, and counts them per entity (`LiveStream.sent`). At the end the recording is
logged whole as before; each entity's rows the feed already sent are not sent to the viewer again
(`Recording._rows`), so the viewer ends with the file's rows, none twice. The hook runs after a step's plant
update, outside the controller's timed step (`ControlTrace` timing), and never stops the run: a failure of the
live path is one line on stderr, after which the run goes on without it.
"""

from __future__ import annotations

import socket
import sys
import time
import urllib.parse
import uuid
from dataclasses import dataclass
from typing import Protocol

import numpy as np
import rerun as rr
import rerun.blueprint as rrb

from sim.errors import ConfigError
from tnctl.control.controllers import TIMING_PARTS, ControlTrace
from tnctl.control.mpc import COST_PARTS
from tnctl.viz.recording import (
    COLORS,
    Drawn,
    send_scalars,
    send_series_style,
    send_strip_style,
    send_strips,
    skeleton,
)

MODES = ("connect", "serve", "spawn")
#: rerun's own default (`RecordingStream.connect_grpc`, `rerun --connect`).
DEFAULT_URL = "rerun+http://127.0.0.1:9876/proxy"
#: How long a TCP connect to the viewer may take before the run counts it absent, s (a local viewer answers in
#: well under a millisecond; rerun's gRPC client would otherwise buffer silently for one that is not there).
PROBE_TIMEOUT = 0.5
_SCHEMES = {"rerun": 443, "rerun+https": 443, "rerun+http": 80}


def viewer_address(url: str) -> tuple[str, int]:
    """`(host, port)` of a rerun gRPC URL (`rerun+http://HOST:PORT/proxy`), as `connect_grpc` takes it; one line if malformed."""
    parts = urllib.parse.urlsplit(url)
    if parts.scheme not in _SCHEMES or not parts.hostname:
        raise ConfigError(f"--url {url!r}: expected rerun+http://HOST:PORT/proxy (schemes: {', '.join(_SCHEMES)})")
    try:
        port = parts.port
    except ValueError:
        raise ConfigError(f"--url {url!r}: the port is not a number in 0-65535") from None
    if parts.path.rstrip("/") != "/proxy":
        raise ConfigError(f"--url {url!r}: the path must be /proxy, as rerun's viewers serve it")
    return parts.hostname, port if port is not None else _SCHEMES[parts.scheme]


def viewer_listening(url: str, timeout: float = PROBE_TIMEOUT) -> bool:
    """Whether something accepts a TCP connection at the URL's host and port within `timeout` s."""
    host, port = viewer_address(url)
    try:
        with socket.create_connection((host, port), timeout=timeout):
            return True
    except OSError:
        return False


@dataclass(frozen=True)
class LiveConfig:
    """Where and how often a run streams live.

    Attributes:
        mode: "connect" (to `url`), "serve" (a gRPC server of this process and a web viewer) or "spawn"
            (start a native viewer and connect to it).
        url: the viewer's gRPC URL for "connect" (None: rerun's default `DEFAULT_URL`).
        every: control steps per batch sent (10: every 100 ms of simulated time).
        flush_timeout: s the end of the run waits for the viewer to take what is left, at most.
    """

    mode: str = "connect"
    url: str | None = None
    every: int = 10
    flush_timeout: float = 2.0

    def __post_init__(self) -> None:
        if self.mode not in MODES:
            raise ConfigError(f"LiveConfig.mode {self.mode!r}: valid: {', '.join(MODES)}")
        if not (isinstance(self.every, int) and self.every >= 1):
            raise ConfigError(f"LiveConfig.every must be an integer >= 1 (control steps per batch), got {self.every!r}")
        if not self.flush_timeout >= 0:
            raise ConfigError(f"LiveConfig.flush_timeout must be >= 0 s, got {self.flush_timeout}")
        if self.url is not None:
            if self.mode != "connect":
                raise ConfigError(f"--url names a viewer to connect to; --{self.mode} starts its own")
            viewer_address(self.url)

    @property
    def target(self) -> str:
        return self.url or DEFAULT_URL


class LiveStream:
    """The live stream of one run (see the module docstring); `close()` it at the end.

    Attributes:
        stream: the rerun stream the viewer receives.
        recording_id: its recording id (the run's `Recording` takes the same).
        name: the recording's name in the viewer (the file's stem, as the recording's).
        sent: rows sent so far per entity path.
        where: where a viewer finds the data (the URL connected to, or the served one).
        failed: the first error of the live path, if any (then nothing more is sent).
    """

    def __init__(self, config: LiveConfig, app_id: str = "tnctl", name: str = "tnctl") -> None:
        self.config, self.name = config, name
        self.recording_id = str(uuid.uuid4())
        self.stream = rr.RecordingStream(app_id, recording_id=self.recording_id)
        self.sent: dict[str, int] = {}
        self.failed: str | None = None
        self.send_seconds: list[float] = []
        if config.mode == "connect":
            self.stream.connect_grpc(config.target)
            self.where = config.target
        elif config.mode == "serve":
            self.where = self.stream.serve_grpc()
            rr.serve_web_viewer(open_browser=False, connect_to=self.where)
        else:
            self.stream.spawn()
            self.where = DEFAULT_URL

    def begin(self, blueprint: rrb.Blueprint | None) -> None:
        """The layout (as the file's: a default, not forced on a user's edited one) and the name, before any data."""
        if blueprint is not None:
            self.stream.send_blueprint(blueprint, make_active=False, make_default=True)
        self.stream.send_recording_name(self.name)

    def fail(self, err: BaseException) -> None:
        if self.failed is None:
            self.failed = f"{type(err).__name__}: {err}"
            print(f"tnctl: live view stopped ({self.failed}); the run goes on, its files are complete", file=sys.stderr)

    def close(self) -> str | None:
        """Wait (at most `flush_timeout` s) for the viewer to take what is left, then disconnect.

        Returns:
            None, or one line saying what the viewer may lack (it did not take everything in time).
        """
        note = None
        try:
            self.stream.flush(timeout_sec=self.config.flush_timeout)
        except Exception as err:  # rerun raises a bare RuntimeError on a timeout; the run's files are not concerned
            note = f"the viewer at {self.where} did not take all the data within {self.config.flush_timeout:g} s ({err})"
        try:
            self.stream.disconnect()
        except Exception as err:
            note = note or f"disconnecting from {self.where} failed ({err})"
        return note


def _batches(live: LiveStream, entity: str, count: int) -> slice | None:
    """Rows of `entity` not sent yet, of the `count` there are (None: none), marked as sent."""
    done = live.sent.get(entity, 0)
    if done >= count:
        return None
    live.sent[entity] = count
    return slice(done, count)


class EpisodeFeed:
    """`run_episode`'s `on_step`: every `every` steps, the episode's rows so far (true state, measurement, torque,
    the 3D mechanism; `tnctl.viz.recording.log_episode`'s paths and values) to a live stream.

    Args:
        live: the stream.
        plant: the plant the episode runs on (names, bodies).
        dt: the control period, s (row k is at time `k * dt`, as `Episode.time`).
        blueprint: the layout the viewer shows (the file's).
    """

    def __init__(self, live: LiveStream, plant: Drawn, dt: float, blueprint: rrb.Blueprint | None = None) -> None:
        self.live, self.dt = live, dt
        self.mech = plant.mechanism
        self.bodies = skeleton(plant)
        self._last = 0
        try:
            live.begin(blueprint)
            s = live.stream
            for name_ in self.mech.state_fields:
                send_series_style(s, f"/state/{name_}", f"{name_} true", COLORS["true"])
            for name_ in self.mech.joint_names:
                send_series_style(s, f"/measurement/{name_}", f"{name_} measured", COLORS["measured"], width=1.0)
            for act in self.mech.actuator_names:
                send_series_style(s, f"/torque/{act}", f"{act} torque", COLORS["true"])
            send_strip_style(s, "/world/mechanism", COLORS["true"], 0.01)
        except Exception as err:  # a live path that fails is reported, never the run's end
            live.fail(err)

    def __call__(self, k: int, xs: np.ndarray, ys: np.ndarray, us: np.ndarray) -> None:
        """After step `k - 1`: `xs[:k + 1]` `(., 2n)`, `ys[:k + 1]` `(., n)` and `us[:k]` `(., m)` hold the run so far."""
        if self.live.failed is not None or k - self._last < self.live.config.every:
            return
        self._last = k
        start = time.perf_counter()
        try:
            self.send(k, xs, ys, us)
        except Exception as err:
            self.live.fail(err)
        self.live.send_seconds.append(time.perf_counter() - start)

    def send(self, k: int, xs: np.ndarray, ys: np.ndarray, us: np.ndarray) -> None:
        s, live, mech = self.live.stream, self.live, self.mech
        times = np.arange(k + 1) * self.dt  # what `Episode.time` holds, to the bit
        for i, name in enumerate(mech.state_fields):
            if (r := _batches(live, f"/state/{name}", k + 1)) is not None:
                send_scalars(s, f"/state/{name}", times[r], xs[r, i])
        for i, name in enumerate(mech.joint_names):
            if (r := _batches(live, f"/measurement/{name}", k + 1)) is not None:
                send_scalars(s, f"/measurement/{name}", times[r], ys[r, i])
        for i, act in enumerate(mech.actuator_names):
            if (r := _batches(live, f"/torque/{act}", k)) is not None:
                send_scalars(s, f"/torque/{act}", times[r], us[r, i])
        if (r := _batches(live, "/world/mechanism", k + 1)) is not None:
            send_strips(s, "/world/mechanism", times[r], self.bodies.strips(xs[r, : mech.n]))


class Traced(Protocol):
    """A controller with a `ControlTrace` (`tnctl.control.controllers.TracedController`)."""

    @property
    def trace(self) -> ControlTrace: ...


class ControlFeed(EpisodeFeed):
    """`EpisodeFeed` plus what a closed-loop controller's trace holds so far: the estimates (series and 3D), the time
    per step's parts, and for an MPC its predictions (series, 3D) and cost parts (`tnctl.viz.control.log_control`'s
    paths and values)."""

    def __init__(
        self,
        live: LiveStream,
        plant: Drawn,
        dt: float,
        controller: Traced,
        blueprint: rrb.Blueprint | None = None,
    ) -> None:
        super().__init__(live, plant, dt, blueprint)
        self.controller = controller  # its trace is read at each batch: `reset()` at the episode's start replaces it
        try:
            s = live.stream
            for name_ in self.mech.state_fields:
                send_series_style(s, f"/estimate/{name_}", f"{name_} estimate", COLORS["estimate"])
            send_strip_style(s, "/world/estimate", COLORS["estimate"], 0.006)
        except Exception as err:
            live.fail(err)

    def send(self, k: int, xs: np.ndarray, ys: np.ndarray, us: np.ndarray) -> None:
        super().send(k, xs, ys, us)
        tr, s, live, n = self.controller.trace, self.live.stream, self.live, self.mech.n
        count = len(tr)
        start = live.sent.get("/world/estimate", 0)
        if count <= start:
            return
        r = slice(start, count)
        t = np.asarray(tr.time[r], dtype=float)
        est = np.asarray(tr.estimate[r], dtype=float)[:, : 2 * n]
        for i, name in enumerate(self.mech.state_fields):
            if _batches(live, f"/estimate/{name}", count) is not None:
                send_scalars(s, f"/estimate/{name}", t, est[:, i])
        _batches(live, "/world/estimate", count)
        send_strips(s, "/world/estimate", t, self.bodies.strips(est[:, :n]))
        timing = np.asarray(tr.timing[r], dtype=float).reshape(len(t), len(TIMING_PARTS))
        for i, part in enumerate(TIMING_PARTS):
            if _batches(live, f"/timing/{part}_ms", count) is not None:
                send_scalars(s, f"/timing/{part}_ms", t, timing[:, i] * 1e3)
        if len(tr.solutions) < count:  # no MPC (the LQR): no plan to show
            return
        sols = tr.solutions[r]
        pred = np.stack([v.predicted for v in sols])  # (B, N + 1, 2n)
        horizon = pred.shape[1] - 1
        dt = float(tr.time[1] - tr.time[0]) if len(tr.time) > 1 else 0.01  # as log_control takes it
        for i, name in enumerate(self.mech.joint_names):
            path = f"/prediction/{name}"
            if start == 0:
                send_series_style(s, path, f"{name} predicted {horizon} steps ahead", COLORS["prediction"])
            if _batches(live, path, count) is not None:
                send_scalars(s, path, t + horizon * dt, pred[:, -1, i])
        pts = self.bodies.points(pred[:, :, :n])  # (B, N + 1, P, 3)
        strips = pts[:, 1:] if self.bodies.is_chain else pts[:, 1:].reshape(len(t), -1, 2, 3)
        for path, data, radius in (("/world/prediction/mechanism", strips, 0.004), ("/world/prediction/tip", pts[:, :, -1, :], 0.003)):
            if start == 0:
                send_strip_style(s, path, COLORS["prediction"], radius)
            if _batches(live, path, count) is not None:
                send_strips(s, path, t, data)
        cost = np.array([[v.cost[p] for p in (*COST_PARTS, "total")] for v in sols])
        for i, part in enumerate((*COST_PARTS, "total")):
            if _batches(live, f"/mpc/cost/{part}", count) is not None:
                send_scalars(s, f"/mpc/cost/{part}", t, cost[:, i])


def feed_summary(live: LiveStream | None) -> dict[str, float | int | str | None] | None:
    """What the live path cost the run: batches sent and the wall time of each (off the timed step), ms."""
    if live is None:
        return None
    sec = np.asarray(live.send_seconds, dtype=float) * 1e3
    return {
        "where": live.where,
        "batches": len(sec),
        "every_steps": live.config.every,
        "send_ms_median": float(np.median(sec)) if len(sec) else None,
        "send_ms_max": float(sec.max()) if len(sec) else None,
        "failed": live.failed,
    }
