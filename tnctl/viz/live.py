"""Live viewing: a run's recording sent to a rerun viewer while the run goes on (docs/recordings.md, "Live viewing").

A `LiveStream` is a second `rerun.RecordingStream` beside the in-memory one of `tnctl.viz.recording.Recording`,
with the same application id and recording id, connected to a viewer (`connect`: a viewer or gRPC server at a
URL; `serve`: a gRPC server of this process, with a web viewer; `spawn`: a native viewer started for it).
During the episode a feed (`EpisodeFeed`, `ControlFeed`) is the episode loop's per-step hook
(`tnctl.sim.episode.run_episode(on_step=...)`): every `every` control steps it sends the rows the run has so far for
the main entities, as columns, and counts them per entity (`LiveStream.sent`). At the end the recording is
logged whole as before; each entity's rows the feed already sent are not sent to the viewer again
(`Recording._rows`), so the viewer ends with the file's rows, none twice. The hook runs after a step's plant
update, outside the controller's timed step (`ControlTrace` timing), and never stops the run: a failure of the
live path is one line on stderr, after which the run goes on without it.

Kept as one module: the stream, its per-step feeds and their summary share one life cycle (open, send each step, flush, close).
"""

from __future__ import annotations

import socket
import sys
import time
import urllib.parse
import uuid
from collections.abc import Callable
from typing import Protocol

import numpy as np
import rerun as rr
import rerun.blueprint as rrb

from tnctl.control.controllers import TIMING_PARTS, ControlTrace
from tnctl.sim.pacing import Pacer
from tnctl.viz.live_config import DEFAULT_URL, LiveConfig
from tnctl.viz.recording import (
    COLORS,
    Drawn,
    send_scalars,
    send_series_style,
    send_strip_style,
    send_strips,
    skeleton,
)

#: rerun's default port of its web viewer (`rerun.serve_web_viewer`), taken when it is free.
WEB_VIEWER_PORT = 9090
#: Time a paced feed wants left before the next step is due to send at all, s: a turn's sending takes ~1 ms
#: (median; `tools/bench_live.py`), up to several on a busy machine.
PACED_BUDGET = 0.004
#: The timing series a closed loop streams as it goes (`TIMING_PARTS`): the whole step's wall time.
LIVE_TIMING = ("step",)


def one_line(err: BaseException) -> str:
    """An error's first line (rerun's own messages run over several, with install instructions)."""
    lines = str(err).strip().splitlines()
    return lines[0].strip().rstrip(".") if lines else type(err).__name__


def serve_web_viewer(connect_to: str) -> str:
    """Host rerun's web viewer for the gRPC server at `connect_to`; returns the page to open, which connects to it.

    The port is chosen here, not by rerun: taken or not, rerun's own default would be a port it only logs (it
    falls back to another when 9090 is in use), and its viewer connects to `connect_to` only in a browser it opens
    itself; the page returned names both (`?url=`). 9090 if free, else one the system gives.
    """
    for port in (WEB_VIEWER_PORT, 0, 0, 0):  # 0: one found free, which may be taken before rerun binds it
        port = port or _free_port()
        try:
            rr.serve_web_viewer(web_port=port, open_browser=False, connect_to=connect_to)
        except RuntimeError:  # in use
            continue
        return f"http://127.0.0.1:{port}/?url={urllib.parse.quote(connect_to, safe='')}"
    raise RuntimeError("no free port for the web viewer")


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("", 0))  # every interface, as rerun's web viewer binds
        return int(s.getsockname()[1])


class LiveStream:
    """The live stream of one run (see the module docstring); `close()` it at the end.

    Attributes:
        stream: the rerun stream the viewer receives.
        recording_id: its recording id (the run's `Recording` takes the same).
        name: the recording's name in the viewer (the file's stem, as the recording's).
        sent: rows sent so far per entity path.
        where: where a viewer finds the data (the URL connected to, or the served one).
        web: with "serve", the web viewer's page that shows it (`serve_web_viewer`); else None.
        failed: the first error of the live path, if any (then nothing more is sent).
    """

    def __init__(self, config: LiveConfig, app_id: str = "tnctl", name: str = "tnctl") -> None:
        self.config, self.name = config, name
        self.recording_id = str(uuid.uuid4())
        self.stream = rr.RecordingStream(app_id, recording_id=self.recording_id)
        self.sent: dict[str, int] = {}
        self.failed: str | None = None
        self.send_seconds: list[float] = []
        self.web: str | None = None
        if config.mode == "connect":
            self.stream.connect_grpc(config.target)
            self.where = config.target
        elif config.mode == "serve":
            self.where = self.stream.serve_grpc()
            self.web = serve_web_viewer(self.where)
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
            self.failed = f"{type(err).__name__}: {one_line(err)}"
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
            note = f"the viewer at {self.where} did not take all the data within {self.config.flush_timeout:g} s ({one_line(err)})"
        try:
            self.stream.disconnect()
        except Exception as err:
            note = note or f"disconnecting from {self.where} failed ({one_line(err)})"
        return note


def _batches(live: LiveStream, entity: str, count: int) -> slice | None:
    """Rows of `entity` not sent yet, of the `count` there are (None: none), marked as sent."""
    done = live.sent.get(entity, 0)
    if done >= count:
        return None
    live.sent[entity] = count
    return slice(done, count)


class EpisodeFeed:
    """`run_episode`'s `on_step`: the episode's rows so far (true state, measurement, torque, the 3D mechanism;
    `tnctl.viz.recording.log_episode`'s paths and values) to a live stream, each entity every `every` steps.

    The entities are sent in parts (a few series, or one 3D strip each), and the parts take turns: at step k
    the parts `i` with `i % every == k % every` send what they have not sent yet. A part costs a few send calls
    (~0.2 ms each, whatever the rows), so the work is spread over the steps instead of falling on one step in
    `every` (with `--realtime` it then fits in each period's slack, docs/recordings.md "Live viewing").

    Args:
        live: the stream.
        plant: the plant the episode runs on (names, bodies).
        dt: the control period, s (row k is at time `k * dt`, as `Episode.time`).
        blueprint: the layout the viewer shows (the file's).
        pacer: the episode's pacer (`--realtime`): a turn that finds less than `PACED_BUDGET` left before the next
            step is due is deferred (its parts send their rows at their next turn), so sending does not make the
            next step start late.
    """

    def __init__(
        self, live: LiveStream, plant: Drawn, dt: float, blueprint: rrb.Blueprint | None = None, pacer: Pacer | None = None
    ) -> None:
        self.live, self.dt, self.pacer = live, dt, pacer
        self.deferred = 0
        self.mech = plant.mechanism
        self.bodies = skeleton(plant)
        self.parts: list[Callable[[int, np.ndarray, np.ndarray, np.ndarray], None]] = [
            self._state,
            self._measurement,
            self._torque,
            self._mechanism,
        ]
        try:
            live.begin(blueprint)
            s = live.stream
            for name in self.mech.state_fields:
                send_series_style(s, f"/state/{name}", f"{name} true", COLORS["true"])
            for name in self.mech.joint_names:
                send_series_style(s, f"/measurement/{name}", f"{name} measured", COLORS["measured"], width=1.0)
            for act in self.mech.actuator_names:
                send_series_style(s, f"/torque/{act}", f"{act} torque", COLORS["true"])
            send_strip_style(s, "/world/mechanism", COLORS["true"], 0.01)
        except Exception as err:  # a live path that fails is reported, never the run's end
            live.fail(err)

    def __call__(self, k: int, xs: np.ndarray, ys: np.ndarray, us: np.ndarray) -> None:
        """After step `k - 1`: `xs[:k + 1]` `(., 2n)`, `ys[:k + 1]` `(., n)` and `us[:k]` `(., m)` hold the run so far."""
        every = self.live.config.every
        due = [part for i, part in enumerate(self.parts) if i % every == k % every]
        if self.live.failed is not None or not due:
            return
        if self.pacer is not None and (next_step := self.pacer.due(k)) is not None and next_step - time.perf_counter() < PACED_BUDGET:
            self.deferred += 1  # too little of the period left: these parts send their rows at their next turn
            return
        start = time.perf_counter()
        try:
            for part in due:
                part(k, xs, ys, us)
        except Exception as err:
            self.live.fail(err)
        self.live.send_seconds.append(time.perf_counter() - start)

    def _series(self, prefix: str, names: tuple[str, ...], count: int, data: np.ndarray) -> None:
        """Rows `[sent, count)` of `data` `(>= count, len(names))`, one series `prefix/name` per column."""
        for i, name in enumerate(names):
            if (r := _batches(self.live, f"{prefix}/{name}", count)) is not None:
                send_scalars(self.live.stream, f"{prefix}/{name}", self._times(r), data[r, i])

    def _times(self, r: slice) -> np.ndarray:
        return np.arange(r.start, r.stop) * self.dt  # what `Episode.time` holds, to the bit

    def _state(self, k: int, xs: np.ndarray, ys: np.ndarray, us: np.ndarray) -> None:
        self._series("/state", self.mech.state_fields, k + 1, xs)

    def _measurement(self, k: int, xs: np.ndarray, ys: np.ndarray, us: np.ndarray) -> None:
        self._series("/measurement", self.mech.joint_names, k + 1, ys)

    def _torque(self, k: int, xs: np.ndarray, ys: np.ndarray, us: np.ndarray) -> None:
        self._series("/torque", self.mech.actuator_names, k, us)

    def _mechanism(self, k: int, xs: np.ndarray, ys: np.ndarray, us: np.ndarray) -> None:
        if (r := _batches(self.live, "/world/mechanism", k + 1)) is not None:
            send_strips(self.live.stream, "/world/mechanism", self._times(r), self.bodies.strips(xs[r, : self.mech.n]))


class Traced(Protocol):
    """A controller with a `ControlTrace` (`tnctl.control.controllers.TracedController`)."""

    @property
    def trace(self) -> ControlTrace: ...


class ControlFeed(EpisodeFeed):
    """`EpisodeFeed` plus what a closed-loop controller's trace holds so far: the estimates (series and 3D), the step's
    time (`LIVE_TIMING`), and for an MPC its predictions (series, 3D) (`tnctl.viz.control.log_control`'s paths and
    values), in parts of their own. The rest (the other timing parts, the MPC's cost parts and solver statistics,
    adaptation) follows at the end: each series sent costs the run about as much as any other, whatever it shows."""

    def __init__(
        self,
        live: LiveStream,
        plant: Drawn,
        dt: float,
        controller: Traced,
        blueprint: rrb.Blueprint | None = None,
        pacer: Pacer | None = None,
    ) -> None:
        super().__init__(live, plant, dt, blueprint, pacer)
        self.controller = controller  # its trace is read at each part: `reset()` at the episode's start replaces it
        self.parts += [self._estimate, self._estimate_3d, self._timing, self._prediction, self._prediction_3d]
        try:
            s = live.stream
            for name in self.mech.state_fields:
                send_series_style(s, f"/estimate/{name}", f"{name} estimate", COLORS["estimate"])
            send_strip_style(s, "/world/estimate", COLORS["estimate"], 0.006)
            send_strip_style(s, "/world/prediction/mechanism", COLORS["prediction"], 0.004)
            send_strip_style(s, "/world/prediction/tip", COLORS["prediction"], 0.003)
        except Exception as err:
            live.fail(err)

    def _rows(self, entity: str, mpc: bool = False) -> tuple[ControlTrace, slice] | None:
        """The trace and its rows `entity` has not had (None: none; with `mpc`, none without MPC solutions)."""
        tr = self.controller.trace
        count = len(tr.solutions) if mpc else len(tr)
        done = self.live.sent.get(entity, 0)
        return (tr, slice(done, count)) if count > done else None

    def _trace_times(self, tr: ControlTrace, r: slice) -> np.ndarray:
        return np.asarray(tr.time[r], dtype=float)

    def _estimate(self, k: int, xs: np.ndarray, ys: np.ndarray, us: np.ndarray) -> None:
        for i, name in enumerate(self.mech.state_fields):
            if (got := self._rows(f"/estimate/{name}")) is not None:
                tr, r = got
                est = np.asarray(tr.estimate[r], dtype=float)
                _batches(self.live, f"/estimate/{name}", r.stop)
                send_scalars(self.live.stream, f"/estimate/{name}", self._trace_times(tr, r), est[:, i])

    def _estimate_3d(self, k: int, xs: np.ndarray, ys: np.ndarray, us: np.ndarray) -> None:
        if (got := self._rows("/world/estimate")) is not None:
            tr, r = got
            est = np.asarray(tr.estimate[r], dtype=float)[:, : self.mech.n]
            _batches(self.live, "/world/estimate", r.stop)
            send_strips(self.live.stream, "/world/estimate", self._trace_times(tr, r), self.bodies.strips(est))

    def _timing(self, k: int, xs: np.ndarray, ys: np.ndarray, us: np.ndarray) -> None:
        for i, part in enumerate(TIMING_PARTS):
            if part not in LIVE_TIMING:
                continue
            path = f"/timing/{part}_ms"
            if (got := self._rows(path)) is not None:
                tr, r = got
                timing = np.asarray(tr.timing[r], dtype=float).reshape(r.stop - r.start, len(TIMING_PARTS))
                _batches(self.live, path, r.stop)
                send_scalars(self.live.stream, path, self._trace_times(tr, r), timing[:, i] * 1e3)

    def _prediction(self, k: int, xs: np.ndarray, ys: np.ndarray, us: np.ndarray) -> None:
        for i, name in enumerate(self.mech.joint_names):
            path = f"/prediction/{name}"
            if (got := self._rows(path, mpc=True)) is not None:
                tr, r = got
                pred = np.stack([v.predicted for v in tr.solutions[r]])  # (B, N + 1, 2n)
                horizon = pred.shape[1] - 1
                if r.start == 0:
                    send_series_style(self.live.stream, path, f"{name} predicted {horizon} steps ahead", COLORS["prediction"])
                _batches(self.live, path, r.stop)
                send_scalars(self.live.stream, path, self._trace_times(tr, r) + horizon * self.dt, pred[:, -1, i])

    def _prediction_3d(self, k: int, xs: np.ndarray, ys: np.ndarray, us: np.ndarray) -> None:
        if (got := self._rows("/world/prediction/mechanism", mpc=True)) is None:
            return
        tr, r = got
        t = self._trace_times(tr, r)
        pts = self.bodies.points(np.stack([v.predicted for v in tr.solutions[r]])[:, :, : self.mech.n])  # (B, N + 1, P, 3)
        strips = pts[:, 1:] if self.bodies.is_chain else pts[:, 1:].reshape(len(t), -1, 2, 3)
        for path, data in (("/world/prediction/mechanism", strips), ("/world/prediction/tip", pts[:, :, -1, :])):
            if (rows := _batches(self.live, path, r.stop)) is not None:
                off = rows.start - r.start
                send_strips(self.live.stream, path, t[off:], data[off:])


def feed_summary(live: LiveStream | None, feed: EpisodeFeed | None = None) -> dict[str, float | int | str | None] | None:
    """What the live path cost the run: the steps it sent at, the wall time each took (off the timed step), ms, and the
    turns a paced run deferred (too little of the period left)."""
    if live is None:
        return None
    sec = np.asarray(live.send_seconds, dtype=float) * 1e3
    return {
        "where": live.where,
        "web": live.web,
        "sends": len(sec),
        "every_steps": live.config.every,
        "send_ms_median": float(np.median(sec)) if len(sec) else None,
        "send_ms_max": float(sec.max()) if len(sec) else None,
        "deferred": feed.deferred if feed is not None else 0,
        "failed": live.failed,
    }
